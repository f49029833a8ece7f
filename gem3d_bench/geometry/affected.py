"""The samples a few new points can affect: those with a new point nearer than their own bound (issue #24).

After each round of picks, the coverage selection (``medial_coverage._coverage_rounds``) re-checks the samples so
far that have a new pick nearer than their k-th nearest chosen point (``d_k``, or an upper bound of it). The
previous path asks pykdtree for every sample's nearest pick (up to 102k samples against 36-128 picks, 8 times a
shape: about 0.1 CPU s on a bathtub, 0.23 µs a query). :func:`affected` first keeps, in one compiled pass, the
samples with some pick within their bound plus a margin (a superset: the margin covers every rounding), and asks
pykdtree only for those; the answer for a sample does not depend on which others are queried with it, so the same
samples are returned, bit for bit. :func:`affected_reference` is the previous path
(``medial_coverage.FILTERED_AFFECTED = False``).
"""
from __future__ import annotations

import numba as nb
import numpy as np
from pykdtree.kdtree import KDTree

MARGIN = 1e-6  # relative margin of the compiled filter (rounding is ~1e-16 relative)


def affected_reference(samples, bound, picks) -> np.ndarray:
    """Indices (A,) int64 of the samples (S, 3) float64 whose nearest of ``picks`` (P, 3) float64, P >= 1, is nearer
    than their ``bound`` (S,) float64: pykdtree's nearest distance of every sample, compared."""
    d, _ = KDTree(np.ascontiguousarray(picks, dtype=np.float64)).query(
        np.ascontiguousarray(samples, dtype=np.float64), k=1)
    return np.flatnonzero(np.asarray(d, dtype=np.float64).reshape(-1) < np.asarray(bound, dtype=np.float64))


def affected(samples, bound, picks) -> np.ndarray:
    """:func:`affected_reference`, with pykdtree asked only for the samples that have a pick within their bound
    (plus :data:`MARGIN`) by a compiled brute-force pass. samples : (S, 3) float64; bound : (S,) float64 (NaN:
    never affected, inf: always); picks : (P, 3) float64, P >= 1. Returns (A,) int64, ascending."""
    x = np.ascontiguousarray(samples, dtype=np.float64)
    b = np.ascontiguousarray(bound, dtype=np.float64)
    p = np.ascontiguousarray(picks, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or b.shape != (len(x),) or p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"need samples (S, 3), bound (S,) and picks (P >= 1, 3), got {x.shape}, {b.shape} and "
                         f"{p.shape}")
    cand = _near_candidates(x, b, p, MARGIN)
    if len(cand) == 0:
        return cand
    d, _ = KDTree(p).query(x[cand], k=1)
    return cand[np.asarray(d, dtype=np.float64).reshape(-1) < b[cand]]


@nb.njit(cache=True, nogil=True)
def _near_candidates(x, bound, p, margin):  # pragma: no cover - compiled
    """Indices of the samples x with some p within bound · (1 + margin) + 1e-12 (squared distances compared)."""
    n, m = x.shape[0], p.shape[0]
    out = np.empty(n, dtype=np.int64)
    c = 0
    for i in range(n):
        r = bound[i] * (1.0 + margin) + 1e-12
        if not r > 0:  # NaN or <= 0: no distance is below it
            continue
        r2 = r * r
        xi, yi, zi = x[i, 0], x[i, 1], x[i, 2]
        for j in range(m):
            dx = xi - p[j, 0]
            dy = yi - p[j, 1]
            dz = zi - p[j, 2]
            if dx * dx + dy * dy + dz * dz < r2:
                out[c] = i
                c += 1
                break
    return out[:c]
