"""FID and KID against closed forms and direct implementations."""
import numpy as np
import pytest
from scipy.linalg import sqrtm

from gem3d_bench.metrics import fid, kid


def fid_sqrtm(a, b):
    ma, mb = a.mean(0), b.mean(0)
    ca, cb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    return float(((ma - mb) ** 2).sum() + np.trace(ca + cb - 2 * sqrtm(ca @ cb).real))


def mmd2_loop(x, y):
    k = lambda u, v: (u @ v / len(u) + 1.0) ** 3  # noqa: E731
    m, n = len(x), len(y)
    sxx = sum(k(x[i], x[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    syy = sum(k(y[i], y[j]) for i in range(n) for j in range(n) if i != j) / (n * (n - 1))
    sxy = sum(k(x[i], y[j]) for i in range(m) for j in range(n)) / (m * n)
    return sxx + syy - 2 * sxy


def test_fid_identical_is_zero():
    a = np.random.default_rng(0).normal(size=(200, 8))
    assert fid(a, a) == pytest.approx(0.0, abs=1e-9)


def test_fid_matches_sqrtm_on_sample_statistics():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(300, 6)) @ rng.normal(size=(6, 6))
    b = rng.normal(size=(250, 6)) @ rng.normal(size=(6, 6)) + 0.5
    assert fid(a, b) == pytest.approx(fid_sqrtm(a, b), rel=1e-8)


def test_fid_two_gaussians_closed_form():
    # diagonal covariances commute: FID = |mu_a - mu_b|^2 + sum (sigma_a - sigma_b)^2
    rng = np.random.default_rng(2)
    sa, sb = np.array([1.0, 2.0, 0.5]), np.array([0.5, 1.0, 1.5])
    mu = np.array([1.0, -1.0, 0.0])
    a = rng.normal(size=(200_000, 3)) * sa
    b = rng.normal(size=(200_000, 3)) * sb + mu
    expected = (mu ** 2).sum() + ((sa - sb) ** 2).sum()
    assert fid(a, b) == pytest.approx(expected, rel=0.01)


def test_fid_warns_rank_deficient():
    a = np.random.default_rng(3).normal(size=(5, 8))
    with pytest.warns(RuntimeWarning, match="n <= d"):
        fid(a, a + 1)


def test_kid_full_subsets_equal_direct_estimator():
    rng = np.random.default_rng(4)
    x, y = rng.normal(size=(12, 5)), rng.normal(size=(10, 5)) + 0.3
    with pytest.warns(RuntimeWarning, match="KID subset size 1000 requested but the sets have 12 and 10 rows: "
                                            "used subsets of 10"):
        r = kid(x, y, subsets=3, subset_size=1000, seed=0)
    assert r.subset_size == 10 and r.subsets == 3 and r.subset_size_requested == 1000
    assert r.note == "KID subset size 1000 requested but the sets have 12 and 10 rows: used subsets of 10"
    # subsets of size 10 from y are y itself (order does not matter); x differs per subset
    g = np.random.default_rng(0)
    vals = []
    for _ in range(3):
        xi = x[g.choice(12, 10, replace=False)]
        yi = y[g.choice(10, 10, replace=False)]
        vals.append(mmd2_loop(xi, yi))
    assert r.mean == pytest.approx(np.mean(vals), rel=1e-10)
    assert r.std == pytest.approx(np.std(vals), rel=1e-8, abs=1e-14)


def test_kid_unbiased_near_zero_for_same_distribution():
    rng = np.random.default_rng(5)
    x, y = rng.normal(size=(400, 4)), rng.normal(size=(400, 4))
    same = kid(x, y, subsets=20, subset_size=200, seed=1)
    shifted = kid(x, y + 1.0, subsets=20, subset_size=200, seed=1)
    assert abs(same.mean) < 3 * same.std + 0.05
    assert shifted.mean > 10 * abs(same.mean)


@pytest.mark.parametrize("fn", [fid, lambda a, b: kid(a, b, subsets=2)])
def test_bad_features(fn):
    a = np.zeros((5, 3))
    with pytest.raises(ValueError, match=r"feature dimensions differ: a has shape \(5, 3\), b has shape \(5, 4\)"):
        fn(a, np.zeros((5, 4)))
    bad = a.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="b contains NaN"):
        fn(a, bad)
    with pytest.raises(ValueError, match=r"a needs at least 2 rows \(shapes\), got shape \(1, 3\)"):
        fn(a[:1], a)
    with pytest.raises(ValueError, match="2-D feature array"):
        fn(np.zeros(5), a)


def test_kid_strict_refuses_small_sets_and_full_size_sets_are_silent():
    import warnings

    rng = np.random.default_rng(6)
    x, y = rng.normal(size=(12, 5)), rng.normal(size=(10, 5))
    with pytest.raises(ValueError, match=r"KID subset_size 11 is larger than the sets \(a has 12 rows, b has 10; "
                                         r"at most 10 is possible\)"):
        kid(x, y, subsets=2, subset_size=11, strict=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # subset size <= both sets: nothing to warn about
        r = kid(x, y, subsets=2, subset_size=10, strict=True)
    assert r.subset_size == r.subset_size_requested == 10 and r.note is None
