"""The approximate EMD kernel with float32 weights (issue #24): ``pairwise_emd(..., precision="float32")``.

:func:`approx_match_cost_f32` is :func:`.emd_gather.approx_match_cost_gathered` (the float64 kernel, the default
and the reference of this one) with one change: the squared distances of the row passes, and from them the weights of the next level,
``exp(lambda_next |x - y|^2)`` (the pass that took most of a pair's time: about 60 %, the polynomial of
``emd.exp_neg`` in float64) and the last level's, are computed in float32, the weights with a float32 exponential
(:func:`exp_neg32`: twice the SIMD lanes, a degree-7 polynomial instead of 12). Everything else stays float64:
the column terms (the weights widened to float64 before they are scaled and added), every row sum, the current
level's weight (the float32 weight widened, then squared twice, as in the float64 kernel), the cutoff test, the
remaining masses and ratios. The cost's distances were float32 square roots before too.

The float32 coordinates are taken about the centre of each row leaf (x - c and y - c rounded, c the leaf box's
centre: ``_centred32``), so they are small exactly where the weights matter, near pairs: the rounding then puts a
squared distance q within about 2^-23 x 2 |x - y| (|x - c| + |y - c|) of the float64 one, and a weight
exp(lambda q) within |lambda| times that, relative (the polynomial adds < 3e-7). Weights below exp(-87) (the
cutoff here, the smallest normal float32) count as 0 where the float64 kernel keeps them down to exp(-100) =
3.7e-44, far below the scale of the 1e-9 guards. Taken about the origin instead, the coordinates' rounding gave
4.3e-6 relative on 300 uniform points (20x the centred error). The errors mostly cancel in the normalised ratios:
observed 7e-10 on two 1024-point surfaces, 2.1e-7 on 300 uniform points, 3.3e-7 for identical clouds; on
2048-point shape samples see bench/metrics_recon.py. ``tests/test_metrics_emd_f32.py`` holds the result to
``F32_EMD_RTOL`` of the float64 kernel on surface clouds, padded, far-apart, duplicate and single-point cases, and
checks the same independence of memory layout, batch position and thread count (every vectorised sum still sits
in a loop that only loads).
"""
from __future__ import annotations

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from .emd import _FM, CUTOFF, LEVELS, _compact_columns, _finish_columns, _level_runs
from .emd_gather import _add_scaled, _gather

# tested agreement of the float32-weight kernel with the float64 one (tests/test_metrics_emd_f32.py; observed at
# most 3.3e-7 there)
F32_EMD_RTOL = 5e-6
CUTOFF32 = -87.0  # float32 weights below exp(-87) = 1.6e-38 (the smallest normal float32) count as 0


@intrinsic
def _bits_as_f32(typingctx, x):
    if x != types.int32:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


@nb.njit(cache=True, nogil=True, inline="always")
def exp_neg32(z):
    """z : float32 <= 0 → exp(z) in float32 (relative error < 3e-7), 0 below ``CUTOFF32``; branch-free."""
    zc = max(z, np.float32(CUTOFF32))
    t = np.floor(zc * np.float32(1.4426950408889634) + np.float32(0.5))
    r = (zc - t * np.float32(0.693145751953125)) - t * np.float32(1.428606765330187e-06)  # |r| <= ln2 / 2
    # Taylor series to degree 7: truncation error < 6e-9 on |r| <= 0.347
    p = np.float32(1.0 / 5040.0)
    p = p * r + np.float32(1.0 / 720.0)
    p = p * r + np.float32(1.0 / 120.0)
    p = p * r + np.float32(1.0 / 24.0)
    p = p * r + np.float32(1.0 / 6.0)
    p = p * r + np.float32(0.5)
    p = p * r + np.float32(1.0)
    p = p * r + np.float32(1.0)
    scale = _bits_as_f32(np.int32((np.int32(t) + np.int32(127)) << np.int32(23)))
    return p * scale if z >= np.float32(CUTOFF32) else np.float32(0.0)


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _weights32(x0, x1, x2, h0, h1, h2, nl, lam, e):
    """x0, x1, x2, lam : float32; h0, h1, h2, e : (>= nl,) float32 → e[:nl] = exp_neg32(lam |x - h|^2)."""
    for i in range(nl):
        d0 = h0[i] - x0
        d1 = h1[i] - x1
        d2 = h2[i] - x2
        e[i] = exp_neg32(lam * (d0 * d0 + d1 * d1 + d2 * d2))


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _dot32(e, b, nl):
    """e : (>= nl,) float32, b : (>= nl,) float64 → sum_i float64(e[i]) b[i] (loads only)."""
    s = 0.0
    for i in range(nl):
        s += np.float64(e[i]) * b[i]
    return s


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _row_sums32q(xs0, xs1, xs2, h0, h1, h2, nl, lam, e, grem, grat):
    """:func:`.emd_gather._row_sums` from the centred float32 coordinates xs*, h* (float32; grem, grat (>= nl,)
    float64) and the next level's weights e : (>= nl,) float32; the weights widened and every sum float64, loads
    only → (sum e grem, plan row sum t, cost row sum c)."""
    s = 0.0
    t = 0.0
    c = 0.0
    for i in range(nl):
        f0 = h0[i] - xs0
        f1 = h1[i] - xs1
        f2 = h2[i] - xs2
        q32 = f0 * f0 + f1 * f1 + f2 * f2
        q = np.float64(q32)
        en = np.float64(e[i])
        s += en * grem[i]
        ec = en * en
        ec = ec * ec
        ec = ec if lam * q >= CUTOFF else 0.0
        w = ec * grat[i]
        t += w
        c += w * np.float64(np.sqrt(q32))
    return s, t, c


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _row_sums_last32(xs0, xs1, xs2, h0, h1, h2, nl, lam, grat):
    """:func:`.emd_gather._row_sums_last` from the centred float32 coordinates xs*, h* and exp_neg32 (lam :
    float32; grat (>= nl,) float64), sums in float64; loads only → (plan row sum t, cost row sum c)."""
    t = 0.0
    c = 0.0
    for i in range(nl):
        f0 = h0[i] - xs0
        f1 = h1[i] - xs1
        f2 = h2[i] - xs2
        q32 = f0 * f0 + f1 * f1 + f2 * f2
        w = np.float64(exp_neg32(lam * q32)) * grat[i]
        t += w
        c += w * np.float64(np.sqrt(q32))
    return t, c


@nb.njit(cache=True, nogil=True)
def _centred32(g0, g1, g2, nl, c0, c1, c2, h0, h1, h2):
    """g0, g1, g2 : (>= nl,) float64 → h*[:nl] = float32(g* - c*) (coordinates about the row leaf's centre)."""
    for i in range(nl):
        h0[i] = np.float32(g0[i] - c0)
        h1[i] = np.float32(g1[i] - c1)
        h2[i] = np.float32(g2[i] - c2)


@nb.njit(cache=True, nogil=True)
def approx_match_cost_f32(xp, xstart, xnl, xbox, n, yp, ystart, ynl, ybox, m):
    """Fan et al. approxmatch on leaf-ordered clouds, float32 weights → (transport cost sum, transported mass).

    The arguments and results of :func:`.emd_gather.approx_match_cost_gathered` (xp : (3, >= n), yp : (3, >= m)
    float64, leaf-ordered), within ``F32_EMD_RTOL`` of it.
    """
    big = max(n, m)
    levels = np.array(LEVELS)
    nlev = len(levels)
    remain_l = np.full(n, big / n)
    remain_r = np.full(m, big / m)
    ratio_l = np.empty(n)
    ratio_l_next = np.empty(n)
    ratio_r = np.zeros(m)
    col = np.zeros(m)
    newpos = np.empty(m, np.int64)
    yc = np.empty((3, m))
    yc[:, :] = yp[:, :m]
    cstart = ystart[:ynl + 1].copy()
    runs = np.empty((xnl, ynl + 1, 2), np.int64)
    nruns = np.empty(xnl, np.int64)
    gb = np.empty((5, m))
    gb32 = np.empty((3, m), np.float32)
    gcol_b = np.empty(m)
    eb = np.empty((2, m), np.float32)
    idx = np.empty(m, np.int64)
    mc = m
    cost = 0.0
    for li in range(-1, nlev):
        if li >= 0:
            mc = _compact_columns(yc, remain_r, col, mc, cstart, ynl, newpos)
            if mc == 0:
                break
            _finish_columns(col, remain_r, ratio_r, mc)
        has_next = li < nlev - 1
        lam = levels[max(li, 0)]
        lam_next = levels[li + 1] if has_next else lam
        lam32 = np.float32(lam_next)
        _level_runs(xbox, xnl, ybox, cstart, ynl, lam_next, runs, nruns)
        col[:mc] = 0.0
        y0 = yc[0]
        y1 = yc[1]
        y2 = yc[2]
        for a in range(xnl):
            nr = nruns[a]
            if nr == 0:
                for k in range(xstart[a], xstart[a + 1]):
                    if li < 0:
                        ratio_l[k] = remain_l[k] / (0.0 + 1e-9)
                    elif has_next:
                        ratio_l_next[k] = remain_l[k] / (0.0 + 1e-9)
                continue
            if nr == 1:
                r0 = runs[a, 0, 0]
                r1 = runs[a, 0, 1]
                nl = r1 - r0
                g0 = y0[r0:r1]
                g1 = y1[r0:r1]
                g2 = y2[r0:r1]
                grem = remain_r[r0:r1]
                grat = ratio_r[r0:r1]
                gcol = col[r0:r1]
            else:
                nl = _gather(runs[a], nr, y0, y1, y2, remain_r, ratio_r, idx, gb[0], gb[1], gb[2], gb[3], gb[4])
                g0 = gb[0, :nl]
                g1 = gb[1, :nl]
                g2 = gb[2, :nl]
                grem = gb[3, :nl]
                grat = gb[4, :nl]
                gcol = gcol_b[:nl]
                gcol[:] = 0.0
            # float32 coordinates about the leaf's centre: small where the weights matter (near pairs)
            c0 = 0.5 * (xbox[a, 0] + xbox[a, 3])
            c1 = 0.5 * (xbox[a, 1] + xbox[a, 4])
            c2 = 0.5 * (xbox[a, 2] + xbox[a, 5])
            h0 = gb32[0, :nl]
            h1 = gb32[1, :nl]
            h2 = gb32[2, :nl]
            _centred32(g0, g1, g2, nl, c0, c1, c2, h0, h1, h2)
            cur = 0
            leaf_cost = 0.0
            rl_prev = 0.0
            have_prev = False
            for k in range(xstart[a], xstart[a + 1]):
                x0 = xp[0, k]
                x1 = xp[1, k]
                x2 = xp[2, k]
                xs0 = np.float32(x0 - c0)
                xs1 = np.float32(x1 - c1)
                xs2 = np.float32(x2 - c2)
                e = eb[cur]
                prev = eb[1 - cur]
                if has_next:
                    _weights32(xs0, xs1, xs2, h0, h1, h2, nl, lam32, e)
                    if have_prev:
                        _add_scaled(gcol, prev, rl_prev, nl)  # the previous row's column terms (elementwise)
                if li < 0:
                    rl = remain_l[k] / (_dot32(e, grem, nl) + 1e-9)
                    ratio_l[k] = rl
                else:
                    if has_next:
                        s, t, c = _row_sums32q(xs0, xs1, xs2, h0, h1, h2, nl, lam, e, grem, grat)
                    else:
                        t, c = _row_sums_last32(xs0, xs1, xs2, h0, h1, h2, nl, np.float32(lam), grat)
                        s = 0.0
                    remain_l[k] = max(0.0, remain_l[k] - ratio_l[k] * t)
                    leaf_cost += ratio_l[k] * c
                    rl = remain_l[k] / (s + 1e-9)
                    if has_next:
                        ratio_l_next[k] = rl
                if has_next:
                    rl_prev = rl
                    have_prev = True
                    cur = 1 - cur
            cost += leaf_cost
            if has_next and have_prev:
                _add_scaled(gcol, eb[1 - cur], rl_prev, nl)
            if nr > 1:
                for i in range(nl):
                    col[idx[i]] += gcol[i]
        if li >= 0:
            tmp = ratio_l
            ratio_l = ratio_l_next
            ratio_l_next = tmp
    moved = 0.0
    for k in range(n):
        moved += big / n - remain_l[k]
    return cost, moved


@nb.njit(cache=True, parallel=True)
def approx_batch_f32(xp, xs, xnl, xb, xl, yp, ys, ynl, yb, yl, out_cost, out_moved):
    """B pairs of ``CloudIndex`` slices → out_cost, out_moved (B,) float64, each divided by max(n, m)."""
    for b in nb.prange(xp.shape[0]):
        c, mv = approx_match_cost_f32(xp[b], xs[b], xnl[b], xb[b], xl[b], yp[b], ys[b], ynl[b], yb[b], yl[b])
        out_cost[b] = c / max(xl[b], yl[b])
        out_moved[b] = mv / max(xl[b], yl[b])
