"""Bootstrap confidence intervals: over shapes for reconstruction means, over both sets for set metrics.

Every interval is a *percentile* bootstrap interval (Efron & Tibshirani 1993, ch. 13): the statistic is
recomputed on ``n_boot`` resamples drawn with replacement, and the interval is the ``(1 - level) / 2`` and
``(1 + level) / 2`` quantiles of the replicates (numpy's default linear interpolation). Randomness is
explicit: every function takes ``seed`` (an int or a ``numpy.random.Generator``); callers derive one seed per
category / metric group with :func:`gem3d_bench.common.seeds.derive_seed`. Sums accumulate in float64.

Set metrics (MMD, COV, 1-NNA) are resampled from their distance matrices: samples and references are drawn
independently with replacement (a two-sample bootstrap) and the metric is evaluated on the sub-matrices.
For 1-NNA a resampled point is never its own neighbour: copies of one original point are excluded from each
other's leave-one-out search (otherwise a duplicated point would find itself at distance 0 and inflate the
accuracy). The intervals are stored as ``<key>_ci95 = [low, high]`` by the scorers.

:func:`bootstrap_mean_ci_reference` is the plain-loop version of :func:`bootstrap_mean_ci` (the vectorised
kernel is tested against it).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

LEVEL = 0.95
DEFAULT_REPLICATES = 1000


def _rng(seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def _check_n_boot(n_boot) -> int:
    if isinstance(n_boot, bool) or not isinstance(n_boot, (int, np.integer)) or n_boot < 1:
        raise ValueError(f"n_boot must be a positive integer, got {n_boot!r}")
    return int(n_boot)


def _check_level(level) -> float:
    if not 0.0 < float(level) < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    return float(level)


def percentile_interval(replicates, level: float = LEVEL) -> list[float]:
    """replicates : (B,) float → [low, high] float, the percentile interval (NaN replicates dropped).

    Returns [nan, nan] when no replicate is finite.
    """
    r = np.asarray(replicates, dtype=np.float64).ravel()
    r = r[np.isfinite(r)]
    level = _check_level(level)
    if r.size == 0:
        return [float("nan"), float("nan")]
    lo, hi = np.quantile(r, [(1 - level) / 2, (1 + level) / 2])
    return [float(lo), float(hi)]


def _values(values) -> np.ndarray:
    v = np.asarray(values)
    if v.ndim != 1:
        raise ValueError(f"values must be a 1-D array of per-shape values, got shape {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise ValueError(f"values must be real-valued, got dtype {v.dtype}")
    v = v.astype(np.float64)
    return v[np.isfinite(v)]


def bootstrap_mean_ci(values, *, n_boot: int = DEFAULT_REPLICATES, seed=0, level: float = LEVEL,
                      chunk: int = 256) -> list[float]:
    """Percentile CI of the mean of per-shape values.

    values : (n,) float (NaN / inf entries are dropped first, as the means drop them)
    Returns [low, high] float; [nan, nan] for no finite value; [v, v] for one value.
    Replicates are drawn ``chunk`` at a time as an index matrix (the values of
    :func:`bootstrap_mean_ci_reference` with the same seed).
    """
    v = _values(values)
    n_boot = _check_n_boot(n_boot)
    _check_level(level)
    if v.size == 0:
        return [float("nan"), float("nan")]
    rng = _rng(seed)
    reps = np.empty(n_boot, dtype=np.float64)
    for s in range(0, n_boot, chunk):
        k = min(chunk, n_boot - s)
        idx = rng.integers(0, v.size, size=(k, v.size))
        reps[s:s + k] = v[idx].mean(axis=1, dtype=np.float64)
    return percentile_interval(reps, level)


def bootstrap_mean_ci_reference(values, *, n_boot: int = DEFAULT_REPLICATES, seed=0, level: float = LEVEL,
                                chunk: int = 256) -> list[float]:
    """:func:`bootstrap_mean_ci` with one replicate at a time (the naive reference; same draws)."""
    v = _values(values)
    n_boot = _check_n_boot(n_boot)
    if v.size == 0:
        return [float("nan"), float("nan")]
    rng = _rng(seed)
    reps = []
    for s in range(0, n_boot, chunk):
        k = min(chunk, n_boot - s)
        idx = rng.integers(0, v.size, size=(k, v.size))
        for row in idx:
            total = 0.0
            for i in row:
                total += float(v[i])
            reps.append(total / v.size)
    return percentile_interval(reps, level)


def bootstrap_statistic(fn: Callable[[np.ndarray], float], n: int, *, n_boot: int = DEFAULT_REPLICATES, seed=0,
                        level: float = LEVEL) -> list[float]:
    """Percentile CI of ``fn(idx)`` where ``idx`` (n,) int64 is a resample of ``range(n)`` with replacement."""
    n_boot = _check_n_boot(n_boot)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = _rng(seed)
    return percentile_interval([fn(rng.integers(0, n, size=n)) for _ in range(n_boot)], level)


# --- set metrics from distance matrices ----------------------------------------------------------

def _loo_min(d: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Row minima of the resampled self matrix ``d[idx][:, idx]`` with copies of a point excluded."""
    sub = d[np.ix_(idx, idx)].copy()
    sub[idx[:, None] == idx[None, :]] = np.inf
    return sub.min(axis=1)


def _side(own: np.ndarray, other: np.ndarray) -> np.ndarray:
    return np.where(own < other, 1.0, np.where(own == other, 0.5, 0.0))


def set_metric_replicates(d_sr, d_ss=None, d_rr=None, *, n_boot: int = DEFAULT_REPLICATES, seed=0
                          ) -> dict[str, np.ndarray]:
    """Bootstrap replicates of MMD, COV (and 1-NNA when both self matrices are given).

    d_sr : (|S|, |R|) float64, rows = samples, columns = references
    d_ss : (|S|, |S|) float64 or None; d_rr : (|R|, |R|) float64 or None
    Returns {"mmd": (B,), "cov": (B,), ["1nna": (B,)]} float64. Samples and references are resampled
    independently with replacement; COV is the share of drawn reference positions whose original
    reference is some sample's nearest (ties go to the first drawn copy, as in :func:`sets.coverage`).
    """
    sr = np.asarray(d_sr, dtype=np.float64)
    if sr.ndim != 2 or sr.shape[0] < 1 or sr.shape[1] < 1:
        raise ValueError(f"d_sr must be a non-empty 2-D matrix, got shape {sr.shape}")
    ns, nr = sr.shape
    with_nna = d_ss is not None and d_rr is not None
    if with_nna:
        ss = np.asarray(d_ss, dtype=np.float64)
        rr = np.asarray(d_rr, dtype=np.float64)
        if ss.shape != (ns, ns) or rr.shape != (nr, nr):
            raise ValueError(f"d_ss must be ({ns}, {ns}) and d_rr ({nr}, {nr}), got {ss.shape} and {rr.shape}")
    n_boot = _check_n_boot(n_boot)
    rng = _rng(seed)
    out = {"mmd": np.empty(n_boot), "cov": np.empty(n_boot)}
    if with_nna:
        out["1nna"] = np.empty(n_boot)
    for b in range(n_boot):
        si = rng.integers(0, ns, size=ns)
        ri = rng.integers(0, nr, size=nr)
        sub = sr[np.ix_(si, ri)]
        out["mmd"][b] = sub.min(axis=0).mean(dtype=np.float64)
        hit = ri[sub.argmin(axis=1)]  # original ids of the references some sample picked
        out["cov"][b] = np.isin(ri, hit).mean()  # every drawn copy of a picked reference is covered
        if with_nna:
            if ns < 2 or nr < 2:
                out["1nna"][b] = np.nan
                continue
            cs = _side(_loo_min(ss, si), sub.min(axis=1))
            cr = _side(_loo_min(rr, ri), sub.min(axis=0))
            out["1nna"][b] = (cs.sum() + cr.sum()) / (cs.size + cr.size)
    return out


def set_metric_cis(d_sr, d_ss=None, d_rr=None, *, suffix: str, n_boot: int = DEFAULT_REPLICATES, seed=0,
                   level: float = LEVEL) -> dict[str, list[float]]:
    """{"mmd_<suffix>_ci95": [lo, hi], "cov_<suffix>_ci95": ..., ["1nna_<suffix>_ci95": ...]} from the matrices."""
    reps = set_metric_replicates(d_sr, d_ss, d_rr, n_boot=n_boot, seed=seed)
    return {f"{k}_{suffix}_ci95": percentile_interval(v, level) for k, v in reps.items()}


def two_sample_cis(fs, fr, stats: dict[str, Callable[[np.ndarray, np.ndarray], float]], *,
                   n_boot: int = DEFAULT_REPLICATES, seed=0, level: float = LEVEL) -> dict[str, list[float]]:
    """Percentile CIs of feature statistics (FID, KID, k-NN precision/recall …).

    fs : (n_s, d) float64 sample features; fr : (n_r, d) float64 reference features
    stats : {key: fn(fs_resampled, fr_resampled) -> float, or -> {name: float} for several statistics of one
        computation}; one resample of both sets per replicate is shared by every statistic.
    Returns {"<name>_ci95": [lo, hi]}. A replicate on which a statistic raises ValueError (e.g. too few
    distinct rows) is NaN and left out of its interval.
    """
    fs = np.asarray(fs, dtype=np.float64)
    fr = np.asarray(fr, dtype=np.float64)
    n_boot = _check_n_boot(n_boot)
    rng = _rng(seed)
    reps: dict[str, np.ndarray] = {}
    for b in range(n_boot):
        a = fs[rng.integers(0, len(fs), size=len(fs))]
        c = fr[rng.integers(0, len(fr), size=len(fr))]
        for k, fn in stats.items():
            try:
                v = fn(a, c)
            except ValueError:
                v = None
            vals = v if isinstance(v, dict) else {k: np.nan if v is None else v}
            for name, x in vals.items():
                reps.setdefault(name, np.full(n_boot, np.nan))[b] = x
    return {f"{k}_ci95": percentile_interval(v, level) for k, v in reps.items()}


__all__ = ["DEFAULT_REPLICATES", "LEVEL", "bootstrap_mean_ci", "bootstrap_mean_ci_reference", "bootstrap_statistic",
           "percentile_interval", "set_metric_cis", "set_metric_replicates", "two_sample_cis"]
