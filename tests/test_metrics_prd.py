"""PRD (Sajjadi et al. 2018) on histograms with known answers, and improved precision/recall."""
import numpy as np
import pytest

from gem3d_bench.metrics import improved_precision_recall, prd
from gem3d_bench.metrics.prd import max_f_beta, prd_curve_from_histograms


def summary(ref, ev):
    p, r = prd_curve_from_histograms(ref, ev)
    return max_f_beta(p, r, 1 / 8), max_f_beta(p, r, 8)


def test_identical_histograms():
    prec, rec = summary([0.2, 0.3, 0.5], [0.2, 0.3, 0.5])
    assert prec == pytest.approx(1.0, abs=1e-3) and rec == pytest.approx(1.0, abs=1e-3)


def test_disjoint_histograms():
    prec, rec = summary([1, 1, 0, 0], [0, 0, 1, 1])
    assert prec == 0.0 and rec == 0.0


def test_half_of_samples_off_support():
    # refs all in bin 0; half of the samples in bin 1: the curve's best point is (alpha, beta) = (0.5, 1)
    prec, rec = summary([1.0, 0.0], [0.5, 0.5])
    f = lambda b, p, r: (1 + b * b) * p * r / (b * b * p + r)  # noqa: E731
    assert prec == pytest.approx(f(1 / 8, 0.5, 1.0), abs=2e-3)  # ~0.504, precision-like
    assert rec == pytest.approx(f(8, 0.5, 1.0), abs=2e-3)  # ~0.985, recall-like
    # and the mirror image: samples cover half of the references' mass -> low recall
    prec2, rec2 = summary([0.5, 0.5], [1.0, 0.0])
    assert prec2 == pytest.approx(rec, abs=2e-3) and rec2 == pytest.approx(prec, abs=2e-3)


def test_curve_formula():
    p, r = prd_curve_from_histograms([0.7, 0.3], [0.4, 0.6], num_angles=11)
    lam = np.tan(np.linspace(1e-10, np.pi / 2 - 1e-10, 11))
    alpha = np.minimum(lam * 0.7, 0.4) + np.minimum(lam * 0.3, 0.6)
    np.testing.assert_allclose(p, np.clip(alpha, 0, 1))
    np.testing.assert_allclose(r, np.clip(alpha / lam, 0, 1))


def test_prd_on_features_mode_dropping():
    rng = np.random.default_rng(0)
    centers = rng.normal(size=(4, 8)) * 20
    refs = np.concatenate([c + rng.normal(size=(50, 8)) for c in centers])
    same = np.concatenate([c + rng.normal(size=(50, 8)) for c in centers])
    dropped = np.concatenate([c + rng.normal(size=(100, 8)) for c in centers[:2]])
    a = prd(same, refs, num_clusters=4, num_runs=3, seed=1)
    b = prd(dropped, refs, num_clusters=4, num_runs=3, seed=1)
    assert a.precision > 0.95 and a.recall > 0.95
    assert b.precision > 0.95 and b.recall < 0.7
    assert a.curve_precision.shape == (1001,)


def test_improved_precision_recall_clusters():
    rng = np.random.default_rng(1)
    c = np.array([[0.0, 0.0], [100.0, 0.0]])
    refs = np.concatenate([c[0] + rng.normal(size=(40, 2)), c[1] + rng.normal(size=(40, 2))])
    one_mode = c[0] + rng.normal(size=(80, 2)) * 0.5
    r = improved_precision_recall(one_mode, refs, k=3)
    assert r.precision == 1.0  # every sample sits in a reference ball
    assert r.recall == pytest.approx(0.5, abs=0.1)  # the far mode has no sample nearby
    off = improved_precision_recall(one_mode + 50.0, refs, k=3)
    assert off.precision == 0.0 and off.recall == 0.0


def test_prd_bad_input():
    with pytest.raises(ValueError, match="feature dimensions differ"):
        prd(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"samples needs at least 4 rows"):
        improved_precision_recall(np.zeros((3, 2)), np.zeros((10, 2)), k=3)
    with pytest.raises(ValueError, match="refs contains NaN"):
        prd(np.zeros((4, 2)), np.full((4, 2), np.nan))
