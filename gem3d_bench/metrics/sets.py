"""Set-level generative metrics from distance matrices: MMD, coverage, 1-NN accuracy.

Convention everywhere in this module: **rows are generated samples S, columns are
references R** (``d_sr[i, j] = d(S_i, R_j)``). Transposing the matrix changes the
answer (MMD and coverage are not symmetric in S and R), which is what PointFlow's
reference code got wrong for a while; the tests pin the orientation.

Definitions (Achlioptas et al. 2018; Yang et al. 2019 for 1-NNA):

* ``mmd`` — minimum matching distance: for every reference the distance of its
  closest sample, averaged over references.
* ``coverage`` — share of references that are the nearest reference of at least
  one sample.
* ``one_nna`` — leave-one-out 1-NN classifier accuracy on S ∪ R (ideal 0.5).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class OneNNA(NamedTuple):
    """Result of :func:`one_nna` (all float)."""

    accuracy: float  # over all |S| + |R| points
    accuracy_samples: float  # share of samples whose 1-NN is a sample
    accuracy_refs: float  # share of references whose 1-NN is a reference


def _check_matrix(name: str, d, rows: int | None = None, cols: int | None = None,
                  min_rows: int = 1, min_cols: int = 1) -> np.ndarray:
    a = np.asarray(d)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D distance matrix, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise ValueError(f"{name} must be real-valued, got dtype {a.dtype}")
    a = a.astype(np.float64, copy=False)
    if rows is not None and a.shape[0] != rows:
        raise ValueError(f"{name} must have {rows} rows, got shape {a.shape}")
    if cols is not None and a.shape[1] != cols:
        raise ValueError(f"{name} must have {cols} columns, got shape {a.shape}")
    if a.shape[0] < min_rows or a.shape[1] < min_cols:
        raise ValueError(f"{name} needs at least {min_rows} rows and {min_cols} columns, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf ({int((~np.isfinite(a)).sum())} entries)")
    if (a < 0).any():  # distances are never negative: a signed score or a wrong matrix was passed
        raise ValueError(f"{name} has {int((a < 0).sum())} negative entries (min {a.min():.6g}); "
                         "expected distances >= 0")
    return a


def mmd(d_sr) -> float:
    """Minimum matching distance.

    d_sr : (|S|, |R|) float, rows = generated samples, columns = references.

    Returns float: mean over references of the minimum over samples.
    """
    d = _check_matrix("d_sr", d_sr)
    return float(d.min(axis=0).mean())


def nearest_reference(d_sr) -> np.ndarray:
    """Index of each sample's nearest reference.

    d_sr : (|S|, |R|) float. Returns (|S|,) int64; ties go to the lowest index.
    """
    d = _check_matrix("d_sr", d_sr)
    return d.argmin(axis=1).astype(np.int64)


def coverage(d_sr) -> float:
    """Coverage: share of references that are some sample's nearest reference.

    d_sr : (|S|, |R|) float, rows = generated samples, columns = references.

    Returns float in (0, 1]; ties of a sample's nearest reference go to the lowest index.
    """
    d = _check_matrix("d_sr", d_sr)
    return float(np.unique(d.argmin(axis=1)).size / d.shape[1])


def one_nna_from_minima(ss_min, sr_row_min, rs_min, rr_min) -> OneNNA:
    """1-NNA from per-point nearest distances (used by the pruned exact-EMD path).

    ss_min : (|S|,) float — distance of each sample to its nearest *other* sample
    sr_row_min : (|S|,) float — distance of each sample to its nearest reference
    rs_min : (|R|,) float — distance of each reference to its nearest sample
    rr_min : (|R|,) float — distance of each reference to its nearest *other* reference

    A point is classified correctly when its nearest neighbour is in its own set;
    when both sets attain the nearest distance exactly, the 1-NN classifier is
    indifferent and the point counts 1/2 (so two copies of the same duplicated set
    give exactly 0.5, and samples identical to the references give 0).
    """
    def side(own, other):
        own = np.asarray(own, dtype=np.float64)
        other = np.asarray(other, dtype=np.float64)
        return np.where(own < other, 1.0, np.where(own == other, 0.5, 0.0))

    cs = side(ss_min, sr_row_min)
    cr = side(rr_min, rs_min)
    acc = float((cs.sum() + cr.sum()) / (cs.size + cr.size))
    return OneNNA(acc, float(cs.mean()), float(cr.mean()))


def _offdiag_min(d: np.ndarray) -> np.ndarray:
    m = d.copy()
    np.fill_diagonal(m, np.inf)  # leave-one-out: a point is not its own neighbour
    return m.min(axis=1)


def one_nna(d_ss, d_rr, d_sr) -> OneNNA:
    """Leave-one-out 1-nearest-neighbour two-sample accuracy.

    d_ss : (|S|, |S|) float, sample-sample distances (diagonal ignored)
    d_rr : (|R|, |R|) float, reference-reference distances (diagonal ignored)
    d_sr : (|S|, |R|) float, rows = samples, columns = references
    |S| >= 2 and |R| >= 2.

    Returns :class:`OneNNA` (overall accuracy, ideal 0.5; and each side's). Exact
    ties between the two sets count 1/2 (see :func:`one_nna_from_minima`).
    """
    sr = _check_matrix("d_sr", d_sr, min_rows=2, min_cols=2)
    ns, nr = sr.shape
    ss = _check_matrix("d_ss", d_ss, rows=ns, cols=ns)
    rr = _check_matrix("d_rr", d_rr, rows=nr, cols=nr)
    return one_nna_from_minima(_offdiag_min(ss), sr.min(axis=1), sr.min(axis=0), _offdiag_min(rr))
