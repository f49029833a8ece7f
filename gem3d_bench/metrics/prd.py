"""Generative precision and recall on feature arrays.

* :func:`prd` — precision and recall for distributions (Sajjadi et al., NeurIPS 2018),
  the measure GEM3D reports: cluster the union of both feature sets with k-means,
  compare the two cluster histograms along a fan of slopes λ = tan θ
  (α(λ) = Σ min(λ·P_ref, P_gen), β(λ) = α(λ)/λ), average the curves over runs and
  summarise them as max F_8 (recall-like) and max F_{1/8} (precision-like).
* :func:`improved_precision_recall` — Kynkäänniemi et al., NeurIPS 2019: the share of
  samples inside the union of the references' k-NN balls (precision) and vice versa.
"""
from __future__ import annotations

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


def kmeans(x: np.ndarray, k: int, rng: np.random.Generator, *, n_init: int = 10,
           max_iter: int = 100) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding; x (n, d) float64 → labels (n,) int64 (best of n_init)."""
    n = len(x)
    assert 1 <= k <= n
    sq = (x * x).sum(axis=1)
    best_labels, best_inertia = None, np.inf
    for _ in range(n_init):
        centers = np.empty((k, x.shape[1]))
        centers[0] = x[rng.integers(n)]
        d2 = np.maximum(sq - 2 * x @ centers[0] + centers[0] @ centers[0], 0.0)
        for c in range(1, k):
            tot = d2.sum()
            i = rng.choice(n, p=d2 / tot) if tot > 0 else rng.integers(n)
            centers[c] = x[i]
            d2 = np.minimum(d2, np.maximum(sq - 2 * x @ centers[c] + centers[c] @ centers[c], 0.0))
        labels = np.full(n, -1)
        for _it in range(max_iter):
            dist = sq[:, None] - 2 * x @ centers.T + (centers * centers).sum(axis=1)[None, :]
            new = dist.argmin(axis=1)
            if np.array_equal(new, labels):
                break
            labels = new
            for c in range(k):
                members = labels == c
                if members.any():
                    centers[c] = x[members].mean(axis=0)
                else:  # re-seed an empty cluster at the worst-fit point
                    far = dist[np.arange(n), labels].argmax()
                    centers[c] = x[far]
        inertia = float(np.maximum(dist[np.arange(n), labels], 0).sum())
        if inertia < best_inertia:
            best_inertia, best_labels = inertia, labels.copy()
    return best_labels.astype(np.int64)


def prd(samples, refs, *, num_clusters: int = 20, num_angles: int = 1001, num_runs: int = 10,
        beta: float = 8.0, seed: int | np.random.Generator = 0) -> PRD:
    """Precision and recall for distributions (Sajjadi et al. 2018).

    samples : (n, d) float features of generated shapes; refs : (m, d) float features
    of references (n, m >= 2). Each run clusters the union into ``num_clusters``
    (capped at n + m) with k-means, builds the two normalised histograms and their
    PRD curve; curves are averaged over ``num_runs`` runs.

    Returns :class:`PRD` with precision = max F_{1/β} and recall = max F_β (β = 8).
    """
    x, y = check_feature_pair(samples, refs, names=("samples", "refs"))
    if num_clusters < 1 or num_runs < 1:
        raise ValueError(f"num_clusters and num_runs must be >= 1, got {num_clusters}, {num_runs}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    union = np.concatenate([x, y])
    k = int(min(num_clusters, len(union)))
    ps, rs = [], []
    for _ in range(num_runs):
        labels = kmeans(union, k, rng)
        eval_hist = np.bincount(labels[: len(x)], minlength=k)
        ref_hist = np.bincount(labels[len(x):], minlength=k)
        p, r = prd_curve_from_histograms(ref_hist, eval_hist, num_angles=num_angles)
        ps.append(p)
        rs.append(r)
    p, r = np.mean(ps, axis=0), np.mean(rs, axis=0)
    return PRD(max_f_beta(p, r, 1.0 / beta), max_f_beta(p, r, beta), p, r, k, int(num_runs))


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
