"""Generative precision and recall on feature arrays.

* :func:`prd` — precision and recall for distributions (Sajjadi et al., NeurIPS 2018),
  the measure GEM3D reports: cluster the union of both feature sets with scikit-learn's
  ``MiniBatchKMeans`` (20 clusters, ``n_init=10``, 10 runs, as the reference code),
  compare the two cluster histograms along a fan of slopes λ = tan θ
  (α(λ) = Σ min(λ·P_ref, P_gen), β(λ) = α(λ)/λ), average the curves over runs and
  summarise them as max F_8 (recall-like) and max F_{1/8} (precision-like).
* :func:`improved_precision_recall` — Kynkäänniemi et al., NeurIPS 2019: the share of
  samples inside the union of the references' k-NN balls (precision) and vice versa.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
from scipy.spatial.distance import cdist

from .fid import check_feature_pair

_EPS = 1e-10


class PRD(NamedTuple):
    precision: float  # max F_{1/beta}
    recall: float  # max F_beta
    curve_precision: np.ndarray  # (num_angles,) float64, averaged over runs
    curve_recall: np.ndarray  # (num_angles,) float64
    num_clusters: int
    num_runs: int
    clustering: str  # estimator, settings and scikit-learn version that ran
    num_samples: int
    num_refs: int
    note: str | None  # set when the two sets differ in size (the reference refuses them)


class IPR(NamedTuple):
    precision: float
    recall: float
    k: int


def prd_curve_from_histograms(ref_hist, eval_hist, *, num_angles: int = 1001) -> tuple[np.ndarray, np.ndarray]:
    """PRD curve of two histograms over the same bins.

    ref_hist, eval_hist : (K,) non-negative, normalised here to sum 1.
    Returns (precision, recall), each (num_angles,) float64 in [0, 1], for slopes
    tan θ with θ evenly spaced in (0, π/2).
    """
    p = np.asarray(ref_hist, dtype=np.float64)
    q = np.asarray(eval_hist, dtype=np.float64)
    if p.ndim != 1 or p.shape != q.shape:
        raise ValueError(f"histograms must be 1-D of equal length, got {p.shape} and {q.shape}")
    if (p < 0).any() or (q < 0).any() or p.sum() <= 0 or q.sum() <= 0:
        raise ValueError("histograms must be non-negative with positive mass")
    if num_angles < 3:
        raise ValueError(f"num_angles must be >= 3, got {num_angles}")
    p, q = p / p.sum(), q / q.sum()
    slopes = np.tan(np.linspace(_EPS, np.pi / 2 - _EPS, num_angles))
    precision = np.minimum(p[None, :] * slopes[:, None], q[None, :]).sum(axis=1)
    recall = precision / slopes
    return np.clip(precision, 0.0, 1.0), np.clip(recall, 0.0, 1.0)


def max_f_beta(precision, recall, beta: float) -> float:
    """max over the curve of F_β = (1+β²) p r / (β² p + r)."""
    p = np.asarray(precision, dtype=np.float64)
    r = np.asarray(recall, dtype=np.float64)
    f = (1 + beta**2) * p * r / (beta**2 * p + r + _EPS)
    return float(f.max())


# The reference code (Sajjadi et al.'s prd_score.compute_prd_from_embedding) clusters with
# MiniBatchKMeans(n_clusters=20, n_init=10) and scikit-learn's other defaults; we pin n_init because
# scikit-learn's own default changed ('auto' = 1 run for k-means++), and seed each run explicitly.
KMEANS_N_INIT = 10


def _minibatch_kmeans_labels(x: np.ndarray, k: int, random_state: int) -> tuple[np.ndarray, str]:
    """x (n, d) float64 → (labels (n,) int64, description of the clustering that ran)."""
    import sklearn
    from sklearn.cluster import MiniBatchKMeans
    from sklearn.exceptions import ConvergenceWarning

    km = MiniBatchKMeans(n_clusters=k, n_init=KMEANS_N_INIT, random_state=random_state)
    with warnings.catch_warnings():
        # duplicate feature rows (identical shapes) leave fewer distinct points than clusters: the
        # histograms are still well defined, so the warning is noise here
        warnings.simplefilter("ignore", ConvergenceWarning)
        labels = km.fit(x).labels_
    desc = (f"sklearn.cluster.MiniBatchKMeans(n_clusters={k}, n_init={KMEANS_N_INIT}, "
            f"batch_size={km.batch_size}), scikit-learn {sklearn.__version__}")
    return np.asarray(labels, dtype=np.int64), desc


def prd(samples, refs, *, num_clusters: int = 20, num_angles: int = 1001, num_runs: int = 10,
        beta: float = 8.0, seed: int | np.random.Generator = 0, enforce_balance: bool = False) -> PRD:
    """Precision and recall for distributions (Sajjadi et al. 2018), with the reference code's clustering.

    samples : (n, d) float features of generated shapes; refs : (m, d) float features
    of references (n, m >= 2). Each run clusters the union into ``num_clusters``
    (capped at n + m) with scikit-learn's ``MiniBatchKMeans`` (``n_init=10``, as the
    reference), builds the two normalised histograms and their PRD curve; curves are
    averaged over ``num_runs`` runs. Run i uses ``random_state`` = the i-th integer drawn
    from ``default_rng(seed)`` (or from ``seed`` when it is a Generator).

    Unequal n and m: the reference refuses them (``enforce_balance``); here they warn
    (RuntimeWarning naming both sizes, and :attr:`PRD.note`) unless ``enforce_balance=True``,
    which raises ValueError.

    Returns :class:`PRD` with precision = max F_{1/β} and recall = max F_β (β = 8) and
    ``clustering`` naming the estimator, its settings and the scikit-learn version.
    """
    x, y = check_feature_pair(samples, refs, names=("samples", "refs"))
    if num_clusters < 1 or num_runs < 1:
        raise ValueError(f"num_clusters and num_runs must be >= 1, got {num_clusters}, {num_runs}")
    note = None
    if len(x) != len(y):
        note = (f"PRD on sets of unequal size: {len(x)} samples and {len(y)} references (the reference "
                "implementation refuses unequal sets: enforce_balance)")
        if enforce_balance:
            raise ValueError(f"PRD with enforce_balance=True needs sets of equal size, got {len(x)} samples "
                             f"and {len(y)} references")
        warnings.warn(note, RuntimeWarning, stacklevel=2)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    union = np.concatenate([x, y])
    k = int(min(num_clusters, len(union)))
    ps, rs = [], []
    desc = ""
    from threadpoolctl import threadpool_limits

    # one thread (OpenMP and BLAS): the sets are small (thousands of rows), and on a busy machine the
    # threads' barriers made a fit up to ~50x slower than single-threaded; the labels do not depend on it
    with threadpool_limits(limits=1):
        for _ in range(num_runs):
            labels, desc = _minibatch_kmeans_labels(union, k, int(rng.integers(2**31 - 1)))
            eval_hist = np.bincount(labels[: len(x)], minlength=k)
            ref_hist = np.bincount(labels[len(x):], minlength=k)
            p, r = prd_curve_from_histograms(ref_hist, eval_hist, num_angles=num_angles)
            ps.append(p)
            rs.append(r)
    p, r = np.mean(ps, axis=0), np.mean(rs, axis=0)
    return PRD(max_f_beta(p, r, 1.0 / beta), max_f_beta(p, r, beta), p, r, k, int(num_runs), desc,
               len(x), len(y), note)


def _kth_nn_radius(x: np.ndarray, k: int, chunk: int = 1024) -> np.ndarray:
    out = np.empty(len(x))
    for s in range(0, len(x), chunk):
        d = cdist(x[s:s + chunk], x)
        # column 0 after partition is the point itself (distance 0); the k-th neighbour is index k
        out[s:s + chunk] = np.partition(d, k, axis=1)[:, k]
    return out


def _inside_any_ball(q: np.ndarray, centers: np.ndarray, radii: np.ndarray, chunk: int = 1024) -> np.ndarray:
    hit = np.empty(len(q), dtype=bool)
    for s in range(0, len(q), chunk):
        d = cdist(q[s:s + chunk], centers)
        hit[s:s + chunk] = (d <= radii[None, :]).any(axis=1)
    return hit


def improved_precision_recall(samples, refs, *, k: int = 3) -> IPR:
    """Improved precision and recall (Kynkäänniemi et al. 2019), Euclidean k-NN manifolds.

    samples : (n, d) float, refs : (m, d) float, with n, m > k.
    precision = share of samples within the k-th-NN radius of at least one reference;
    recall = share of references within the k-th-NN radius of at least one sample.
    """
    x, y = check_feature_pair(samples, refs, names=("samples", "refs"), min_rows=k + 1)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    r_ref = _kth_nn_radius(y, k)
    r_gen = _kth_nn_radius(x, k)
    precision = float(_inside_any_ball(x, y, r_ref).mean())
    recall = float(_inside_any_ball(y, x, r_gen).mean())
    return IPR(precision, recall, int(k))
