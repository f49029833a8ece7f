"""Approx-EMD set metrics in PointFlow's argument order (issue #12 item 9).

Fan et al.'s matcher is not symmetric; PointFlow's ``compute_all_metrics`` evaluates
``match(ref_i, sample_j)`` for the cross matrix and the full self matrices (both orders). The
reference below is that code's EMD part written out (``_pairwise_EMD_CD_``, ``lgan_mmd_cov``,
``knn`` with k = 1), with the toolkit's matcher as its kernel.
"""
import numpy as np
import pytest

from gem3d_bench.metrics.emd import emd_approx_pair
from gem3d_bench.metrics.generative import emd_full_matrices, generative_point_metrics_detailed


def pointflow_emd_metrics(sample: np.ndarray, ref: np.ndarray, match) -> dict:
    """PointFlow's formulas: sample (|S|, N, 3), ref (|R|, N, 3) → {mmd_emd, cov_emd, 1nna_emd}."""
    ns, nr = len(sample), len(ref)
    m_rs = np.array([[match(ref[i], sample[j]) for j in range(ns)] for i in range(nr)])  # (ref, sample)
    m_rr = np.array([[match(ref[i], ref[j]) for j in range(nr)] for i in range(nr)])
    m_ss = np.array([[match(sample[i], sample[j]) for j in range(ns)] for i in range(ns)])
    all_dist = m_rs.T  # lgan_mmd_cov(M_rs.t()): (N_sample, N_ref)
    mmd = all_dist.min(axis=0).mean()
    cov = np.unique(all_dist.argmin(axis=1)).size / nr
    label = np.concatenate([np.ones(nr), np.zeros(ns)])  # knn(M_rr, M_rs, M_ss, k=1)
    m = np.block([[m_rr, m_rs], [m_rs.T, m_ss]]) + np.diag(np.full(nr + ns, np.inf))
    idx = m.argmin(axis=0)  # topk(1, dim=0, largest=False): each column's nearest row
    pred = (label[idx] >= 0.5).astype(float)
    return {"mmd_emd": float(mmd), "cov_emd": float(cov), "1nna_emd": float((label == pred).mean())}


def triangle_emd_metrics(sample: np.ndarray, ref: np.ndarray, match) -> dict:
    """The earlier variant: match(sample, ref), one triangle of each self matrix (i < j) mirrored."""
    d_sr = np.array([[match(a, b) for b in ref] for a in sample])

    def own(x):
        d = np.full((len(x), len(x)), np.inf)
        for i in range(len(x)):
            for j in range(i + 1, len(x)):
                d[i, j] = d[j, i] = match(x[i], x[j])
        return d.min(axis=1)

    ss, rr = own(sample), own(ref)
    correct = np.concatenate([ss < d_sr.min(axis=1), rr < d_sr.min(axis=0)])
    return {"mmd_emd": float(d_sr.min(axis=0).mean()), "cov_emd": float(np.unique(d_sr.argmin(1)).size / len(ref)),
            "1nna_emd": float(correct.mean())}


@pytest.fixture(scope="module")
def clouds():
    # unit-frame sized shapes (the matcher then moves all mass, so the pruning bounds hold)
    rng = np.random.default_rng(12)
    scale = np.array([0.35, 0.2, 0.1])
    r = rng.normal(size=(7, 48, 3)) * scale * rng.uniform(0.6, 1.4, (7, 1, 3))
    s = np.concatenate([r[:4] + rng.normal(0, 0.02, (4, 48, 3)),
                        rng.normal(size=(6, 48, 3)) * scale * rng.uniform(0.6, 1.4, (6, 1, 3))])
    return s, r


def match(a, b):
    return float(emd_approx_pair(a, b))


def test_matcher_is_not_symmetric(clouds):
    s, r = clouds
    rel = max(abs(match(a, b) - match(b, a)) / match(a, b) for a in s for b in r)
    assert rel > 1e-4  # else argument order would not matter and the tests below could not fail


def test_default_order_equals_pointflow_formulas(clouds):
    s, r = clouds
    ref = pointflow_emd_metrics(s, r, match)
    for search in ("pruned", "brute"):
        res = generative_point_metrics_detailed(s, r, chamfer=None, emd="approx", emd_search=search)
        assert res.details["emd"]["order"] == "pointflow" and res.details["emd"]["search"] == search
        for k, v in ref.items():
            assert res.metrics[k] == pytest.approx(v, rel=1e-12, abs=1e-15), (search, k)
    full = res.details["emd"]
    assert full["pairs_total"] == 10 * 7 + 10 * 9 + 7 * 6  # the self matrices in both orders
    legacy = triangle_emd_metrics(s, r, match)
    assert legacy["mmd_emd"] != pytest.approx(ref["mmd_emd"], rel=1e-6)  # the two orders do differ here


def test_named_variant_keeps_the_earlier_order(clouds):
    s, r = clouds
    ref = triangle_emd_metrics(s, r, match)
    for search in ("pruned", "brute"):
        res = generative_point_metrics_detailed(s, r, chamfer=None, emd="approx", emd_search=search,
                                                emd_order="sample_ref_triangle")
        for k, v in ref.items():
            assert res.metrics[k] == pytest.approx(v, rel=1e-12, abs=1e-15), (search, k)
    assert res.details["emd"]["pairs_total"] == 10 * 7 + 10 * 9 // 2 + 7 * 6 // 2
    with pytest.raises(ValueError, match="emd_order must be one of pointflow, sample_ref_triangle, got 'ref_sample'"):
        generative_point_metrics_detailed(s, r, chamfer=None, emd="approx", emd_order="ref_sample")


def test_full_matrices_orientation(clouds):
    s, r = clouds
    m = emd_full_matrices(s[:3], r[:2], match)
    # up to the last bits: one full-suite run saw the matcher differ by one ulp between two calls on the same arrays
    assert m["sr"][1, 0] == pytest.approx(match(r[0], s[1]), rel=1e-12)  # rows are the queries: sample 1 to ref 0
    assert m["ss"][2, 0] == pytest.approx(match(s[0], s[2]), rel=1e-12)
    assert m["ss"][0, 2] == pytest.approx(match(s[2], s[0]), rel=1e-12)
    assert m["rr"][0, 0] == 0.0
