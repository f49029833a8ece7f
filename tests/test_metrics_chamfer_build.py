"""The binned index build of the float32 Chamfer matrices (metrics/chamfer_build.py, issue #24) against the reference
build (chamfer.build_index + chamfer_simd.split_halves), and the "keyed_binned" matrices against "keyed", float64
and the brute force.

Where no split value ties the two builds must agree bit for bit; with ties the leaves may hold other tied points, so
there the index is checked for what the kernels rely on (a median split per node, boxes, leaf order) and the
distances within FUSED_ULPS of "keyed".
"""
from __future__ import annotations

import numba
import numpy as np
import pytest

from gem3d_bench.metrics.chamfer import build_index
from gem3d_bench.metrics.chamfer_build import _kth_value, build_index_binned, build_indices_binned
from gem3d_bench.metrics.chamfer_f32 import F32_LEAF_SIZE, F32_RTOL
from gem3d_bench.metrics.chamfer_simd import FUSED_ULPS, SIMD_LEAF, split_halves
from gem3d_bench.metrics.pairwise import _cpu_chamfer_matrix, pairwise_chamfer

from chamfer_cases import brute32, kernel_cases, nn32

CASES = kernel_cases(2424, many_leaves=True)
# cases whose split values never tie (checked by the test itself: the reference must then be matched bit for bit)
DISTINCT = ("surfaces", "identical", "far apart", "uniform", "one point", "one point each", "tiny reference",
            "many leaves")


def _ref(x, halves=True):
    ix = build_index(x[None], np.array([len(x)]), F32_LEAF_SIZE)
    return split_halves(ix) if halves else ix


def _new(x, halves=True):
    return build_index_binned(x[None], np.array([len(x)]), F32_LEAF_SIZE, halves=halves)


@pytest.mark.parametrize("name", DISTINCT)
def test_same_index_bits_without_ties(name):
    for a in CASES[name]:
        ref, new = _ref(a), _new(a)
        for field in ref._fields:
            assert np.array_equal(getattr(ref, field), getattr(new, field)), (name, field)


@pytest.mark.parametrize("name", list(CASES))
def test_index_structure_with_or_without_ties(name):
    for a in CASES[name]:
        for halves in (True, False):
            ref, new = _ref(a, halves), _new(a, halves)
            n = len(a)
            assert new.nleaf[0] == ref.nleaf[0] and np.array_equal(new.start, ref.start), name  # same leaf sizes
            assert np.array_equal(np.sort(new.perm[0, :n]), np.arange(n)), name  # a permutation
            assert np.array_equal(new.pts[0][:, :n], a[new.perm[0, :n]].T), name  # the points in that order
            for leaf in range(new.nleaf[0]):
                s, e = new.start[0, leaf], new.start[0, leaf + 1]
                p = new.pts[0][:, s:e]
                box = np.concatenate([p.min(1), p.max(1)])
                assert np.array_equal(new.box[0, leaf], box), (name, leaf)  # exact boxes
                if halves and e - s == SIMD_LEAF:  # ordered along the leaf's widest axis (split_halves' rule)
                    w = box[3:] - box[:3]
                    axis = 1 if w[1] > w[0] and w[1] >= w[2] else 2 if w[2] > w[0] and w[2] > w[1] else 0
                    assert np.all(np.diff(p[axis]) >= 0), (name, leaf)
            if n > F32_LEAF_SIZE:  # the root split: the n // 2 smallest along the widest axis go left, as the reference
                w = a.max(0) - a.min(0)
                axis = 1 if w[1] > w[0] and w[1] >= w[2] else 2 if w[2] > w[0] and w[2] > w[1] else 0
                m = n // 2
                assert new.pts[0][axis, :m].max() <= new.pts[0][axis, m:n].min(), name
                assert np.array_equal(np.sort(new.pts[0][axis, :m]), np.sort(ref.pts[0][axis, :m])), name


def test_median_by_bins_against_numpy_partition():
    rng = np.random.default_rng(3)
    count, bins = np.empty(256, np.int64), np.empty(5000, np.int64)
    cand = np.empty(5000)
    for trial in range(300):
        n = int(rng.integers(2, 5000))
        kind = trial % 5
        v = rng.random(n) if kind == 0 else np.round(rng.random(n), 2) if kind == 1 else \
            rng.standard_exponential(n) ** 4 if kind == 2 else np.full(n, 0.25) if kind == 3 else \
            np.where(rng.random(n) < 0.5, 0.0, 5e-324)  # all equal / a subnormal range
        k = int(rng.integers(0, n))
        t, nless = _kth_value(v, 0, n, k, v.min(), v.max(), count, bins, cand)
        assert t == np.partition(v, k)[k], trial
        assert nless == int(np.sum(v < t)), trial


@pytest.mark.parametrize("name", list(CASES))
def test_keyed_binned_distances(name):
    x, y = CASES[name]
    for a, b in ((x, y), (y, x)):
        ref = nn32(a, b, "keyed")
        new = nn32(a, b, "keyed_binned")
        if name in DISTINCT:
            assert np.array_equal(new, ref), name  # the same index: the same bits
        ulp = np.spacing(ref).astype(np.float64)
        assert np.all(np.abs(new.astype(np.float64) - ref) <= FUSED_ULPS * ulp), name
        sub = slice(0, 512)
        np.testing.assert_allclose(new[sub], brute32(a[sub], b), rtol=2e-6, atol=1e-12)


def test_matrices_against_keyed_float64_and_brute_force():
    rng = np.random.default_rng(11)
    s = np.stack([CASES["surfaces"][0][:1000], CASES["duplicates and ties"][0][:1000], rng.random((1000, 3))])
    r = np.stack([CASES["surfaces"][1][:1000], CASES["mixed leaves"][1], rng.random((1000, 3)) + 2.0,
                  CASES["identical"][0][:1000]])
    sl, rl = np.array([1000, 777, 1]), np.array([1000, 1000, 333, 64])  # padded lengths, a 1-point cloud
    kw = dict(convention="3ds2vs")
    new = _cpu_chamfer_matrix(s, sl, r, rl, "3ds2vs", "float32", kernel="keyed_binned")
    ref = _cpu_chamfer_matrix(s, sl, r, rl, "3ds2vs", "float32", kernel="keyed")
    # each point's distance within FUSED_ULPS of keyed's (a tied point may fall in a full leaf in one build and in
    # the loop form's leaf in the other), so each sum within FUSED_ULPS * 2^-23 relative; observed ~1e-10
    np.testing.assert_allclose(new, ref, rtol=FUSED_ULPS * 2.0 ** -23, atol=0)
    assert np.array_equal(new[0, 0], ref[0, 0])  # two surfaces without ties: the same index, the same bits
    f64 = pairwise_chamfer(s, r, S_lengths=sl, R_lengths=rl, **kw)
    assert np.max(np.abs(new - f64) / f64) <= F32_RTOL
    for i in range(len(s)):
        for j in range(len(r)):
            x, y = s[i, :sl[i]], r[j, :rl[j]]
            want = np.sqrt(brute32(x, y)).mean() + np.sqrt(brute32(y, x)).mean()
            assert abs(new[i, j] - want) <= 1e-5 * want, (i, j)
    # sets of other point counts (one build region with two scratch sizes): each entry as built alone
    rs, rls = r[:, :700], np.minimum(rl, 700)
    other = _cpu_chamfer_matrix(s, sl, rs, rls, "3ds2vs", "float32", kernel="keyed_binned")
    alone = _cpu_chamfer_matrix(s[1:2, :sl[1]], sl[1:2], rs[3:4, :rls[3]], rls[3:4], "3ds2vs", "float32",
                                kernel="keyed_binned")
    assert other[1, 3] == alone[0, 0]
    np.testing.assert_allclose(other, _cpu_chamfer_matrix(s, sl, rs, rls, "3ds2vs", "float32", kernel="keyed"),
                               rtol=FUSED_ULPS * 2.0 ** -23, atol=0)
    # threads, layout and padding values do not change a bit
    old = numba.get_num_threads()
    try:
        for th in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(th)
            f = np.asfortranarray(s)
            f[2, 1:] = 1e6  # padding beyond the length is never read
            again = _cpu_chamfer_matrix(f, sl, r, rl, "3ds2vs", "float32", kernel="keyed_binned")
            assert np.array_equal(again, new), th
    finally:
        numba.set_num_threads(old)


def test_far_apart_and_identical_hand_cases():
    # identical clouds: every distance is 0; a cloud and its copy shifted by (0, 3, 4): every distance 5
    x = np.stack([np.arange(64.0), np.zeros(64), np.zeros(64)], 1)
    d = _cpu_chamfer_matrix(np.stack([x, x]), np.array([64, 64]), np.stack([x, x + [0.0, 3.0, 4.0]]),
                            np.array([64, 64]), "3ds2vs", "float32", kernel="keyed_binned")
    np.testing.assert_array_equal(d, [[0.0, 10.0], [0.0, 10.0]])


def test_build_validation_messages():
    good = np.zeros((2, 5, 3))
    with pytest.raises(ValueError, match=r"xpoints must be a \(B, N, 3\) float64 array, got \(2, 5, 2\) float64"):
        build_indices_binned(np.zeros((2, 5, 2)), [5, 5], good, [5, 5], 32)
    with pytest.raises(ValueError, match=r"ypoints must be a \(B, N, 3\) float64 array, got \(2, 5, 3\) float32"):
        build_indices_binned(good, [5, 5], good.astype(np.float32), [5, 5], 32)
    with pytest.raises(ValueError, match=r"xpoints lengths must have shape \(2,\), got \(3,\)"):
        build_indices_binned(good, [5, 5, 5], good, [5, 5], 32)
    with pytest.raises(ValueError, match=r"ypoints lengths must lie in 0..5, got 0..6"):
        build_indices_binned(good, [5, 5], good, [0, 6], 32)
    with pytest.raises(ValueError, match="leaf must be a positive integer, got 0"):
        build_index_binned(good, [5, 5], 0)
