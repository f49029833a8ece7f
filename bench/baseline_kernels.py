"""The previous per-shape preprocessing kernels, kept callable as the baselines of
``bench/profile_stages.py`` (issue #12 item 8); not used by the package.

* :func:`points_mesh_distance_old` — the spatial-hash distance query before the repeat / box
  pruning (every triangle of every searched cell tested, rings scanned as whole blocks);
* :func:`decimate_old` — the quadric edge collapse with the two-array heap and top-down sift.

Both return exactly what the package's versions return (checked by the bench on every fixture
and by the tests against naive references); only the speed differs.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from baseline_decimate import _gather  # the linked-list corners (bench/ is on sys.path)
from gem3d_bench.geometry.decimate import _normal_ok
from gem3d_bench.geometry.decimate import is_closed_consistent_reference as is_closed_consistent
from gem3d_bench.geometry.distance import point_triangle_sq


@nb.njit(cache=False)
def _hash_triangles(tris, lo, cell, dims):
    """CSR lists of the triangles near each cell: (start (C + 1,), items) int64.

    A triangle goes into every cell of its bounding box whose centre is within half a cell
    diagonal of its plane (every cell the triangle meets; large sheets then cost their area,
    not their bounding box's volume).
    """
    n0, n1, n2 = dims[0], dims[1], dims[2]
    counts = np.zeros(n0 * n1 * n2 + 1, np.int64)
    half_diag = 0.8660254037844386 * cell + 1e-12
    for sweep in range(2):
        if sweep == 1:
            for c in range(1, counts.shape[0]):
                counts[c] += counts[c - 1]
            items = np.empty(counts[-1], np.int64)
            fill = counts.copy()
        for t in range(tris.shape[0]):
            a, b, c = tris[t, 0], tris[t, 1], tris[t, 2]
            nx = (b[1] - a[1]) * (c[2] - a[2]) - (b[2] - a[2]) * (c[1] - a[1])
            ny = (b[2] - a[2]) * (c[0] - a[0]) - (b[0] - a[0]) * (c[2] - a[2])
            nz = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
            nl = np.sqrt(nx * nx + ny * ny + nz * nz)
            i0 = np.empty(3, np.int64)
            i1 = np.empty(3, np.int64)
            for k in range(3):
                i0[k] = min(max(int((min(a[k], b[k], c[k]) - lo[k]) / cell), 0), dims[k] - 1)
                i1[k] = min(max(int((max(a[k], b[k], c[k]) - lo[k]) / cell), 0), dims[k] - 1)
            for i in range(i0[0], i1[0] + 1):
                for j in range(i0[1], i1[1] + 1):
                    for k in range(i0[2], i1[2] + 1):
                        if nl > 0.0:
                            cx = lo[0] + (i + 0.5) * cell - a[0]
                            cy = lo[1] + (j + 0.5) * cell - a[1]
                            cz = lo[2] + (k + 0.5) * cell - a[2]
                            if abs(cx * nx + cy * ny + cz * nz) > half_diag * nl:
                                continue
                        idx = (i * n1 + j) * n2 + k
                        if sweep == 0:
                            counts[idx + 1] += 1
                        else:
                            items[fill[idx]] = t
                            fill[idx] += 1
    return counts, items


@nb.njit(cache=False)
def _hashed_distance_sq(points, tris, lo, cell, dims, start, items):
    """Exact squared distance from each point to the nearest triangle, searching rings of cells."""
    out = np.empty(points.shape[0])
    n1, n2 = dims[1], dims[2]
    for p in range(points.shape[0]):
        px, py, pz = points[p, 0], points[p, 1], points[p, 2]
        ci = np.empty(3, np.int64)
        for k in range(3):
            ci[k] = min(max(int(np.floor((points[p, k] - lo[k]) / cell)), 0), dims[k] - 1)
        best = np.inf
        r = 0
        while True:
            for i in range(max(ci[0] - r, 0), min(ci[0] + r, dims[0] - 1) + 1):
                for j in range(max(ci[1] - r, 0), min(ci[1] + r, dims[1] - 1) + 1):
                    for k in range(max(ci[2] - r, 0), min(ci[2] + r, dims[2] - 1) + 1):
                        if max(abs(i - ci[0]), abs(j - ci[1]), abs(k - ci[2])) != r:
                            continue  # inner cells were searched at smaller r
                        idx = (i * n1 + j) * n2 + k
                        for s in range(start[idx], start[idx + 1]):
                            t = items[s]
                            d = point_triangle_sq(px, py, pz, tris[t, 0, 0], tris[t, 0, 1], tris[t, 0, 2],
                                                  tris[t, 1, 0], tris[t, 1, 1], tris[t, 1, 2],
                                                  tris[t, 2, 0], tris[t, 2, 1], tris[t, 2, 2])
                            if d < best:
                                best = d
            # unsearched triangles lie in cells outside the searched block: at least this far
            margin = np.inf
            whole = True
            for k in range(3):
                if ci[k] - r > 0:
                    whole = False
                    margin = min(margin, points[p, k] - (lo[k] + (ci[k] - r) * cell))
                if ci[k] + r < dims[k] - 1:
                    whole = False
                    margin = min(margin, lo[k] + (ci[k] + r + 1) * cell - points[p, k])
            if whole or (margin > 0.0 and best <= margin * margin):
                break
            r += 1
        out[p] = best
    return out


def points_mesh_distance_old(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact unsigned distance from each point to the nearest triangle of a mesh.

    points : (P, 3) float ; vertices : (V, 3) float ; faces : (F, 3) int, F > 0 → (P,) float64

    Triangles are hashed into a uniform grid of about 2F cells (at most 64 per side) and each
    point searches rings of cells around its own until no unsearched cell can be closer.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    tris = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)])
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
    if tris.ndim != 3 or len(tris) == 0:
        raise ValueError(f"faces must be a non-empty (F, 3) integer array, got {np.shape(faces)}")
    lo = tris.reshape(-1, 3).min(0)
    ext = float((tris.reshape(-1, 3).max(0) - lo).max()) + 1e-12
    side = int(np.clip(round((2.0 * len(tris)) ** (1 / 3)), 1, 64))
    cell = ext / side
    dims = np.maximum(np.ceil((tris.reshape(-1, 3).max(0) - lo) / cell).astype(np.int64), 1)
    start, items = _hash_triangles(tris, lo, cell, dims)
    return np.sqrt(_hashed_distance_sq(pts, tris, lo, cell, dims, start, items))


@nb.njit(cache=False)
def _collapse_cost(Q, V, u, v, w_len):
    """Quadric cost and position of collapsing edge (u, v); regularised towards the midpoint.

    ``w_len * length²`` is added so that flat regions (zero quadric error) collapse short edges
    first instead of piling up fans of high valence.
    """
    q = np.empty(10)
    for i in range(10):
        q[i] = Q[u, i] + Q[v, i]
    # q: (10,) upper triangle of the 4x4 quadric: a2 ab ac ad b2 bc bd c2 cd d2
    mx, my, mz = 0.5 * (V[u, 0] + V[v, 0]), 0.5 * (V[u, 1] + V[v, 1]), 0.5 * (V[u, 2] + V[v, 2])
    lam = 1e-3 * (q[0] + q[4] + q[7]) / 3.0 + 1e-300
    a00, a01, a02, a11, a12, a22 = q[0] + lam, q[1], q[2], q[4] + lam, q[5], q[7] + lam
    r0, r1, r2 = -q[3] + lam * mx, -q[6] + lam * my, -q[8] + lam * mz
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det > 0.0:
        c11 = a00 * a22 - a02 * a02
        c12 = a01 * a02 - a00 * a12
        c22 = a00 * a11 - a01 * a01
        px = (c00 * r0 + c01 * r1 + c02 * r2) / det
        py = (c01 * r0 + c11 * r1 + c12 * r2) / det
        pz = (c02 * r0 + c12 * r1 + c22 * r2) / det
    else:
        px, py, pz = mx, my, mz
    cost = (q[0] * px * px + 2 * q[1] * px * py + 2 * q[2] * px * pz + 2 * q[3] * px + q[4] * py * py
            + 2 * q[5] * py * pz + 2 * q[6] * py + q[7] * pz * pz + 2 * q[8] * pz + q[9])
    ex, ey, ez = V[u, 0] - V[v, 0], V[u, 1] - V[v, 1], V[u, 2] - V[v, 2]
    return max(cost, 0.0) + w_len * (ex * ex + ey * ey + ez * ez), px, py, pz


@nb.njit(cache=False, inline="always")
def _sift_down(hc, hi, j, nh):
    """Restore the min-heap (costs hc, payloads hi, size nh) below position j."""
    while True:
        l = 2 * j + 1
        if l >= nh:
            break
        r = l + 1
        s = r if r < nh and hc[r] < hc[l] else l
        if hc[s] >= hc[j]:
            break
        hc[j], hc[s] = hc[s], hc[j]
        hi[j], hi[s] = hi[s], hi[j]
        j = s


@nb.njit(cache=False)
def _qem_decimate(V, F, target, min_cos):
    """Collapse edges (cheapest quadric error first) of a closed manifold mesh until target faces.

    V : (n, 3) float64 (modified) ; F : (m, 3) int64 (modified). Returns falive (m,) bool, valive (n,) bool.
    Topology is kept by the link condition (the two edge endpoints share exactly the two
    opposite vertices, which must keep valence >= 3) and fold-overs are refused by a normal test.
    """
    n, m = V.shape[0], F.shape[0]
    Q = np.zeros((n, 10))
    total_area = 0.0
    for f in range(m):
        i0, i1, i2 = F[f, 0], F[f, 1], F[f, 2]
        e1x, e1y, e1z = V[i1, 0] - V[i0, 0], V[i1, 1] - V[i0, 1], V[i1, 2] - V[i0, 2]
        e2x, e2y, e2z = V[i2, 0] - V[i0, 0], V[i2, 1] - V[i0, 1], V[i2, 2] - V[i0, 2]
        nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        ln = np.sqrt(nx * nx + ny * ny + nz * nz)
        if ln == 0.0:
            continue
        a, b, c = nx / ln, ny / ln, nz / ln
        d = -(a * V[i0, 0] + b * V[i0, 1] + c * V[i0, 2])
        w = 0.5 * ln  # area weight
        total_area += w
        for k in range(3):
            x = F[f, k]
            Q[x, 0] += w * a * a
            Q[x, 1] += w * a * b
            Q[x, 2] += w * a * c
            Q[x, 3] += w * a * d
            Q[x, 4] += w * b * b
            Q[x, 5] += w * b * c
            Q[x, 6] += w * b * d
            Q[x, 7] += w * c * c
            Q[x, 8] += w * c * d
            Q[x, 9] += w * d * d
    w_len = 0.01 * total_area / max(m, 1)
    vhead = np.full(n, -1, np.int64)
    cnext = np.full(3 * m, -1, np.int64)
    val = np.zeros(n, np.int64)
    for c in range(3 * m):
        x = F[c // 3, c % 3]
        cnext[c] = vhead[x]
        vhead[x] = c
        val[x] += 1
    falive = np.ones(m, np.bool_)
    valive = val > 0
    stamp = np.zeros(n, np.int64)
    mark = np.zeros(n, np.int64)
    mark2 = np.zeros(n, np.int64)
    token = 0
    # heap of (cost, key), key = u << 40 | v << 16 | (stamp[u] + stamp[v]) & 0xFFFF: a stale key
    # that happens to pass the stamp test only costs a collapse whose cost is recomputed anyway
    cap = 2 * m + 64
    hc = np.empty(cap)
    hi = np.empty(cap, np.int64)
    nh = 0
    # initial edges: each directed edge (a, b) with a < b appears once in a closed oriented mesh
    for f in range(m):
        for k in range(3):
            a, b = F[f, k], F[f, (k + 1) % 3]
            if a < b:
                cost, _, _, _ = _collapse_cost(Q, V, a, b, w_len)
                hc[nh], hi[nh] = cost, (a << 40) | (b << 16)
                nh += 1
    for i in range(nh // 2 - 1, -1, -1):  # heapify
        _sift_down(hc, hi, i, nh)
    bufu = np.empty(256, np.int64)
    bufv = np.empty(256, np.int64)
    shared = np.empty(2, np.int64)
    nf = m
    while nf > target and nh > 0:
        e = hi[0]
        nh -= 1
        hc[0], hi[0] = hc[nh], hi[nh]
        _sift_down(hc, hi, 0, nh)
        u, v = e >> 40, (e >> 16) & 0xFFFFFF
        if not (valive[u] and valive[v]) or ((stamp[u] + stamp[v]) & 0xFFFF) != (e & 0xFFFF):
            continue  # stale entry
        cu = _gather(u, vhead, cnext, falive, bufu)
        cv = _gather(v, vhead, cnext, falive, bufv)
        if cu < 0 or cv < 0:
            continue
        token += 1
        for i in range(cu):
            f = bufu[i] // 3
            for k in range(3):
                mark[F[f, k]] = token
        ns = 0
        common = 0
        ok = True
        for i in range(cv):
            f = bufv[i] // 3
            if F[f, 0] == u or F[f, 1] == u or F[f, 2] == u:
                if ns == 2:
                    ok = False
                    break
                shared[ns] = f
                ns += 1
            for k in range(3):
                w = F[f, k]
                if w != u and w != v and mark[w] == token and mark2[w] != token:
                    mark2[w] = token
                    common += 1
                    if val[w] <= 3:
                        ok = False
        if not ok or ns != 2 or common != 2:
            continue
        cost, px, py, pz = _collapse_cost(Q, V, u, v, w_len)
        for i in range(cu):
            f = bufu[i] // 3
            if f != shared[0] and f != shared[1] and not _normal_ok(V, F, f, bufu[i] % 3, px, py, pz, min_cos):
                ok = False
                break
        if ok:
            for i in range(cv):
                f = bufv[i] // 3
                if f != shared[0] and f != shared[1] and not _normal_ok(V, F, f, bufv[i] % 3, px, py, pz, min_cos):
                    ok = False
                    break
        if not ok:
            continue
        # collapse v into u at p
        for s_ in range(2):
            f = shared[s_]
            falive[f] = False
            for k in range(3):
                val[F[f, k]] -= 1
        nf -= 2
        last = -1
        for i in range(cv):
            c = bufv[i]
            F[c // 3, c % 3] = u
        c = vhead[v]
        while c != -1:
            last = c
            c = cnext[c]
        if last != -1:
            cnext[last] = vhead[u]
            vhead[u] = vhead[v]
        vhead[v] = -1
        val[u] += val[v]
        val[v] = 0
        valive[v] = False
        V[u, 0], V[u, 1], V[u, 2] = px, py, pz
        Q[u] += Q[v]
        stamp[u] += 1
        # new costs for the edges around u
        cu = _gather(u, vhead, cnext, falive, bufu)
        if cu < 0:
            continue
        if nh + cu + 2 > cap:  # grow the heap
            cap = 2 * cap
            hc2, hi2 = np.empty(cap), np.empty(cap, np.int64)
            hc2[:nh], hi2[:nh] = hc[:nh], hi[:nh]
            hc, hi = hc2, hi2
        token += 1
        for i in range(cu):
            f = bufu[i] // 3
            w = F[f, (bufu[i] % 3 + 1) % 3]  # each neighbour follows u in exactly one face
            if mark[w] == token:
                continue
            mark[w] = token
            cost, _, _, _ = _collapse_cost(Q, V, u, w, w_len)
            j = nh
            hc[j], hi[j] = cost, (u << 40) | (w << 16) | ((stamp[u] + stamp[w]) & 0xFFFF)
            nh += 1
            while j > 0:  # sift up
                p = (j - 1) // 2
                if hc[p] <= hc[j]:
                    break
                hc[j], hc[p] = hc[p], hc[j]
                hi[j], hi[p] = hi[p], hi[j]
                j = p
    return falive, valive


def decimate_old(v: np.ndarray, f: np.ndarray, max_faces: int, *, min_cos: float = 0.2):
    """Quadric edge collapse to at most ``max_faces``, keeping topology, closedness and orientation.

    v : (V, 3) float64 ; f : (F, 3) int64, closed, edge-manifold and consistently oriented

    Returns vertices (V', 3) float64, faces (F', 3) int64 and a status: ``ok``, ``partial`` (no
    more valid collapses before the target) or ``skipped`` (input not closed/consistent).
    """
    if not is_closed_consistent(f) or len(v) >= 2**24:
        return v, f, "skipped"
    V = np.array(v, dtype=np.float64, order="C")
    F = np.array(f, dtype=np.int64, order="C")
    falive, _ = _qem_decimate(V, F, int(max_faces), float(min_cos))
    F = F[falive]
    used = np.zeros(len(V), bool)
    used[F.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    F = remap[F]
    assert is_closed_consistent(F)
    return V[used], F, "ok" if len(F) <= max_faces else "partial"


# -- ray casting before bounded rays (issue #12 item 8, this round) ---------------------------------
def embree_init_soup(self, mesh, *, nthreads=None):
    """EmbreeRaycaster.__init__ as before: the (F, 3, 3) triangle soup (about twice the build time)."""
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    from gem3d_bench.geometry import raycast as grc

    grc._Raycaster.__init__(self, nthreads)
    v, f = grc._mesh_arrays(mesh)
    self._scene = rtcore_scene.EmbreeScene()
    TriangleMesh(self._scene, np.ascontiguousarray(v[f], dtype=np.float32))

