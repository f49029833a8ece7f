"""The float32 form of the kd-leaf nearest-neighbour kernel of :mod:`.chamfer`, for Chamfer matrices.

The visiting order and pruning of :func:`.chamfer.nn_pair` (the float64 kernel, kept as the reference),
on leaves of ``F32_LEAF_SIZE`` points, but the point coordinates, the distances of the leaf blocks and the
point-to-box tests are float32: twice the SIMD lanes per instruction. The per-direction sums accumulate
the float32 squared distances (and their square roots) in float64. Error: the float32 coordinates and
differences put each distance within about 2^-23 (|x|_max + |y|_max) sqrt(3) of the float64 one (3e-7 in
[-1, 1]^3; a nearest neighbour may differ between near-ties, within that), so an unsquared Chamfer value within
about twice that, absolute. The errors have both signs and mostly cancel in the means: on 2048-point shape
samples the relative difference to the float64 kernel is ~3e-8 (``bench/metrics_recon.py``), and
``tests/test_metrics_chamfer_f32.py`` holds it to ``F32_RTOL`` on surface clouds, exact ties, padded and
far-apart sets. For dense clouds (small distances) or exact values use the float64 kernel. The box-to-box
leaf bounds stay float64 (on the float64 boxes), compared with the current worst distance widened by 1e-6
relative, so no leaf that can hold a nearer point is skipped.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .chamfer import _argmin4

F32_RTOL = 2e-5  # tested relative agreement with the float64 kernel on 2048-point clouds (observed ~3e-8)
# leaves of 32 points for this kernel (the float64 one: 16): a block is 4 AVX2 float32 vectors wide, and half
# the leaves halve the box-to-box passes. Pairs per CPU-second against the float64 kernel, 24 x 24 pairs of
# 2048 points, one numba thread (issue #24): 1.37x with 32-point leaves, 1.07x with 16, 1.22x with 64
F32_LEAF_SIZE = 32


@nb.njit(cache=True, nogil=True, inline="always")
def _max4_32(v, n):
    m0 = np.float32(0.0)
    m1 = np.float32(0.0)
    m2 = np.float32(0.0)
    m3 = np.float32(0.0)
    k = 0
    while k + 3 < n:
        m0 = max(m0, v[k])
        m1 = max(m1, v[k + 1])
        m2 = max(m2, v[k + 2])
        m3 = max(m3, v[k + 3])
        k += 4
    while k < n:
        m0 = max(m0, v[k])
        k += 1
    return max(max(m0, m1), max(m2, m3))


@nb.njit(cache=True, nogil=True, inline="always")
def _leaf_block32(x0, x1, x2, na, yp, b0, b1, od):
    """od[q] = min(od[q], min_j |x_q - y_j|^2) in float32 (query points innermost: vectorises)."""
    for j in range(b0, b1):
        yx = yp[0, j]
        yy = yp[1, j]
        yz = yp[2, j]
        for q in range(na):
            ex = x0[q] - yx
            ey = x1[q] - yy
            ez = x2[q] - yz
            od[q] = min(od[q], ex * ex + ey * ey + ez * ez)


@nb.njit(cache=True, nogil=True)
def nn_pair32(xp, xstart, xnl, xbox, yp, ystart, ynl, yboxt, yboxt32, out_d2, lb, cd):
    """Squared nearest-neighbour distances (float32) of every point of X in Y, both leaf-ordered.

    xp : (3, Nx), yp : (3, Ny) float32 leaf-ordered points; xbox (Lx, 6), yboxt (6, Ly) float64 as in
    ``CloudIndex``; yboxt32 : yboxt as float32; out_d2 : (>= nx,) float32 in X's leaf order; lb, cd :
    (>= ynl,) float64 scratch. The steps of :func:`.chamfer.nn_pair` (distances only).
    """
    for a in range(xnl):
        a0 = xstart[a]
        a1 = xstart[a + 1]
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
        first = _argmin4(cd, ynl)
        na = a1 - a0
        od = out_d2[a0:a1]
        x0 = xp[0, a0:a1]
        x1 = xp[1, a0:a1]
        x2 = xp[2, a0:a1]
        for q in range(na):
            od[q] = np.float32(np.inf)
        _leaf_block32(x0, x1, x2, na, yp, ystart[first], ystart[first + 1], od)
        worst = np.float64(_max4_32(od, na)) * (1.0 + 1e-6)  # float32 rounding: never prune a closer leaf
        for bl in range(ynl):
            if bl == first or lb[bl] >= worst:
                continue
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
            _leaf_block32(x0, x1, x2, na, yp, ystart[bl], ystart[bl + 1], od)
            worst = np.float64(_max4_32(od, na)) * (1.0 + 1e-6)


@nb.njit(cache=True, nogil=True)
def pair_sums32(xp32, xs, xnl, xb, xbt, xbt32, xn, yp32, ys, ynl, yb, ybt, ybt32, yn, d2buf, lb, cd):
    """One pair in float32 → (sum d^2 x→y, sum d x→y, sum d^2 y→x, sum d y→x), sums in float64.

    The arguments of :func:`.chamfer.pair_sums` with float32 point copies (``*p32``) and float32 copies of
    the bound-major boxes (``*bt32``); d2buf : (>= max(xn, yn),) float32.
    """
    nn_pair32(xp32, xs, xnl, xb, yp32, ys, ynl, ybt, ybt32, d2buf, lb, cd)
    s2xy = 0.0
    s1xy = 0.0
    for i in range(xn):
        v = np.float64(d2buf[i])
        s2xy += v
        s1xy += np.sqrt(v)
    nn_pair32(yp32, ys, ynl, yb, xp32, xs, xnl, xbt, xbt32, d2buf, lb, cd)
    s2yx = 0.0
    s1yx = 0.0
    for i in range(yn):
        v = np.float64(d2buf[i])
        s2yx += v
        s1yx += np.sqrt(v)
    return s2xy, s1xy, s2yx, s1yx
