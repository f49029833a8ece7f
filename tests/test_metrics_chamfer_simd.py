"""The vector float32 Chamfer kernel (metrics/chamfer_simd.py, issue #24) against the previous kernels.

``fused=False`` must give the per-point distances of the loop-form kernels (chamfer_ordered.nn_pair32_ordered and the
index-order chamfer_f32.nn_pair32, which stay as the references) bit for bit; ``fused=True`` (the float32 default of
pairwise_chamfer before the keyed kernel) within FUSED_ULPS per point; both against the brute force. The layout,
thread and tile independence of the default matrix is tested in test_metrics_chamfer_keyed.
"""
from __future__ import annotations

import numba
import numpy as np
import pytest

from gem3d_bench.metrics import pairwise_chamfer
from gem3d_bench.metrics.chamfer import CONVENTIONS, build_index
from gem3d_bench.metrics.chamfer_f32 import F32_LEAF_SIZE, F32_RTOL
from gem3d_bench.metrics.chamfer_ordered import _candidates
from gem3d_bench.metrics.chamfer_simd import (FUSED_ULPS, LANES, SIMD_LEAF, _candidates_ranked, _hits_loop,
                                              _hits_simd, split_halves)
from gem3d_bench.metrics.pairwise import _cpu_chamfer_matrix

from chamfer_cases import brute32, kernel_cases, nn32
from chamfer_cases import surface as _surface


@pytest.mark.parametrize("name", list(kernel_cases(24)))
def test_exact_form_gives_the_previous_kernels_distances_bit_for_bit(name):
    x, y = kernel_cases(24)[name]
    for a, b in ((x, y), (y, x)):
        ref = nn32(a, b, "index")
        assert np.array_equal(nn32(a, b, "ordered"), ref)
        assert np.array_equal(nn32(a, b, "simd_exact"), ref), name
        fused = nn32(a, b, "simd")
        ulp = np.spacing(ref.astype(np.float32))
        assert np.all(np.abs(fused.astype(np.float64) - ref) <= FUSED_ULPS * ulp), name
        # against the brute force on the same float32 coordinates
        np.testing.assert_allclose(fused, brute32(a, b), rtol=2e-6, atol=1e-12)
    if name == "identical":
        assert not nn32(x, y, "simd").any()  # every point finds itself: exact zeros, fused or not


def test_the_vector_path_runs_and_fused_differs():
    # 2048 points: every leaf has 32 points, so every query leaf takes the vector block
    x, y = kernel_cases(24)["surfaces"]
    xi = build_index(x[None], np.array([2048]), F32_LEAF_SIZE)
    assert np.all(np.diff(xi.start[0, :xi.nleaf[0] + 1]) == SIMD_LEAF)
    exact, fused = nn32(x, y, "simd_exact"), nn32(x, y, "simd")
    assert not np.array_equal(exact, fused)  # the fused formula ran (it rounds differently)
    assert np.mean(exact != fused) < 0.5


def test_split_halves_keeps_leaves_and_splits_each_at_the_median():
    rng = np.random.default_rng(1)
    pts = np.stack([_surface(rng, "torus", 2048), _surface(rng, "sphere", 2048)])
    lengths = np.array([2048, 1100])  # 64 full leaves, then leaves of 34 / 35 -> 17 / 18 points
    ix = build_index(pts, lengths, F32_LEAF_SIZE)
    hx = split_halves(ix)
    assert np.array_equal(hx.start, ix.start) and np.array_equal(hx.box, ix.box)
    assert not np.array_equal(hx.perm, ix.perm)  # it reordered something
    full = 0
    for b in range(2):
        for leaf in range(ix.nleaf[b]):
            s, e = ix.start[b, leaf], ix.start[b, leaf + 1]
            assert set(hx.perm[b, s:e]) == set(ix.perm[b, s:e])
            np.testing.assert_array_equal(hx.pts[b, :, s:e], pts[b, hx.perm[b, s:e]].T)
            if e - s == SIMD_LEAF:
                full += 1
                axis = np.argmax(ix.box[b, leaf, 3:] - ix.box[b, leaf, :3])
                c = hx.pts[b, axis, s:e]
                assert c[:LANES].max() <= c[LANES:].min()
    assert full == 64


def test_ranked_candidates_are_the_insertion_sort_ones():
    rng = np.random.default_rng(7)
    for trial in range(200):
        n = int(rng.integers(1, 80))
        lb = np.round(rng.random(n) * 4, 1) * (rng.random(n) < 0.7)  # many ties, many zeros
        first = int(rng.integers(n))
        worst = float(rng.choice([0.0, 0.5, 1.5, 5.0]))
        o1, o2 = np.full(n, -1), np.full(n, -1)
        k1 = _candidates(lb, n, first, worst, o1)
        k2 = _candidates_ranked(lb, n, first, worst, o2, np.empty(n), np.empty(n, np.int64))
        assert k1 == k2 and np.array_equal(o1[:k1], o2[:k2]), trial


@numba.njit(cache=False)
def _both_hits(xp, a0, od, box):
    x0, x1, x2 = xp[0, a0:a0 + SIMD_LEAF], xp[1, a0:a0 + SIMD_LEAF], xp[2, a0:a0 + SIMD_LEAF]
    lo = _hits_loop(x0[:LANES], x1[:LANES], x2[:LANES], LANES, od[a0:a0 + LANES], box, 0)
    hi = _hits_loop(x0[LANES:], x1[LANES:], x2[LANES:], SIMD_LEAF - LANES, od[a0 + LANES:a0 + SIMD_LEAF], box, 0)
    v = _hits_simd(xp, a0, od, box[0, 0], box[1, 0], box[2, 0], box[3, 0], box[4, 0], box[5, 0])
    return v, np.int64(lo) | (np.int64(hi) << 1)


def test_vector_box_test_matches_the_loop_test_half_by_half():
    rng = np.random.default_rng(3)
    xp = np.round(rng.random((3, 40)), 1).astype(np.float32)  # points on the box faces: ties of g and od
    seen = set()
    for _ in range(400):
        lo = np.round(rng.random(3), 1)
        box = np.concatenate([lo, lo + np.round(rng.random(3) * 0.5, 1)]).astype(np.float32)[:, None].copy()
        od = (np.round(rng.random(40), 2) * rng.choice([0.01, 0.1, 1.0])).astype(np.float32)
        v, ref = _both_hits(xp, 5, od, box)
        assert v == ref
        seen.add(int(v))
    assert seen == {0, 1, 2, 3}  # every answer occurred


def test_matrix_kernels_agree_and_stay_within_float32_tolerance():
    cases = kernel_cases(24)
    S = np.stack([cases["surfaces"][0][:2016], cases["mixed leaves"][0], cases["duplicates and ties"][0]
                  .repeat(2, 0)[:2016]])
    R = np.stack([cases["surfaces"][1][:1100], cases["mixed leaves"][1].repeat(2, 0)[:1100],
                  cases["far apart"][1].repeat(3, 0)[:1100]])
    sl, rl = np.array([2016, 1500, 1024]), np.array([1100, 1000, 999])  # vector, loop and mixed leaves
    for conv in CONVENTIONS:
        d64 = pairwise_chamfer(S, R, convention=conv, S_lengths=sl, R_lengths=rl)
        d32 = _cpu_chamfer_matrix(S, sl, R, rl, conv, "float32", kernel="simd")  # the float32 default before "keyed"
        np.testing.assert_allclose(d32, d64, rtol=F32_RTOL)
        prev = _cpu_chamfer_matrix(S, sl, R, rl, conv, "float32", previous=True)
        exact = _cpu_chamfer_matrix(S, sl, R, rl, conv, "float32", kernel="simd_exact")
        np.testing.assert_allclose(exact, prev, rtol=1e-12, atol=0)  # same distances, another summation order
        np.testing.assert_allclose(d32, prev, rtol=2e-7, atol=0)  # fused: each distance within a few ulp


def test_hand_case_on_the_vector_path():
    # 32 query points on a line at x = 0..31 (one full leaf), 32 reference points shifted by (0, 3, 4): every
    # nearest distance is exactly 5 (squared 25), both ways; the fused and plain formulas agree on these integers
    x = np.stack([np.arange(32.0), np.zeros(32), np.zeros(32)], 1)
    y = x + np.array([0.0, 3.0, 4.0])
    for kernel in ("simd", "simd_exact"):
        assert np.array_equal(nn32(x, y, kernel), np.full(32, 25.0, np.float32))
    d = pairwise_chamfer(x[None], y[None], convention="3ds2vs", precision="float32")
    assert d[0, 0] == 10.0  # mean 5 + mean 5


def test_unknown_kernel_refused_with_its_name():
    x = np.zeros((1, 4, 3))
    with pytest.raises(ValueError, match="kernel"):
        _cpu_chamfer_matrix(x, np.array([4]), x, np.array([4]), "3ds2vs", "float64", kernel="simd")
