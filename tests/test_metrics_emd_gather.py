"""The gathered approximate-EMD kernel (issue #24) against the previous kernel and the numpy transcription.

``emd_gather.approx_match_cost_gathered`` serves every public approximate EMD; ``emd.approx_match_cost``
(the previous kernel) stays as its reference. The two differ only in the order of float64 sums, so they
agree to ``GATHER_RTOL``; every result must be independent of memory layout, batch position and threads.
"""
from __future__ import annotations

import numpy as np
import pytest

from gem3d_bench.metrics import earth_movers_distance, emd_approx_pair, pairwise_emd
from gem3d_bench.metrics.emd import emd_approx_pair_previous
from gem3d_bench.metrics.emd_gather import GATHER_RTOL
from gem3d_bench.metrics.reference import numpy_approxmatch

from emd_cases import emd_cases, surface


@pytest.mark.parametrize("name,x,y", list(emd_cases()), ids=[c[0] for c in emd_cases()])
def test_gathered_matches_previous_kernel_and_numpy(name, x, y):
    new, old = emd_approx_pair(x, y), emd_approx_pair_previous(x, y)
    assert new == pytest.approx(old, rel=GATHER_RTOL, abs=1e-300), name
    if len(x) * len(y) <= 300 * 300:
        # float32 square roots in the cost: relative error < 6e-8 (emd module docstring)
        assert new == pytest.approx(numpy_approxmatch(x, y), rel=1e-7), name


def test_hand_computed_single_points():
    # one point each, 0.1 apart (q = 0.01): level -16384 is cut off (lambda q = -163.84), level -4096 moves
    # ~1.6e-9 of the mass, level -1024 (w = e^-10.24 = 3.6e-5 against the 1e-9 guard) all but ~3e-5 of the
    # rest, the flatter levels nearly all that remains: the cost is the moved mass (<= 1) times 0.1
    # (the float32 square root of 0.01 is 0.1 to 1.5e-8 relative)
    x, y = np.zeros((1, 3)), np.array([[0.1, 0.0, 0.0]])
    got = emd_approx_pair(x, y)
    assert got == pytest.approx(numpy_approxmatch(x, y), rel=1e-7)
    assert 0.1 * (1 - 1e-6) < got <= 0.1 * (1 + 2e-8)


def test_independent_of_layout_batch_position_and_threads():
    rng = np.random.default_rng(7)
    x, y = surface(rng, "torus", 500), surface(rng, "ellipsoid", 450)
    ref = emd_approx_pair(x, y)
    assert emd_approx_pair(np.asfortranarray(x), np.asfortranarray(y)) == ref
    big = np.zeros((1000, 6))
    big[::2, ::2] = x
    assert emd_approx_pair(big[::2, ::2], y) == ref  # a non-contiguous view
    X = np.stack([rng.random((500, 3)), x, rng.random((500, 3))])
    Y = np.zeros((3, 500, 3))
    Y[:, :450] = y
    Y[0] = rng.random((500, 3))
    got = earth_movers_distance(X, Y, method="approx", y_lengths=np.array([500, 450, 450]))
    assert got[1] == ref  # batch position and padding
    S = np.stack([rng.random((500, 3)), x])
    R = np.full((3, 450, 3), 0.0)
    R[0], R[1], R[2] = rng.random((450, 3)), y, rng.random((450, 3))
    D2 = pairwise_emd(S, R, method="approx", n_threads=2)
    D1 = pairwise_emd(S, R, method="approx", n_threads=1)
    assert np.array_equal(D1, D2) and D2[1, 1] == ref


@pytest.mark.parametrize("gap", [0, 1, 16])
def test_row_kernels_do_not_depend_on_buffer_addresses(gap):
    """Sums only in loops that load (emd._row_sum): adjacent buffers must give the far-apart bits."""
    from gem3d_bench.metrics.emd_gather import _row_sums, _weights

    nl = 53

    def run(g):
        rng = np.random.default_rng(3)
        buf = np.zeros(8 * (nl + g))
        g0, g1, g2, grem, grat, e, prev, gcol = (buf[i * (nl + g): i * (nl + g) + nl] for i in range(8))
        for a in (g0, g1, g2):
            a[:] = rng.normal(size=nl) * 0.1
        grem[:], grat[:], prev[:] = np.linspace(0.5, 1.5, nl), np.linspace(0.2, 0.9, nl), np.linspace(0, 1, nl)
        _weights(0.01, -0.02, 0.03, g0, g1, g2, nl, -16.0, e, prev, 0.7, gcol)
        s, t, c = _row_sums(0.01, -0.02, 0.03, g0, g1, g2, nl, -64.0, e, grem, grat)
        return np.concatenate([e, gcol, [s, t, c]])

    far = run(100_000)
    assert np.array_equal(run(gap), far)


def test_pairwise_uses_the_gathered_kernel():
    from gem3d_bench.metrics.chamfer import build_index
    from gem3d_bench.metrics.emd_gather import GATHER_LEAF_SIZE, approx_match_cost_gathered

    rng = np.random.default_rng(11)
    S, R = rng.random((2, 200, 3)), rng.random((3, 180, 3))
    xi = build_index(S[:1], np.array([200]), GATHER_LEAF_SIZE)
    yi = build_index(R[:1], np.array([180]), GATHER_LEAF_SIZE)
    cost, moved = approx_match_cost_gathered(xi.pts[0], xi.start[0], xi.nleaf[0], xi.box[0], 200,
                                             yi.pts[0], yi.start[0], yi.nleaf[0], yi.box[0], 180)
    assert emd_approx_pair(S[0], R[0]) == cost / 200 and 0.99 * 200 < moved <= 200 * (1 + 1e-12)
    D = pairwise_emd(S, R, method="approx")
    for i in range(2):
        for j in range(3):
            assert D[i, j] == emd_approx_pair(S[i], R[j])
            assert D[i, j] == pytest.approx(emd_approx_pair_previous(S[i], R[j]), rel=GATHER_RTOL)
