"""The chamfer_ordered kernels (issue #24) give the index-order kernels' distances bit for bit.

The index-order kernels (``chamfer.nn_pair``, ``chamfer_f32.nn_pair32``) stay as the references;
``pairwise._cpu_chamfer_matrix(previous=True)`` runs them.
"""
from __future__ import annotations

import numpy as np
import pytest

from gem3d_bench.metrics import chamfer_distance, nearest_neighbor, pairwise_chamfer
from gem3d_bench.metrics.chamfer import CONVENTIONS, _batch_sums, build_index
from gem3d_bench.metrics.chamfer_f32 import F32_LEAF_SIZE
from gem3d_bench.metrics.chamfer_ordered import ORDERED_RTOL, nn_pair32_ordered, nn_pair_ordered
from gem3d_bench.metrics.pairwise import _cpu_chamfer_matrix

from chamfer_cases import surface as _surface


def _sets():
    rng = np.random.default_rng(24)
    S = np.stack([_surface(rng, k, 800) for k in ("torus", "ellipsoid", "sphere")])
    R = np.stack([_surface(rng, k, 800) for k in ("sphere", "torus")] + [_surface(rng, "ellipsoid", 800) + 3.0])
    return S, R, np.array([800, 600, 800]), np.array([800, 800, 500])


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_ordered_matrix_is_bit_identical_to_index_order(precision):
    S, R, sl, rl = _sets()
    for conv in CONVENTIONS:
        # float32: the ordered kernel by name (the float32 default is now chamfer_simd's, test_metrics_chamfer_simd)
        new = _cpu_chamfer_matrix(S, sl, R, rl, conv, precision, kernel="ordered")
        if precision == "float64":
            assert np.array_equal(new, pairwise_chamfer(S, R, convention=conv, S_lengths=sl, R_lengths=rl))
        old = _cpu_chamfer_matrix(S, sl, R, rl, conv, precision, previous=True)
        if precision == "float32":
            assert np.array_equal(new, old), conv  # same leaves: the same bits
        else:  # 32- instead of 16-point leaves: the same distances, summed in another order
            np.testing.assert_allclose(new, old, rtol=ORDERED_RTOL, atol=0)


def _brute(x, y):
    return np.concatenate([((x[s:s + 512, None] - y[None]) ** 2).sum(-1).min(1) for s in range(0, len(x), 512)])


def test_ordered_kernels_against_brute_force():
    rng = np.random.default_rng(3)
    x, y = _surface(rng, "torus", 900), _surface(rng, "sphere", 700)  # the sphere has exact ties
    a = _brute(x, y)
    for leaf, f32 in ((16, False), (F32_LEAF_SIZE, True)):
        xi, yi = build_index(x[None], np.array([900]), leaf), build_index(y[None], np.array([700]), leaf)
        lmax = max(xi.box.shape[1], yi.box.shape[1])
        lb, cd, order = np.empty(lmax), np.empty(lmax), np.empty(lmax, np.int64)
        if f32:
            d2 = np.empty(900, np.float32)
            nn_pair32_ordered(xi.pts[0].astype(np.float32), xi.start[0], xi.nleaf[0], xi.box[0], yi.pts[0].astype(
                np.float32), yi.start[0], yi.nleaf[0], yi.boxt[0], yi.boxt[0].astype(np.float32), d2, lb, cd, order)
            np.testing.assert_allclose(d2[np.argsort(xi.perm[0])], a, rtol=1e-6, atol=2e-8)  # float32 coordinates
        else:
            d2 = np.empty(900)
            nn_pair_ordered(xi.pts[0], xi.start[0], xi.nleaf[0], xi.box[0], yi.pts[0], yi.start[0], yi.nleaf[0],
                            yi.boxt[0], d2, lb, cd, order)
            assert np.array_equal(d2[np.argsort(xi.perm[0])], a)  # exact: the brute force's formula


def test_chamfer_distance_uses_ordered_kernel_same_bits():
    S, R, sl, rl = _sets()
    xi, yi = build_index(S, sl), build_index(R, rl)
    old = np.zeros((3, 4))
    _batch_sums(xi.pts, xi.start, xi.nleaf, xi.box, xi.boxt, xi.lengths,
                yi.pts, yi.start, yi.nleaf, yi.box, yi.boxt, yi.lengths, old)
    got = chamfer_distance(S, R, convention="pointflow", x_lengths=sl, y_lengths=rl)
    assert np.array_equal(got, old[:, 0] / sl + old[:, 2] / rl)


def test_ordered_independent_of_layout_and_threads():
    import numba

    S, R, sl, rl = _sets()
    ref = _cpu_chamfer_matrix(S, sl, R, rl, "3ds2vs", "float32", kernel="ordered")
    Sf = np.asfortranarray(S)
    big = np.zeros((3, 1600, 6))
    big[:, ::2, ::2] = R
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    try:  # _cpu_chamfer_matrix takes validated arrays: the layouts go through pairwise_chamfer's validation
        from gem3d_bench.metrics.pairwise import _sets as validated

        sa, sl2, ra, rl2 = validated(Sf, big[:, ::2, ::2], sl, rl)
        got = _cpu_chamfer_matrix(sa, sl2, ra, rl2, "3ds2vs", "float32", kernel="ordered")
    finally:
        numba.set_num_threads(old)
    assert np.array_equal(got, ref)
    # a pair's value does not depend on its position in the matrix
    one = _cpu_chamfer_matrix(S[2:3], np.array([800]), R[1:2], np.array([800]), "3ds2vs", "float32", kernel="ordered")
    assert one[0, 0] == ref[2, 1]


def _nn_previous(x, y, xl, yl):
    """The one-point index kernel (chamfer._batch_nn, the reference of nearest_neighbor's two-point one)."""
    from gem3d_bench.metrics.chamfer import _batch_nn

    xi, yi = build_index(x, xl), build_index(y, yl)
    d2, idx = np.full(x.shape[:2], np.nan), np.full(x.shape[:2], -1, np.int64)
    _batch_nn(xi.pts, xi.start, xi.nleaf, xi.box, xi.lengths, xi.perm, yi.pts, yi.start, yi.nleaf, yi.boxt, yi.perm,
              d2, idx)
    return d2, idx


def test_nearest_neighbor_two_point_block_same_distances_and_indices():
    rng = np.random.default_rng(11)
    # the rounded sphere has duplicate points and exact ties; odd leaf sizes exercise the one-point remainder
    X = np.stack([_surface(rng, "torus", 700), _surface(rng, "sphere", 700), _surface(rng, "ellipsoid", 700)])
    Y = np.stack([_surface(rng, "sphere", 531), _surface(rng, "sphere", 531), np.round(_surface(rng, "torus", 531), 1)])
    xl, yl = np.array([700, 699, 650]), np.array([531, 17, 531])
    d2, idx = nearest_neighbor(X, Y, x_lengths=xl, y_lengths=yl)
    d2_old, idx_old = _nn_previous(X, Y, xl, yl)
    assert np.array_equal(d2, d2_old, equal_nan=True)
    assert np.array_equal(idx, idx_old)
    for b in range(3):  # exact against the brute force; a tie may pick any of the nearest points
        n, m = xl[b], yl[b]
        assert np.array_equal(d2[b, :n], _brute(X[b, :n], Y[b, :m]))
        assert np.array_equal(((X[b, :n] - Y[b, idx[b, :n]]) ** 2).sum(-1), d2[b, :n])
        assert np.isnan(d2[b, n:]).all() and (idx[b, n:] == -1).all()
    ties = (((X[2, :650, None] - Y[2, None, :531]) ** 2).sum(-1) == d2[2, :650, None]).sum(1) > 1
    assert ties.sum() > 20  # the case is about ties


def test_nearest_neighbor_ties_hand_case():
    # one query point, equidistant from four points (two of them duplicates): one leaf, first in leaf order wins
    x = np.array([[0.0, 0.0, 0.0]])
    y = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    d2, idx = nearest_neighbor(x, y)
    assert d2[0] == 1.0 and idx[0] in (1, 2, 3, 4)
    yi = build_index(y[None], np.array([5]))
    first_in_leaf_order = next(int(p) for p in yi.perm[0] if p != 0)
    assert idx[0] == first_in_leaf_order  # the one-point loop's rule, kept: the first one met with a strict <
    assert idx[0] == _nn_previous(x[None], y[None], np.array([1]), np.array([5]))[1][0, 0]


def test_nearest_neighbor_independent_of_layout_batch_position_and_threads():
    import numba

    rng = np.random.default_rng(2)
    X, Y = rng.random((3, 300, 3)), np.round(rng.random((3, 257, 3)), 1)
    d2, idx = nearest_neighbor(X, Y)
    big = np.zeros((3, 514, 6))
    big[:, ::2, ::2] = Y
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        d2b, idxb = nearest_neighbor(np.asfortranarray(X), big[:, ::2, ::2])
    finally:
        numba.set_num_threads(old)
    assert np.array_equal(d2, d2b) and np.array_equal(idx, idxb)
    d2c, idxc = nearest_neighbor(X[1], Y[1])
    assert np.array_equal(d2c, d2[1]) and np.array_equal(idxc, idx[1])
