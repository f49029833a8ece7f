"""Density-aware Chamfer (metrics.dcd) and the normal-aware F-score (metrics.normals), pinned by hand."""
import math

import numpy as np
import pytest

from gem3d_bench.metrics.dcd import density_aware_chamfer, density_aware_chamfer_reference
from gem3d_bench.metrics.normals import normal_fscore


def test_dcd_hand_computed_two_points_against_one():
    x = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    y = np.array([[0.0, 0, 0]])
    # x→y: both pick y0 (crowd 2), frac |x|/|y| = 2 → weight 1: terms 0 and 1 - e^-1 (squared d = 1, alpha 1)
    # y→x: y0 picks x0 (d 0, crowd 1), frac 1/2 → term 1 - 1/2
    want = 0.5 * ((1 - math.exp(-1)) / 2 + 0.5)
    assert float(density_aware_chamfer(x, y, alpha=1.0)) == pytest.approx(want, abs=1e-12)
    assert density_aware_chamfer_reference(x, y, alpha=1.0) == pytest.approx(want, abs=1e-12)


def test_dcd_squared_vs_unsquared_and_lambda():
    x = np.array([[0.0, 0, 0], [2.0, 0, 0]])
    y = np.array([[0.0, 0, 0], [2.0, 0, 0.5]])
    # one-to-one neighbours, crowd 1, frac 1: each direction (0 + 1 - e^{-alpha d}) / 2
    for distance, d in (("squared", 0.25), ("unsquared", 0.5)):
        want = (1 - math.exp(-2.0 * d)) / 2
        got = float(density_aware_chamfer(x, y, alpha=2.0, distance=distance))
        assert got == pytest.approx(want, abs=1e-12), distance
    # n_lambda = 0 removes the density term: crowd no longer matters
    a = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    b = np.array([[0.0, 0, 0], [5.0, 0, 0]])
    got0 = float(density_aware_chamfer(a, b, alpha=1.0, n_lambda=0.0))
    want0 = 0.5 * ((0 + 1 - math.exp(-0.01)) / 2 + (0 + 1 - math.exp(-(4.9 ** 2))) / 2)
    assert got0 == pytest.approx(want0, abs=1e-12)


def test_dcd_identical_is_zero_and_kernel_matches_reference():
    rng = np.random.default_rng(0)
    x = rng.random((50, 3))
    assert float(density_aware_chamfer(x, x)) == pytest.approx(0.0, abs=1e-12)
    y = rng.random((40, 3))
    for kw in ({}, {"alpha": 30.0, "n_lambda": 0.5}, {"distance": "unsquared", "non_reg": True, "alpha": 5.0}):
        assert float(density_aware_chamfer(x, y, **kw)) == pytest.approx(density_aware_chamfer_reference(x, y, **kw),
                                                                           abs=1e-12)
    batched = density_aware_chamfer(np.stack([x[:40], y]), np.stack([y, x[:40]]), alpha=3.0)
    assert batched.shape == (2,)
    assert batched[0] == pytest.approx(density_aware_chamfer_reference(x[:40], y, alpha=3.0), abs=1e-12)


def test_dcd_torch_backend_equals_numba():
    rng = np.random.default_rng(2)
    x, y = rng.random((64, 3)), rng.random((48, 3))
    a = float(density_aware_chamfer(x, y, alpha=20.0))
    b = float(density_aware_chamfer(x, y, alpha=20.0, backend="torch", device="cpu"))
    assert abs(a - b) < 1e-6


@pytest.mark.parametrize("kw,match", [({"alpha": 0}, "alpha must be a positive finite number, got 0"),
                                      ({"n_lambda": -1}, "n_lambda must be a finite number >= 0, got -1"),
                                      ({"distance": "l1"}, "distance must be one of 'squared', 'unsquared', got 'l1'")])
def test_dcd_refusals(kw, match):
    with pytest.raises(ValueError, match=match):
        density_aware_chamfer(np.zeros((2, 3)), np.ones((2, 3)), **kw)


def test_normal_fscore_hand_computed():
    # two x points at the reference points; the first has a matching normal, the second is turned by 60°
    y = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    yn = np.array([[0.0, 0, 1], [0.0, 0, 1]])
    x = y.copy()
    xn = np.array([[0.0, 0, -2], [0.0, math.sin(math.radians(60)), math.cos(math.radians(60))]])  # unoriented
    # precision: x0 agrees (|cos| = 1), x1 at 60° > 30° does not → 1/2; recall the same → F1 1/2
    assert normal_fscore(x, xn, y, yn, threshold=0.1) == pytest.approx(0.5)
    assert normal_fscore(x, xn, y, yn, threshold=0.1, max_angle_deg=61) == pytest.approx(1.0)
    # a point beyond the distance threshold never counts, whatever its normal
    assert normal_fscore(x + [0, 0, 0.2], xn, y, yn, threshold=0.1, max_angle_deg=90) == 0.0
    # zero-length normals never agree
    assert normal_fscore(x, np.zeros_like(xn), y, yn, threshold=0.1, max_angle_deg=90) == 0.0


def test_normal_fscore_refusals():
    with pytest.raises(ValueError, match=r"x_normals must match x, got x_normals shape \(1, 3\)"):
        normal_fscore(np.zeros((2, 3)), np.zeros((1, 3)), np.zeros((2, 3)), np.zeros((2, 3)), threshold=0.1)
    with pytest.raises(ValueError, match="max_angle_deg must be in"):
        normal_fscore(np.zeros((2, 3)), np.ones((2, 3)), np.zeros((2, 3)), np.ones((2, 3)), threshold=0.1,
                      max_angle_deg=120)
