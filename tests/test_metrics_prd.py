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


# --- the reference protocol: scikit-learn MiniBatchKMeans, balance check, reported clustering ----------

def blobs(rng, n, center, d=4):
    return center + rng.normal(size=(n, d))


def reference_prd(eval_data, ref_data, seeds, num_clusters=20, num_angles=1001, beta=8.0):
    """Sajjadi et al.'s protocol written out: per run MiniBatchKMeans(n_init=10) on the union, density
    histograms, the PRD curve of each run, the curves averaged, then max F_beta and max F_{1/beta}."""
    from sklearn.cluster import MiniBatchKMeans
    from threadpoolctl import threadpool_limits

    union = np.vstack([eval_data, ref_data])
    angles = np.linspace(1e-10, np.pi / 2 - 1e-10, num_angles)
    slopes = np.tan(angles)
    precisions, recalls = [], []
    for s in seeds:
        with threadpool_limits(limits=1):  # speed only: labels do not depend on threads
            labels = MiniBatchKMeans(n_clusters=num_clusters, n_init=10, random_state=s).fit(union).labels_
        ev = np.histogram(labels[:len(eval_data)], bins=num_clusters, range=[0, num_clusters], density=True)[0]
        rf = np.histogram(labels[len(eval_data):], bins=num_clusters, range=[0, num_clusters], density=True)[0]
        prec = np.array([np.minimum(rf * t, ev).sum() for t in slopes])
        precisions.append(np.clip(prec, 0, 1))
        recalls.append(np.clip(prec / slopes, 0, 1))
    p, r = np.mean(precisions, axis=0), np.mean(recalls, axis=0)

    def fmax(b):
        return max((1 + b * b) * pi * ri / (b * b * pi + ri + 1e-10) for pi, ri in zip(p, r))

    return fmax(1 / beta), fmax(beta)  # (precision-like, recall-like)


def test_prd_equals_the_reference_protocol_with_the_same_kmeans_seeds():
    rng = np.random.default_rng(3)
    refs = np.concatenate([blobs(rng, 30, c) for c in (0.0, 6.0, 12.0)])
    samples = np.concatenate([blobs(rng, 45, c) for c in (0.0, 6.0)])  # the mode at 12 is dropped
    got = prd(samples, refs, num_runs=3, seed=11)
    seeds = [int(s) for s in np.random.default_rng(11).integers(2**31 - 1, size=3)]
    want = reference_prd(samples, refs, seeds)
    assert (got.precision, got.recall) == pytest.approx(want, abs=1e-12)
    assert got.recall < 0.9  # the third mode has no sample: the number compared is not a trivial 1


def test_prd_identical_and_disjoint_blobs():
    rng = np.random.default_rng(0)
    two = np.concatenate([blobs(rng, 40, 0.0), blobs(rng, 40, 50.0)])
    same = prd(two, two.copy(), seed=0)
    # identical sets: every cluster holds the same share of both, the curve passes through (1, 1)
    assert same.precision == pytest.approx(1.0, abs=1e-6) and same.recall == pytest.approx(1.0, abs=1e-6)
    assert same.note is None and (same.num_samples, same.num_refs) == (80, 80)
    far = prd(blobs(rng, 80, 0.0), blobs(rng, 80, 100.0), seed=0)
    # no cluster is shared by the two sets: the curve is 0 everywhere
    assert far.precision == pytest.approx(0.0, abs=1e-9) and far.recall == pytest.approx(0.0, abs=1e-9)


def test_prd_reports_the_clustering_that_ran():
    import sklearn

    rng = np.random.default_rng(1)
    r = prd(blobs(rng, 30, 0.0), blobs(rng, 30, 0.5), num_runs=2, seed=5)
    assert r.clustering.startswith("sklearn.cluster.MiniBatchKMeans(n_clusters=20, n_init=10, batch_size=")
    assert r.clustering.endswith(f"scikit-learn {sklearn.__version__}")
    assert r.num_clusters == 20 and r.num_runs == 2
    x, y = blobs(rng, 30, 0.0), blobs(rng, 30, 0.5)
    a, b = prd(x, y, num_runs=2, seed=5), prd(x, y, num_runs=2, seed=5)
    np.testing.assert_array_equal(a.curve_precision, b.curve_precision)  # explicit seed: reproducible


def test_prd_unequal_sizes_warn_or_refuse():
    rng = np.random.default_rng(2)
    s, r = blobs(rng, 30, 0.0), blobs(rng, 20, 0.0)
    with pytest.warns(RuntimeWarning, match=r"PRD on sets of unequal size: 30 samples and 20 references "
                                           r"\(the reference implementation refuses unequal sets: enforce_balance\)"):
        res = prd(s, r, num_runs=1)
    assert res.note.startswith("PRD on sets of unequal size: 30 samples and 20 references")
    assert (res.num_samples, res.num_refs) == (30, 20)
    with pytest.raises(ValueError, match=r"PRD with enforce_balance=True needs sets of equal size, got 30 samples "
                                         r"and 20 references"):
        prd(s, r, enforce_balance=True)
