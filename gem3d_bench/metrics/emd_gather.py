"""The approximate EMD kernel on gathered live columns (issue #24): the fast form of ``emd.approx_match_cost``.

Same algorithm, levels, masses, cutoff and guards as :func:`.emd.approx_match_cost` (the previous
kernel, kept in :mod:`.emd` as the reference; see there for the matcher itself). What changed is the
memory layout of the inner loops:

* for every leaf of x (``GATHER_LEAF_SIZE`` points) and level, the columns (points of y) that can
  carry a non-zero weight, a handful of runs of the leaf-ordered y, are gathered once into
  contiguous float64 scratch (coordinates, remaining mass, column ratio), so the rows of the leaf run
  one long vector loop instead of several short ones that mostly fell into scalar remainders (a
  leaf whose columns form one run uses the arrays in place, without a copy);
* the column sums of a row are added into the gathered leaf-local column sums (then added to the
  global ones once per leaf), within the loop that computes the next row's weights: one pass less
  per row;
* as before, every reassociated (vectorised) sum sits in a loop that only loads, so no result depends
  on where buffers lie in memory, and every pair is evaluated on its own (batch position and thread
  count do not matter either).

Precision: the values are the previous kernel's up to the order of float64 sums (the column sums are
grouped by leaf, the row sums run over the gathered order): tests/test_metrics_emd_gather.py holds
the result to ``GATHER_RTOL`` relative of :func:`.emd.approx_match_cost` (observed ~1e-15) and to 1e-7
of the dense numpy transcription ``reference.numpy_approxmatch``.

Speed (bench/metrics_recon.py --quick, same run, 2048-point pairs): 4.0x the previous kernel's pairs/s
(docs/SCALING.md, issue #24). Per pair it visits the same ~14.5M (row, live column) entries over the nine
levels as before (most of them at levels -1024 to -64, where nearly all remaining columns are live); what
fell is the time per visit.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .emd import _FM, CUTOFF, LEVELS, _compact_columns, _finish_columns, _level_runs, exp_neg

GATHER_RTOL = 1e-12  # tested agreement with the previous kernel (emd.approx_match_cost)
# leaf size of x (rows) and y (columns): 16 beat 8 and 32 (29.1 vs 23.6 and 24.6 pairs per CPU-second, 4 pairs of
# 2048 shape points, one thread, issue #24)
GATHER_LEAF_SIZE = 16


@nb.njit(cache=True, nogil=True)
def _gather(runs, nr, y0, y1, y2, rem, rat, idx, g0, g1, g2, grem, grat):
    """runs : (>= nr, 2) int64 column ranges; y0, y1, y2, rem, rat : (m,) float64 → their columns copied into
    g0, g1, g2, grem, grat, the column numbers into idx (int64); returns the count."""
    w = 0
    for r in range(nr):
        for l in range(runs[r, 0], runs[r, 1]):
            g0[w] = y0[l]
            g1[w] = y1[l]
            g2[w] = y2[l]
            grem[w] = rem[l]
            grat[w] = rat[l]
            idx[w] = l
            w += 1
    return w


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _weights(x0, x1, x2, g0, g1, g2, nl, lam, e, prev, rl_prev, gcol):
    """x0, x1, x2 : float; g*, e, prev, gcol : (>= nl,) float64 → e[:nl] = exp_neg(lam |x - g|^2) and
    gcol[:nl] += prev[:nl] * rl_prev (the previous row's column terms; elementwise, no sums)."""
    for i in range(nl):
        d0 = g0[i] - x0
        d1 = g1[i] - x1
        d2 = g2[i] - x2
        e[i] = exp_neg(lam * (d0 * d0 + d1 * d1 + d2 * d2))
        gcol[i] += prev[i] * rl_prev


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _weights_first(x0, x1, x2, g0, g1, g2, nl, lam, e):
    """x0, x1, x2 : float; g0, g1, g2, e : (>= nl,) float64 → e[:nl] = exp_neg(lam |x - g|^2)."""
    for i in range(nl):
        d0 = g0[i] - x0
        d1 = g1[i] - x1
        d2 = g2[i] - x2
        e[i] = exp_neg(lam * (d0 * d0 + d1 * d1 + d2 * d2))


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _add_scaled(gcol, e, rl, nl):
    """gcol, e : (>= nl,) float64 → gcol[:nl] += e[:nl] * rl (elementwise)."""
    for i in range(nl):
        gcol[i] += e[i] * rl


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _dot(a, b, nl):
    """a, b : (>= nl,) float64 → sum_i a[i] b[i], in a loop that only loads (vectorised, layout-independent)."""
    s = 0.0
    for i in range(nl):
        s += a[i] * b[i]
    return s


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _row_sums(x0, x1, x2, g0, g1, g2, nl, lam, e, grem, grat):
    """g*, e, grem, grat : (>= nl,) float64; loads only → (sum e grem, plan row sum t, cost row sum c) for
    level ``lam`` from the next level's weights e.

    The current level's weight is exp(lam q) = e^4 (lam = 4 lam_next), zero below the cutoff.
    """
    s = 0.0
    t = 0.0
    c = 0.0
    for i in range(nl):
        d0 = g0[i] - x0
        d1 = g1[i] - x1
        d2 = g2[i] - x2
        q = d0 * d0 + d1 * d1 + d2 * d2
        en = e[i]
        s += en * grem[i]
        ec = en * en
        ec = ec * ec
        ec = ec if lam * q >= CUTOFF else 0.0
        w = ec * grat[i]
        t += w
        c += w * np.float64(np.sqrt(np.float32(q)))
    return s, t, c


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _row_sums_last(x0, x1, x2, g0, g1, g2, nl, lam, grat):
    """g*, grat : (>= nl,) float64; loads only → (plan row sum t, cost row sum c) of the last level."""
    t = 0.0
    c = 0.0
    for i in range(nl):
        d0 = g0[i] - x0
        d1 = g1[i] - x1
        d2 = g2[i] - x2
        q = d0 * d0 + d1 * d1 + d2 * d2
        w = exp_neg(lam * q) * grat[i]
        t += w
        c += w * np.float64(np.sqrt(np.float32(q)))
    return t, c


@nb.njit(cache=True, nogil=True)
def approx_match_cost_gathered(xp, xstart, xnl, xbox, n, yp, ystart, ynl, ybox, m):
    """Fan et al. approxmatch on leaf-ordered clouds → (transport cost sum, transported mass).

    The arguments and results of :func:`.emd.approx_match_cost` (xp : (3, >=n), yp : (3, >=m) float64
    leaf-ordered, axis-major; start/nl/box as in ``chamfer.CloudIndex``), within ``GATHER_RTOL``.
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
    # gathered scratch: coordinates, remaining mass, column ratio, leaf-local column sums, two weight rows
    gb = np.empty((5, m))
    gcol_b = np.empty(m)
    eb = np.empty((2, m))
    idx = np.empty(m, np.int64)
    mc = m
    cost = 0.0
    for li in range(-1, nlev):
        # li = -1: the first level's ratioL and column sums; li >= 0: finish level li, start li + 1
        if li >= 0:
            mc = _compact_columns(yc, remain_r, col, mc, cstart, ynl, newpos)
            if mc == 0:
                break
            _finish_columns(col, remain_r, ratio_r, mc)
        has_next = li < nlev - 1
        lam = levels[max(li, 0)]
        lam_next = levels[li + 1] if has_next else lam
        _level_runs(xbox, xnl, ybox, cstart, ynl, lam_next, runs, nruns)
        col[:mc] = 0.0
        y0 = yc[0]
        y1 = yc[1]
        y2 = yc[2]
        for a in range(xnl):
            nr = nruns[a]
            if nr == 0:
                # no column within reach: the rows' sums are 0, as in the previous kernel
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
            cur = 0
            leaf_cost = 0.0
            rl_prev = 0.0
            have_prev = False
            for k in range(xstart[a], xstart[a + 1]):
                x0 = xp[0, k]
                x1 = xp[1, k]
                x2 = xp[2, k]
                e = eb[cur]
                prev = eb[1 - cur]
                if has_next:
                    if have_prev:
                        _weights(x0, x1, x2, g0, g1, g2, nl, lam_next, e, prev, rl_prev, gcol)
                    else:
                        _weights_first(x0, x1, x2, g0, g1, g2, nl, lam_next, e)
                if li < 0:
                    rl = remain_l[k] / (_dot(e, grem, nl) + 1e-9)
                    ratio_l[k] = rl
                else:
                    if has_next:
                        s, t, c = _row_sums(x0, x1, x2, g0, g1, g2, nl, lam, e, grem, grat)
                    else:
                        t, c = _row_sums_last(x0, x1, x2, g0, g1, g2, nl, lam, grat)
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
def approx_batch_gathered(xp, xs, xnl, xb, xl, yp, ys, ynl, yb, yl, out_cost, out_moved):
    """B pairs of ``CloudIndex`` slices → out_cost, out_moved (B,) float64, each divided by max(n, m)."""
    for b in nb.prange(xp.shape[0]):
        c, mv = approx_match_cost_gathered(xp[b], xs[b], xnl[b], xb[b], xl[b], yp[b], ys[b], ynl[b], yb[b], yl[b])
        out_cost[b] = c / max(xl[b], yl[b])
        out_moved[b] = mv / max(xl[b], yl[b])
