"""Compiled exact k-nearest neighbours in 3-D (a kd-tree in numba), with pykdtree's results bit for bit.

Why (issue #24): the medial iterations (``geometry/medial.py``) keep each point's 48 nearest surface samples
and re-query a point once its cache can no longer prove its 20 nearest; with the first query of all 6000
points, about 23k queries a shape, in small batches, took 0.37 CPU s a shape through pykdtree (16 µs a
point, measured on 4 ShapeNet fixtures). :func:`requery_candidates` starts from the point's previous
candidates (kc distinct points: the farthest of them from the new position bounds the new kc-th distance), so
the search only collects the samples within that bound (and the first query goes along a Morton curve, each
point bounded by the previous one's answer): 7 µs a re-query on a 64-point-leaf tree.

Not faster than pykdtree (measured, so not used elsewhere): the plain search (:func:`knn_query`, kept as the
tree's test), also with a heap of the best k, and the same chained bound for the Morton-ordered k = 1 and k = 8
queries of 100k surface samples against 2048 medial points (raypairs, the coverage): those balls hold few
points, and pykdtree's search is already about 1 µs.

Results: the same as ``pykdtree.kdtree.KDTree(points).query(queries, k=k)`` (:func:`knn_reference`): the
same float64 distances (the square root of ``dx·dx + dy·dy + dz·dz``, summed in that order) and the same
indices, nearest first. Where two of the k + 1 nearest distances are equal or within a relative 1e-12 of
each other (exact ties, e.g. repeated points) the order among them is pykdtree's traversal order, which this
tree does not reproduce: those queries are flagged and answered by pykdtree itself (tested on repeated,
gridded and random points).
"""
from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

LEAF_SIZE = 16  # points per leaf (8 and 16 measured: 16 was as fast or faster for k = 1, 8, 20 and 48)
TIE_RTOL = 1e-12  # neighbouring squared distances closer than this (relative) count as a tie


@dataclass(frozen=True)
class KnnTree:
    """A kd-tree over points (n, 3) float64: ``pts`` the points in leaf order (float64 copies), ``perm``
    (n,) int64 their indices into the input, per node ``lo``/``hi`` (ranges into ``pts``), ``left``/``right``
    (children, -1 at leaves), ``bmin``/``bmax`` (nodes, 3) float64 bounding boxes; ``depth`` the tree's depth."""

    pts: np.ndarray
    perm: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    left: np.ndarray
    right: np.ndarray
    bmin: np.ndarray
    bmax: np.ndarray
    depth: int

    @property
    def n(self) -> int:
        return len(self.pts)


def build_knn_tree(points, leaf_size: int = LEAF_SIZE) -> KnnTree:
    """points : (n, 3) float, finite, n >= 1 → :class:`KnnTree` (median splits on the widest axis)."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"points must have shape (n, 3) with n >= 1, got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("points contain NaN or inf")
    if leaf_size < 1:
        raise ValueError(f"leaf_size must be >= 1, got {leaf_size}")
    return KnnTree(*_build(p, int(leaf_size)))


def knn_query(tree: KnnTree, queries, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest tree points of each query: distances (Q, k) float64 and indices (Q, k) int64, nearest
    first; ``pykdtree``'s values bit for bit (queries with ties are answered by pykdtree, module docstring).

    queries : (Q, 3) float; k : 1 <= k <= tree.n
    """
    q = np.ascontiguousarray(queries, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"queries must have shape (Q, 3), got {q.shape}")
    if not 1 <= k <= tree.n:
        raise ValueError(f"k must be in [1, {tree.n}] for a tree of {tree.n} points, got {k}")
    dist, idx, tie = _query_batch(tree.pts, tree.perm, tree.lo, tree.hi, tree.left, tree.right, tree.bmin,
                                  tree.bmax, _stack_size(tree), q, int(k), TIE_RTOL)
    bad = np.flatnonzero(tie)
    if len(bad):
        dist[bad], idx[bad] = knn_reference(_input_points(tree), q[bad], k)
    return dist, idx


def knn_reference(points, queries, k: int) -> tuple[np.ndarray, np.ndarray]:
    """pykdtree's k nearest (the reference): distances (Q, k) float64 and indices (Q, k) int64."""
    from pykdtree.kdtree import KDTree

    p = np.ascontiguousarray(points, dtype=np.float64)
    q = np.ascontiguousarray(queries, dtype=np.float64)
    dist, idx = KDTree(p).query(q, k=k)
    return (np.asarray(dist, dtype=np.float64).reshape(len(q), k),
            np.asarray(idx, dtype=np.int64).reshape(len(q), k))


def requery_candidates(tree: KnnTree, q, ids, cand, cand_c, cand_r, warm: bool) -> np.ndarray:
    """Refresh the medial iterations' candidate cache (``geometry.medial.medial_iterations``) for points ``ids``.

    q : (N, 3) float64 current points; ids : (R,) int64; cand : (N, kc) int64 cached candidates (nearest first),
    cand_c : (N, 3) float64 where they were queried, cand_r : (N,) float64 the kc-th distance (all updated in
    place for the rows ``ids`` answered). warm : the rows' current ``cand`` are kc distinct tree points, whose
    farthest from the new position bounds the search; False (e.g. the first query): the rows are answered in
    the given order (pass them along a Morton curve), the first by a plain search, each later one within the
    farthest of the previous row's answer (kc distinct points too). kc must be smaller than the tree's size.

    Returns (R,) bool: the rows left to the caller (ties, module docstring; every row when kc is the tree's
    size), unchanged. The others get pykdtree's kc nearest of ``q[i]``, ``cand_c[i] = q[i]`` and ``cand_r[i]``
    = the kc-th distance, as the caller's pykdtree query gives them.
    """
    ids = np.ascontiguousarray(ids, dtype=np.int64)
    kc = cand.shape[1] if np.ndim(cand) == 2 else 0
    if not 1 <= kc <= tree.n:
        raise ValueError(f"cand must have 1 to {tree.n} columns for a tree of {tree.n} points, got {np.shape(cand)}")
    n = len(cand)
    for name, a, shape, dtype in (("q", q, (n, 3), np.float64), ("cand", cand, (n, kc), np.int64),
                                  ("cand_c", cand_c, (n, 3), np.float64), ("cand_r", cand_r, (n,), np.float64)):
        # updated in place: the caller's own arrays, not converted copies
        if not (isinstance(a, np.ndarray) and a.shape == shape and a.dtype == dtype and a.flags.c_contiguous):
            raise ValueError(f"{name} must be a C-contiguous {np.dtype(dtype)} array of shape {shape}, got "
                             f"{getattr(a, 'dtype', type(a).__name__)} {np.shape(a)}")
    if ids.ndim != 1 or (len(ids) and (ids.min() < 0 or ids.max() >= n)):
        raise ValueError(f"ids must be a 1-D array of rows in [0, {n}), got shape {ids.shape}"
                         + (f", range [{ids.min()}, {ids.max()}]" if ids.ndim == 1 and len(ids) else ""))
    return _requery(tree.pts, tree.perm, tree.lo, tree.hi, tree.left, tree.right, tree.bmin, tree.bmax,
                    _stack_size(tree), q, ids, cand, cand_c, cand_r, bool(warm), TIE_RTOL)


def _input_points(tree: KnnTree) -> np.ndarray:
    p = np.empty_like(tree.pts)
    p[tree.perm] = tree.pts
    return p


def _stack_size(tree: KnnTree) -> int:
    return 2 * tree.depth + 4  # a depth-first search holds at most one sibling per level, plus the current pair


@nb.njit(cache=True)
def _build(p, leaf):  # pragma: no cover - compiled
    n = p.shape[0]
    perm = np.arange(n)
    cap = 4 * (n // leaf + 2)
    lo = np.empty(cap, np.int64)
    hi = np.empty(cap, np.int64)
    left = np.full(cap, -1, np.int64)
    right = np.full(cap, -1, np.int64)
    lvl = np.zeros(cap, np.int64)
    bmin = np.empty((cap, 3))
    bmax = np.empty((cap, 3))
    lo[0], hi[0] = 0, n
    nodes = 1
    depth = 0
    stack = [0]
    while len(stack):
        node = stack.pop()
        a0, a1 = lo[node], hi[node]
        depth = max(depth, lvl[node])
        for a in range(3):
            mn, mx = p[perm[a0], a], p[perm[a0], a]
            for t in range(a0 + 1, a1):
                v = p[perm[t], a]
                mn = min(mn, v)
                mx = max(mx, v)
            bmin[node, a], bmax[node, a] = mn, mx
        if a1 - a0 <= leaf:
            continue
        dim = 0
        for a in range(1, 3):
            if bmax[node, a] - bmin[node, a] > bmax[node, dim] - bmin[node, dim]:
                dim = a
        seg = perm[a0:a1].copy()
        key = np.empty(a1 - a0)
        for t in range(a1 - a0):
            key[t] = p[seg[t], dim]
        o = np.argsort(key, kind="mergesort")
        for t in range(a1 - a0):
            perm[a0 + t] = seg[o[t]]
        mid = (a0 + a1) // 2
        lft, rgt = nodes, nodes + 1
        nodes += 2
        lo[lft], hi[lft], lo[rgt], hi[rgt] = a0, mid, mid, a1
        lvl[lft] = lvl[rgt] = lvl[node] + 1
        left[node], right[node] = lft, rgt
        stack.append(lft)
        stack.append(rgt)
    pts = np.empty((n, 3))
    for t in range(n):
        for a in range(3):
            pts[t, a] = p[perm[t], a]
    return (pts, perm, lo[:nodes].copy(), hi[:nodes].copy(), left[:nodes].copy(), right[:nodes].copy(),
            bmin[:nodes].copy(), bmax[:nodes].copy(), depth)


@nb.njit(cache=True, inline="always")
def _box_d2(q0, q1, q2, bmin, bmax, node):  # pragma: no cover - compiled
    """Squared distance from q to the node's box (a lower bound of every point's, also after rounding)."""
    s = 0.0
    g = bmin[node, 0] - q0
    if g > 0:
        s += g * g
    elif q0 > bmax[node, 0]:
        g = q0 - bmax[node, 0]
        s += g * g
    g = bmin[node, 1] - q1
    if g > 0:
        s += g * g
    elif q1 > bmax[node, 1]:
        g = q1 - bmax[node, 1]
        s += g * g
    g = bmin[node, 2] - q2
    if g > 0:
        s += g * g
    elif q2 > bmax[node, 2]:
        g = q2 - bmax[node, 2]
        s += g * g
    return s


@nb.njit(cache=True, inline="always")
def _sift(hd, hi_, c, j):  # pragma: no cover - compiled
    """Restore the max-heap (hd, hi_) of c entries below position j."""
    x, xi = hd[j], hi_[j]
    while True:
        ch = 2 * j + 1
        if ch >= c:
            break
        if ch + 1 < c and hd[ch + 1] > hd[ch]:
            ch += 1
        if hd[ch] <= x:
            break
        hd[j], hi_[j] = hd[ch], hi_[ch]
        j = ch
    hd[j], hi_[j] = x, xi


@nb.njit(cache=True)
def _search(pts, lo, hi, left, right, bmin, bmax, stack, sd, q0, q1, q2, bd, bi, bound2):  # pragma: no cover
    """The len(bd) nearest of q among points with squared distance <= bound2 into bd (ascending squared
    distances, inf where fewer) and bi (leaf-order indices, -1 where fewer). A max-heap of the best so far
    (O(log k) an insertion), sorted at the end: the same values as any exact search; the order among equal
    values is arbitrary (callers treat ties apart)."""
    kk = bd.shape[0]
    c = 0  # heap entries in bd[:c] (root = the largest)
    lim = bound2
    sp = 1
    stack[0] = 0
    sd[0] = 0.0
    while sp:
        sp -= 1
        node = stack[sp]
        if sd[sp] > lim:
            continue
        lft = left[node]
        if lft < 0:
            for t in range(lo[node], hi[node]):
                dx, dy, dz = q0 - pts[t, 0], q1 - pts[t, 1], q2 - pts[t, 2]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 <= lim:
                    if c < kk:  # sift up
                        j = c
                        c += 1
                        while j > 0 and bd[(j - 1) // 2] < d2:
                            bd[j], bi[j] = bd[(j - 1) // 2], bi[(j - 1) // 2]
                            j = (j - 1) // 2
                        bd[j], bi[j] = d2, t
                    else:  # replace the largest
                        bd[0], bi[0] = d2, t
                        _sift(bd, bi, c, 0)
                    if c == kk:
                        lim = min(bd[0], bound2)
            continue
        rgt = right[node]
        dl = _box_d2(q0, q1, q2, bmin, bmax, lft)
        dr = _box_d2(q0, q1, q2, bmin, bmax, rgt)
        # the nearer child on top of the stack: it is searched first and tightens the bound
        first, second, d_first, d_second = (lft, rgt, dl, dr) if dl <= dr else (rgt, lft, dr, dl)
        if d_second <= lim:
            stack[sp] = second
            sd[sp] = d_second
            sp += 1
        if d_first <= lim:
            stack[sp] = first
            sd[sp] = d_first
            sp += 1
    # heap → ascending (pop the largest into the last free slot)
    for t in range(c, kk):
        bd[t] = np.inf
        bi[t] = -1
    while c > 1:
        c -= 1
        x, xi = bd[c], bi[c]
        bd[c], bi[c] = bd[0], bi[0]
        bd[0], bi[0] = x, xi
        _sift(bd, bi, c, 0)


@nb.njit(cache=True, inline="always")
def _has_tie(bd, k, rtol):  # pragma: no cover - compiled
    """Whether two of the first min(k + 1, len) squared distances are equal or within rtol (relative)."""
    for t in range(1, min(k + 1, bd.shape[0])):
        if bd[t] <= bd[t - 1] * (1.0 + rtol):
            return True
    return False


@nb.njit(cache=True)
def _query_batch(pts, perm, lo, hi, left, right, bmin, bmax, ss, q, k, rtol):  # pragma: no cover - compiled
    m, n = q.shape[0], pts.shape[0]
    kk = min(k + 1, n)
    dist = np.empty((m, k))
    idx = np.empty((m, k), np.int64)
    tie = np.zeros(m, np.bool_)
    bd = np.empty(kk)
    bi = np.empty(kk, np.int64)
    stack = np.empty(ss, np.int64)
    sd = np.empty(ss)
    for i in range(m):
        _search(pts, lo, hi, left, right, bmin, bmax, stack, sd, q[i, 0], q[i, 1], q[i, 2], bd, bi, np.inf)
        tie[i] = _has_tie(bd, k, rtol)
        for t in range(k):
            dist[i, t] = np.sqrt(bd[t])
            idx[i, t] = perm[bi[t]]
    return dist, idx, tie


@nb.njit(cache=True)
def _collect(pts, lo, hi, left, right, bmin, bmax, stack, q0, q1, q2, bound2, buf, bufi):  # pragma: no cover
    """Every point with squared distance <= bound2 from q into buf / bufi (leaf-order indices, traversal
    order). Returns their number."""
    m = 0
    sp = 1
    stack[0] = 0
    while sp:
        sp -= 1
        node = stack[sp]
        lft = left[node]
        if lft < 0:
            for t in range(lo[node], hi[node]):
                dx, dy, dz = q0 - pts[t, 0], q1 - pts[t, 1], q2 - pts[t, 2]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 <= bound2:
                    buf[m] = d2
                    bufi[m] = t
                    m += 1
            continue
        rgt = right[node]
        if _box_d2(q0, q1, q2, bmin, bmax, lft) <= bound2:
            stack[sp] = lft
            sp += 1
        if _box_d2(q0, q1, q2, bmin, bmax, rgt) <= bound2:
            stack[sp] = rgt
            sp += 1
    return m


@nb.njit(cache=True)
def _requery(pts, perm, lo, hi, left, right, bmin, bmax, ss, q, ids, cand, cand_c, cand_r, warm,
             rtol):  # pragma: no cover - compiled
    """Re-queries (requery_candidates): the row's kc cached candidates (warm) or the previous row's answer
    (cold; the first cold row by a plain search) are kc distinct points, so the new kc nearest (and the
    (kc + 1)-th, where it ties with them) lie no farther than the farthest of them: collect the points within
    that bound, sort those kc by their new distances (nearly sorted already: the point moved a little), then
    insert the others, keeping the kc + 1 smallest."""
    n = pts.shape[0]
    kc = cand.shape[1]
    left_over = np.zeros(ids.shape[0], np.bool_)
    if kc >= n:
        left_over[:] = True
        return left_over
    inv = np.empty(n, np.int64)  # input index -> leaf order
    for t in range(n):
        inv[perm[t]] = t
    stack = np.empty(ss, np.int64)
    buf = np.empty(n)
    bufi = np.empty(n, np.int64)
    ld = np.empty(kc + 1)
    li = np.empty(kc + 1, np.int64)
    mark = np.zeros(n, np.int64)
    sd = np.empty(ss)
    prev = np.empty(kc, np.int64)
    for r in range(ids.shape[0]):
        i = ids[r]
        q0, q1, q2 = q[i, 0], q[i, 1], q[i, 2]
        if not warm and r == 0:  # a plain search (sorted, inf-padded), then on to the next row
            _search(pts, lo, hi, left, right, bmin, bmax, stack, sd, q0, q1, q2, ld, li, np.inf)
            _finish_row(i, r, ld, li, kc, n, perm, cand, cand_c, cand_r, prev, left_over, q0, q1, q2, rtol)
            continue
        bound2 = 0.0
        for j in range(kc):
            # warm: the row's cached candidates; cold: the previous row's answer (the caller's rows follow a
            # Morton curve, so that row was near)
            t = inv[cand[i, j]] if warm else prev[j]
            dx, dy, dz = q0 - pts[t, 0], q1 - pts[t, 1], q2 - pts[t, 2]
            d2 = dx * dx + dy * dy + dz * dz
            ld[j] = d2
            li[j] = t
            mark[t] = r + 1
            bound2 = max(bound2, d2)
        m = _collect(pts, lo, hi, left, right, bmin, bmax, stack, q0, q1, q2, bound2, buf, bufi)
        for a in range(1, kc):  # the cached candidates by their new distances (nearly sorted already)
            x, xi = ld[a], li[a]
            j = a
            while j > 0 and ld[j - 1] > x:
                ld[j] = ld[j - 1]
                li[j] = li[j - 1]
                j -= 1
            ld[j], li[j] = x, xi
        c = kc  # then the new points, keeping the kc + 1 smallest (the last one only for the tie test)
        for a in range(m):
            if mark[bufi[a]] == r + 1:
                continue
            x, xi = buf[a], bufi[a]
            if c == kc + 1:
                if x >= ld[kc]:
                    continue
                j = kc
            else:
                j = c
                c += 1
            while j > 0 and ld[j - 1] > x:
                ld[j] = ld[j - 1]
                li[j] = li[j - 1]
                j -= 1
            ld[j], li[j] = x, xi
        for a in range(c, kc + 1):
            ld[a] = np.inf
        _finish_row(i, r, ld, li, kc, n, perm, cand, cand_c, cand_r, prev, left_over, q0, q1, q2, rtol)
    return left_over


@nb.njit(cache=True, inline="always")
def _finish_row(i, r, ld, li, kc, n, perm, cand, cand_c, cand_r, prev, left_over, q0, q1, q2,
                rtol):  # pragma: no cover - compiled
    """Store row i's kc nearest (ld/li: the kc + 1 smallest, ascending) unless two of them tie."""
    for j in range(kc):
        prev[j] = li[j]
    if _has_tie(ld, kc, rtol):
        left_over[r] = True
        return
    for j in range(kc):
        cand[i, j] = perm[li[j]]
    cand_c[i, 0], cand_c[i, 1], cand_c[i, 2] = q0, q1, q2
    cand_r[i] = np.sqrt(ld[kc - 1])

