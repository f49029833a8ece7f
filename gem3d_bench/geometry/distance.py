"""Exact distances between points and triangles (numba): single pairs, a narrow band on a grid,
and hashed point-to-mesh queries.

* :func:`point_triangle_sq` — squared distance of a point to a triangle (Voronoi-region test).
* :func:`band_distance` — exact unsigned distance on grid nodes within a narrow band of the
  triangles (one pass over the triangles), marking the grid edges that cross a triangle; the
  watertighting's distance field.
* :func:`points_mesh_distance` — exact distance of query points to a mesh: triangles hashed
  into a uniform grid, each query searched ring by ring until no closer triangle can exist.
"""
from __future__ import annotations

import numba as nb
import numpy as np

# Issue #24: points_mesh_distance answers its queries in the points' Morton order (neighbouring queries read the
# same cells and triangles: 2.3x fewer CPU seconds on the watertight stage's 10k-sample figures, measured on 6
# ShapeNet fixtures). Each query's value does not depend on the order; False: input order, the previous path,
# kept as the reference (the same distances bit for bit, tested).
COHERENT_QUERIES = True
COHERENT_MIN = 1024  # fewer queries than this run in input order


# ---------------------------------------------------------------------------------------------
# exact point–triangle distance (numba)
# ---------------------------------------------------------------------------------------------
@nb.njit(cache=True, inline="always")
def _seg_sq(px, py, pz, ax, ay, az, bx, by, bz):
    """Squared distance from p to segment ab."""
    ux, uy, uz = bx - ax, by - ay, bz - az
    wx, wy, wz = px - ax, py - ay, pz - az
    uu = ux * ux + uy * uy + uz * uz
    t = 0.0
    if uu > 0.0:
        t = (wx * ux + wy * uy + wz * uz) / uu
        t = min(max(t, 0.0), 1.0)
    dx, dy, dz = wx - t * ux, wy - t * uy, wz - t * uz
    return dx * dx + dy * dy + dz * dz


@nb.njit(cache=True)
def point_triangle_sq(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Squared distance from point p to triangle abc (float64 scalars), degenerate triangles included.

    Classifies p by the triangle's Voronoi regions (vertices, edges, face) from the dot products
    of p - a, p - b, p - c with the edge vectors ab, ac.
    """
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    nx = aby * acz - abz * acy
    ny = abz * acx - abx * acz
    nz = abx * acy - aby * acx
    nn = nx * nx + ny * ny + nz * nz
    ll = abx * abx + aby * aby + abz * abz + acx * acx + acy * acy + acz * acz
    if nn <= 1e-24 * ll * ll or nn == 0.0:  # (near) zero area: nearest of the three edges
        d = _seg_sq(px, py, pz, ax, ay, az, bx, by, bz)
        d = min(d, _seg_sq(px, py, pz, bx, by, bz, cx, cy, cz))
        return min(d, _seg_sq(px, py, pz, cx, cy, cz, ax, ay, az))
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        qx, qy, qz = ax, ay, az
    else:
        bpx, bpy, bpz = px - bx, py - by, pz - bz
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        cpx, cpy, cpz = px - cx, py - cy, pz - cz
        d5 = abx * cpx + aby * cpy + abz * cpz
        d6 = acx * cpx + acy * cpy + acz * cpz
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            qx, qy, qz = bx, by, bz
        elif d6 >= 0.0 and d5 <= d6:
            qx, qy, qz = cx, cy, cz
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            v = d1 / (d1 - d3)
            qx, qy, qz = ax + v * abx, ay + v * aby, az + v * abz
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            w = d2 / (d2 - d6)
            qx, qy, qz = ax + w * acx, ay + w * acy, az + w * acz
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            qx, qy, qz = bx + w * (cx - bx), by + w * (cy - by), bz + w * (cz - bz)
        else:
            inv = 1.0 / (va + vb + vc)
            v = vb * inv
            w = vc * inv
            qx, qy, qz = ax + v * abx + w * acx, ay + v * aby + w * acy, az + v * abz + w * acz
    dx, dy, dz = px - qx, py - qy, pz - qz
    return dx * dx + dy * dy + dz * dz


@nb.njit(cache=True)
def points_triangles_sq(points, tris):
    """Brute-force squared distance from each point to the nearest triangle.

    points : (P, 3) float64 ; tris : (T, 3, 3) float64 → (P,) float64 (for tests and small inputs)
    """
    out = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        best = np.inf
        for t in range(tris.shape[0]):
            d = point_triangle_sq(points[i, 0], points[i, 1], points[i, 2],
                                  tris[t, 0, 0], tris[t, 0, 1], tris[t, 0, 2],
                                  tris[t, 1, 0], tris[t, 1, 1], tris[t, 1, 2],
                                  tris[t, 2, 0], tris[t, 2, 1], tris[t, 2, 2])
            best = min(best, d)
        out[i] = best
    return out


@nb.njit(cache=True, inline="always")
def _edge_hits(q0, q1, q2, k, a, b, c, nrm):
    """Whether the grid edge from node q to q + e_k meets triangle abc (boundary inclusive)."""
    if nrm[k] == 0.0:
        return False  # edge parallel to the plane: it cannot cross the surface
    q = (q0, q1, q2)
    t = (nrm[0] * (a[0] - q0) + nrm[1] * (a[1] - q1) + nrm[2] * (a[2] - q2)) / nrm[k]
    if t < -1e-9 or t > 1.0 + 1e-9:
        return False
    u = (k + 1) % 3
    v = (k + 2) % 3
    pu, pv = q[u], q[v]  # the edge's (u, v) are constant
    # signed areas in the (u, v) projection, all of one sign (or zero) ⇔ inside
    w0 = (b[u] - a[u]) * (pv - a[v]) - (b[v] - a[v]) * (pu - a[u])
    w1 = (c[u] - b[u]) * (pv - b[v]) - (c[v] - b[v]) * (pu - b[u])
    w2 = (a[u] - c[u]) * (pv - c[v]) - (a[v] - c[v]) * (pu - c[u])
    tol = 1e-9 * (abs(nrm[k]) + 1e-300)
    return (w0 >= -tol and w1 >= -tol and w2 >= -tol) or (w0 <= tol and w1 <= tol and w2 <= tol)


@nb.njit(cache=True)
def _band_sq_kernel(tris, radius, out, blocked, want_blocked):
    """Min squared distance (grid units) to the triangles, written where it is below radius².

    tris : (T, 3, 3) float64 in grid-index coordinates; out : (n0, n1, n2) float32, pre-filled
    with radius² (anything farther stays there); blocked : (n0, n1, n2) uint8, bit k set when
    the edge from the node to its +k neighbour crosses a triangle.
    """
    n = out.shape
    r2 = radius * radius
    q = np.empty(3, np.int64)
    for t in range(tris.shape[0]):
        a = tris[t, 0]
        b = tris[t, 1]
        c = tris[t, 2]
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        for k in range(3):
            mn = min(a[k], b[k], c[k]) - radius
            mx = max(a[k], b[k], c[k]) + radius
            lo[k] = max(0, int(np.ceil(mn)))
            hi[k] = min(n[k] - 1, int(np.floor(mx)))
        if lo[0] > hi[0] or lo[1] > hi[1] or lo[2] > hi[2]:
            continue
        ex = np.array([b[0] - a[0], b[1] - a[1], b[2] - a[2]])
        ey = np.array([c[0] - a[0], c[1] - a[1], c[2] - a[2]])
        nrm = np.array([ex[1] * ey[2] - ex[2] * ey[1], ex[2] * ey[0] - ex[0] * ey[2], ex[0] * ey[1] - ex[1] * ey[0]])
        nl = np.sqrt(nrm[0] ** 2 + nrm[1] ** 2 + nrm[2] ** 2)
        # dominant normal axis k: along it the band is a short interval per (u, v) column
        k = 0
        if abs(nrm[1]) > abs(nrm[k]):
            k = 1
        if abs(nrm[2]) > abs(nrm[k]):
            k = 2
        u = (k + 1) % 3
        v = (k + 2) % 3
        use_plane = nl > 1e-9 * (ex @ ex + ey @ ey) and nl > 0.0
        if use_plane:
            nk = nrm[k] / nl
            nu = nrm[u] / nl
            nv = nrm[v] / nl
            half = radius / abs(nk)
        for iu in range(lo[u], hi[u] + 1):
            for iv in range(lo[v], hi[v] + 1):
                k0, k1 = lo[k], hi[k]
                if use_plane:
                    zc = a[k] - (nu * (iu - a[u]) + nv * (iv - a[v])) / nk
                    k0 = max(k0, int(np.ceil(zc - half)))
                    k1 = min(k1, int(np.floor(zc + half)))
                q[u] = iu
                q[v] = iv
                for ik in range(k0, k1 + 1):
                    q[k] = ik
                    d = point_triangle_sq(q[0] * 1.0, q[1] * 1.0, q[2] * 1.0, a[0], a[1], a[2],
                                          b[0], b[1], b[2], c[0], c[1], c[2])
                    if d < r2 and d < out[q[0], q[1], q[2]]:
                        out[q[0], q[1], q[2]] = d
                    if want_blocked and d <= 1.0 and use_plane:  # only nodes within an edge length
                        for e in range(3):
                            if q[e] + 1 < n[e] and _edge_hits(q[0] * 1.0, q[1] * 1.0, q[2] * 1.0, e, a, b, c, nrm):
                                blocked[q[0], q[1], q[2]] |= np.uint8(1 << e)


def band_distance(tris_grid: np.ndarray, shape: tuple[int, int, int], radius: float, *,
                  return_blocked: bool = False):
    """Unsigned distance (grid units) to triangles, exact below ``radius``, ``radius`` elsewhere.

    tris_grid : (T, 3, 3) float64 triangles in grid-index coordinates
    shape : grid shape (n0, n1, n2); node (i, j, k) sits at index coordinates (i, j, k)

    Returns (n0, n1, n2) float32, and with ``return_blocked`` also (n0, n1, n2) uint8 whose bit k
    says that the grid edge from the node to its +k neighbour crosses a triangle (zero-area
    triangles are ignored there).
    """
    out = np.full(shape, np.float32(radius * radius), dtype=np.float32)
    blocked = np.zeros(shape if return_blocked else (1, 1, 1), np.uint8)
    _band_sq_kernel(np.ascontiguousarray(tris_grid, dtype=np.float64), float(radius), out, blocked,
                    bool(return_blocked))
    np.sqrt(out, out=out)
    return (out, blocked) if return_blocked else out


@nb.njit(cache=True)
def _triangle_soup(v, f):
    """Triangles (T, 3, 3) float64 of v (V, 3)[f (T, 3)], their boxes bmin/bmax (T, 3) and the whole box lo/hi (3,)."""
    n = f.shape[0]
    tris = np.empty((n, 3, 3))
    bmin = np.empty((n, 3))
    bmax = np.empty((n, 3))
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for t in range(n):
        for c in range(3):
            for d in range(3):
                tris[t, c, d] = v[f[t, c], d]
        for d in range(3):
            a = min(tris[t, 0, d], tris[t, 1, d], tris[t, 2, d])
            b = max(tris[t, 0, d], tris[t, 1, d], tris[t, 2, d])
            bmin[t, d] = a
            bmax[t, d] = b
            lo[d] = min(lo[d], a)
            hi[d] = max(hi[d], b)
    return tris, bmin, bmax, lo, hi


@nb.njit(cache=True)
def _hash_triangles(tris, bmin, bmax, lo, cell, dims):
    """CSR lists of the triangles near each cell: (start (C + 1,), items) int64.

    A triangle goes into every cell of its bounding box whose centre is within half a cell
    diagonal of its plane (every cell the triangle meets; large sheets then cost their area,
    not their bounding box's volume).
    """
    n0, n1, n2 = dims[0], dims[1], dims[2]
    counts = np.zeros(n0 * n1 * n2 + 1, np.int64)
    items = np.empty(0, np.int64)
    fill = counts
    half_diag = 0.8660254037844386 * cell + 1e-12
    for sweep in range(2):
        if sweep == 1:
            for c in range(1, counts.shape[0]):
                counts[c] += counts[c - 1]
            items = np.empty(counts[-1], np.int64)
            fill = counts.copy()
        for t in range(tris.shape[0]):
            ax, ay, az = tris[t, 0, 0], tris[t, 0, 1], tris[t, 0, 2]
            ux, uy, uz = tris[t, 1, 0] - ax, tris[t, 1, 1] - ay, tris[t, 1, 2] - az
            wx, wy, wz = tris[t, 2, 0] - ax, tris[t, 2, 1] - ay, tris[t, 2, 2] - az
            nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
            nl = np.sqrt(nx * nx + ny * ny + nz * nz)
            i0 = min(max(int((bmin[t, 0] - lo[0]) / cell), 0), n0 - 1)
            i1 = min(max(int((bmax[t, 0] - lo[0]) / cell), 0), n0 - 1)
            j0 = min(max(int((bmin[t, 1] - lo[1]) / cell), 0), n1 - 1)
            j1 = min(max(int((bmax[t, 1] - lo[1]) / cell), 0), n1 - 1)
            k0 = min(max(int((bmin[t, 2] - lo[2]) / cell), 0), n2 - 1)
            k1 = min(max(int((bmax[t, 2] - lo[2]) / cell), 0), n2 - 1)
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    for k in range(k0, k1 + 1):
                        if nl > 0.0:
                            cx = lo[0] + (i + 0.5) * cell - ax
                            cy = lo[1] + (j + 0.5) * cell - ay
                            cz = lo[2] + (k + 0.5) * cell - az
                            if abs(cx * nx + cy * ny + cz * nz) > half_diag * nl:
                                continue
                        idx = (i * n1 + j) * n2 + k
                        if sweep == 0:
                            counts[idx + 1] += 1
                        else:
                            items[fill[idx]] = t
                            fill[idx] += 1
    return counts, items


@nb.njit(cache=True, inline="always")
def _scan_cell(idx, p, px, py, pz, best, tris, bmin, bmax, start, items, stamp):
    """Lower ``best`` (squared) by the cell's triangles not yet seen by query p (box test first)."""
    for s in range(start[idx], start[idx + 1]):
        t = items[s]
        if stamp[t] == p:  # a triangle spanning several cells is tested once per query
            continue
        stamp[t] = p
        dx = max(bmin[t, 0] - px, 0.0, px - bmax[t, 0])
        dy = max(bmin[t, 1] - py, 0.0, py - bmax[t, 1])
        dz = max(bmin[t, 2] - pz, 0.0, pz - bmax[t, 2])
        if dx * dx + dy * dy + dz * dz >= best:  # its box is no closer: it cannot be either
            continue
        d = point_triangle_sq(px, py, pz, tris[t, 0, 0], tris[t, 0, 1], tris[t, 0, 2],
                              tris[t, 1, 0], tris[t, 1, 1], tris[t, 1, 2], tris[t, 2, 0], tris[t, 2, 1], tris[t, 2, 2])
        if d < best:
            best = d
    return best


@nb.njit(cache=True)
def _hashed_distance_sq(points, tris, bmin, bmax, lo, cell, dims, start, items):
    """Exact squared distance from each point to the nearest triangle, searching shells of cells.

    The minimum over the same exact point–triangle values as a scan of every triangle in the
    searched cells: skipping repeats and triangles whose box is no closer than the best so far
    leaves the result unchanged.
    """
    out = np.empty(points.shape[0])
    n0, n1, n2 = dims[0], dims[1], dims[2]
    stamp = np.full(tris.shape[0], -1, np.int64)
    for p in range(points.shape[0]):
        px, py, pz = points[p, 0], points[p, 1], points[p, 2]
        c0 = min(max(int(np.floor((px - lo[0]) / cell)), 0), n0 - 1)
        c1 = min(max(int(np.floor((py - lo[1]) / cell)), 0), n1 - 1)
        c2 = min(max(int(np.floor((pz - lo[2]) / cell)), 0), n2 - 1)
        best = np.inf
        r = 0
        while True:
            for i in range(max(c0 - r, 0), min(c0 + r, n0 - 1) + 1):
                for j in range(max(c1 - r, 0), min(c1 + r, n1 - 1) + 1):
                    base = (i * n1 + j) * n2
                    if abs(i - c0) == r or abs(j - c1) == r:  # on the shell: the whole k range
                        for k in range(max(c2 - r, 0), min(c2 + r, n2 - 1) + 1):
                            best = _scan_cell(base + k, p, px, py, pz, best, tris, bmin, bmax, start, items, stamp)
                    else:  # inside: only the two end cells are on the shell (inner ones were searched)
                        if c2 - r >= 0:
                            best = _scan_cell(base + c2 - r, p, px, py, pz, best, tris, bmin, bmax, start, items,
                                              stamp)
                        if c2 + r <= n2 - 1:
                            best = _scan_cell(base + c2 + r, p, px, py, pz, best, tris, bmin, bmax, start, items,
                                              stamp)
            # unsearched triangles lie in cells outside the searched block: at least this far
            margin = np.inf
            whole = True
            if c0 - r > 0:
                whole = False
                margin = min(margin, px - (lo[0] + (c0 - r) * cell))
            if c0 + r < n0 - 1:
                whole = False
                margin = min(margin, lo[0] + (c0 + r + 1) * cell - px)
            if c1 - r > 0:
                whole = False
                margin = min(margin, py - (lo[1] + (c1 - r) * cell))
            if c1 + r < n1 - 1:
                whole = False
                margin = min(margin, lo[1] + (c1 + r + 1) * cell - py)
            if c2 - r > 0:
                whole = False
                margin = min(margin, pz - (lo[2] + (c2 - r) * cell))
            if c2 + r < n2 - 1:
                whole = False
                margin = min(margin, lo[2] + (c2 + r + 1) * cell - pz)
            if whole or (margin > 0.0 and best <= margin * margin):
                break
            r += 1
        out[p] = best
    return out


def points_mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact unsigned distance from each point to the nearest triangle of a mesh.

    points : (P, 3) float ; vertices : (V, 3) float ; faces : (F, 3) int, F > 0 → (P,) float64

    Triangles are hashed into a uniform grid of about 2F cells (at most 64 per side) and each
    point searches shells of cells around its own until no unsearched cell can be closer; in a
    cell it tests each triangle once and only when its bounding box is closer than the best so
    far (the same minimum as testing them all: ``bench/profile_stages.py`` times both). The queries run in
    the points' Morton order (:data:`COHERENT_QUERIES`; the same values as in input order).
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces must be a non-empty (F, 3) integer array, got {np.shape(faces)}")
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces index vertices outside [0, {len(v)}): range [{f.min()}, {f.max()}]")
    tris, bmin, bmax, lo, hi = _triangle_soup(v, f)
    ext = float((hi - lo).max()) + 1e-12
    side = int(np.clip(round((2.0 * len(tris)) ** (1 / 3)), 1, 64))
    cell = ext / side
    dims = np.maximum(np.ceil((hi - lo) / cell).astype(np.int64), 1)
    start, items = _hash_triangles(tris, bmin, bmax, lo, cell, dims)
    if COHERENT_QUERIES and len(pts) >= COHERENT_MIN and np.isfinite(pts).all():
        from .raycast import morton_perm

        order = morton_perm(pts)
        out = np.empty(len(pts))
        out[order] = _hashed_distance_sq(pts[order], tris, bmin, bmax, lo, cell, dims, start, items)
        return np.sqrt(out)
    return np.sqrt(_hashed_distance_sq(pts, tris, bmin, bmax, lo, cell, dims, start, items))
