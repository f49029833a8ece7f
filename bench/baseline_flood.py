"""Verbatim copies of the watertight kernel's grid parts before their speed-up (issue #12 item 8): the
same-run timing baseline of this bench and the reference its outputs are compared with, bit for bit
(vertices, faces, info counts); not used by the package.

Usage: .venv/bin/python bench/baseline_flood.py [--shared ../shared/data] [--limit N] [--max-faces 200000]

Runs ``make_watertight_old`` (below) and the package's ``make_watertight`` on the normalised ShapeNet
fixtures, alternating which goes first, and prints per shape the CPU seconds without decimation and
whether the outputs are identical, then per part (prepare, band distance, flood = fills, closing,
sheets, phi, diagonal fixes, marching-cubes mask; marching cubes with specks and orientation;
decimation) the mean / median / max CPU seconds of both and the ratio old / new.

Copied unchanged from ``gem3d_bench/geometry/watertight.py`` (``_outside_label``, ``_flood_outside``,
``_sheet_nodes``, ``_marching_cubes``, ``_signed_volume``, ``make_watertight`` as ``make_watertight_old``)
and ``gem3d_bench/geometry/closing.py`` (``_t6_fast``, ``_enqueue``, ``_grow``, ``close_outside``,
``separate_diagonal_outside``, ``separate_body_diagonal_outside``) at commit 49400e4; the helpers they call
that did not change are imported from the package. Numba kernels compile here with ``cache=False``.
"""
from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numba as nb
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem3d_bench.geometry.closing import (_FACE, _N18, _PAIRS, NUM_LEVELS, _euler_gain, _link_open,  # noqa: E402
                                          t6_outside, t6_table)
from gem3d_bench.geometry.decimate import decimate  # noqa: E402
from gem3d_bench.geometry.distance import band_distance  # noqa: E402
from gem3d_bench.geometry.topology import drop_small_components  # noqa: E402
from gem3d_bench.geometry.watertight import (AUTO_CLOSED_OFFSET, AUTO_OPEN_OFFSET, DEFAULT_CLOSE_VOXELS,  # noqa: E402
                                             DEFAULT_RESOLUTION, _clean, _hole_patches, _no_odd_interior_edges,
                                             _validate)


@nb.njit(cache=False, inline="always")
def _t6_fast(out, table, i, j, k, n18):
    n0, n1, n2 = out.shape
    mask = 0
    for m in range(18):
        a, b, c = i + n18[m, 0], j + n18[m, 1], k + n18[m, 2]
        if 0 <= a < n0 and 0 <= b < n1 and 0 <= c < n2 and out[a, b, c]:
            mask |= 1 << m
    return table[mask]


@nb.njit(cache=False)
def _enqueue(queue, lev, val):
    """Append val to level lev of the bucket queue (head (L,), tail (L,), values, next links, count)."""
    head, tail, vals, nxt, n = queue
    if n == vals.shape[0]:
        v2 = np.empty(2 * n, np.int64)
        x2 = np.empty(2 * n, np.int64)
        v2[:n] = vals
        x2[:n] = nxt
        vals, nxt = v2, x2
    vals[n] = val
    nxt[n] = -1
    if tail[lev] >= 0:
        nxt[tail[lev]] = n
    else:
        head[lev] = n
    tail[lev] = n
    return head, tail, vals, nxt, n + 1


@nb.njit(cache=False)
def _grow(out, free, udf, lo, hi, blocked, use_blocked, table, n18, face, pairs):
    """Grow ``out`` (in place) into ``free`` nodes with T6 == 1, farthest from the surface first.

    A bucket queue over ``NUM_LEVELS`` distance levels between lo and hi, first in first out within a
    level: the growth is a breadth-first wave where the distance is flat (beyond the band the field is
    clamped to one value). An arbitrary order there grows tendrils that fold back on themselves, and
    every node between two folds then has T6 = 2 and is refused for good. A node is queued each time a
    face neighbour joins the outside (at most 6 times); a refused node waits for the next one.
    Returns the number of nodes added.
    """
    n0, n1, n2 = out.shape
    L = NUM_LEVELS
    queue = (np.full(L, -1, np.int64), np.full(L, -1, np.int64), np.empty(1 << 16, np.int64),
             np.empty(1 << 16, np.int64), 0)
    scale = (L - 1) / max(hi - lo, 1e-9)
    # the frontier: free nodes with a face neighbour outside
    for i in range(n0):
        for j in range(n1):
            for k in range(n2):
                if not free[i, j, k] or out[i, j, k]:
                    continue
                if not ((i > 0 and out[i - 1, j, k]) or (i + 1 < n0 and out[i + 1, j, k])
                        or (j > 0 and out[i, j - 1, k]) or (j + 1 < n1 and out[i, j + 1, k])
                        or (k > 0 and out[i, j, k - 1]) or (k + 1 < n2 and out[i, j, k + 1])):
                    continue
                lev = min(L - 1, max(0, int((udf[i, j, k] - lo) * scale)))
                queue = _enqueue(queue, lev, (i * n1 + j) * n2 + k)
    top = L - 1
    added = 0
    while True:
        head, tail, vals, nxt, _ = queue
        while top >= 0 and head[top] < 0:
            top -= 1
        if top < 0:
            break
        e = head[top]
        head[top] = nxt[e]
        if head[top] < 0:
            tail[top] = -1
        idx = vals[e]
        k = idx % n2
        j = (idx // n2) % n1
        i = idx // (n1 * n2)
        if out[i, j, k]:
            continue
        if use_blocked:
            t6 = t6_outside(out, blocked, use_blocked, i, j, k, n18, face, pairs)
        else:
            t6 = _t6_fast(out, table, i, j, k, n18)
        if t6 != 1:
            continue
        out[i, j, k] = True
        added += 1
        for d in range(6):
            a, b, c = i, j, k
            if d == 0:
                a += 1
            elif d == 1:
                a -= 1
            elif d == 2:
                b += 1
            elif d == 3:
                b -= 1
            elif d == 4:
                c += 1
            else:
                c -= 1
            if not (0 <= a < n0 and 0 <= b < n1 and 0 <= c < n2) or out[a, b, c] or not free[a, b, c]:
                continue
            if not _link_open(blocked, use_blocked, i, j, k, a, b, c):
                continue
            # a node above the current level joins the current one (the wave never goes back up)
            lev = min(top, max(0, int((udf[a, b, c] - lo) * scale)))
            queue = _enqueue(queue, lev, (a * n1 + b) * n2 + c)
    return added


def close_outside(free: np.ndarray, udf: np.ndarray, close_voxels: float, *, blocked: np.ndarray | None = None,
                  flood=None) -> tuple[np.ndarray, dict]:
    """Outside nodes after sealing the tunnels narrower than the closing size (module docstring).

    free : (n0, n1, n2) bool — nodes the plain fill may cross (distance > offset)
    udf : (n0, n1, n2) float32 — unsigned distance to the surface (grid units); exact at least up to
        ``close_voxels`` (the caller's band must reach that far)
    close_voxels : the core is the fill through nodes with ``udf > close_voxels`` (> the offset)
    blocked : optional (n0, n1, n2) uint8 edge marks (bit k: edge to +k crosses a triangle), as in
        :func:`gem3d_bench.geometry.distance.band_distance`; the outside never crosses a marked edge
    flood : callable ``flood(free_mask) -> outside_mask`` (the plain fill used for the core)

    Returns (outside (n0, n1, n2) bool, info with ``core_nodes``, ``grown_nodes`` and, computed
    against the plain fill, ``sealed_nodes``, ``handles_closed`` and ``sealed`` (n0, n1, n2) bool: the
    membrane nodes, free in the plain fill but not outside).
    """
    assert free.shape == udf.shape
    use_blocked = blocked is not None
    bl = blocked if use_blocked else np.zeros((1, 1, 1), np.uint8)
    plain = flood(free)
    core = flood(free & (udf > np.float32(close_voxels)))
    out = core.copy()
    rest = plain & ~core
    lo = float(udf[rest].min()) if rest.any() else 0.0
    grown = _grow(out, plain, udf, lo, float(close_voxels), bl, use_blocked, t6_table(), _N18, _FACE, _PAIRS)
    assert not (out & ~plain).any()
    sealed = plain & ~out
    n_sealed = int(sealed.sum())
    handles = 0
    if n_sealed:
        # handles closed = −Δgenus of the solid = Δχ − Δb0 (genus = b0 − χ for a solid without cavities)
        from scipy import ndimage

        full = np.ones((3, 3, 3), bool)
        merged = ndimage.label(~plain, structure=full)[1] - ndimage.label(~out, structure=full)[1]
        handles = int(_euler_gain(~plain, sealed)) + int(merged)
    return out, {"core_nodes": int(core.sum()), "grown_nodes": int(grown), "sealed_nodes": n_sealed,
                 "handles_closed": handles, "sealed": sealed}


@nb.njit(cache=False)
def separate_diagonal_outside(phi, ratio=0.25):
    """Lower positive values so that marching cubes never joins outside nodes across a face diagonal.

    phi : (n0, n1, n2) float32, positive outside, negative solid; modified in place. On a face whose
    corners alternate in sign (outside a, c on one diagonal, solid b, d on the other) the
    asymptotic decider of marching cubes joins a and c when ``a·c > b·d``; there the larger of a, c
    is scaled so that ``a·c = ratio·b·d``. Lowering positive values only shrinks the outside region
    of the interpolant, so no other face starts joining outside nodes. The outside is then
    6-connected for marching cubes too, as it is for the flood fill and the closing. Returns the
    number of values changed.
    """
    n0, n1, n2 = phi.shape
    changed = 0
    for ax in range(3):
        for i in range(n0 - (ax != 0)):
            for j in range(n1 - (ax != 1)):
                for k in range(n2 - (ax != 2)):
                    # the face spanned by the two axes other than ax, at node (i, j, k)
                    if ax == 0:
                        p00, p10, p01, p11 = (i, j, k), (i, j + 1, k), (i, j, k + 1), (i, j + 1, k + 1)
                    elif ax == 1:
                        p00, p10, p01, p11 = (i, j, k), (i + 1, j, k), (i, j, k + 1), (i + 1, j, k + 1)
                    else:
                        p00, p10, p01, p11 = (i, j, k), (i + 1, j, k), (i, j + 1, k), (i + 1, j + 1, k)
                    v00, v10, v01, v11 = phi[p00], phi[p10], phi[p01], phi[p11]
                    if v00 > 0 and v11 > 0 and v10 < 0 and v01 < 0:
                        a, c, pa, pc = v00, v11, p00, p11
                        bd = v10 * v01
                    elif v10 > 0 and v01 > 0 and v00 < 0 and v11 < 0:
                        a, c, pa, pc = v10, v01, p10, p01
                        bd = v00 * v11
                    else:
                        continue
                    if a * c <= ratio * bd:
                        continue
                    if a >= c:
                        phi[pa] = np.float32(ratio * bd / c)
                    else:
                        phi[pc] = np.float32(ratio * bd / a)
                    changed += 1
    return changed


@nb.njit(cache=False)
def separate_body_diagonal_outside(phi, ratio=0.1):
    """Lower positive values in cubes where two outside corners are opposite ends of a body diagonal
    and not joined along the cube's edges: marching cubes' interior test could join them by a tube.

    phi : (n0, n1, n2) float32, modified in place; every positive corner of such a cube is lowered to
    at most ``ratio`` times the smallest magnitude of its negative corners, which keeps the outside
    part of the trilinear interpolant within the corners' neighbourhoods. Returns the cube count.
    """
    n0, n1, n2 = phi.shape
    changed = 0
    pos = np.zeros(8, np.bool_)
    lab = np.empty(8, np.int64)
    for i in range(n0 - 1):
        for j in range(n1 - 1):
            for k in range(n2 - 1):
                npos = 0
                mneg = np.inf
                for c in range(8):
                    v = phi[i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1)]
                    pos[c] = v > 0
                    if v > 0:
                        npos += 1
                    else:
                        mneg = min(mneg, -v)
                if npos < 2 or npos > 6:
                    continue
                # components of positive corners along the cube's edges (corners differing in one bit)
                for c in range(8):
                    lab[c] = c
                for _ in range(3):
                    for c in range(8):
                        if pos[c]:
                            for b in range(3):
                                d = c ^ (1 << b)
                                if pos[d] and lab[d] < lab[c]:
                                    lab[c] = lab[d]
                bad = False
                for c in range(4):
                    d = 7 - c
                    if pos[c] and pos[d] and lab[c] != lab[d]:
                        bad = True
                if not bad:
                    continue
                cap = np.float32(ratio * mneg)
                for c in range(8):
                    if pos[c]:
                        ii, jj, kk = i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1)
                        if phi[ii, jj, kk] > cap:
                            phi[ii, jj, kk] = cap
                changed += 1
    return changed


def _outside_label(free: np.ndarray) -> np.ndarray:
    """Nodes of ``free`` (bool grid) 6-connected to the grid border (scipy labelling)."""
    from scipy import ndimage

    lab, _ = ndimage.label(free)
    border = np.unique(np.concatenate([
        lab[0].ravel(), lab[-1].ravel(), lab[:, 0].ravel(), lab[:, -1].ravel(), lab[:, :, 0].ravel(),
        lab[:, :, -1].ravel()]))
    border = border[border > 0]
    return lab == border[0] if len(border) == 1 else np.isin(lab, border)


@nb.njit(cache=False)
def _flood_outside(free, blocked):
    """Nodes reachable from the grid border through free nodes and edges that cross no triangle.

    free : (n0, n1, n2) bool ; blocked : (n0, n1, n2) uint8 (bit k: edge to the +k neighbour crosses)
    Returns (n0, n1, n2) bool.
    """
    n0, n1, n2 = free.shape
    out = np.zeros(free.shape, np.bool_)
    stack = np.empty(n0 * n1 * n2, np.int64)  # each node is pushed at most once
    top = 0
    for i in range(n0):
        for j in range(n1):
            for k in range(n2):
                if (i == 0 or j == 0 or k == 0 or i == n0 - 1 or j == n1 - 1 or k == n2 - 1) and free[i, j, k]:
                    out[i, j, k] = True
                    stack[top] = (i * n1 + j) * n2 + k
                    top += 1
    while top > 0:
        top -= 1
        idx = stack[top]
        k = idx % n2
        j = (idx // n2) % n1
        i = idx // (n1 * n2)
        bl = blocked[i, j, k]
        for d in range(6):
            ii, jj, kk = i, j, k
            if d == 0:
                if i + 1 >= n0 or bl & 1:
                    continue
                ii += 1
            elif d == 1:
                if i == 0 or blocked[i - 1, j, k] & 1:
                    continue
                ii -= 1
            elif d == 2:
                if j + 1 >= n1 or bl & 2:
                    continue
                jj += 1
            elif d == 3:
                if j == 0 or blocked[i, j - 1, k] & 2:
                    continue
                jj -= 1
            elif d == 4:
                if k + 1 >= n2 or bl & 4:
                    continue
                kk += 1
            else:
                if k == 0 or blocked[i, j, k - 1] & 4:
                    continue
                kk -= 1
            if free[ii, jj, kk] and not out[ii, jj, kk]:
                out[ii, jj, kk] = True
                stack[top] = (ii * n1 + jj) * n2 + kk
                top += 1
    return out


def _sheet_nodes(outside: np.ndarray, udf: np.ndarray, blocked: np.ndarray):
    """Outside nodes that belong to a sheet: within half a voxel of a surface seen from both sides.

    A crossed grid edge whose two ends are both outside is a sheet (or a wall thinner than a
    voxel); its nearer end and, around it, every outside node within half a voxel of the
    surface become solid, which rebuilds the closed half-voxel band there (every edge that
    crosses the sheet then has a solid end) while the walls of closed parts keep a thinner offset.
    """
    from scipy import ndimage

    seed = np.zeros_like(outside)
    for k in range(3):
        sl0 = [slice(None)] * 3
        sl1 = [slice(None)] * 3
        sl0[k] = slice(0, -1)
        sl1[k] = slice(1, None)
        a, b = tuple(sl0), tuple(sl1)
        both = outside[a] & outside[b] & ((blocked[a] >> k) & 1).astype(bool)
        if not both.any():
            continue
        first = udf[a] <= udf[b]
        seed[a] |= both & first
        seed[b] |= both & ~first
    if not seed.any():
        return seed, seed
    # the zone where the half-voxel offset applies: two 26-neighbourhoods around the seeds, so
    # that every marching cube touching a sheet node sees one continuous field (mixing offsets
    # inside one cube changes its saddle decisions and punches tunnels into the sheet)
    zone = ndimage.binary_dilation(seed, structure=np.ones((3, 3, 3), bool), iterations=2)
    return seed | (zone & outside & (udf <= 0.5)), zone


def _marching_cubes(phi: np.ndarray):
    """Level 0 of phi (positive outside); returns vertices in grid units (M, 3) float64, faces (K, 3) int64."""
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(phi, level=0.0, allow_degenerate=False)
    return verts.astype(np.float64), faces.astype(np.int64)


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def make_watertight_old(mesh, *, resolution: int = DEFAULT_RESOLUTION, half_extent: float = 0.5,
                    offset_voxels: float | str = "auto", hole_max_edges: int = 16, hole_max_area_fraction: float = 0.1,
                    max_faces: int | None = 200_000, speck_voxels: float = 2.0, max_grid_nodes: int = 80_000_000,
                    close_voxels: float = DEFAULT_CLOSE_VOXELS, separate_diagonals: bool = True):
    """Solid watertight version of a mesh (see the module docstring for the method).

    mesh : trimesh.Trimesh (or anything with ``vertices`` (V, 3) and ``faces`` (F, 3) int)
    resolution : grid cells across the frame's cube side (voxel = 2 * half_extent / resolution)
    half_extent : half side of the frame's cube (0.5 for [-0.5, 0.5]^3, 1.0 for [-1, 1]^3); only
        fixes the voxel size and grid alignment, the grid itself is cropped to the mesh
    offset_voxels : surface offset in voxels, in [0.1, 2], or ``"auto"`` (default): 0.25 when the
        cleaned and patched input is closed (no boundary edge left, every edge used by an even
        number of faces), 0.5 otherwise. At 0.5 and above every grid edge that crosses the
        surface has an end inside the band, so the result is the plain flood fill of the band.
        Below 0.5 the fill is also stopped by the grid edges that cross a triangle: closed parts
        keep holes down to about one voxel wide (two at 0.5), sheets (both sides outside) keep a
        half-voxel band; but open shells (a hole too big to patch) can get spurious handles
        where the surface passes between grid nodes, hence the per-shape choice (measured in
        bench/watertight.py). ``info["offset_voxels"]`` says which offset was used.
    hole_max_edges / hole_max_area_fraction : which boundary loops get patched (0 edges = none)
    max_faces : decimate above this many faces (None = never)
    speck_voxels : drop output components whose bounding-box diagonal is below this many voxels
    close_voxels : open inputs only: seal the tunnels that a fill through nodes farther than this
        many voxels from the surface cannot pass (cracks and holes narrower than about twice this;
        0 = off). Real handles of open shells narrower than that are sealed too; the default 1.25 keeps
        the slats of ShapeNet benches (gaps of about 3 voxels) and seals the cracks of tubs and chairs
    separate_diagonals : make marching cubes see the outside 6-connected (module docstring, step 4);
        False gives scikit-image's own decisions

    Returns (trimesh.Trimesh with float64 vertices / int64 faces, info dict with timings in
    seconds and counts). Raises ValueError for invalid input or an empty result.
    """
    import trimesh

    if int(resolution) < 8:
        raise ValueError(f"resolution must be >= 8, got {resolution}")
    auto = isinstance(offset_voxels, str)
    if auto and offset_voxels != "auto":
        raise ValueError(f"offset_voxels must be 'auto' or a number in [0.1, 2], got {offset_voxels!r}")
    if not auto and not 0.1 <= offset_voxels <= 2.0:
        raise ValueError(f"offset_voxels must be in [0.1, 2], got {offset_voxels}")
    if not half_extent > 0:
        raise ValueError(f"half_extent must be > 0, got {half_extent}")
    if not 0 <= close_voxels <= 8:
        raise ValueError(f"close_voxels must be in [0, 8] (0 = no closing), got {close_voxels}")
    if max_faces is not None and max_faces < 4:
        raise ValueError(f"max_faces must be >= 4 or None, got {max_faces}")
    v_in, f_in = _validate(mesh)
    info: dict = {}
    t0 = time.perf_counter()
    v, f = _clean(v_in, f_in)
    if len(f) == 0:
        raise ValueError("mesh has no non-degenerate faces")
    patch, n_patched, n_holes = _hole_patches(v, f, hole_max_edges, hole_max_area_fraction)
    info["holes_patched"] = n_patched
    info["holes_left_open"] = n_holes - n_patched
    info["input_closed"] = n_holes == n_patched and _no_odd_interior_edges(f)
    if auto:
        offset_voxels = AUTO_CLOSED_OFFSET if info["input_closed"] else AUTO_OPEN_OFFSET
    info["offset_voxels"] = float(offset_voxels)
    h = 2.0 * half_extent / int(resolution)
    eps = offset_voxels  # grid units from here on
    # a closed input has no cracks (inside and outside are defined): its tunnels are real holes
    closing = close_voxels > eps and not info["input_closed"]
    # exact distances where a level crossing can involve the voxel, and as far as the closing's core
    radius = max(eps + 1.0, float(close_voxels) if closing else 0.0) + 1e-3
    pad = int(np.ceil(radius)) + 2
    lo_b, hi_b = v[np.unique(f)].min(0), v[np.unique(f)].max(0)
    i_lo = np.floor((lo_b + half_extent) / h).astype(np.int64) - pad
    i_hi = np.ceil((hi_b + half_extent) / h).astype(np.int64) + pad
    shape = tuple(int(x) for x in (i_hi - i_lo + 1))
    if int(np.prod(shape, dtype=np.int64)) > max_grid_nodes:
        raise ValueError(f"grid of {shape} nodes exceeds max_grid_nodes={max_grid_nodes} "
                         "(mesh not normalised to the frame?)")
    origin = -half_extent + i_lo * h
    tris = v[f]
    if len(patch):
        tris = np.concatenate([tris, patch])
    tris_grid = (tris - origin) / h
    info["seconds_prepare"] = time.perf_counter() - t0

    t = time.perf_counter()
    # at offsets >= 0.5 voxel every crossed edge has an end in the band: the edge marks change nothing
    thin = eps < 0.5
    udf, blocked = band_distance(tris_grid, shape, radius, return_blocked=True) if thin else (
        band_distance(tris_grid, shape, radius), None)
    info["seconds_distance"] = time.perf_counter() - t

    t = time.perf_counter()
    info["sheet_nodes"] = 0
    info["handles_closed"] = info["sealed_nodes"] = 0
    sealed = None
    flood = (lambda m: _flood_outside(m, blocked)) if thin else _outside_label
    if closing:
        outside, cinfo = close_outside(udf > eps, udf, close_voxels, blocked=blocked if thin else None, flood=flood)
        sealed = cinfo["sealed"]
        info["handles_closed"], info["sealed_nodes"] = cinfo["handles_closed"], cinfo["sealed_nodes"]
    else:
        outside = flood(udf > eps)
    if thin:
        sheet, zone = _sheet_nodes(outside, udf, blocked)
        outside &= ~sheet
        info["sheet_nodes"] = int(sheet.sum())
    # phi > 0 exactly on the outside; the solid side is < 0 (never exactly 0: no vertices on nodes)
    phi = udf - np.float32(eps)
    if thin:  # around sheets the offset is half a voxel: a closed layer of solid nodes on both sides
        phi[zone] = udf[zone] - np.float32(0.5)
    # solid nodes farther than the offset are enclosed by the surface: their signed distance is
    # -udf, so "distance - offset" is -udf - eps (clamping them to ~0 instead pulled the surface
    # up to one voxel inward on thin closed parts); nodes within the offset keep udf - eps
    deep = ~outside & (udf >= np.float32(eps))
    phi[deep] = -udf[deep] - np.float32(eps)
    np.minimum(phi, np.float32(-1e-3), out=phi, where=~outside)
    if sealed is not None:  # membranes: half a voxel inside, so the caps over sealed tunnels are plain
        np.minimum(phi, np.float32(-0.5), out=phi, where=sealed)
    if separate_diagonals:
        info["diagonal_fixes"] = separate_diagonal_outside(phi)
        info["body_fixes"] = separate_body_diagonal_outside(phi)
    info["seconds_flood"] = time.perf_counter() - t
    info["grid_shape"] = shape

    t = time.perf_counter()
    mv, mf = _marching_cubes(phi)
    if len(mf) == 0:
        raise ValueError("marching cubes found no surface (mesh smaller than a voxel?)")
    mv = mv * h + origin
    mv, mf, n_specks = drop_small_components(mv, mf, speck_voxels * h)
    info["specks_dropped"] = n_specks
    if _signed_volume(mv, mf) < 0:
        mf = mf[:, ::-1].copy()
    info["seconds_marching_cubes"] = time.perf_counter() - t
    info["faces_marching_cubes"] = int(len(mf))

    t = time.perf_counter()
    info["decimation"] = "none"
    if max_faces is not None and len(mf) > max_faces:
        mv, mf, info["decimation"] = decimate(mv, mf, max_faces)
    info["seconds_decimate"] = time.perf_counter() - t
    info["seconds_total"] = time.perf_counter() - t0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = trimesh.Trimesh(mv, mf, process=False, validate=False)
    return out, info


# ---------------------------------------------------------------------------------------------
# the bench: python bench/baseline_flood.py [--shared ../shared/data] [--limit N] [--max-faces 200000]
# ---------------------------------------------------------------------------------------------
# parts timed by wrapping the names each make_watertight calls in its own module (CPU seconds);
# "flood" is the rest of the kernel: fills, closing, sheets, phi, diagonal fixes. A name one module lacks
# is skipped: the volume is ``_signed_volume`` here and ``signed_volume`` in the package
PARTS = {"prepare": ("_validate", "_clean", "_hole_patches", "_no_odd_interior_edges"), "distance": ("band_distance",),
         "marching_cubes": ("_marching_cubes", "drop_small_components", "_signed_volume", "signed_volume"),
         "decimate": ("decimate",)}


def _timed_run(module, fn, mesh, **kw):
    """Run fn(mesh, **kw) with the PARTS names of module wrapped; returns (mesh, info, CPU seconds by part)."""
    import contextlib

    acc = {p: 0.0 for p in PARTS}
    saved = []
    with contextlib.ExitStack() as stack:
        for part, names in PARTS.items():
            for name in names:
                orig = getattr(module, name, None)
                if orig is None:
                    continue

                def timed(*a, _fn=orig, _part=part, **k):
                    t = time.process_time()
                    try:
                        return _fn(*a, **k)
                    finally:
                        acc[_part] += time.process_time() - t

                saved.append((name, orig))
                setattr(module, name, timed)
        stack.callback(lambda: [setattr(module, n, o) for n, o in reversed(saved)])
        t = time.process_time()
        out, info = fn(mesh, **kw)
        total = time.process_time() - t
    acc["flood"] = total - sum(acc.values())
    acc["total"] = total
    return out, info, acc


# counts the kernel gained after this copy (issue #26: double layers and gap bridges, off in the comparison)
NEW_COUNTS = ("input_duplicate_faces", "double_layer_faces", "gap_bridges")
# the package's kernel with what came after this copy switched off (issue #26)
BEFORE_26 = {"double_layers": False, "bridge_gaps": False}


def _counts(info: dict) -> dict:
    return {k: v for k, v in info.items() if not k.startswith("seconds") and k not in NEW_COUNTS}


def main():
    import argparse
    import statistics

    import gem3d_bench.geometry.watertight as gwt
    from gem3d_bench.datasets.base import list_dataset
    from gem3d_bench.pipelines.config import resolve_config
    from gem3d_bench.pipelines.stage import STAGES, ShapeContext

    ap = argparse.ArgumentParser(description="watertight grid parts: previous kernels (this file) vs the package")
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument("--limit", type=int, default=None, help="first N ShapeNet fixtures only")
    ap.add_argument("--max-faces", type=int, default=200_000, help="decimation cap (0 = no decimation)")
    args = ap.parse_args()
    root = Path(args.shared) / "shapenet" / "ShapeNetCore.v2"
    if not root.is_dir():
        print(f"no ShapeNet fixtures at {root}; nothing to measure")
        return
    cfg = resolve_config({"dataset": {"kind": "shapenet", "root": str(root)}})
    meshes = []
    for s in list_dataset("shapenet", str(root)).sources[:args.limit]:
        ctx = ShapeContext(source=s, seed=cfg.seed, dataset_arrays={})
        for name in ("load", "normalize"):
            STAGES[name].run(ctx, cfg.stages[name])
        meshes.append((s.shape_id, ctx.mesh))
    kw = {"max_faces": args.max_faces or None}
    this = sys.modules[__name__]
    runs = {"old": (this, make_watertight_old), "new": (gwt, lambda m, **k: gwt.make_watertight(m, **k, **BEFORE_26))}
    for mod, fn in runs.values():  # numba compiles / loads its caches outside the timings: an open and a closed input
        for _, m in meshes[:2]:
            fn(m, **kw)
    times = {k: [] for k in runs}
    bad = []
    for i, (sid, mesh) in enumerate(meshes):
        res = {}
        for key in (("old", "new") if i % 2 == 0 else ("new", "old")):
            res[key] = _timed_run(*runs[key], mesh, **kw)
            times[key].append(res[key][2])
        (a, ia, _), (b, ib, _) = res["old"], res["new"]
        same = (np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
                and a.vertices.dtype == b.vertices.dtype and a.faces.dtype == b.faces.dtype
                and _counts(ia) == _counts(ib))
        if not same:
            bad.append(sid)
        print(f"{sid:44s} old {res['old'][2]['total'] - res['old'][2]['decimate']:6.3f} s  new "
              f"{res['new'][2]['total'] - res['new'][2]['decimate']:6.3f} s  faces {len(b.faces):7d}  "
              f"{'identical' if same else 'DIFFERENT'}", flush=True)
    n = len(meshes)
    print(f"\nCPU seconds per shape over {n} ShapeNet fixtures (mean; median, max), old = this file, new = package:")
    for part in ("prepare", "distance", "flood", "marching_cubes", "decimate", "total"):
        o = [t[part] for t in times["old"]]
        w = [t[part] for t in times["new"]]
        r = sum(o) / max(sum(w), 1e-12)
        print(f"  {part:15s} old {statistics.mean(o):6.3f} ({statistics.median(o):.3f}, {max(o):.3f})  new "
              f"{statistics.mean(w):6.3f} ({statistics.median(w):.3f}, {max(w):.3f})  ratio {r:5.2f}")
    o = sum(t["total"] - t["decimate"] for t in times["old"])
    w = sum(t["total"] - t["decimate"] for t in times["new"])
    print(f"  without decimation: old {o / n:.3f} s, new {w / n:.3f} s per shape, ratio old/new {o / w:.2f}")
    print(f"outputs (vertices, faces, info counts) bit-identical on {n - len(bad)}/{n} fixtures"
          + (f"; DIFFERENT: {', '.join(bad)}" if bad else ""))


if __name__ == "__main__":
    main()
