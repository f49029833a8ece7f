"""A cheaper build of the float32 Chamfer matrices' kd-leaf index: the same leaves, by binned selection (issue #24).

:func:`build_index_binned` gives what ``split_halves(build_index(points, lengths, leaf))`` gives (:mod:`.chamfer`,
:mod:`.chamfer_simd`; both stay as the reference): the same median splits on the widest axis, the leaves in the same
(depth-first) order with the same point sets and boxes, and each full ``SIMD_LEAF`` leaf ordered along its widest
axis by the same stable rule. Only the way the median is found differs. The reference runs a Hoare quickselect
through ``perm`` on the (N, 3) input (indirect, strided loads and a data-dependent branch per comparison) and then an
insertion sort per leaf; here each cloud's coordinates are copied axis-major once and every node works on contiguous
memory:

* the node's k-th smallest value along the split axis comes from a histogram of up to 256 equal-width bins over the
  node's range (the bin index, ``floor((v - lo) * scale)``, never decreases as v grows, so every value of a lower bin
  is below every value of a higher one): the bin holding rank k is found from the counts, only its values are
  gathered (branch-free stores) and sorted;
* the node is split by one branch-free stable pass (values below the pivot, then as many values equal to it as rank
  k needs, to the left; the rest to a scratch row copied back after);
* a full leaf is ordered by ranks (the count of smaller keys, or equal keys at a smaller position: the stable
  insertion sort's order) without data-dependent branches.

Results: the left child of every split is the k smallest values along the axis, as the reference's, so with distinct
coordinates along each split axis the leaves, boxes and point orders are the reference's bit for bit, and so are the
kernels' per-point distances and the matrices. Where values tie at a median the two builds may put different tied
points on each side: the leaves differ, the exact nearest distances do not (the kernels' pruning keeps them exact
up to the float32 rounding ``chamfer_simd.FUSED_ULPS`` allows: a tied point may sit in a full leaf in one build and
in a loop-form leaf in the other), and the float64 sums differ by that and their summation order
(tests/test_metrics_chamfer_build.py). ShapeNet surface samples tie often (flat axis-aligned faces): on the bench's
24 x 24 matrix the leaves differ in most clouds and the matrices agree with the reference build's to 2.3e-16.

:func:`build_indices_binned` builds both sets of a matrix in one parallel region, the clouds handed out one at a time
(an atomic counter, as the pair kernels), instead of four regions with equal static shares. Measured (one thread,
CPU, 48 2048-point clouds, bench/metrics_recon.py, loaded 2-core machine): 9.6-13.2 ms against 19.4-22.6 for
build_index + split_halves (1.71x-2.03x); the 24 x 24 float32 matrix 0.93x-1.11x, median 1.07x (docs/SCALING.md).
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .chamfer import CloudIndex, max_leaves
from .chamfer_simd import SIMD_LEAF, take_next

MAX_BINS = 256  # histogram bins of one selection (a node of n points uses min(256, max(8, n // 4)))
SORT_SMALL = 32  # bins of up to this many values are sorted by insertion; larger ones by numpy's sort


@nb.njit(cache=True, nogil=True, inline="always")
def _widest(w0, w1, w2):
    """The split axis rule of ``chamfer._build_one`` (ties: x before y before z)."""
    axis = 0
    if w1 > w0 and w1 >= w2:
        axis = 1
    elif w2 > w0 and w2 > w1:
        axis = 2
    return axis


@nb.njit(cache=True, nogil=True)
def _kth_value(v, s, e, k, lo, hi, count, bins, cand):
    """v : (N,) float64 (one axis of a node's points, v[s:e], all within [lo, hi]), 0 <= k < e - s → (t, nless):
    the value of rank k (0-based) of v[s:e] and how many of v[s:e] are below it.

    count : (>= MAX_BINS,) int64, bins : (>= e - s,) int64 and cand : (>= e - s,) float64 scratch.
    """
    if not hi > lo:
        return lo, 0
    n = e - s
    nbin = min(MAX_BINS, max(8, n // 4))
    scale = nbin / (hi - lo)
    if not scale < 1e300:  # a range of subnormal width: one bin (then a plain sort)
        nbin = 1
        scale = 0.0
    for b in range(nbin):
        count[b] = 0
    for i in range(n):
        b = max(0, min(np.int64((v[s + i] - lo) * scale), nbin - 1))
        bins[i] = b
        count[b] += 1
    below = 0
    bk = 0
    while below + count[bk] <= k:
        below += count[bk]
        bk += 1
    c = 0
    for i in range(n):
        cand[c] = v[s + i]
        c += bins[i] == bk
    if c <= SORT_SMALL:
        for i in range(1, c):
            x = cand[i]
            p = i
            while p > 0 and cand[p - 1] > x:
                cand[p] = cand[p - 1]
                p -= 1
            cand[p] = x
    else:
        cand[:c].sort()
    t = cand[k - below]
    j = k - below
    while j > 0 and cand[j - 1] == t:
        j -= 1
    return t, below + j


@nb.njit(cache=True, nogil=True)
def _split(pts, perm, s, e, axis, t, need, tmp, tperm):
    """Stable split of pts[:, s:e] / perm[s:e] (in place): the values of axis ``axis`` below t, then the first
    ``need`` values equal to t, on the left; the rest after them. tmp : (3, >= e - s) float64, tperm int64 scratch."""
    v = pts[axis]
    p0 = pts[0]
    p1 = pts[1]
    p2 = pts[2]
    nl = s
    nr = 0
    eq = 0
    for i in range(s, e):
        a = v[i]
        x0 = p0[i]
        x1 = p1[i]
        x2 = p2[i]
        q = perm[i]
        tie = a == t
        left = (a < t) | (tie & (eq < need))
        eq += tie
        p0[nl] = x0
        p1[nl] = x1
        p2[nl] = x2
        perm[nl] = q
        tmp[0, nr] = x0
        tmp[1, nr] = x1
        tmp[2, nr] = x2
        tperm[nr] = q
        nl += left
        nr += 1 - left
    for i in range(nr):
        p0[nl + i] = tmp[0, i]
        p1[nl + i] = tmp[1, i]
        p2[nl + i] = tmp[2, i]
        perm[nl + i] = tperm[i]


@nb.njit(cache=True, nogil=True)
def _order_leaf(pts, perm, s, axis, key, rank, tmp, tperm):
    """pts[:, s:s + SIMD_LEAF] / perm ordered by axis ``axis`` (stable: as ``chamfer_simd._split_halves``'s insertion
    sort), by ranks. key : (SIMD_LEAF,) float64, rank : (SIMD_LEAF,) int64, tmp : (3, >= SIMD_LEAF) float64 and
    tperm : (>= SIMD_LEAF,) int64 scratch."""
    for i in range(SIMD_LEAF):
        key[i] = pts[axis, s + i]
    for i in range(SIMD_LEAF):
        x = key[i]
        r = 0
        for j in range(SIMD_LEAF):  # contiguous, branch-free: vectorised
            y = key[j]
            r += np.int64((y < x) | ((y == x) & (j < i)))
        rank[i] = r
    for i in range(SIMD_LEAF):
        r = rank[i]
        tmp[0, r] = pts[0, s + i]
        tmp[1, r] = pts[1, s + i]
        tmp[2, r] = pts[2, s + i]
        tperm[r] = perm[s + i]
    for i in range(SIMD_LEAF):
        pts[0, s + i] = tmp[0, i]
        pts[1, s + i] = tmp[1, i]
        pts[2, s + i] = tmp[2, i]
        perm[s + i] = tperm[i]


@nb.njit(cache=True, nogil=True)
def _build_one_binned(p, n, leaf, halves, pts, perm, start, box, count, bins, cand, tmp, tperm, key, rank):
    """p : (N, 3) float64 → one cloud's pts (3, N), perm (N,), start, box as ``chamfer._build_one``; returns the leaf
    count. halves: order each full ``SIMD_LEAF`` leaf along its widest axis (``chamfer_simd.split_halves``)."""
    for i in range(n):
        pts[0, i] = p[i, 0]
        pts[1, i] = p[i, 1]
        pts[2, i] = p[i, 2]
        perm[i] = i
    stack = np.empty((128, 2), np.int64)
    stack[0, 0] = 0
    stack[0, 1] = n
    top = 1
    nl = 0
    while top > 0:
        top -= 1
        s = stack[top, 0]
        e = stack[top, 1]
        lo0 = np.inf
        lo1 = np.inf
        lo2 = np.inf
        hi0 = -np.inf
        hi1 = -np.inf
        hi2 = -np.inf
        for i in range(s, e):
            lo0 = min(lo0, pts[0, i])
            lo1 = min(lo1, pts[1, i])
            lo2 = min(lo2, pts[2, i])
            hi0 = max(hi0, pts[0, i])
            hi1 = max(hi1, pts[1, i])
            hi2 = max(hi2, pts[2, i])
        axis = _widest(hi0 - lo0, hi1 - lo1, hi2 - lo2)
        if e - s <= leaf:
            start[nl] = s
            box[nl, 0] = lo0
            box[nl, 1] = lo1
            box[nl, 2] = lo2
            box[nl, 3] = hi0
            box[nl, 4] = hi1
            box[nl, 5] = hi2
            nl += 1
            if halves and e - s == SIMD_LEAF:
                _order_leaf(pts, perm, s, axis, key, rank, tmp, tperm)
            continue
        m = s + (e - s) // 2
        lo = lo0 if axis == 0 else lo1 if axis == 1 else lo2
        hi = hi0 if axis == 0 else hi1 if axis == 1 else hi2
        t, nless = _kth_value(pts[axis], s, e, m - s, lo, hi, count, bins, cand)
        _split(pts, perm, s, e, axis, t, m - s - nless, tmp, tperm)
        # right half first so the left one pops first: leaves come out in DFS (spatial) order
        stack[top, 0] = m
        stack[top, 1] = e
        top += 1
        stack[top, 0] = s
        stack[top, 1] = m
        top += 1
    start[nl] = n
    return nl


@nb.njit(cache=True, nogil=True)
def _build_task(points, lengths, leaf, halves, pts, perm, start, nleaf, box, b, count, bins, cand, tmp, tperm, key,
                rank):
    nleaf[b] = _build_one_binned(points[b], lengths[b], leaf, halves, pts[b], perm[b], start[b], box[b], count, bins,
                                 cand, tmp, tperm, key, rank)


@nb.njit(cache=True, parallel=True)
def _build_sets_binned(xpoints, xlengths, xpts, xperm, xstart, xnleaf, xbox, ypoints, ylengths, ypts, yperm, ystart,
                       ynleaf, ybox, leaf, halves, workers):
    """Both sets' clouds in one parallel region, handed out one at a time from an atomic counter (X's clouds, then
    Y's): no barrier between the two sets, and a thread on a busy core takes fewer clouds."""
    nx = xpoints.shape[0]
    ntask = nx + ypoints.shape[0]
    n = max(xpoints.shape[1], ypoints.shape[1], SIMD_LEAF)
    counter = np.zeros(1, np.int64)
    for _w in nb.prange(workers):
        count = np.empty(MAX_BINS, np.int64)
        bins = np.empty(n, np.int64)
        cand = np.empty(n)
        tmp = np.empty((3, n))
        tperm = np.empty(n, np.int64)
        key = np.empty(SIMD_LEAF)
        rank = np.empty(SIMD_LEAF, np.int64)
        t = take_next(counter)
        while t < ntask:
            if t < nx:
                _build_task(xpoints, xlengths, leaf, halves, xpts, xperm, xstart, xnleaf, xbox, t, count, bins, cand,
                            tmp, tperm, key, rank)
            else:
                _build_task(ypoints, ylengths, leaf, halves, ypts, yperm, ystart, ynleaf, ybox, t - nx, count, bins,
                            cand, tmp, tperm, key, rank)
            t = take_next(counter)


def _check(points, lengths, name):
    if not (isinstance(points, np.ndarray) and points.ndim == 3 and points.shape[2] == 3
            and points.dtype == np.float64):
        raise ValueError(f"{name} must be a (B, N, 3) float64 array, got {getattr(points, 'shape', type(points))} "
                         f"{getattr(points, 'dtype', '')}".rstrip())
    lengths = np.asarray(lengths)
    if lengths.shape != (points.shape[0],):
        raise ValueError(f"{name} lengths must have shape ({points.shape[0]},), got {lengths.shape}")
    lengths = lengths.astype(np.int64)
    if np.any(lengths < 0) or np.any(lengths > points.shape[1]):
        raise ValueError(f"{name} lengths must lie in 0..{points.shape[1]}, got {lengths.min()}..{lengths.max()}")
    b, n, _ = points.shape
    return np.ascontiguousarray(points), lengths, b, n


def _empty_index(b, n, leaf):
    nl = max_leaves(n, leaf)
    return (np.zeros((b, 3, n)), np.zeros((b, n), np.int64), np.zeros((b, nl + 1), np.int64), np.zeros(b, np.int64),
            np.zeros((b, nl, 6)))


def build_indices_binned(xpoints: np.ndarray, xlengths, ypoints: np.ndarray, ylengths, leaf: int,
                         halves: bool = True, workers: int | None = None) -> tuple[CloudIndex, CloudIndex]:
    """xpoints : (Bx, Nx, 3), ypoints : (By, Ny, 3) float64, lengths (Bx,), (By,) int → (X's, Y's) CloudIndex: the
    leaves of ``chamfer.build_index(points, lengths, leaf)``; with ``halves`` (and leaf == ``SIMD_LEAF``) each full
    leaf ordered as ``chamfer_simd.split_halves`` orders it (the same bits where split values do not tie: module
    docstring). One parallel region for both sets (workers: numba threads, default ``numba.get_num_threads()``).
    """
    if int(leaf) != leaf or leaf < 1:
        raise ValueError(f"leaf must be a positive integer, got {leaf!r}")
    xp, xl, bx, nx = _check(xpoints, xlengths, "xpoints")
    yp, yl, by, ny = _check(ypoints, ylengths, "ypoints")
    xs = _empty_index(bx, nx, int(leaf))
    ys = _empty_index(by, ny, int(leaf))
    _build_sets_binned(xp, xl, *xs, yp, yl, *ys, int(leaf), bool(halves and leaf == SIMD_LEAF),
                       nb.get_num_threads() if workers is None else max(1, int(workers)))
    return tuple(CloudIndex(pts, perm, start, nleaf, box, ln, np.ascontiguousarray(box.transpose(0, 2, 1)))
                 for (pts, perm, start, nleaf, box), ln in ((xs, xl), (ys, yl)))


def build_index_binned(points: np.ndarray, lengths, leaf: int, halves: bool = True) -> CloudIndex:
    """points : (B, N, 3) float64, lengths : (B,) int → CloudIndex: :func:`build_indices_binned` for one set."""
    empty = np.zeros((0, 1, 3))
    return build_indices_binned(points, lengths, empty, np.zeros(0, np.int64), leaf, halves)[0]
