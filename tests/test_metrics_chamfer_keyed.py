"""The keyed float32 Chamfer kernel (metrics/chamfer_keyed.py, issue #24) against the previous kernels
(chamfer_simd, chamfer_ordered, the index-order chamfer_f32, kept as references) and the brute force.

``fused=False`` must give the index-order kernel's per-point distances bit for bit; ``fused=True`` (the float32
default of pairwise_chamfer) within FUSED_ULPS of those and of the previous fused kernel (chamfer_simd).
"""
from __future__ import annotations

import numba
import numpy as np
import pytest

from gem3d_bench.metrics import pairwise_chamfer
from gem3d_bench.metrics.chamfer import CONVENTIONS, build_index
from gem3d_bench.metrics.chamfer_f32 import F32_LEAF_SIZE, F32_RTOL
from gem3d_bench.metrics.chamfer_keyed import SCAN_LEAVES, _first_leaf, _smallest_above, key_bits, scan_keys
from gem3d_bench.metrics.chamfer_simd import FUSED_ULPS
from gem3d_bench.metrics.pairwise import TILE, _cpu_chamfer_matrix

from chamfer_cases import brute32, kernel_cases, nn32


@pytest.mark.parametrize("name", list(kernel_cases(2424, many_leaves=True)))
def test_keyed_distances_match_the_previous_kernels(name):
    x, y = kernel_cases(2424, many_leaves=True)[name]
    for a, b in ((x, y), (y, x)):
        ref = nn32(a, b, "index")
        assert np.array_equal(nn32(a, b, "keyed_exact"), ref), name  # the plain formula: the same bits
        ulp = np.spacing(ref.astype(np.float32)).astype(np.float64)
        fused = nn32(a, b, "keyed")
        assert np.all(np.abs(fused.astype(np.float64) - ref) <= FUSED_ULPS * ulp), name
        prev = nn32(a, b, "simd")  # the previous default, fused
        assert np.all(np.abs(fused.astype(np.float64) - prev) <= FUSED_ULPS * ulp), name
        sub = slice(0, 1024)  # the brute force on a subset (the 8192-point case would take seconds)
        np.testing.assert_allclose(fused[sub], brute32(a[sub], b), rtol=2e-6, atol=1e-12)
    if name == "identical":
        assert not nn32(x, y, "keyed").any()  # every point finds itself: exact zeros
    if name == "many leaves":
        assert build_index(y[None], np.array([len(y)]), F32_LEAF_SIZE).nleaf[0] > SCAN_LEAVES  # the gathered path


def test_hand_case_on_the_vector_path():
    # 32 query points on a line at x = 0..31 (one full leaf), the reference shifted by (0, 3, 4): every nearest
    # distance is exactly 5 (squared 25), both ways, fused or not
    x = np.stack([np.arange(32.0), np.zeros(32), np.zeros(32)], 1)
    y = x + np.array([0.0, 3.0, 4.0])
    for kernel in ("keyed", "keyed_exact"):
        assert np.array_equal(nn32(x, y, kernel), np.full(32, 25.0, np.float32))
    d = pairwise_chamfer(x[None], y[None], convention="3ds2vs", precision="float32")
    assert d[0, 0] == 10.0  # mean 5 + mean 5


def test_keys_order_as_the_bounds_and_carry_the_leaf():
    assert [key_bits(n) for n in (1, 2, 3, 64, 65, 128, 129)] == [1, 1, 2, 6, 7, 7, 8]
    assert [scan_keys(n) for n in (1, 64, 65, 128, 129)] == [32, 64, 96, 128, 129]
    rng = np.random.default_rng(5)
    for trial in range(100):
        n = int(rng.integers(1, 100))
        lb = np.round(rng.random(n), 2) * (rng.random(n) < 0.8)  # ties and zeros
        mask = (1 << key_bits(n)) - 1
        keys = (lb.view(np.int64) & ~mask) | np.arange(n)
        assert _first_leaf(lb.view(np.int64), n, mask) == np.argmin(lb)  # smallest value, then smallest index
        seen, m = [], -1
        while True:
            m = _smallest_above(keys, n, m)
            if m == np.iinfo(np.int64).max:
                break
            seen.append(m & mask)
        assert seen == list(np.lexsort((np.arange(n), lb))), trial  # by bound, ties by index: every leaf once
        truncated = (keys & ~mask).view(np.float64)
        assert np.all(truncated <= lb) and np.all(truncated >= lb * (1 - 2.0 ** -44))


def test_matrix_kernels_agree_and_stay_within_float32_tolerance():
    cases = kernel_cases(2424, many_leaves=True)
    S = np.stack([cases["surfaces"][0][:2016], cases["mixed leaves"][0], cases["duplicates and ties"][0]
                  .repeat(2, 0)[:2016]])
    R = np.stack([cases["surfaces"][1][:1100], cases["mixed leaves"][1].repeat(2, 0)[:1100],
                  cases["far apart"][1].repeat(3, 0)[:1100]])
    sl, rl = np.array([2016, 1500, 1024]), np.array([1100, 1000, 999])  # vector, loop and mixed leaves
    for conv in CONVENTIONS:
        d64 = pairwise_chamfer(S, R, convention=conv, S_lengths=sl, R_lengths=rl)
        d32 = pairwise_chamfer(S, R, convention=conv, S_lengths=sl, R_lengths=rl, precision="float32")
        assert np.array_equal(d32, _cpu_chamfer_matrix(S, sl, R, rl, conv, "float32", kernel="keyed_binned"))
        keyed = _cpu_chamfer_matrix(S, sl, R, rl, conv, "float32", kernel="keyed")  # the default's reference
        np.testing.assert_allclose(d32, keyed, rtol=FUSED_ULPS * 2.0 ** -23, atol=0)  # ties: chamfer_build
        np.testing.assert_allclose(keyed, d64, rtol=F32_RTOL)
        np.testing.assert_allclose(d32, d64, rtol=F32_RTOL)
        exact = _cpu_chamfer_matrix(S, sl, R, rl, conv, "float32", kernel="keyed_exact")
        prev = _cpu_chamfer_matrix(S, sl, R, rl, conv, "float32", previous=True)
        np.testing.assert_allclose(exact, prev, rtol=1e-12, atol=0)  # same distances, another summation order
        simd = _cpu_chamfer_matrix(S, sl, R, rl, conv, "float32", kernel="simd")
        np.testing.assert_allclose(d32, simd, rtol=2e-7, atol=0)  # within FUSED_ULPS a point of the previous default
        assert np.array_equal(exact, _cpu_chamfer_matrix(S, sl, R, rl, conv, "float32", kernel="simd_exact"))
        np.testing.assert_allclose(d32, prev, rtol=2e-7, atol=0)  # fused: each distance within a few ulp


def test_matrix_independent_of_layout_threads_and_tiles():
    rng = np.random.default_rng(0)
    S, R = rng.random((TILE + 3, 96, 3)), np.round(rng.random((5, 70, 3)), 1)
    sl, rl = rng.integers(1, 97, len(S)), rng.integers(1, 71, len(R))
    sl[:4] = 64  # full 32-point leaves: the vector path
    rl[:2] = 64
    ref = pairwise_chamfer(S, R, convention="pointflow", S_lengths=sl, R_lengths=rl, precision="float32")
    big = np.zeros((5, 140, 6))
    big[:, ::2, ::2] = R
    got = pairwise_chamfer(np.asfortranarray(S), big[:, ::2, ::2], convention="pointflow", S_lengths=sl,
                           R_lengths=rl, precision="float32", n_threads=1)
    assert np.array_equal(got, ref)
    if numba.config.NUMBA_NUM_THREADS > 1:
        assert np.array_equal(pairwise_chamfer(S, R, convention="pointflow", S_lengths=sl, R_lengths=rl,
                                               precision="float32", n_threads=2), ref)
    one = pairwise_chamfer(S[TILE + 1:TILE + 2, :sl[TILE + 1]], R[3:4, :rl[3]], convention="pointflow",
                           precision="float32")
    assert one[0, 0] == ref[TILE + 1, 3]  # a pair's value does not depend on its tile or position
    padded = S.copy()
    for i, n in enumerate(sl):
        padded[i, n:] = 1e6  # whatever lies past a cloud's length is never read
    assert np.array_equal(pairwise_chamfer(padded, R, convention="pointflow", S_lengths=sl, R_lengths=rl,
                                           precision="float32"), ref)
