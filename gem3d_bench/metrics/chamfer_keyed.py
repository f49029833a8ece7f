"""Candidate leaves picked by integer keys for the float32 Chamfer matrices (issue #24).

:func:`nn_pair32_keyed` is :func:`.chamfer_simd.nn_pair32_simd` (the same leaves, the same vector blocks, box tests
and pruning rule) with a cheaper choice of the next leaf to visit. Measured first (one thread, process CPU, 24 x 24
pairs of 2048-point shape samples, the previous kernel alone, ~165 us a pair): the leaf blocks replayed on their own
took ~60 us, the box-to-box bounds and the nearest-centre leaf ~15-19 us, and adding the candidate ranks
(:func:`.chamfer_simd._candidates_ranked`, a count of smaller bounds for each of the ~12 candidates of a query leaf)
to a kernel without the candidate loop ~38 us. The blocks were already about the fewest an exact leaf-level search
can run: 724 a pair (both directions) against 717 whose box lies within the final nearest distance of some query
point, so the work left is the choice of leaves and the serial loop around the blocks.

Each bound becomes an int64 key: the bits of the float64 value (non-negative, so its bit pattern orders as the
value does) with the low ``key_bits(L)`` bits replaced by the leaf's index, so the keys are distinct and a plain
integer minimum (which LLVM vectorises; numba's float minimum it does not) gives the nearest leaf and its index:

* the first leaf is the one of smallest key of the doubled centre distances (``.chamfer._argmin4`` took the
  smallest centre distance: the same leaf unless two of them agree to ~2^-46 relative);
* then each step takes the smallest key above the previous one (:func:`_smallest_above`: a vector minimum over the
  keys of all leaves, nothing stored, so no step waits for the previous one's stores) instead of ranking the
  candidates first; a key whose bound (the key with its index bits cleared: never above the float64 bound, at
  most 2^(key_bits - 52) relative below it: 2^-46 for 64 leaves) reaches the current worst distance ends the
  search, as the sorted bound did (every later key is at least as large). Above ``SCAN_LEAVES`` reference leaves
  the candidates' keys are gathered first (bound below the worst distance after the first block, as before) and
  each step takes the smallest of those (:func:`_take_gathered`).

The visiting order is the previous one except between bounds within that truncation of each other, and the
per-point distances do not depend on the order: with the plain formula (``fused=False``) they are the previous
kernels' bit for bit; fused within ``chamfer_simd.FUSED_ULPS`` of those and of
:func:`.chamfer_simd.nn_pair32_simd` (tests/test_metrics_chamfer_keyed.py). Kernel alone, one thread, CPU:
1.04x-1.13x the previous kernel in five loaded runs (docs/SCALING.md). Tried and dropped (same runs): a box test
per half of each reference leaf as well (35 % fewer half-blocks, no faster), box tests of all candidates against
the distances after the first block before any other block (slower: 757 blocks instead of 596 a pair),
Morton-order leaves (1.75x slower kernel).
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .chamfer_ordered import _bounds
from .chamfer_simd import ALL_HALVES, SIMD_LEAF, _hits_loop, _hits_simd, _leaf_step, _sums

_NO_KEY = np.int64(0x7FFFFFFFFFFFFFFF)  # larger than every key (the bits of +inf are 0x7FF0...)
# up to this many reference leaves (4,096 points) each step takes the minimum over all leaves' keys (a few vector
# instructions for 64 leaves); above it the candidates' keys are gathered first, as the ranks were before
SCAN_LEAVES = 128


@nb.njit(cache=True, nogil=True, inline="always")
def key_bits(nleaf):
    """nleaf : int >= 1 → the number of low bits that hold a leaf index 0 .. nleaf - 1 (at least 1)."""
    bits = 1
    while (1 << bits) < nleaf:
        bits += 1
    return bits


@nb.njit(cache=True, nogil=True, inline="always")
def scan_keys(nleaf):
    """nleaf : int → the length of the key scratch :func:`nn_pair32_keyed` needs: nleaf rounded up to a multiple of
    32 (a whole number of the vectorised minimum's steps) up to ``SCAN_LEAVES``, nleaf above."""
    return (nleaf + 31) // 32 * 32 if nleaf <= SCAN_LEAVES else nleaf


@nb.njit(cache=True, nogil=True, inline="always")
def _first_leaf(cdi, ynl, mask):
    """cdi : (>= ynl,) int64, the bits of the (non-negative float64) centre distances → the leaf of smallest key."""
    m = _NO_KEY
    for bl in range(ynl):
        m = min(m, (cdi[bl] & ~mask) | bl)
    return m & mask


@nb.njit(cache=True, nogil=True, inline="always")
def _smallest(keys, n):
    """The smallest of keys[:n] (int64; a vectorised minimum)."""
    m = _NO_KEY
    for i in range(n):
        m = min(m, keys[i])
    return m


@nb.njit(cache=True, nogil=True, inline="always")
def _gather_keys(lb, lbi, ynl, first, worst, mask, keys):
    """keys[:k] = the keys of the leaves other than ``first`` with lb < worst (branch-free stores); returns k.

    lb : (>= ynl,) float64 bounds, lbi : the same memory as int64; keys : (>= ynl,) int64 scratch.
    """
    k = 0
    for bl in range(ynl):
        keys[k] = (lbi[bl] & ~mask) | bl
        k += (lb[bl] < worst) & (bl != first)
    return k


@nb.njit(cache=True, nogil=True, inline="always")
def _take_gathered(keys, k):
    """The smallest of keys[:k] (``_NO_KEY`` when all are taken), marked as taken (set to ``_NO_KEY``)."""
    m = _smallest(keys, k)
    for i in range(k):
        keys[i] = _NO_KEY if keys[i] == m else keys[i]
    return m


@nb.njit(cache=True, nogil=True, inline="always")
def _smallest_above(keys, n, prev):
    """The smallest of keys[:n] above ``prev`` (``_NO_KEY`` if none): the keys are distinct, so this steps through
    them in order without marking any (a store would make the next step's vector loads wait for it)."""
    m = _NO_KEY
    for i in range(n):
        v = keys[i]
        m = min(m, v if v > prev else _NO_KEY)
    return m


@nb.njit(cache=True, nogil=True)
def nn_pair32_keyed(xp, xstart, xnl, xbox, yp, ystart, ynl, yboxt, yboxt32, out_d2, lb, cd, keys, bound, fused):
    """xp : (3, Nx), yp : (3, Ny) float32 → out_d2 (Nx,) float32: nearest squared distances, keyed visits.

    The arguments of :func:`.chamfer_simd.nn_pair32_simd` except the scratch: lb, cd : (>= ynl,) float64, keys :
    (>= scan_keys(ynl),) int64, bound : (1,) float64. out_d2 in X's leaf order. Up to ``SCAN_LEAVES`` reference
    leaves the keys of all leaves stay in place (the first leaf's set to ``_NO_KEY``) and each step is the
    smallest key above the previous one; with more leaves (where a minimum over all of them would cost more than a
    gather) only the candidates' keys are gathered first.
    """
    mask = np.int64((1 << key_bits(ynl)) - 1)
    lbi = lb.view(np.int64)
    cdi = cd.view(np.int64)
    bi = bound.view(np.int64)
    scan = ynl <= SCAN_LEAVES
    nscan = scan_keys(ynl)
    for a in range(xnl):
        a0 = xstart[a]
        a1 = xstart[a + 1]
        _bounds(xbox, a, yboxt, ynl, lb, cd)
        first = _first_leaf(cdi, ynl, mask)
        na = a1 - a0
        od = out_d2[a0:a1]
        x0 = xp[0, a0:a1]
        x1 = xp[1, a0:a1]
        x2 = xp[2, a0:a1]
        for q in range(na):
            od[q] = np.float32(np.inf)
        vec = na == SIMD_LEAF
        w = _leaf_step(xp, a0, yp, ystart[first], ystart[first + 1], out_d2, ALL_HALVES, x0, x1, x2, na, od, vec,
                       fused)
        worst = np.float64(w) * (1.0 + 1e-6)  # float32 rounding: never prune a closer leaf (as nn_pair32)
        if scan:
            for bl in range(ynl):
                keys[bl] = (lbi[bl] & ~mask) | bl
            for bl in range(ynl, nscan):
                keys[bl] = _NO_KEY
            keys[first] = _NO_KEY
            nkeys = nscan
        else:
            nkeys = _gather_keys(lb, lbi, ynl, first, worst, mask, keys)
        m = np.int64(-1)
        for _ in range(ynl - 1):
            m = _smallest_above(keys, nkeys, m) if scan else _take_gathered(keys, nkeys)
            bi[0] = m & ~mask
            if m == _NO_KEY or bound[0] >= worst:
                break  # nothing left, or a bound (the key's, never above the float64 one) reaches the worst distance
            bl = m & mask
            if vec:
                hit = _hits_simd(xp, a0, out_d2, yboxt32[0, bl], yboxt32[1, bl], yboxt32[2, bl], yboxt32[3, bl],
                                 yboxt32[4, bl], yboxt32[5, bl])
            else:
                hit = np.int64(_hits_loop(x0, x1, x2, na, od, yboxt32, bl))
            if hit == 0:
                continue
            w = _leaf_step(xp, a0, yp, ystart[bl], ystart[bl + 1], out_d2, hit, x0, x1, x2, na, od, vec, fused)
            worst = np.float64(w) * (1.0 + 1e-6)


@nb.njit(cache=True, nogil=True)
def pair_sums32_keyed(xp32, xs, xnl, xb, xbt, xbt32, xn, yp32, ys, ynl, yb, ybt, ybt32, yn, d2buf, lb, cd, keys,
                      bound, sqbuf, fused):
    """:func:`.chamfer_simd.pair_sums32_simd` on :func:`nn_pair32_keyed`.

    → (sum d^2 x→y, sum d x→y, sum d^2 y→x, sum d y→x), float64 sums of the float32 squared distances
    (index order, the same loop as there); keys : (>= scan_keys(max leaves),) int64, bound : (1,) float64 scratch.
    """
    nn_pair32_keyed(xp32, xs, xnl, xb, yp32, ys, ynl, ybt, ybt32, d2buf, lb, cd, keys, bound, fused)
    s2xy, s1xy = _sums(d2buf, xn, sqbuf)
    nn_pair32_keyed(yp32, ys, ynl, yb, xp32, xs, xnl, xbt, xbt32, d2buf, lb, cd, keys, bound, fused)
    s2yx, s1yx = _sums(d2buf, yn, sqbuf)
    return s2xy, s1xy, s2yx, s1yx
