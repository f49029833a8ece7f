"""Feature-distribution distances: Fréchet distance (FID) and kernel distance (KID).

Both take feature arrays ``(n, d)`` (one row per shape) and accumulate in float64.
Which extractor produced the features decides what the numbers mean; results are
only comparable between runs with the same extractor id and parameter hash.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np


def check_features(name: str, a, *, min_rows: int = 2) -> np.ndarray:
    """Validate one feature array: (n, d) real, finite, n >= min_rows. Returns float64."""
    x = np.asarray(a)
    if x.ndim != 2:
        raise ValueError(f"{name} must be a 2-D feature array (n, d), got shape {x.shape}")
    if not np.issubdtype(x.dtype, np.number) or np.issubdtype(x.dtype, np.complexfloating):
        raise ValueError(f"{name} must be real-valued, got dtype {x.dtype}")
    if x.shape[0] < min_rows:
        raise ValueError(f"{name} needs at least {min_rows} rows (shapes), got shape {x.shape}")
    if x.shape[1] < 1:
        raise ValueError(f"{name} has no feature dimensions, shape {x.shape}")
    x = x.astype(np.float64, copy=False)
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf ({int((~np.isfinite(x)).sum())} entries)")
    return x


def check_feature_pair(a, b, *, names=("a", "b"), min_rows: int = 2) -> tuple[np.ndarray, np.ndarray]:
    x = check_features(names[0], a, min_rows=min_rows)
    y = check_features(names[1], b, min_rows=min_rows)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"feature dimensions differ: {names[0]} has shape {x.shape}, {names[1]} has shape {y.shape}")
    return x, y


def _psd_sqrt(c: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(c)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def fid(a, b) -> float:
    """Fréchet distance between Gaussians fitted to two feature sets.

    a : (na, d) float, b : (nb, d) float; na, nb >= 2.

    Returns ‖μa−μb‖² + tr Σa + tr Σb − 2 tr (Σa Σb)^{1/2} (float, >= 0), with unbiased
    covariances. The trace term is Σ √λ over the eigenvalues λ of Σa Σb, taken
    from the similar symmetric matrix Σa^{1/2} Σb Σa^{1/2} (real, >= 0) instead of a
    general ``sqrtm``. Warns when n <= d (rank-deficient covariance estimates).
    """
    x, y = check_feature_pair(a, b)
    d = x.shape[1]
    if min(len(x), len(y)) <= d:
        warnings.warn(f"FID with {len(x)} and {len(y)} samples of {d}-D features: n <= d, the covariance "
                      "estimates are rank-deficient and FID is biased", RuntimeWarning, stacklevel=2)
    mu_a, mu_b = x.mean(axis=0), y.mean(axis=0)
    ca = np.atleast_2d(np.cov(x, rowvar=False))
    cb = np.atleast_2d(np.cov(y, rowvar=False))
    sa = _psd_sqrt(ca)
    m = sa @ cb @ sa
    lam = np.linalg.eigvalsh((m + m.T) * 0.5)
    tr_sqrt = float(np.sqrt(np.clip(lam, 0.0, None)).sum())
    val = float(((mu_a - mu_b) ** 2).sum() + np.trace(ca) + np.trace(cb) - 2.0 * tr_sqrt)
    return max(val, 0.0)  # round-off can push identical sets a hair below zero


def fid_gram(a, b) -> float:
    """:func:`fid` computed from the samples instead of the d x d covariances (the same value).

    a : (na, d) float, b : (nb, d) float; na, nb >= 2. With centred rows A, B, Σa = AᵀA / (na − 1) and
    Σb = BᵀB / (nb − 1), the non-zero eigenvalues of Σa Σb are the squared singular values of A Bᵀ divided
    by (na − 1)(nb − 1), so tr (Σa Σb)^{1/2} = ‖A Bᵀ‖_* / √((na − 1)(nb − 1)) (nuclear norm of an na x nb
    matrix): O(na nb d) instead of O(d³), for the bootstrap replicates of small sets in high dimension.
    Returns float >= 0.
    """
    x, y = check_feature_pair(a, b)
    xa, ya = x - x.mean(axis=0), y - y.mean(axis=0)
    na, nb = len(x) - 1, len(y) - 1
    nuc = float(np.linalg.svd(xa @ ya.T, compute_uv=False).sum())
    val = float(((x.mean(axis=0) - y.mean(axis=0)) ** 2).sum() + (xa * xa).sum() / na + (ya * ya).sum() / nb
                - 2.0 * nuc / np.sqrt(na * nb))
    return max(val, 0.0)


class KID(NamedTuple):
    mean: float
    std: float
    subset_size: int  # rows per subset actually used: min(requested, na, nb)
    subsets: int
    subset_size_requested: int
    note: str | None  # set when a set was smaller than the requested subset size


def polynomial_kernel(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """k(x, y) = (xᵀy / d + 1)³ for rows of x (n, d) and y (m, d) → (n, m) float64."""
    d = x.shape[1]
    return (x @ y.T / d + 1.0) ** 3


def mmd2_unbiased(x: np.ndarray, y: np.ndarray) -> float:
    """Unbiased MMD² estimate with :func:`polynomial_kernel`; x (m, d), y (n, d), m, n >= 2."""
    m, n = len(x), len(y)
    kxx = polynomial_kernel(x, x)
    kyy = polynomial_kernel(y, y)
    kxy = polynomial_kernel(x, y)
    sxx = (kxx.sum() - np.trace(kxx)) / (m * (m - 1))
    syy = (kyy.sum() - np.trace(kyy)) / (n * (n - 1))
    return float(sxx + syy - 2.0 * kxy.mean())


def kid(a, b, *, subsets: int = 100, subset_size: int = 1000, seed: int | np.random.Generator = 0,
        strict: bool = False) -> KID:
    """Kernel (Inception) distance: unbiased MMD² with the cubic kernel, averaged over subsets.

    a : (na, d) float, b : (nb, d) float; na, nb >= 2
    subsets : number of random subsets; subset_size : rows per subset requested. Each subset
    draws rows without replacement from a and from b independently.
    When na or nb < subset_size, the subset size used is min(na, nb): a RuntimeWarning names the
    sizes and :attr:`KID.note` records it; ``strict=True`` raises ValueError instead (as
    torch-fidelity does), since KID at another subset size is not the same estimate.

    Returns :class:`KID` (mean, std over subsets, subset size used, subsets, subset size requested, note).
    """
    x, y = check_feature_pair(a, b)
    if subsets < 1:
        raise ValueError(f"subsets must be >= 1, got {subsets}")
    if subset_size < 2:
        raise ValueError(f"subset_size must be >= 2, got {subset_size}")
    m = int(min(subset_size, len(x), len(y)))
    note = None
    if m < subset_size:
        if strict:
            raise ValueError(f"KID subset_size {subset_size} is larger than the sets (a has {len(x)} rows, b has "
                             f"{len(y)}; at most {m} is possible)")
        note = (f"KID subset size {subset_size} requested but the sets have {len(x)} and {len(y)} rows: "
                f"used subsets of {m}")
        warnings.warn(note, RuntimeWarning, stacklevel=2)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    vals = np.empty(subsets, dtype=np.float64)
    for i in range(subsets):
        xi = x[rng.choice(len(x), m, replace=False)]
        yi = y[rng.choice(len(y), m, replace=False)]
        vals[i] = mmd2_unbiased(xi, yi)
    return KID(float(vals.mean()), float(vals.std()), m, int(subsets), int(subset_size), note)


PIS_SPLIT_SIZE = 5000  # Point-E's evals/fid_is.py compute_inception_score default


def inception_score(probs, *, split_size: int = PIS_SPLIT_SIZE) -> float:
    """Inception score of class probabilities (P-IS with Point-E's PointNet++ classifier).

    probs : (n, C) float, rows are probability vectors (non-negative, summing to 1 within 1e-4)
    split_size : consecutive rows per split (Point-E / improved-GAN convention); the score is the mean over
        splits of exp(mean_x KL(p(y|x) || p(y))), p(y) the split's mean row; 0·log 0 counts as 0.

    Returns float in [1, C].
    """
    p = check_features("probs", probs, min_rows=1)
    if (p < 0).any() or not np.allclose(p.sum(axis=1), 1.0, atol=1e-4):
        raise ValueError(f"probs must be rows of probabilities (>= 0, summing to 1), got shape {p.shape} with row "
                         f"sums in [{p.sum(axis=1).min():.6g}, {p.sum(axis=1).max():.6g}]")
    if split_size < 1:
        raise ValueError(f"split_size must be >= 1, got {split_size}")
    scores = []
    for s in range(0, len(p), split_size):
        part = p[s:s + split_size]
        marg = part.mean(axis=0, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            kl = np.where(part > 0, part * (np.log(part) - np.log(marg)), 0.0)
        scores.append(np.exp(kl.sum(axis=1).mean(dtype=np.float64)))
    return float(np.mean(scores))
