"""Bootstrap intervals (metrics.bootstrap): kernel = naive reference, coverage at the nominal rate, set metrics."""
import numpy as np
import pytest

from gem3d_bench.metrics.bootstrap import (bootstrap_mean_ci, bootstrap_mean_ci_reference, percentile_interval,
                                           set_metric_cis, set_metric_replicates, two_sample_cis)
from gem3d_bench.metrics.sets import mmd


def test_mean_ci_equals_naive_reference_and_is_seeded():
    v = np.random.default_rng(1).normal(size=37)
    a = bootstrap_mean_ci(v, n_boot=300, seed=5)
    b = bootstrap_mean_ci_reference(v, n_boot=300, seed=5)
    assert np.allclose(a, b, rtol=0, atol=1e-12)
    assert a == bootstrap_mean_ci(v, n_boot=300, seed=5)
    assert a != bootstrap_mean_ci(v, n_boot=300, seed=6)
    assert a[0] < v.mean() < a[1]


def test_mean_ci_hand_cases():
    assert bootstrap_mean_ci([2.0, 2.0, 2.0], n_boot=50) == [2.0, 2.0]
    assert bootstrap_mean_ci([np.nan, 3.0], n_boot=20) == [3.0, 3.0]  # NaN dropped like the means
    assert all(np.isnan(bootstrap_mean_ci([np.nan], n_boot=20)))
    assert np.allclose(percentile_interval(np.arange(101.0), 0.9), [5.0, 95.0], atol=1e-9)


def test_mean_ci_covers_the_truth_at_about_the_nominal_rate():
    # known sampling distribution: exponential(1), true mean 1; 300 independent data sets of 60 shapes
    rng = np.random.default_rng(0)
    hits = 0
    trials = 300
    for t in range(trials):
        x = rng.exponential(1.0, size=60)
        lo, hi = bootstrap_mean_ci(x, n_boot=400, seed=t)
        hits += lo <= 1.0 <= hi
    rate = hits / trials
    # percentile intervals under-cover slightly for a skewed law at n = 60 (about 0.93); a broken interval
    # (e.g. the spread of the data instead of the mean, or a 50% interval) lands far outside
    assert 0.88 <= rate <= 0.985, rate


@pytest.mark.parametrize("bad,match", [(0, "n_boot must be a positive integer, got 0"),
                                       (True, "n_boot must be a positive integer, got True")])
def test_bad_replicates(bad, match):
    with pytest.raises(ValueError, match=match):
        bootstrap_mean_ci([1.0, 2.0], n_boot=bad)


def test_values_must_be_1d():
    with pytest.raises(ValueError, match=r"1-D array of per-shape values, got shape \(2, 2\)"):
        bootstrap_mean_ci(np.ones((2, 2)))


def _naive_replicates(sr, ss, rr, n_boot, seed):
    rng = np.random.default_rng(seed)
    out = {"mmd": [], "cov": [], "1nna": []}
    for _ in range(n_boot):
        si = rng.integers(0, sr.shape[0], size=sr.shape[0])
        ri = rng.integers(0, sr.shape[1], size=sr.shape[1])
        sub = sr[np.ix_(si, ri)]
        out["mmd"].append(mmd(sub))
        picked = {ri[int(np.argmin(row))] for row in sub}
        out["cov"].append(np.mean([r in picked for r in ri]))
        correct = 0.0
        for a, own, other_row, ids in ((si, ss, sub, si), (ri, rr, sub.T, ri)):
            for p in range(len(a)):
                best_own = min(own[a[p], a[q]] for q in range(len(a)) if ids[q] != ids[p])
                best_other = other_row[p].min()
                correct += 1.0 if best_own < best_other else (0.5 if best_own == best_other else 0.0)
        out["1nna"].append(correct / (len(si) + len(ri)))
    return {k: np.array(v) for k, v in out.items()}


def test_set_replicates_equal_naive_loops():
    rng = np.random.default_rng(3)
    s, r = rng.random((7, 2)), rng.random((5, 2)) + 0.1
    d = lambda a, b: np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1))  # noqa: E731
    sr, ss, rr = d(s, r), d(s, s), d(r, r)
    fast = set_metric_replicates(sr, ss, rr, n_boot=40, seed=9)
    slow = _naive_replicates(sr, ss, rr, 40, 9)
    for k in ("mmd", "cov", "1nna"):
        assert np.allclose(fast[k], slow[k], atol=1e-12), k


def test_copies_are_not_their_own_neighbours():
    # samples == references exactly: without excluding copies 1-NNA would read 100% on every replicate
    x = np.random.default_rng(0).random((6, 3))
    d = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
    reps = set_metric_replicates(d, d, d, n_boot=200, seed=1)
    assert reps["1nna"].max() < 1.0
    assert np.all(reps["mmd"] >= 0)
    ci = set_metric_cis(d, d, d, suffix="cd", n_boot=200, seed=1)
    assert set(ci) == {"mmd_cd_ci95", "cov_cd_ci95", "1nna_cd_ci95"}
    assert ci["1nna_cd_ci95"][0] <= 0.5


def test_two_sample_cis_dict_statistics_and_failures():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(30, 2)), rng.normal(size=(25, 2)) + 1.0

    def both(x, y):
        return {"dx": float(x.mean() - y.mean()), "dy": float(y.std())}

    def fails(x, y):
        raise ValueError("no")

    ci = two_sample_cis(a, b, {"pair": both, "bad": fails}, n_boot=200, seed=2)
    assert ci["dx_ci95"][0] < a.mean() - b.mean() < ci["dx_ci95"][1]
    assert ci["dy_ci95"][0] < b.std() < ci["dy_ci95"][1]
    assert all(np.isnan(ci["bad_ci95"]))


def test_fid_gram_equals_fid():
    import warnings

    from gem3d_bench.metrics.fid import fid, fid_gram

    rng = np.random.default_rng(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # n <= d: rank-deficient on purpose
        for na, nb, d in ((10, 6, 40), (30, 25, 5)):
            a, b = rng.normal(size=(na, d)), rng.normal(size=(nb, d)) * 1.5 + 0.2
            assert fid_gram(a, b) == pytest.approx(fid(a, b), rel=1e-6)
