"""MMD / COV / 1-NNA from matrices, and generative_point_metrics with Chamfer and pruned exact EMD."""
import warnings

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from gem3d_bench.metrics import coverage, generative_point_metrics, mmd, one_nna
from gem3d_bench.metrics.generative import (EMDNearestNeighbours, chamfer_self_matrix,
                                            generative_point_metrics_detailed)


# --- naive references --------------------------------------------------------------------------

def mmd_loop(d):
    ns, nr = d.shape
    return sum(min(d[i, j] for i in range(ns)) for j in range(nr)) / nr


def cov_loop(d):
    ns, nr = d.shape
    hit = set()
    for i in range(ns):
        best = min(range(nr), key=lambda j: (d[i, j], j))
        hit.add(best)
    return len(hit) / nr


def nna_loop(d_ss, d_rr, d_sr):
    ns, nr = d_sr.shape
    full = np.block([[d_ss, d_sr], [d_sr.T, d_rr]])
    label = np.r_[np.ones(ns), np.zeros(nr)]
    score = 0.0
    for i in range(ns + nr):
        others = [j for j in range(ns + nr) if j != i]
        m = min(full[i, j] for j in others)
        tied = {label[j] for j in others if full[i, j] == m}
        score += 0.5 if len(tied) == 2 else float(label[i] in tied)
    return score / (ns + nr)


def chamfer_naive(x, y):
    a = cKDTree(y).query(x)[0]
    b = cKDTree(x).query(y)[0]
    return (a ** 2).mean() + (b ** 2).mean()


def emd_naive(x, y):
    c = cdist(x, y)
    r, k = linear_sum_assignment(c)
    return c[r, k].mean()


def sym(rng, n):
    a = rng.random((n, n))
    a = a + a.T
    np.fill_diagonal(a, 0)
    return a


# --- matrices -------------------------------------------------------------------------------------

def test_against_loops_random():
    rng = np.random.default_rng(0)
    for ns, nr in [(7, 3), (4, 9), (12, 12)]:
        d_sr, d_ss, d_rr = rng.random((ns, nr)), sym(rng, ns), sym(rng, nr)
        assert mmd(d_sr) == pytest.approx(mmd_loop(d_sr))
        assert coverage(d_sr) == pytest.approx(cov_loop(d_sr))
        res = one_nna(d_ss, d_rr, d_sr)
        assert res.accuracy == pytest.approx(nna_loop(d_ss, d_rr, d_sr))
        assert res.accuracy == pytest.approx((res.accuracy_samples * ns + res.accuracy_refs * nr) / (ns + nr))


def test_against_loops_with_ties():
    rng = np.random.default_rng(1)
    d_sr = rng.integers(0, 3, (8, 5)).astype(float)
    d_ss = np.triu(rng.integers(0, 3, (8, 8)), 1).astype(float)
    d_rr = np.triu(rng.integers(0, 3, (5, 5)), 1).astype(float)
    d_ss, d_rr = d_ss + d_ss.T, d_rr + d_rr.T
    assert coverage(d_sr) == pytest.approx(cov_loop(d_sr))
    assert one_nna(d_ss, d_rr, d_sr).accuracy == pytest.approx(nna_loop(d_ss, d_rr, d_sr))


def test_rows_are_samples_pinned():
    # 1-D: references at 0 and 10, samples crowd near 0
    s, r = np.array([0.0, 0.1, 0.2]), np.array([0.0, 10.0])
    d_sr = np.abs(s[:, None] - r[None, :])
    assert mmd(d_sr) == pytest.approx(4.9)  # ref 10's closest sample is 0.2
    assert coverage(d_sr) == pytest.approx(0.5)  # every sample's nearest reference is 0
    # the transposed (swapped) call gives a different, wrong answer
    assert mmd(d_sr.T) == pytest.approx(0.1)
    assert coverage(d_sr.T) == pytest.approx(2 / 3)


def test_samples_equal_references():
    rng = np.random.default_rng(2)
    x = rng.random((6, 3))
    d = cdist(x, x)
    assert mmd(d) == 0.0
    assert coverage(d) == 1.0
    assert one_nna(d, d, d).accuracy == 0.0  # memorised: every point's 1-NN is its copy in the other set
    x2 = np.concatenate([x, x])  # duplicated sets: each shape twice on both sides
    d2 = cdist(x2, x2)
    res = one_nna(d2, d2, d2)
    assert res.accuracy == 0.5 and res.accuracy_samples == 0.5 and res.accuracy_refs == 0.5


def test_one_nna_separated_and_mixed():
    s = np.array([0.0, 1.0, 2.0])
    r = np.array([100.0, 101.0, 102.0])
    f = lambda a, b: np.abs(a[:, None] - b[None, :])  # noqa: E731
    assert one_nna(f(s, s), f(r, r), f(s, r)).accuracy == 1.0
    # interleaved: each point's nearest neighbour is in the other set
    s, r = np.array([0.0, 10.0, 20.0]), np.array([1.0, 11.0, 21.0])
    assert one_nna(f(s, s), f(r, r), f(s, r)).accuracy == 0.0


def test_one_nna_iid_near_half():
    rng = np.random.default_rng(3)
    s, r = rng.normal(size=(300, 2)), rng.normal(size=(300, 2))
    acc = one_nna(cdist(s, s), cdist(r, r), cdist(s, r)).accuracy
    assert 0.4 < acc < 0.6


def test_bad_matrices():
    with pytest.raises(ValueError, match=r"d_sr must be a 2-D"):
        mmd(np.zeros(3))
    with pytest.raises(ValueError, match="d_sr contains NaN"):
        coverage(np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError, match=r"d_ss must have 2 rows, got shape \(3, 3\)"):
        one_nna(np.zeros((3, 3)), np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="at least 2 rows"):
        one_nna(np.zeros((1, 1)), np.zeros((2, 2)), np.zeros((1, 2)))


# --- generative_point_metrics ---------------------------------------------------------------------

def clouds(rng, b, n, spread=1.0):
    base = rng.normal(size=(b, 1, 3)) * spread
    return base + rng.normal(size=(b, n, 3)) * rng.uniform(0.5, 1.5, size=(b, 1, 3))


def test_chamfer_metrics_match_naive():
    rng = np.random.default_rng(4)
    s, r = clouds(rng, 6, 40), clouds(rng, 4, 50)
    d_sr = np.array([[chamfer_naive(a, b) for b in r] for a in s])
    d_ss = np.array([[chamfer_naive(a, b) for b in s] for a in s])
    d_rr = np.array([[chamfer_naive(a, b) for b in r] for a in r])
    np.testing.assert_allclose(chamfer_self_matrix(s, "pointflow", block=4), d_ss, rtol=1e-9, atol=1e-12)
    m = generative_point_metrics(s, r, chamfer="pointflow", emd=None)
    assert m["mmd_cd"] == pytest.approx(mmd_loop(d_sr), rel=1e-9)
    assert m["cov_cd"] == pytest.approx(cov_loop(d_sr))
    assert m["1nna_cd"] == pytest.approx(nna_loop(d_ss, d_rr, d_sr))
    assert set(m) == {"mmd_cd", "cov_cd", "1nna_cd"}


@pytest.mark.parametrize("seed", [5, 6])
def test_pruned_exact_emd_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    r = clouds(rng, 8, 48, spread=2.0)
    s = np.concatenate([r[rng.choice(8, 6)] + rng.normal(0, 0.05, (6, 48, 3)), clouds(rng, 6, 48, 2.0)])
    s[0] = r[3]  # an exact copy: ties at distance 0 must be handled like the matrix
    d_sr = np.array([[emd_naive(a, b) for b in r] for a in s])
    d_ss = np.array([[emd_naive(a, b) for b in s] for a in s])
    d_rr = np.array([[emd_naive(a, b) for b in r] for a in r])
    res = generative_point_metrics_detailed(s, r, chamfer=None, emd="exact")
    assert res.metrics["mmd_emd"] == pytest.approx(mmd_loop(d_sr), rel=1e-9)
    assert res.metrics["cov_emd"] == pytest.approx(cov_loop(d_sr))
    assert res.metrics["1nna_emd"] == pytest.approx(nna_loop(d_ss, d_rr, d_sr))
    info = res.details["emd"]
    assert info["pairs_total"] == 12 * 8 + 12 * 11 // 2 + 8 * 7 // 2
    assert 0 < info["fraction_solved"] < 0.6  # the bounds prune most pairs
    brute = generative_point_metrics_detailed(s, r, chamfer=None, emd="exact", emd_search="brute")
    assert brute.metrics == pytest.approx(res.metrics)


def test_emd_lower_bounds_hold():
    rng = np.random.default_rng(7)
    x = clouds(rng, 10, 32)
    nn = EMDNearestNeighbours(x, emd_naive)
    for i in range(10):
        lb = nn.cheap_bounds(i, np.arange(10))
        for j in range(10):
            if i != j:
                e = emd_naive(x[i], x[j])
                assert lb[j] <= e + 1e-12
                assert nn.nn_bound(i, j) <= e + 1e-12


def test_generative_bad_input():
    rng = np.random.default_rng(8)
    s, r = clouds(rng, 3, 16), clouds(rng, 3, 20)
    with pytest.raises(ValueError, match="EMD needs equal point counts: samples have 16 .* refs have 20"):
        generative_point_metrics(s, r, emd="exact")
    with pytest.raises(ValueError, match=r"samples needs at least 2 clouds, got shape \(1, 16, 3\)"):
        generative_point_metrics(s[:1], r, emd=None)
    bad = s.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="samples contains NaN"):
        generative_point_metrics(bad, r, emd=None)
    with pytest.raises(ValueError, match="chamfer must be one of"):
        generative_point_metrics(s, r, chamfer="l2", emd=None)


def test_pruned_approx_emd_equals_brute_force():
    # unit-cube-sized shapes: Fan et al.'s matcher then moves all mass and stays above W1, so the
    # bounds hold (for far-apart clouds it leaves mass unmatched; see the fallback test below)
    rng = np.random.default_rng(9)
    r = clouds(rng, 6, 40, spread=2.0) * 0.1
    s = np.concatenate([r[:3] + rng.normal(0, 0.005, (3, 40, 3)), clouds(rng, 5, 40, 2.0) * 0.1])
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        pruned = generative_point_metrics_detailed(s, r, chamfer=None, emd="approx")
    assert pruned.details["emd"]["search"] == "pruned"
    brute = generative_point_metrics_detailed(s, r, chamfer=None, emd="approx", emd_search="brute")
    assert pruned.metrics == pytest.approx(brute.metrics)
    assert brute.details["emd"]["fraction_solved"] == 1.0


def test_bounds_violation_falls_back_to_brute_force(monkeypatch):
    import gem3d_bench.metrics.generative as gen

    rng = np.random.default_rng(10)
    s, r = clouds(rng, 5, 24), clouds(rng, 4, 24)
    half = lambda a, b: 0.1 * emd_naive(a, b)  # noqa: E731 - far below the W1 lower bounds
    monkeypatch.setattr(gen, "emd_pair_function", lambda method: (half, "test"))
    with pytest.warns(RuntimeWarning, match="violate W1 lower bounds"):
        res = gen.generative_point_metrics_detailed(s, r, chamfer=None, emd="exact")
    d_sr = np.array([[half(a, b) for b in r] for a in s])
    assert res.metrics["mmd_emd"] == pytest.approx(mmd_loop(d_sr))
    assert res.details["emd"]["search"] == "brute (bounds violated)"
