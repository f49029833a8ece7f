"""Open a report in headless Chromium: a screenshot and a check that tables and images render.

Optional: everything here needs a ``chromium`` binary (Debian: ``apt-get install chromium``);
:func:`find_chromium` is the capability check.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

# WebGL without a GPU: ANGLE on SwiftShader (software), so the 3D viewer runs headless.
_FLAGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
          "--ignore-gpu-blocklist", "--disable-quic", "--no-first-run",
          "--disable-background-networking", "--disable-component-update", "--disable-sync",
          "--hide-scrollbars", "--mute-audio"]

# Put first in <head> of a temporary copy only: records errors and console.error calls.
_ERRORS_JS = """<script>
window.__gem3dErrors = [];
window.addEventListener('error', function (e) { window.__gem3dErrors.push(String(e.message || e)); });
(function () { var ce = console.error; console.error = function () {
  window.__gem3dErrors.push(Array.prototype.join.call(arguments, ' ')); return ce.apply(console, arguments); }; })();
</script>"""
# Appended to the temporary copy: counts images, tables, overflow; opens the first 3D view.
_CHECK_JS = """<script>
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var broken = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); }).length;
  var doc = document.documentElement, view = {opened: false, ink: 0, webgl: false};
  var out = {images: imgs.length, broken: broken,
    tables: document.querySelectorAll('table').length,
    rows: document.querySelectorAll('table.results tbody tr').length,
    width: doc.scrollWidth, client_width: doc.clientWidth, height: doc.scrollHeight,
    body_overflow: Math.max(doc.scrollWidth, document.body.scrollWidth) > doc.clientWidth,
    scroll_boxes_overflowing: Array.prototype.filter.call(document.querySelectorAll('.scroll'),
      function (b) { return b.scrollWidth > b.clientWidth; }).length,
    shapes: document.querySelectorAll('figure.shape').length};
  if (window.gem3dViewer && out.shapes) {
    try { view.opened = window.gem3dViewer.open(0); view.ink = window.gem3dViewer.inkPixels();
          view.webgl = !!document.getElementById('viewer-canvas').getContext('webgl'); }
    catch (e) { window.__gem3dErrors.push('viewer: ' + e); }
  }
  out.viewer = view; out.errors = window.__gem3dErrors || [];
  var d = document.createElement('pre'); d.id = 'gem3d-check';
  d.textContent = JSON.stringify(out);
  document.body.appendChild(d);
});
</script>"""


def find_chromium() -> str | None:
    """Path of a Chromium binary, or None (env ``GEM3D_CHROMIUM`` overrides)."""
    env = os.environ.get("GEM3D_CHROMIUM")
    if env and Path(env).exists():
        return env
    for name in ("/usr/bin/chromium", "chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name) if not name.startswith("/") else (name if Path(name).exists() else None)
        if p:
            return p
    return None


def _run(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    exe = find_chromium()
    if exe is None:
        raise RuntimeError("chromium not found (install Debian's 'chromium' or set GEM3D_CHROMIUM)")
    with tempfile.TemporaryDirectory(prefix="gem3d-chromium-") as prof:
        return subprocess.run([exe, *_FLAGS, f"--user-data-dir={prof}", *args], capture_output=True,
                              text=True, timeout=timeout)


def screenshot(html_path: str | Path, png_path: str | Path, *, width: int = 1400, height: int = 3000,
               fragment: str = "", timeout: float = 120.0) -> Path:
    """Screenshot ``html_path`` into ``png_path`` (a ``width`` × ``height`` window); ``fragment``
    e.g. ``view-0`` opens the 3D view of the first gallery shape."""
    html_path, png_path = Path(html_path).resolve(), Path(png_path).resolve()
    url = html_path.as_uri() + (f"#{fragment}" if fragment else "")
    res = _run([f"--screenshot={png_path}", f"--window-size={width},{height}", "--virtual-time-budget=5000", url],
               timeout)
    if not png_path.exists():
        raise RuntimeError(f"chromium wrote no screenshot (exit {res.returncode}): {res.stderr.strip()[-300:]}")
    return png_path


def render_check(html_path: str | Path, *, width: int = 1400, timeout: float = 120.0) -> dict:
    """Load the page headless in a ``width`` px window and report: images (``broken``: not
    decoded), tables and table rows, page width vs window (``body_overflow``), table boxes that
    scroll, gallery shapes, the 3D viewer on the first shape (``viewer.opened``, ``viewer.ink``:
    pixels drawn unlike the background) and script errors / ``console.error`` calls (``errors``)."""
    src = Path(html_path).read_text()
    if "<head>" in src:
        src = src.replace("<head>", "<head>" + _ERRORS_JS, 1)
    src = src.replace("</body>", _CHECK_JS + "</body>") if "</body>" in src else src + _CHECK_JS
    with tempfile.TemporaryDirectory(prefix="gem3d-check-") as d:
        probe = Path(d) / "probe.html"
        probe.write_text(src)
        res = _run(["--dump-dom", f"--window-size={width},1000", "--virtual-time-budget=5000", probe.as_uri()],
                   timeout)
    m = re.search(r'<pre id="gem3d-check">(.*?)</pre>', res.stdout, re.S)
    if not m:
        raise RuntimeError(f"the page did not finish loading in chromium (exit {res.returncode}): "
                           f"{res.stderr.strip()[-300:]}")
    import html as _html

    return json.loads(_html.unescape(m.group(1)))


def png_stats(png_path: str | Path) -> dict:
    """Size and pixel spread of a PNG: ``std`` near 0 means a blank page."""
    import matplotlib.image as mpimg
    import numpy as np

    a = mpimg.imread(str(png_path))[..., :3]
    rows_with_ink = int((a.std(axis=(1, 2)) > 0.02).sum())
    return {"height": int(a.shape[0]), "width": int(a.shape[1]), "std": float(a.std()),
            "rows_with_ink": rows_with_ink, "non_white": float((a.min(axis=2) < 0.95).mean())}


def open_in_browser(html_path: str | Path) -> tuple[str, bool]:
    """The report's ``file://`` URL, and whether a browser was asked to open it (only where a
    desktop exists: a display, macOS or Windows; ``GEM3D_NO_BROWSER=1`` never opens)."""
    import sys
    import webbrowser

    p = Path(html_path)
    if not p.is_file():
        raise ValueError(f"--open: {p} is not a file")
    url = p.resolve().as_uri()
    desktop = sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or
                                                          os.environ.get("WAYLAND_DISPLAY"))
    if os.environ.get("GEM3D_NO_BROWSER") or not desktop:
        return url, False
    try:
        return url, bool(webbrowser.open(url))
    except webbrowser.Error:
        return url, False
