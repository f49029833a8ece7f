"""A small self-contained WebGL viewer for the gallery: a click on a shape opens its mesh and
medial points in a dialog (drag: rotate, wheel: zoom, double-click: reset).

No library and no network: the script below is written for this report, and each shape's data is
inline JSON (decimated mesh, vertices rounded to 1e-3 of the unit frame, medial points
subsampled), so one HTML file works offline.
"""
from __future__ import annotations

import json

import numpy as np

from gem3d_bench.reports.plots import decimate

VIEW_FACES = 3000  # display only: keeps a shape's JSON near 50 kB
VIEW_MEDIAL = 1500


def _subsample(p: np.ndarray, n: int, key: str) -> np.ndarray:
    """Deterministic subsample of at most ``n`` rows (seeded from the shape id)."""
    if len(p) <= n:
        return p
    import zlib

    rng = np.random.default_rng(zlib.crc32(key.encode("utf-8")))
    return p[np.sort(rng.choice(len(p), n, replace=False))]


def shape_payload(shape_id: str, *, vertices=None, faces=None, surface=None, medial=None, up: str = "y") -> dict:
    """JSON-ready viewer data of one shape.

    vertices : (V, 3) float, faces : (F, 3) int, surface : (N, 3) float, medial : (P, 3) float — any
    may be None. Returns ``{"id", "up", "v": [x, y, z, ...], "f": [i, j, k, ...], "p": [...], "m": [...]}``
    with ``v``/``p``/``m`` flat coordinate lists centred on the shape and scaled to unit size.
    """
    def arr(a, name):
        if a is None:
            return None
        a = np.asarray(a, np.float64)
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"viewer: {name} must be (N, 3), got shape {a.shape}")
        a = a[np.isfinite(a).all(axis=1)]
        return a if len(a) else None

    v, s, m = arr(vertices, "vertices"), arr(surface, "surface"), arr(medial, "medial")
    f = None
    if v is not None and faces is not None:
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"viewer: faces must be (F, 3), got shape {f.shape}")
        if len(f):
            v, f = decimate(v, f, VIEW_FACES)
        else:
            f = None
    ref = v if f is not None else s if s is not None else m
    if ref is None:
        raise ValueError(f"viewer: shape {shape_id!r} has nothing to show")
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    c, size = (lo + hi) / 2, float((hi - lo).max()) or 1.0

    def flat(a):
        return [] if a is None else np.round((a - c) / size, 3).ravel().tolist()

    return {"id": str(shape_id), "up": up, "v": flat(v) if f is not None else [],
            "f": [] if f is None else np.asarray(f, np.int64).ravel().tolist(),
            "p": flat(_subsample(s, 2000, shape_id)) if f is None and s is not None else [],
            "m": flat(_subsample(m, VIEW_MEDIAL, shape_id) if m is not None else None)}


def payload_script(index: int, payload: dict) -> str:
    """The shape's data as an inert ``<script type="application/json">`` (every ``<`` written as
    ``\\u003c`` so no string in it, e.g. a shape id, can end or comment out the element)."""
    text = json.dumps(payload, separators=(",", ":"), ensure_ascii=True).replace("<", "\\u003c")
    return f'<script type="application/json" id="shape-data-{index}">{text}</script>'


DIALOG = ('<dialog id="viewer"><div class="vhead"><b id="viewer-title"></b>'
          '<span class="sub">drag: rotate · wheel: zoom · double-click: reset · '
          '<span class="swatch mesh"></span> mesh <span class="swatch med"></span> medial points</span>'
          '<button type="button" id="viewer-close">close</button></div>'
          '<canvas id="viewer-canvas" width="760" height="560"></canvas><p id="viewer-msg" class="sub"></p></dialog>')

CSS = """
dialog#viewer { border: 1px solid var(--line); border-radius: 8px; padding: 10px; max-width: 96vw; }
dialog#viewer canvas { display: block; width: min(760px, 90vw); height: auto; aspect-ratio: 760 / 560;
                       background: #f4f6f9; cursor: grab; touch-action: none; }
.vhead { display: flex; gap: 12px; align-items: baseline; margin-bottom: 6px; flex-wrap: wrap; }
.vhead button { margin-left: auto; }
.swatch { display: inline-block; width: 10px; height: 10px; border-radius: 2px; vertical-align: middle; }
.swatch.mesh { background: #8ca9d6; } .swatch.med { background: #d9381e; }
.gallery figure.shape { cursor: zoom-in; } .gallery figure.shape:focus { outline: 2px solid var(--acc); }
"""

# The viewer: flat-shaded triangles (per-face normals from expanded vertices) and GL points,
# an orbit camera around the origin. preserveDrawingBuffer lets tests read the pixels back.
JS = r"""
(function () {
  'use strict';
  var dlg = document.getElementById('viewer'), canvas = document.getElementById('viewer-canvas');
  var msg = document.getElementById('viewer-msg'), gl = null, prog = null, state = null;
  var VS = 'attribute vec3 aPos; attribute vec3 aNrm; uniform mat4 uMvp; uniform mat3 uRot;' +
    'uniform float uSize; varying float vShade;' +
    'void main() { gl_Position = uMvp * vec4(aPos, 1.0); gl_PointSize = uSize;' +
    ' vec3 n = uRot * aNrm; float l = length(n);' +  // points carry a zero normal: unlit, never NaN
    ' vShade = l > 0.0 ? 0.35 + 0.65 * abs(dot(n / l, normalize(vec3(-0.4, 0.6, 0.7)))) : 1.0; }';
  var FS = 'precision mediump float; uniform vec3 uColor; uniform float uLit; varying float vShade;' +
    'void main() { gl_FragColor = vec4(uColor * (uLit > 0.5 ? vShade : 1.0), 1.0); }';
  function compile(type, src) {
    var s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) { throw new Error(gl.getShaderInfoLog(s)); }
    return s;
  }
  function init() {
    if (gl) { return true; }
    gl = canvas.getContext('webgl', {preserveDrawingBuffer: true, antialias: true});
    if (!gl) { msg.textContent = 'WebGL is not available in this browser.'; return false; }
    prog = gl.createProgram();
    gl.attachShader(prog, compile(gl.VERTEX_SHADER, VS)); gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) { throw new Error(gl.getProgramInfoLog(prog)); }
    gl.useProgram(prog); gl.enable(gl.DEPTH_TEST);
    return true;
  }
  function upY(a, up) {  // data y-up (ShapeNet) stays; z-up data is turned to y-up
    if (up === 'y') { return a; }
    var o = new Float32Array(a.length);
    for (var i = 0; i < a.length; i += 3) { o[i] = a[i]; o[i + 1] = a[i + 2]; o[i + 2] = -a[i + 1]; }
    return o;
  }
  function buffers(d) {
    var v = upY(new Float32Array(d.v), d.up), f = d.f, nt = f.length / 3;
    var pos = new Float32Array(nt * 9), nrm = new Float32Array(nt * 9);
    for (var t = 0; t < nt; t++) {
      var a = f[3 * t] * 3, b = f[3 * t + 1] * 3, c = f[3 * t + 2] * 3;
      var ux = v[b] - v[a], uy = v[b + 1] - v[a + 1], uz = v[b + 2] - v[a + 2];
      var wx = v[c] - v[a], wy = v[c + 1] - v[a + 1], wz = v[c + 2] - v[a + 2];
      var nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
      var idx = [a, b, c];
      for (var k = 0; k < 3; k++) {
        pos.set([v[idx[k]], v[idx[k] + 1], v[idx[k] + 2]], 9 * t + 3 * k);
        nrm.set([nx, ny, nz], 9 * t + 3 * k);
      }
    }
    function buf(a) { var b = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, b);
      gl.bufferData(gl.ARRAY_BUFFER, a, gl.STATIC_DRAW); return b; }
    var pts = upY(new Float32Array(d.p), d.up), med = upY(new Float32Array(d.m), d.up);
    return {tri: buf(pos), trin: buf(nrm), ntri: nt * 3, pts: buf(pts), npts: pts.length / 3,
            med: buf(med), nmed: med.length / 3, zero: buf(new Float32Array(Math.max(pts.length, med.length, 3)))};
  }
  function mat(yaw, pitch, dist, aspect) {
    var cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
    var r = [cy, sy * sp, -sy * cp, 0, cp, sp, sy, -cy * sp, cy * cp];  // column-major rotation
    var f = 1 / Math.tan(0.45), n = 0.05, fa = 20;
    var p = [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (fa + n) / (n - fa), -1, 0, 0, 2 * fa * n / (n - fa), 0];
    var m = [r[0], r[1], r[2], 0, r[3], r[4], r[5], 0, r[6], r[7], r[8], 0, 0, 0, -dist, 1];
    var o = new Array(16);
    for (var i = 0; i < 4; i++) { for (var j = 0; j < 4; j++) { var s = 0;
      for (var k = 0; k < 4; k++) { s += p[k * 4 + j] * m[i * 4 + k]; } o[i * 4 + j] = s; } }
    return {mvp: o, rot: r};
  }
  function attr(name, b) { var l = gl.getAttribLocation(prog, name); gl.bindBuffer(gl.ARRAY_BUFFER, b);
    gl.enableVertexAttribArray(l); gl.vertexAttribPointer(l, 3, gl.FLOAT, false, 0, 0); }
  function draw() {
    if (!state) { return; }
    var m = mat(state.yaw, state.pitch, state.dist, canvas.width / canvas.height), b = state.b;
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0.957, 0.965, 0.976, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.uniformMatrix4fv(gl.getUniformLocation(prog, 'uMvp'), false, new Float32Array(m.mvp));
    gl.uniformMatrix3fv(gl.getUniformLocation(prog, 'uRot'), false, new Float32Array(m.rot));
    var col = gl.getUniformLocation(prog, 'uColor'), lit = gl.getUniformLocation(prog, 'uLit');
    var size = gl.getUniformLocation(prog, 'uSize');
    if (b.ntri) { attr('aPos', b.tri); attr('aNrm', b.trin); gl.uniform3f(col, 0.55, 0.66, 0.84);
      gl.uniform1f(lit, 1); gl.drawArrays(gl.TRIANGLES, 0, b.ntri); }
    if (b.npts) { attr('aPos', b.pts); attr('aNrm', b.zero); gl.uniform3f(col, 0.45, 0.55, 0.75);
      gl.uniform1f(lit, 0); gl.uniform1f(size, 2); gl.drawArrays(gl.POINTS, 0, b.npts); }
    if (b.nmed) { attr('aPos', b.med); attr('aNrm', b.zero); gl.uniform3f(col, 0.85, 0.22, 0.12);
      gl.uniform1f(lit, 0); gl.uniform1f(size, 3); gl.disable(gl.DEPTH_TEST);  // medial points sit inside
      gl.drawArrays(gl.POINTS, 0, b.nmed); gl.enable(gl.DEPTH_TEST); }
  }
  function open(i) {
    var el = document.getElementById('shape-data-' + i);
    if (!el) { return false; }
    var d = JSON.parse(el.textContent);
    document.getElementById('viewer-title').textContent = d.id;
    if (!dlg.open) { if (dlg.showModal) { dlg.showModal(); } else { dlg.setAttribute('open', ''); } }
    if (!init()) { return false; }
    state = {b: buffers(d), yaw: 0.6, pitch: 0.35, dist: 2.1};
    draw();
    return true;
  }
  function inkPixels() {  // pixels that differ from the background (for the headless test)
    if (!gl) { return 0; }
    var w = canvas.width, h = canvas.height, px = new Uint8Array(w * h * 4), n = 0;
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    for (var i = 0; i < px.length; i += 4) {
      if (Math.abs(px[i] - 244) + Math.abs(px[i + 1] - 246) + Math.abs(px[i + 2] - 249) > 24) { n++; } }
    return n;
  }
  var drag = null;
  canvas.addEventListener('pointerdown', function (e) { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener('pointerup', function () { drag = null; });
  canvas.addEventListener('pointermove', function (e) {
    if (!drag || !state) { return; }
    state.yaw += (e.clientX - drag[0]) * 0.01;
    state.pitch = Math.max(-1.5, Math.min(1.5, state.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY]; draw();
  });
  canvas.addEventListener('wheel', function (e) { if (!state) { return; } e.preventDefault();
    state.dist = Math.max(0.6, Math.min(8, state.dist * Math.exp(e.deltaY * 0.001))); draw(); }, {passive: false});
  canvas.addEventListener('dblclick', function () { if (state) { state.yaw = 0.6; state.pitch = 0.35; state.dist = 2.1; draw(); } });
  document.getElementById('viewer-close').addEventListener('click', function () { dlg.close ? dlg.close() : dlg.removeAttribute('open'); });
  Array.prototype.forEach.call(document.querySelectorAll('figure.shape'), function (fig) {
    function go() { open(fig.getAttribute('data-shape')); }
    fig.addEventListener('click', go);
    fig.addEventListener('keydown', function (e) { if (e.key === 'Enter' || e.key === ' ') { e.preventDefault(); go(); } });
  });
  window.gem3dViewer = {open: open, inkPixels: inkPixels};
  var h = /^#view-(\d+)$/.exec(window.location.hash);  // a link to one shape's 3D view
  if (h) { open(h[1]); }
})();
"""
