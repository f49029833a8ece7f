"""Quadric edge-collapse decimation of closed, edge-manifold, consistently oriented triangle meshes.

Garland–Heckbert quadrics (area weighted, plus a small edge-length term so that flat regions
collapse short edges first), a binary heap of edge costs with lazy invalidation, and two
guards per collapse: the link condition (the endpoints share exactly the two opposite
vertices, which keep valence >= 3) keeps the topology and closedness, a normal test refuses
fold-overs (so the orientation stays consistent). numba, single thread; 5-10x faster than
pymeshlab's quadric filter on marching-cubes meshes (``bench/watertight.py``).
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .prefetch import prefetch

# the heap's rows aligned so that a row's two children share half a cache line and its four grandchildren one
# line, and the eight rows three levels below prefetched while the sift compares (_sift_down), the next entry's stamps
# prefetched while the popped one is tested: the same heap operations, so the same output bit for bit. False: the
# kernel before issue #24's fourth round (the reference; bench/profile_stages.py --baseline decimate)
FAST_HEAP = True


def is_closed_consistent(f: np.ndarray) -> bool:
    """f : (F, 3) int → whether the mesh is closed, edge-manifold and consistently oriented.

    That holds exactly when each directed edge occurs once and so does its reverse, and no face repeats a
    vertex. Counted per source vertex in linear time (``is_closed_consistent_reference`` is the test by
    sorting, 2-3x slower on marching-cubes meshes of 0.7-1M faces, which lets a lone degenerate face pass).
    """
    f = np.asarray(f)
    if len(f) == 0:
        return False
    if f.min() < 0:
        return False
    return bool(_closed_consistent_kernel(np.ascontiguousarray(f, dtype=np.int64), int(f.max()) + 1))


def is_closed_consistent_reference(f: np.ndarray) -> bool:
    """:func:`is_closed_consistent` by sorting the directed edge keys (the previous implementation)."""
    if len(f) == 0:
        return False
    f = np.asarray(f, dtype=np.int64)
    n = int(f.max()) + 1
    a, b = f.reshape(-1), np.roll(f, -1, axis=1).reshape(-1)
    key = np.sort(a * n + b)
    rkey = np.sort(b * n + a)
    return bool(np.all(key[1:] != key[:-1]) and np.array_equal(key, rkey))


@nb.njit(cache=True)
def _closed_consistent_kernel(f, n):  # pragma: no cover - compiled
    """Directed edges a → b grouped by a (counting sort); each must be unique and have its reverse once."""
    m = f.shape[0] * 3
    start = np.zeros(n + 1, dtype=np.int64)
    for i in range(f.shape[0]):
        for c in range(3):
            start[f[i, c] + 1] += 1
    for v in range(n):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    dst = np.empty(m, dtype=np.int64)
    for i in range(f.shape[0]):
        for c in range(3):
            a = f[i, c]
            dst[fill[a]] = f[i, (c + 1) % 3]
            fill[a] += 1
    for a in range(n):
        for t in range(start[a], start[a + 1]):
            b = dst[t]
            if b == a:
                return False
            for u in range(t + 1, start[a + 1]):  # a → b once (valences are small)
                if dst[u] == b:
                    return False
            back = 0
            for u in range(start[b], start[b + 1]):  # b → a once
                if dst[u] == a:
                    back += 1
            if back != 1:
                return False
    return True


@nb.njit(cache=True, inline="always")
def _collapse_cost(Q, V, u, v, w_len):
    """Quadric cost and position of collapsing edge (u, v); regularised towards the midpoint.

    ``w_len * length²`` is added so that flat regions (zero quadric error) collapse short edges
    first instead of piling up fans of high valence. The cost is >= +0.0 (never -0.0): its bits,
    read as int64, order like the float (the heap compares them so).
    """
    # q: the summed upper triangle of the 4x4 quadrics: a2 ab ac ad b2 bc bd c2 cd d2
    q0, q1, q2, q3, q4 = Q[u, 0] + Q[v, 0], Q[u, 1] + Q[v, 1], Q[u, 2] + Q[v, 2], Q[u, 3] + Q[v, 3], Q[u, 4] + Q[v, 4]
    q5, q6, q7, q8, q9 = Q[u, 5] + Q[v, 5], Q[u, 6] + Q[v, 6], Q[u, 7] + Q[v, 7], Q[u, 8] + Q[v, 8], Q[u, 9] + Q[v, 9]
    mx, my, mz = 0.5 * (V[u, 0] + V[v, 0]), 0.5 * (V[u, 1] + V[v, 1]), 0.5 * (V[u, 2] + V[v, 2])
    lam = 1e-3 * (q0 + q4 + q7) / 3.0 + 1e-300
    a00, a01, a02, a11, a12, a22 = q0 + lam, q1, q2, q4 + lam, q5, q7 + lam
    r0, r1, r2 = -q3 + lam * mx, -q6 + lam * my, -q8 + lam * mz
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
    cost = (q0 * px * px + 2 * q1 * px * py + 2 * q2 * px * pz + 2 * q3 * px + q4 * py * py
            + 2 * q5 * py * pz + 2 * q6 * py + q7 * pz * pz + 2 * q8 * pz + q9)
    ex, ey, ez = V[u, 0] - V[v, 0], V[u, 1] - V[v, 1], V[u, 2] - V[v, 2]
    return (max(cost, 0.0) + w_len * (ex * ex + ey * ey + ez * ez)) + 0.0, px, py, pz


@nb.njit(cache=True)
def _heap(cap, align):
    """(cap, 2) int64 rows; align: row 0 at 16 bytes past a 64-byte boundary, so that rows 4j + 3 .. 4j + 6 (the
    grandchildren of j) fill one cache line and rows 2j + 1, 2j + 2 (its children) half of one."""
    b = np.empty((cap + 4, 2), np.int64)
    off = ((16 - b.ctypes.data) % 64) // 16 if align else 0
    return b[off:off + cap]


@nb.njit(cache=True, inline="always")
def _sift_down(h, j, nh, pf=False):
    """Restore the min-heap h (nh rows of (cost bits, payload) int64) below position j.

    Bottom-up (Floyd): the hole at j follows the smaller child down to a leaf, then the
    element that was at j climbs back while its parent is >= it. That ends where the plain
    sift-down (stop at the first child >= the element) ends, ties included, with one
    comparison per level instead of two. Cost and payload share a row: one cache line a level.
    pf: prefetch the eight rows three levels below j (8j + 7 .. 8j + 14: two lines of a heap from ``_heap(cap, True)``)
    before each level's comparison; the memory the descent will read next is then on its way.
    """
    x0, x1 = h[j, 0], h[j, 1]
    top = j
    while True:
        if pf:
            prefetch(h, 8 * j + 7)
            prefetch(h, 8 * j + 11)
        l = 2 * j + 1
        if l >= nh:
            break
        r = l + 1
        s = r if r < nh and h[r, 0] < h[l, 0] else l
        h[j, 0], h[j, 1] = h[s, 0], h[s, 1]
        j = s
    while j > top:
        p = (j - 1) // 2
        if h[p, 0] < x0:
            break
        h[j, 0], h[j, 1] = h[p, 0], h[p, 1]
        j = p
    h[j, 0], h[j, 1] = x0, x1


@nb.njit(cache=True)
def _normal_ok(V, F, f, k, px, py, pz, min_cos):
    """Whether moving corner k of face f to p keeps the face's normal within min_cos of the old one."""
    a = F[f, k]
    b = F[f, (k + 1) % 3]
    c = F[f, (k + 2) % 3]
    bx, by, bz = V[b, 0], V[b, 1], V[b, 2]
    e2x, e2y, e2z = V[c, 0] - bx, V[c, 1] - by, V[c, 2] - bz
    e1x, e1y, e1z = V[a, 0] - bx, V[a, 1] - by, V[a, 2] - bz  # old corner, relative to b
    g1x, g1y, g1z = px - bx, py - by, pz - bz  # new corner
    n0x, n0y, n0z = e2y * e1z - e2z * e1y, e2z * e1x - e2x * e1z, e2x * e1y - e2y * e1x
    n1x, n1y, n1z = e2y * g1z - e2z * g1y, e2z * g1x - e2x * g1z, e2x * g1y - e2y * g1x
    dot = n0x * n1x + n0y * n1y + n0z * n1z
    return dot > min_cos * np.sqrt((n0x * n0x + n0y * n0y + n0z * n0z) * (n1x * n1x + n1y * n1y + n1z * n1z))


@nb.njit(cache=True, inline="always")
def _gather_live(x, start, ln, pool, falive, buf):
    """Live corners of vertex x (its pool run, in order) into buf, compacting the run; -1 when buf is too small."""
    s = start[x]
    cnt = 0
    for i in range(ln[x]):
        c = pool[s + i]
        if falive[c // 3]:
            if cnt == buf.shape[0]:
                return -1
            buf[cnt] = c
            cnt += 1
    for i in range(cnt):
        pool[s + i] = buf[i]
    ln[x] = cnt
    return cnt


@nb.njit(cache=True)
def _qem_decimate(V, F, target, min_cos, fast=False):
    """Collapse edges (cheapest quadric error first) of a closed manifold mesh until target faces.

    V : (n, 3) float64 (modified) ; F : (m, 3) int64. Returns falive (m,) bool, valive (n,) bool and
    the collapsed faces G (m, 3) int32 (rows where falive). fast: the aligned, prefetched heap
    (``FAST_HEAP``; the same pushes and pops, so the same output).
    Topology is kept by the link condition (the two edge endpoints share exactly the two
    opposite vertices, which must keep valence >= 3) and fold-overs are refused by a normal test.

    Same collapses, in the same order, as the linked-list kernel it replaced (bench/baseline_decimate.py):
    the heap sees the same pushes and pops. Faster by locality: each vertex's corners are one run of a
    pool (a merged vertex gets a new run appended at the end) instead of a linked list walked with one
    dependent cache miss per corner, and the per-vertex and face arrays are int32.
    """
    n, m = V.shape[0], F.shape[0]
    Q = np.zeros((n, 10))
    total_area = 0.0
    for f in range(m):
        i0, i1, i2 = F[f, 0], F[f, 1], F[f, 2]
        e1x, e1y, e1z = V[i1, 0] - V[i0, 0], V[i1, 1] - V[i0, 1], V[i1, 2] - V[i0, 2]
        e2x, e2y, e2z = V[i2, 0] - V[i0, 0], V[i2, 1] - V[i0, 1], V[i2, 2] - V[i0, 2]
        nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        ln_ = np.sqrt(nx * nx + ny * ny + nz * nz)
        if ln_ == 0.0:
            continue
        a, b, c = nx / ln_, ny / ln_, nz / ln_
        d = -(a * V[i0, 0] + b * V[i0, 1] + c * V[i0, 2])
        w = 0.5 * ln_  # area weight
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
    G = np.empty((m, 3), np.int32)
    val = np.zeros(n, np.int32)
    for f in range(m):
        for k in range(3):
            G[f, k] = F[f, k]
            val[F[f, k]] += 1
    # corner runs: vertex x's corners in decreasing corner order (the linked lists' order)
    start = np.empty(n, np.int64)
    ln = np.zeros(n, np.int32)
    acc = 0
    for x in range(n):
        start[x] = acc
        acc += val[x]
    pool = np.empty(max(2 * 3 * m, 64), np.int32)
    top = acc
    for c in range(3 * m - 1, -1, -1):
        x = G[c // 3, c % 3]
        pool[start[x] + ln[x]] = c
        ln[x] += 1
    falive = np.ones(m, np.bool_)
    valive = val > 0
    stamp = np.zeros(n, np.int32)
    mark = np.zeros(n, np.int32)
    mark2 = np.zeros(n, np.int32)
    token = 0
    # heap of (cost, key), key = u << 40 | v << 16 | (stamp[u] + stamp[v]) & 0xFFFF: a stale key
    # that happens to pass the stamp test only costs a collapse whose cost is recomputed anyway
    cap = 2 * m + 64
    h = _heap(cap, fast)
    cbuf = np.empty(1)
    cbits = cbuf.view(np.int64)
    nh = 0
    # initial edges: each directed edge (a, b) with a < b appears once in a closed oriented mesh
    for f in range(m):
        for k in range(3):
            a, b = F[f, k], F[f, (k + 1) % 3]
            if a < b:
                cbuf[0], _, _, _ = _collapse_cost(Q, V, a, b, w_len)
                h[nh, 0], h[nh, 1] = cbits[0], (a << 40) | (b << 16)
                nh += 1
    for i in range(nh // 2 - 1, -1, -1):  # heapify
        _sift_down(h, i, nh, fast)
    bufu = np.empty(256, np.int32)
    bufv = np.empty(256, np.int32)
    shared = np.empty(2, np.int64)
    nf = m
    while nf > target and nh > 0:
        e = h[0, 1]
        nh -= 1
        h[0, 0], h[0, 1] = h[nh, 0], h[nh, 1]
        _sift_down(h, 0, nh, fast)
        if fast:  # the next entry's stale test reads these
            e2 = h[0, 1]
            prefetch(stamp, e2 >> 40)
            prefetch(stamp, (e2 >> 16) & 0xFFFFFF)
            prefetch(valive, e2 >> 40)
            prefetch(valive, (e2 >> 16) & 0xFFFFFF)
        u, v = e >> 40, (e >> 16) & 0xFFFFFF
        if not (valive[u] and valive[v]) or ((np.int64(stamp[u]) + stamp[v]) & 0xFFFF) != (e & 0xFFFF):
            continue  # stale entry
        cu = _gather_live(u, start, ln, pool, falive, bufu)
        cv = _gather_live(v, start, ln, pool, falive, bufv)
        if cu < 0 or cv < 0:
            continue
        token += 1
        for i in range(cu):
            f = bufu[i] // 3
            mark[G[f, 0]] = token
            mark[G[f, 1]] = token
            mark[G[f, 2]] = token
        ns = 0
        common = 0
        ok = True
        for i in range(cv):
            f = bufv[i] // 3
            if G[f, 0] == u or G[f, 1] == u or G[f, 2] == u:
                if ns == 2:
                    ok = False
                    break
                shared[ns] = f
                ns += 1
            for k in range(3):
                w = G[f, k]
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
            if f != shared[0] and f != shared[1] and not _normal_ok(V, G, f, bufu[i] % 3, px, py, pz, min_cos):
                ok = False
                break
        if ok:
            for i in range(cv):
                f = bufv[i] // 3
                if f != shared[0] and f != shared[1] and not _normal_ok(V, G, f, bufv[i] % 3, px, py, pz, min_cos):
                    ok = False
                    break
        if not ok:
            continue
        # collapse v into u at p
        for s_ in range(2):
            f = shared[s_]
            falive[f] = False
            for k in range(3):
                val[G[f, k]] -= 1
        nf -= 2
        for i in range(cv):
            c = bufv[i]
            G[c // 3, c % 3] = u
        # u's new run: v's live corners, then u's (the order the linked lists concatenated them in)
        if top + cu + cv > pool.shape[0]:
            pool2 = np.empty(2 * pool.shape[0] + cu + cv, np.int32)
            pool2[:top] = pool[:top]
            pool = pool2
        s0 = top
        for i in range(cv):
            c = bufv[i]
            if falive[c // 3]:
                pool[top] = c
                top += 1
        for i in range(cu):
            c = bufu[i]
            if falive[c // 3]:
                pool[top] = c
                top += 1
        start[u] = s0
        ln[u] = top - s0
        ln[v] = 0
        val[u] += val[v]
        val[v] = 0
        valive[v] = False
        V[u, 0], V[u, 1], V[u, 2] = px, py, pz
        for k in range(10):
            Q[u, k] += Q[v, k]
        stamp[u] += 1
        # new costs for the edges around u
        cu = top - s0
        if cu > bufu.shape[0]:
            continue
        if nh + cu + 2 > cap:  # grow the heap
            cap = 2 * cap
            h2 = _heap(cap, fast)
            h2[:nh] = h[:nh]
            h = h2
        token += 1
        su = np.int64(stamp[u])
        for i in range(cu):
            c = pool[s0 + i]
            w = G[c // 3, (c % 3 + 1) % 3]  # each neighbour follows u in exactly one face
            if mark[w] == token:
                continue
            mark[w] = token
            cbuf[0], _, _, _ = _collapse_cost(Q, V, u, w, w_len)
            j = nh
            h[j, 0], h[j, 1] = cbits[0], (u << 40) | (np.int64(w) << 16) | ((su + stamp[w]) & 0xFFFF)
            nh += 1
            while j > 0:  # sift up
                p = (j - 1) // 2
                if h[p, 0] <= h[j, 0]:
                    break
                a0, a1 = h[j, 0], h[j, 1]
                h[j, 0], h[j, 1] = h[p, 0], h[p, 1]
                h[p, 0], h[p, 1] = a0, a1
                j = p
    return falive, valive, G


def decimate(v: np.ndarray, f: np.ndarray, max_faces: int, *, min_cos: float = 0.2):
    """Quadric edge collapse to at most ``max_faces``, keeping topology, closedness and orientation.

    v : (V, 3) float64 ; f : (F, 3) int64, closed, edge-manifold and consistently oriented

    Returns vertices (V', 3) float64, faces (F', 3) int64 and a status: ``ok``, ``partial`` (no
    more valid collapses before the target) or ``skipped`` (input not closed/consistent).
    """
    if not is_closed_consistent(f) or len(v) >= 2**24:
        return v, f, "skipped"
    V = np.array(v, dtype=np.float64, order="C")
    F = np.array(f, dtype=np.int64, order="C")
    falive, _, G = _qem_decimate(V, F, int(max_faces), float(min_cos), bool(FAST_HEAP))
    F = G[falive].astype(np.int64)
    used = np.zeros(len(V), bool)
    used[F.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    F = remap[F]
    assert is_closed_consistent(F)
    return V[used], F, "ok" if len(F) <= max_faces else "partial"
