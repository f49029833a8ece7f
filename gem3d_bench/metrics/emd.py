"""Earth mover's distance between point clouds: the exact bijection and Fan et al.'s approximation.

``method="exact"``: the optimal bijection between two clouds of equal size (the assignment
problem, solved by ``scipy.optimize.linear_sum_assignment`` on the unsquared distance matrix);
the result is the mean matched distance ``(1/N) sum_i |x_i - y_pi(i)|``.

``method="approx"``: the approximate matcher of Fan, Su & Guibas 2017 ("approxmatch", the CUDA
op behind PointFlow's and 3DShape2VecSet's published EMD numbers), reproduced here:

* masses: every point of x carries ``max(n, m) / n``, every point of y ``max(n, m) / m``
  (1 each when n = m; the original uses integer division here, which only differs when the
  sizes do not divide each other);
* for levels ``lambda = -4^j``, j = 7, 6, ..., -1 (nine levels, from sharp to flat), with weights
  ``w_kl = exp(lambda |x_k - y_l|^2)``:
  ``ratioL_k = remainL_k / (1e-9 + sum_l w_kl remainR_l)``;
  ``sumR_l = remainR_l sum_k w_kl ratioL_k``;
  ``ratioR_l = min(remainR_l / (sumR_l + 1e-9), 1) remainR_l``; ``remainR_l -= sumR_l`` (clamped at 0);
  the plan gains ``w_kl ratioL_k ratioR_l``, and ``remainL_k`` loses its row sum (clamped at 0);
* the cost is ``sum_kl plan_kl |x_k - y_l|`` (unsquared).

The original returns that *sum*; PointFlow's evaluation divides it by the number of points,
and so does this function: ``approx = cost / max(n, m)`` (the mean per point, comparable with
the published tables). The plan is never stored: the cost is accumulated level by level.
Mass left unmatched after the last level (normally well under 1%) is not charged, so the value
is an upper bound of the exact EMD only in practice (25-45% above it on typical shapes).

Speed and precision: float64 weights from a vectorisable exp (relative error < 3e-15); the
distances in the cost use float32 square roots (relative error < 6e-8 on each, hence on the
cost); row sums are vectorised (reassociated) float64 sums. Weights with ``lambda d^2 < -100``
(below 4e-44, where the float32 original already flushes to zero) count as 0, which lets the
sharp levels skip far blocks of points; columns whose remaining mass is exactly 0 are dropped
from later levels (their terms are exactly 0). Against a dense float64 numpy transcription
the result agrees to ~1e-8 relative, and it runs ~50x faster.

Kernels: every public approximate EMD runs :func:`.emd_gather.approx_match_cost_gathered` (issue #24:
the live columns of each leaf gathered into contiguous scratch, one pass less per row), within
``emd_gather.GATHER_RTOL`` of :func:`approx_match_cost` here, the previous kernel, which stays as its
reference (``emd_approx_pair_previous``; tests/test_metrics_emd_gather.py, bench/metrics_recon.py).
``pairwise_emd(..., precision="float32")`` runs :mod:`.emd_f32` instead (float32 weights, within
``emd_f32.F32_EMD_RTOL`` of the gathered kernel).
"""
from __future__ import annotations

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from ._validate import as_point_pair, check_choice, describe, finish

METHODS = ("exact", "approx")
LEVELS = tuple(-(4.0 ** j) for j in range(7, -2, -1))  # -16384 ... -0.25
CUTOFF = -100.0  # exp argument below which a weight counts as 0


# ----------------------------------------------------------------------------------------
# exact
# ----------------------------------------------------------------------------------------
def emd_exact_pair(x: np.ndarray, y: np.ndarray) -> float:
    """x, y : (N, 3) float64 (validated, equal N) → mean matched distance of the optimal bijection."""
    from scipy.optimize import linear_sum_assignment

    assert x.shape == y.shape and x.ndim == 2
    d = np.sqrt(((x[:, None, :] - y[None, :, :]) ** 2).sum(-1))
    r, c = linear_sum_assignment(d)
    return float(d[r, c].sum() / len(x))


# ----------------------------------------------------------------------------------------
# approx (Fan et al. 2017)
# ----------------------------------------------------------------------------------------
@intrinsic
def _bits_as_f64(typingctx, x):
    if x != types.int64:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.int64), codegen


_LOG2E = 1.4426950408889634
_LN2_HI = 0.6931471803691238  # ln 2 split so that t * _LN2_HI is exact for |t| < 2^20
_LN2_LO = 1.9082149292705877e-10


@nb.njit(cache=True, nogil=True, inline="always")
def exp_neg(z):
    """exp(z) for finite z <= 0, 0 below CUTOFF; branch-free so loops over it vectorise."""
    zc = max(z, -700.0)
    t = np.floor(zc * _LOG2E + 0.5)
    r = (zc - t * _LN2_HI) - t * _LN2_LO  # |r| <= ln2/2
    # Taylor series to degree 12: truncation error < 2e-16 on |r| <= 0.347
    p = 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    scale = _bits_as_f64((np.int64(t) + 1023) << 52)
    return p * scale if z >= CUTOFF else 0.0


@nb.njit(cache=True, nogil=True)
def _exp_array(z, out):
    for i in range(z.shape[0]):
        out[i] = exp_neg(z[i])


@nb.njit(cache=True, nogil=True)
def _level_runs(xbox, xnl, ybox, ystart, ynl, lam, runs, nruns):
    """For each x-leaf, the contiguous runs of y (leaf order) whose weights can be non-zero."""
    for a in range(xnl):
        k = 0
        open_ = False
        for b in range(ynl):
            g0 = max(ybox[b, 0] - xbox[a, 3], xbox[a, 0] - ybox[b, 3], 0.0)
            g1 = max(ybox[b, 1] - xbox[a, 4], xbox[a, 1] - ybox[b, 4], 0.0)
            g2 = max(ybox[b, 2] - xbox[a, 5], xbox[a, 2] - ybox[b, 5], 0.0)
            live = lam * (g0 * g0 + g1 * g1 + g2 * g2) >= CUTOFF
            if live and not open_:
                runs[a, k, 0] = ystart[b]
                open_ = True
            elif not live and open_:
                runs[a, k, 1] = ystart[b]
                k += 1
                open_ = False
        if open_:
            runs[a, k, 1] = ystart[ynl]
            k += 1
        nruns[a] = k


@nb.njit(cache=True, nogil=True)
def _finish_columns(col, remain_r, ratio_r, m):
    for l in range(m):
        sr = col[l] * remain_r[l]
        cons = min(remain_r[l] / (sr + 1e-9), 1.0)
        ratio_r[l] = cons * remain_r[l]
        remain_r[l] = max(0.0, remain_r[l] - sr)


# Reassociation lets LLVM vectorise the row sums; contraction gives FMAs. No finite-math
# assumptions: inf/NaN semantics are kept. Results agree with a plain float64 evaluation to ~1e-13.
# Every reassociated sum sits in a loop that only loads (``_row_sum``), so that the result never
# depends on where the buffers lie in memory (tests/test_metrics_emd.py).
_FM = {"reassoc", "contract"}


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _row_sum(a, b, runs, nr):
    """sum over the runs' columns l of a[l] * b[l].

    A loop with loads only: LLVM vectorises it without runtime alias checks, so the
    reassociated sum is the same whatever the buffers' addresses. Fused into a loop that also
    stores, the vector body would be guarded by address checks whose scalar fallback sums in
    another order: the last bits would then depend on the heap layout of the process.
    """
    s = 0.0
    for r in range(nr):
        for l in range(runs[r, 0], runs[r, 1]):
            s += a[l] * b[l]
    return s


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _first_rows(xp, a0, a1, yp, runs, nr, lam, remain_l, remain_r, ratio_l, col, e):
    """Rows a0:a1, first level only: ratioL and the column sums."""
    for k in range(a0, a1):
        x0 = xp[0, k]
        x1 = xp[1, k]
        x2 = xp[2, k]
        for r in range(nr):  # elementwise: the same values on the vector and scalar paths
            for l in range(runs[r, 0], runs[r, 1]):
                d0 = yp[0, l] - x0
                d1 = yp[1, l] - x1
                d2 = yp[2, l] - x2
                e[l] = exp_neg(lam * (d0 * d0 + d1 * d1 + d2 * d2))
        rl = remain_l[k] / (_row_sum(e, remain_r, runs, nr) + 1e-9)
        ratio_l[k] = rl
        for r in range(nr):
            for l in range(runs[r, 0], runs[r, 1]):
                col[l] += e[l] * rl


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _fused_rows(xp, a0, a1, yp, runs, nr, lam, lam_next, has_next, remain_l, remain_r, ratio_l, ratio_r,
                ratio_l_next, col, e):
    """Rows a0:a1: finish level ``lam`` (plan, cost, remainL) and start ``lam_next`` (ratioL, columns).

    The next level's weight is computed once and the current one derived from it,
    exp(lam q) = exp(lam_next q)^4 (lam = 4 lam_next), so each level costs one exp per pair.
    The row's sums run in a loop that only loads (see ``_row_sum``): the weights are stored by
    an elementwise loop first, and the squared distances recomputed (cheaper than storing them).
    Returns the cost accumulated over these rows.
    """
    cost = 0.0
    for k in range(a0, a1):
        x0 = xp[0, k]
        x1 = xp[1, k]
        x2 = xp[2, k]
        t = 0.0
        c = 0.0
        s = 0.0
        if has_next:
            for r in range(nr):
                for l in range(runs[r, 0], runs[r, 1]):
                    d0 = yp[0, l] - x0
                    d1 = yp[1, l] - x1
                    d2 = yp[2, l] - x2
                    e[l] = exp_neg(lam_next * (d0 * d0 + d1 * d1 + d2 * d2))
            for r in range(nr):
                for l in range(runs[r, 0], runs[r, 1]):
                    d0 = yp[0, l] - x0
                    d1 = yp[1, l] - x1
                    d2 = yp[2, l] - x2
                    q = d0 * d0 + d1 * d1 + d2 * d2
                    en = e[l]
                    s += en * remain_r[l]
                    ec = en * en
                    ec = ec * ec
                    ec = ec if lam * q >= CUTOFF else 0.0
                    w = ec * ratio_r[l]
                    t += w
                    # float32 sqrt: relative error < 6e-8 on each distance, hence on the cost
                    c += w * np.float64(np.sqrt(np.float32(q)))
        else:
            for r in range(nr):
                for l in range(runs[r, 0], runs[r, 1]):
                    d0 = yp[0, l] - x0
                    d1 = yp[1, l] - x1
                    d2 = yp[2, l] - x2
                    q = d0 * d0 + d1 * d1 + d2 * d2
                    w = exp_neg(lam * q) * ratio_r[l]
                    t += w
                    c += w * np.float64(np.sqrt(np.float32(q)))
        remain_l[k] = max(0.0, remain_l[k] - ratio_l[k] * t)
        cost += ratio_l[k] * c
        if has_next:
            rl = remain_l[k] / (s + 1e-9)
            ratio_l_next[k] = rl
            for r in range(nr):
                for l in range(runs[r, 0], runs[r, 1]):
                    col[l] += e[l] * rl
    return cost


@nb.njit(cache=True, nogil=True)
def _compact_columns(yc, remain_r, col, mc, cstart, ynl, newpos):
    """Drop columns whose remaining mass is exactly 0 (they take no part in later levels).

    Keeps the leaf order, so leaf l now spans cstart[l]:cstart[l + 1] of the compacted arrays.
    Returns the new column count.
    """
    w = 0
    for l in range(mc):
        newpos[l] = w
        if remain_r[l] > 0.0:
            yc[0, w] = yc[0, l]
            yc[1, w] = yc[1, l]
            yc[2, w] = yc[2, l]
            remain_r[w] = remain_r[l]
            col[w] = col[l]
            w += 1
    for b in range(ynl + 1):
        p = cstart[b]
        cstart[b] = newpos[p] if p < mc else w
    return w


@nb.njit(cache=True, nogil=True)
def approx_match_cost(xp, xstart, xnl, xbox, n, yp, ystart, ynl, ybox, m):
    """Fan et al. approxmatch on leaf-ordered clouds → (transport cost sum, transported mass).

    xp : (3, >=n) float64, yp : (3, >=m) float64 (leaf-ordered, axis-major); start/nl/box as in
    ``chamfer.CloudIndex``.

    Columns (points of y) whose remaining mass reaches exactly 0 are dropped from later levels:
    their terms are exactly 0 there, and most columns saturate within the sharp levels, so
    the dense flat levels touch only a small share of the pairs.
    """
    big = max(n, m)
    levels = np.array(LEVELS)
    remain_l = np.full(n, big / n)
    remain_r = np.full(m, big / m)
    ratio_l = np.empty(n)
    ratio_l_next = np.empty(n)
    ratio_r = np.empty(m)
    col = np.zeros(m)
    e = np.zeros(m)
    newpos = np.empty(m, np.int64)
    yc = np.empty((3, m))
    yc[:, :] = yp[:, :m]
    cstart = ystart[:ynl + 1].copy()
    mc = m
    runs = np.empty((xnl, ynl + 1, 2), np.int64)
    nruns = np.empty(xnl, np.int64)
    _level_runs(xbox, xnl, ybox, cstart, ynl, levels[0], runs, nruns)
    for a in range(xnl):
        _first_rows(xp, xstart[a], xstart[a + 1], yc, runs[a], nruns[a], levels[0],
                    remain_l, remain_r, ratio_l, col, e)
    cost = 0.0
    nlev = len(levels)
    for li in range(nlev):
        mc = _compact_columns(yc, remain_r, col, mc, cstart, ynl, newpos)
        if mc == 0:
            break
        _finish_columns(col, remain_r, ratio_r, mc)
        has_next = li < nlev - 1
        lam = levels[li]
        lam_next = levels[li + 1] if has_next else lam
        # the flatter (next) level has the larger support
        _level_runs(xbox, xnl, ybox, cstart, ynl, lam_next, runs, nruns)
        col[:mc] = 0.0
        for a in range(xnl):
            cost += _fused_rows(xp, xstart[a], xstart[a + 1], yc, runs[a], nruns[a], lam, lam_next, has_next,
                                remain_l, remain_r, ratio_l, ratio_r, ratio_l_next, col, e)
        tmp = ratio_l
        ratio_l = ratio_l_next
        ratio_l_next = tmp
    moved = 0.0
    for k in range(n):
        moved += big / n - remain_l[k]
    return cost, moved


@nb.njit(cache=True, parallel=True)
def _approx_batch_previous(xp, xs, xnl, xb, xl, yp, ys, ynl, yb, yl, out_cost, out_moved):
    for b in nb.prange(xp.shape[0]):
        c, mv = approx_match_cost(xp[b], xs[b], xnl[b], xb[b], xl[b], yp[b], ys[b], ynl[b], yb[b], yl[b])
        out_cost[b] = c / max(xl[b], yl[b])
        out_moved[b] = mv / max(xl[b], yl[b])


def _approx(xa, ya, xl, yl, *, previous: bool = False):
    """(B, N, 3), (B, M, 3) float64 + lengths → (cost (B,), moved (B,)) float64, mean per point.

    previous : run :func:`approx_match_cost` (the previous kernel, the reference of
    :mod:`.emd_gather`) instead of the gathered kernel that serves every public call.
    """
    from .chamfer import LEAF_SIZE, build_index
    from .emd_gather import GATHER_LEAF_SIZE, approx_batch_gathered

    leaf = LEAF_SIZE if previous else GATHER_LEAF_SIZE
    xi = build_index(xa, xl, leaf)
    yi = build_index(ya, yl, leaf)
    cost = np.zeros(len(xa))
    moved = np.zeros(len(xa))
    run = _approx_batch_previous if previous else approx_batch_gathered
    run(xi.pts, xi.start, xi.nleaf, xi.box, xi.lengths, yi.pts, yi.start, yi.nleaf, yi.box, yi.lengths, cost, moved)
    return cost, moved


def emd_approx_pair_previous(x: np.ndarray, y: np.ndarray) -> float:
    """x : (N, 3), y : (M, 3) float64 (validated) → the previous kernel's value (reference of the gathered one)."""
    cost, _ = _approx(x[None], y[None], np.array([len(x)]), np.array([len(y)]), previous=True)
    return float(cost[0])


def emd_approx_pair(x: np.ndarray, y: np.ndarray) -> float:
    """x : (N, 3), y : (M, 3) float64 (validated) → Fan et al. approximate EMD, mean per point."""
    cost, _ = _approx(x[None], y[None], np.array([len(x)]), np.array([len(y)]))
    return float(cost[0])


def approx_transported_mass(x, y) -> float:
    """x : (N, 3), y : (M, 3) → share of the mass the approximate plan moved (diagnostic, ≈ 1)."""
    xa, ya, xl, yl, _ = as_point_pair(x, y)
    _, moved = _approx(xa, ya, xl, yl)
    return float(moved[0])


def earth_movers_distance(x, y, *, method: str, x_lengths=None, y_lengths=None) -> np.ndarray:
    """Earth mover's distance between paired point clouds, as the mean per point.

    x : (B, N, 3) or (N, 3) float (numpy or torch); y : (B, M, 3) or (M, 3)
    method : "exact" (optimal bijection; needs equal sizes per pair) or "approx"
        (Fan et al. 2017 annealed soft matching, as in PointFlow's tables) — required
    x_lengths, y_lengths : optional (B,) int for padded clouds

    Returns (B,) float64 or 0-d float64 (unsquared distances, mean per point).
    """
    check_choice(method, "method", METHODS)
    xa, ya, xl, yl, batched = as_point_pair(x, y, x_lengths, y_lengths)
    if method == "exact":
        if np.any(xl != yl):
            i = int(np.argmax(xl != yl))
            raise ValueError(f"exact EMD needs clouds of equal size, got x {describe(xa)} and y {describe(ya)}"
                             f" (pair {i}: {xl[i]} vs {yl[i]} points)")
        out = np.array([emd_exact_pair(xa[i, :xl[i]], ya[i, :yl[i]]) for i in range(len(xa))])
    else:
        out, _ = _approx(xa, ya, xl, yl)
    return finish(out, batched)


# ----------------------------------------------------------------------------------------
# approx on a torch device (dense, batched; bench/gpu.py)
# ----------------------------------------------------------------------------------------
def emd_approx_torch(x, y, *, device=None, dtype=None) -> np.ndarray:
    """Fan et al. approximate EMD of B pairs on a torch device, dense (the plan of a level is formed whole).

    x : (B, N, 3), y : (B, M, 3) float (numpy or torch), no padding; device : a torch device (default: the
    inputs' device, else CPU); dtype : torch dtype of the computation (default float64).

    Returns (B,) float64, mean per point. The same levels, masses and 1e-9 guards as ``method="approx"``
    (the numba kernel) and ``metrics.reference.numpy_approxmatch``; in float64 it agrees with both to ~1e-9
    relative (tests/test_metrics_emd_torch.py; the numba kernel drops weights below 4e-44, this one keeps
    them). Memory: a few (B, N, M) tensors, so batch the pairs to fit the device.
    """
    import torch

    from ._validate import is_torch

    if dtype is None:
        dtype = torch.float64
    xa, ya, xl, yl, batched = as_point_pair(x, y)
    if np.any(xl != xa.shape[1]) or np.any(yl != ya.shape[1]):
        raise ValueError(f"emd_approx_torch takes unpadded clouds, got x {describe(xa)} and y {describe(ya)}")
    dev = torch.device(device) if device is not None else next((a.device for a in (x, y) if is_torch(a)),
                                                                torch.device("cpu"))
    xt = torch.as_tensor(xa, dtype=dtype, device=dev)
    yt = torch.as_tensor(ya, dtype=dtype, device=dev)
    n, m = xt.shape[1], yt.shape[1]
    big = max(n, m)
    d2 = ((xt[:, :, None, :] - yt[:, None, :, :]) ** 2).sum(-1)  # (B, N, M)
    d = d2.sqrt()
    rl = torch.full((len(xt), n), big / n, dtype=dtype, device=dev)
    rr = torch.full((len(xt), m), big / m, dtype=dtype, device=dev)
    cost = torch.zeros(len(xt), dtype=dtype, device=dev)
    for lam in LEVELS:
        w = torch.exp(lam * d2)
        ratio_l = rl / (1e-9 + torch.einsum("bnm,bm->bn", w, rr))
        sumr = rr * torch.einsum("bn,bnm->bm", ratio_l, w)
        ratio_r = torch.clamp(rr / (sumr + 1e-9), max=1.0) * rr
        rr = torch.clamp(rr - sumr, min=0.0)
        plan = w * ratio_l[:, :, None] * ratio_r[:, None, :]
        rl = torch.clamp(rl - plan.sum(2), min=0.0)
        cost = cost + (plan * d).sum((1, 2))
    return finish((cost / big).double().cpu().numpy(), batched)
