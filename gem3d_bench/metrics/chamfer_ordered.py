"""Faster leaf blocks and nearest-box-first visits for the kd-leaf nearest-neighbour kernels (issue #24).

The kernels here (:func:`nn_pair_ordered` float64, :func:`nn_pair32_ordered` float32) are
:func:`.chamfer.nn_pair` and :func:`.chamfer_f32.nn_pair32` (distances only) with two changes:

* the leaf block (all points of a query leaf against all points of a reference leaf) takes two
  reference points per pass over the query points (:func:`_leaf_block2`): one load and store of each
  current distance per two points instead of one, which halves the memory round trips that bound the
  one-point loop, and the larger loop body gets a vector step LLVM can use on a whole leaf (the
  one-point loop's step, 16 float32 lanes x 4, was wider than a 32-point leaf, so the leaf ran in its
  scalar remainder: no ``vminps`` in the compiled index-order kernel);
* after the leaf whose centre is nearest, the other candidate leaves are visited in order of increasing
  box-to-box bound, stopping at the first bound that reaches the query leaf's current worst distance.

The per-point distances are bit for bit those of the index-order kernels, which stay as the references: a point's
distance is the minimum over the blocks that can hold its nearest neighbour, both visit every such
block (the bounds round the same way as the distances; the float32 kernel widens its worst distance by
1e-6 as before), every distance is computed with the same formula, and the minimum depends neither on
the visiting order nor on the grouping of the min operations (tests/test_metrics_chamfer_ordered.py
checks equality). On leaves of the same size the Chamfer sums are then the same bits too (the float32
matrices, ``chamfer_distance``); the float64 matrices use ``ORDERED_LEAF_SIZE``-point leaves, which sums the
same distances in another order (within ``ORDERED_RTOL``). ``nearest_neighbor`` (which also returns indices)
keeps the index-order visits (which decide the index on ties) with the two-point block that keeps the index
(:func:`nn_pair_idx2`: :func:`.chamfer.nn_pair`'s distances and indices bit for bit, 1.35x queries per CPU-second
on 2048-point shape samples, one thread; ``chamfer._batch_nn`` stays as the reference).
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .chamfer import _argmin4, _max4
from .chamfer_f32 import _max4_32

# leaves of the float64 Chamfer matrices (pairwise_chamfer; the index-order kernel's: chamfer.LEAF_SIZE = 16): with
# the two-point blocks a 32-point leaf vectorises whole. 1.23x pairs per CPU-second against 16-point leaves,
# 12 x 12 pairs of 2048 points, one thread (issue #24). The float32 kernel keeps chamfer_f32.F32_LEAF_SIZE = 32.
ORDERED_LEAF_SIZE = 32
# tested agreement of float64 matrices with the index-order kernel: the per-point distances are the same
# bits, their sums run in another order (32- instead of 16-point leaves); observed 6.3e-16 (bench/metrics_recon.py)
ORDERED_RTOL = 1e-14


@nb.njit(cache=True, nogil=True, inline="always")
def _leaf_block2(x0, x1, x2, na, yp, b0, b1, od):
    """od[q] = min(od[q], min_j |x_q - y_j|^2) for y[b0:b1], two points of y per pass (float32 or float64).

    x0, x1, x2, od : (>= na,) one dtype; yp : (3, >= b1) the same dtype. The distances and the (exact)
    minimum of :func:`.chamfer._leaf_block`; see the module docstring for why two points per pass.
    """
    j = b0
    while j + 1 < b1:
        ax = yp[0, j]
        ay = yp[1, j]
        az = yp[2, j]
        bx = yp[0, j + 1]
        by = yp[1, j + 1]
        bz = yp[2, j + 1]
        for q in range(na):
            ex = x0[q] - ax
            ey = x1[q] - ay
            ez = x2[q] - az
            fx = x0[q] - bx
            fy = x1[q] - by
            fz = x2[q] - bz
            od[q] = min(min(od[q], ex * ex + ey * ey + ez * ez), fx * fx + fy * fy + fz * fz)
        j += 2
    if j < b1:
        ax = yp[0, j]
        ay = yp[1, j]
        az = yp[2, j]
        for q in range(na):
            ex = x0[q] - ax
            ey = x1[q] - ay
            ez = x2[q] - az
            od[q] = min(od[q], ex * ex + ey * ey + ez * ez)


@nb.njit(cache=True, nogil=True, inline="always")
def _bounds(xbox, a, yboxt, ynl, lb, cd):
    """lb[:ynl] = squared box-to-box lower bounds of x-leaf a to every y-leaf, cd = doubled centre distances²."""
    amn0 = xbox[a, 0]
    amn1 = xbox[a, 1]
    amn2 = xbox[a, 2]
    amx0 = xbox[a, 3]
    amx1 = xbox[a, 4]
    amx2 = xbox[a, 5]
    c0 = amn0 + amx0
    c1 = amn1 + amx1
    c2 = amn2 + amx2
    for bl in range(ynl):
        g0 = max(yboxt[0, bl] - amx0, amn0 - yboxt[3, bl], 0.0)
        g1 = max(yboxt[1, bl] - amx1, amn1 - yboxt[4, bl], 0.0)
        g2 = max(yboxt[2, bl] - amx2, amn2 - yboxt[5, bl], 0.0)
        lb[bl] = g0 * g0 + g1 * g1 + g2 * g2
        e0 = yboxt[0, bl] + yboxt[3, bl] - c0
        e1 = yboxt[1, bl] + yboxt[4, bl] - c1
        e2 = yboxt[2, bl] + yboxt[5, bl] - c2
        cd[bl] = e0 * e0 + e1 * e1 + e2 * e2


@nb.njit(cache=True, nogil=True, inline="always")
def _candidates(lb, ynl, first, worst, order):
    """order[:k] = the leaves other than ``first`` with lb < worst, by increasing lb (ties by index); returns k."""
    k = 0
    for bl in range(ynl):
        v = lb[bl]
        if bl == first or v >= worst:
            continue
        p = k
        while p > 0 and lb[order[p - 1]] > v:
            order[p] = order[p - 1]
            p -= 1
        order[p] = bl
        k += 1
    return k


@nb.njit(cache=True, nogil=True)
def nn_pair_ordered(xp, xstart, xnl, xbox, yp, ystart, ynl, yboxt, out_d2, lb, cd, order):
    """:func:`.chamfer.nn_pair` (distances only) with candidate leaves visited nearest box first, bit for bit.

    order : (>= ynl,) int64 scratch; the other arguments as there (float64).
    """
    for a in range(xnl):
        a0 = xstart[a]
        a1 = xstart[a + 1]
        _bounds(xbox, a, yboxt, ynl, lb, cd)
        first = _argmin4(cd, ynl)
        na = a1 - a0
        od = out_d2[a0:a1]
        x0 = xp[0, a0:a1]
        x1 = xp[1, a0:a1]
        x2 = xp[2, a0:a1]
        for q in range(na):
            od[q] = np.inf
        _leaf_block2(x0, x1, x2, na, yp, ystart[first], ystart[first + 1], od)
        worst = _max4(od, na)
        nc = _candidates(lb, ynl, first, worst, order)
        for c in range(nc):
            bl = order[c]
            if lb[bl] >= worst:
                break  # the rest are at least as far
            bmn0 = yboxt[0, bl]
            bmn1 = yboxt[1, bl]
            bmn2 = yboxt[2, bl]
            bmx0 = yboxt[3, bl]
            bmx1 = yboxt[4, bl]
            bmx2 = yboxt[5, bl]
            hit = 0
            for q in range(na):
                g0 = max(bmn0 - x0[q], x0[q] - bmx0, 0.0)
                g1 = max(bmn1 - x1[q], x1[q] - bmx1, 0.0)
                g2 = max(bmn2 - x2[q], x2[q] - bmx2, 0.0)
                hit += (g0 * g0 + g1 * g1 + g2 * g2) < od[q]
            if hit == 0:
                continue
            _leaf_block2(x0, x1, x2, na, yp, ystart[bl], ystart[bl + 1], od)
            worst = _max4(od, na)


@nb.njit(cache=True, nogil=True)
def nn_pair32_ordered(xp, xstart, xnl, xbox, yp, ystart, ynl, yboxt, yboxt32, out_d2, lb, cd, order):
    """:func:`.chamfer_f32.nn_pair32` with candidate leaves visited nearest box first, bit for bit.

    order : (>= ynl,) int64 scratch; the other arguments as there.
    """
    for a in range(xnl):
        a0 = xstart[a]
        a1 = xstart[a + 1]
        _bounds(xbox, a, yboxt, ynl, lb, cd)
        first = _argmin4(cd, ynl)
        na = a1 - a0
        od = out_d2[a0:a1]
        x0 = xp[0, a0:a1]
        x1 = xp[1, a0:a1]
        x2 = xp[2, a0:a1]
        for q in range(na):
            od[q] = np.float32(np.inf)
        _leaf_block2(x0, x1, x2, na, yp, ystart[first], ystart[first + 1], od)
        worst = np.float64(_max4_32(od, na)) * (1.0 + 1e-6)
        nc = _candidates(lb, ynl, first, worst, order)
        for c in range(nc):
            bl = order[c]
            if lb[bl] >= worst:
                break
            bmn0 = yboxt32[0, bl]
            bmn1 = yboxt32[1, bl]
            bmn2 = yboxt32[2, bl]
            bmx0 = yboxt32[3, bl]
            bmx1 = yboxt32[4, bl]
            bmx2 = yboxt32[5, bl]
            hit = 0
            for q in range(na):
                g0 = max(bmn0 - x0[q], x0[q] - bmx0, np.float32(0.0))
                g1 = max(bmn1 - x1[q], x1[q] - bmx1, np.float32(0.0))
                g2 = max(bmn2 - x2[q], x2[q] - bmx2, np.float32(0.0))
                hit += (g0 * g0 + g1 * g1 + g2 * g2) < od[q]
            if hit == 0:
                continue
            _leaf_block2(x0, x1, x2, na, yp, ystart[bl], ystart[bl + 1], od)
            worst = np.float64(_max4_32(od, na)) * (1.0 + 1e-6)


@nb.njit(cache=True, nogil=True)
def pair_sums_ordered(xi_pts, xi_start, xi_nl, xi_box, xi_boxt, xn, yi_pts, yi_start, yi_nl, yi_box, yi_boxt, yn,
                      d2buf, lb, cd, order):
    """:func:`.chamfer.pair_sums` on :func:`nn_pair_ordered` (bit for bit); order : (>= max leaves,) int64."""
    nn_pair_ordered(xi_pts, xi_start, xi_nl, xi_box, yi_pts, yi_start, yi_nl, yi_boxt, d2buf, lb, cd, order)
    s2xy = 0.0
    s1xy = 0.0
    for i in range(xn):
        s2xy += d2buf[i]
        s1xy += np.sqrt(d2buf[i])
    nn_pair_ordered(yi_pts, yi_start, yi_nl, yi_box, xi_pts, xi_start, xi_nl, xi_boxt, d2buf, lb, cd, order)
    s2yx = 0.0
    s1yx = 0.0
    for i in range(yn):
        s2yx += d2buf[i]
        s1yx += np.sqrt(d2buf[i])
    return s2xy, s1xy, s2yx, s1yx


@nb.njit(cache=True, nogil=True)
def pair_sums32_ordered(xp32, xs, xnl, xb, xbt, xbt32, xn, yp32, ys, ynl, yb, ybt, ybt32, yn, d2buf, lb, cd, order):
    """:func:`.chamfer_f32.pair_sums32` on :func:`nn_pair32_ordered` (bit for bit)."""
    nn_pair32_ordered(xp32, xs, xnl, xb, yp32, ys, ynl, ybt, ybt32, d2buf, lb, cd, order)
    s2xy = 0.0
    s1xy = 0.0
    for i in range(xn):
        v = np.float64(d2buf[i])
        s2xy += v
        s1xy += np.sqrt(v)
    nn_pair32_ordered(yp32, ys, ynl, yb, xp32, xs, xnl, xbt, xbt32, d2buf, lb, cd, order)
    s2yx = 0.0
    s1yx = 0.0
    for i in range(yn):
        v = np.float64(d2buf[i])
        s2yx += v
        s1yx += np.sqrt(v)
    return s2xy, s1xy, s2yx, s1yx


@nb.njit(cache=True, parallel=True)
def batch_sums_ordered(xp, xs, xnl, xb, xbt, xl, yp, ys, ynl, yb, ybt, yl, out):
    """:func:`.chamfer._batch_sums` (paired clouds → out (B, 4) per-direction sums) on the ordered kernel."""
    nmax = max(xp.shape[2], yp.shape[2])
    lmax = max(xb.shape[1], yb.shape[1])
    for b in nb.prange(xp.shape[0]):
        d2buf = np.empty(nmax)
        lb = np.empty(lmax)
        cd = np.empty(lmax)
        order = np.empty(lmax, np.int64)
        r = pair_sums_ordered(xp[b], xs[b], xnl[b], xb[b], xbt[b], xl[b], yp[b], ys[b], ynl[b], yb[b], ybt[b], yl[b],
                              d2buf, lb, cd, order)
        out[b, 0] = r[0]
        out[b, 1] = r[1]
        out[b, 2] = r[2]
        out[b, 3] = r[3]


# ----------------------------------------------------------------------------------------
# nearest_neighbor (distances and indices): the two-point block with the index kept
# ----------------------------------------------------------------------------------------
@nb.njit(cache=True, nogil=True, inline="always")
def _leaf_block2_idx(x0, x1, x2, na, yp, b0, b1, od, oj):
    """:func:`.chamfer._leaf_block_idx` (od, oj : the current distance and its leaf-ordered index) two points a pass.

    x0, x1, x2, od : (>= na,) float64, oj : (>= na,) int64, yp : (3, >= b1) float64. Point j is taken before
    j + 1, each with a strict ``<``, exactly as the one-point loop does: the same distances and, on ties, the same
    index (the first one met wins), bit for bit.
    """
    j = b0
    while j + 1 < b1:
        ax = yp[0, j]
        ay = yp[1, j]
        az = yp[2, j]
        bx = yp[0, j + 1]
        by = yp[1, j + 1]
        bz = yp[2, j + 1]
        for q in range(na):
            ex = x0[q] - ax
            ey = x1[q] - ay
            ez = x2[q] - az
            fx = x0[q] - bx
            fy = x1[q] - by
            fz = x2[q] - bz
            da = ex * ex + ey * ey + ez * ez
            db = fx * fx + fy * fy + fz * fz
            o = od[q]
            oi = oj[q]
            better = da < o
            o = da if better else o
            oi = j if better else oi
            better = db < o
            o = db if better else o
            oi = j + 1 if better else oi
            od[q] = o
            oj[q] = oi
        j += 2
    if j < b1:
        ax = yp[0, j]
        ay = yp[1, j]
        az = yp[2, j]
        for q in range(na):
            ex = x0[q] - ax
            ey = x1[q] - ay
            ez = x2[q] - az
            d = ex * ex + ey * ey + ez * ez
            better = d < od[q]
            od[q] = d if better else od[q]
            oj[q] = j if better else oj[q]


@nb.njit(cache=True, nogil=True)
def nn_pair_idx2(xp, xstart, xnl, xbox, yp, ystart, ynl, yboxt, out_d2, out_j, lb, cd):
    """:func:`.chamfer.nn_pair` with indices (out_j required) on :func:`_leaf_block2_idx`: the same leaves in the
    same order (the nearest-centre leaf, then the others by index), so the same distances and indices, bit for bit.

    The arguments of :func:`.chamfer.nn_pair` (float64 points, out_j : (>= nx,) int64).
    """
    for a in range(xnl):
        a0 = xstart[a]
        a1 = xstart[a + 1]
        _bounds(xbox, a, yboxt, ynl, lb, cd)
        first = _argmin4(cd, ynl)
        na = a1 - a0
        od = out_d2[a0:a1]
        oj = out_j[a0:a1]
        x0 = xp[0, a0:a1]
        x1 = xp[1, a0:a1]
        x2 = xp[2, a0:a1]
        for q in range(na):
            od[q] = np.inf
        _leaf_block2_idx(x0, x1, x2, na, yp, ystart[first], ystart[first + 1], od, oj)
        worst = _max4(od, na)
        for bl in range(ynl):
            if bl == first or lb[bl] >= worst:
                continue
            bmn0 = yboxt[0, bl]
            bmn1 = yboxt[1, bl]
            bmn2 = yboxt[2, bl]
            bmx0 = yboxt[3, bl]
            bmx1 = yboxt[4, bl]
            bmx2 = yboxt[5, bl]
            hit = 0
            for q in range(na):
                g0 = max(bmn0 - x0[q], x0[q] - bmx0, 0.0)
                g1 = max(bmn1 - x1[q], x1[q] - bmx1, 0.0)
                g2 = max(bmn2 - x2[q], x2[q] - bmx2, 0.0)
                hit += (g0 * g0 + g1 * g1 + g2 * g2) < od[q]
            if hit == 0:
                continue
            _leaf_block2_idx(x0, x1, x2, na, yp, ystart[bl], ystart[bl + 1], od, oj)
            worst = _max4(od, na)


@nb.njit(cache=True, parallel=True)
def batch_nn_idx2(xp, xs, xnl, xb, xl, xperm, yp, ys, ynl, ybt, yperm, out_d2, out_idx):
    """:func:`.chamfer._batch_nn` (out_d2 (B, N) float64, out_idx (B, N) int64 in the input order) on
    :func:`nn_pair_idx2`."""
    lmax = ybt.shape[2]
    for b in nb.prange(xp.shape[0]):
        n = xl[b]
        d2buf = np.empty(n)
        jbuf = np.empty(n, np.int64)
        lb = np.empty(lmax)
        cd = np.empty(lmax)
        nn_pair_idx2(xp[b], xs[b], xnl[b], xb[b], yp[b], ys[b], ynl[b], ybt[b], d2buf, jbuf, lb, cd)
        for i in range(n):
            out_d2[b, xperm[b, i]] = d2buf[i]
            out_idx[b, xperm[b, i]] = yperm[b, jbuf[i]]
