"""Normal consistency (Occupancy Networks, Mescheder et al. 2019).

For each point of the prediction, the absolute cosine between its normal and the normal of
its nearest reference point ("accuracy" normals), and symmetrically for each reference point
("completeness" normals); the score is the mean of the two means, in [0, 1], higher is better.
Normals are normalised here; the absolute value makes the score independent of orientation.
Zero-length normals (degenerate faces) count as 0.
"""
from __future__ import annotations

import numpy as np

from ._validate import as_batched_points, as_point_pair, describe, finish
from .chamfer import nearest_neighbor


def _unit(n: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = n / norm
    u[~np.isfinite(u)] = 0.0
    return u


def normal_consistency(x, x_normals, y, y_normals, *, x_lengths=None, y_lengths=None,
                       backend: str | None = None) -> np.ndarray:
    """Occupancy Networks' normal consistency.

    x : (B, N, 3) or (N, 3) points of the prediction, x_normals : same shape
    y : (B, M, 3) or (M, 3) points of the reference, y_normals : same shape
    x_lengths, y_lengths : optional (B,) int for padded clouds

    Returns (B,) float64 or 0-d float64 in [0, 1].
    """
    xa, ya, xl, yl, batched = as_point_pair(x, y, x_lengths, y_lengths)
    xn, _, _ = as_batched_points(x_normals, "x_normals", x_lengths, "x_lengths")
    yn, _, _ = as_batched_points(y_normals, "y_normals", y_lengths, "y_lengths")
    if xn.shape != xa.shape:
        raise ValueError(f"x_normals must match x, got x_normals {describe(xn)} and x {describe(xa)}")
    if yn.shape != ya.shape:
        raise ValueError(f"y_normals must match y, got y_normals {describe(yn)} and y {describe(ya)}")
    xn, yn = _unit(xn), _unit(yn)
    _, ixy = nearest_neighbor(xa, ya, x_lengths=xl, y_lengths=yl, backend=backend)
    _, iyx = nearest_neighbor(ya, xa, x_lengths=yl, y_lengths=xl, backend=backend)
    out = np.empty(len(xa))
    for b in range(len(xa)):
        acc = np.abs((xn[b, :xl[b]] * yn[b, ixy[b, :xl[b]]]).sum(-1)).mean()
        comp = np.abs((yn[b, :yl[b]] * xn[b, iyx[b, :yl[b]]]).sum(-1)).mean()
        out[b] = 0.5 * (acc + comp)
    return finish(out, batched)


def normal_consistency_from_nn(i_xy, i_yx, x_normals, y_normals) -> float:
    """Normal consistency of one pair from nearest-neighbour indices.

    i_xy : (N,) int64 index of each x point's nearest y point; i_yx : (M,) int64 the other direction
    x_normals : (N, 3) float, y_normals : (M, 3) float. Returns float in [0, 1] (the value of
    :func:`normal_consistency` on the same points).
    """
    xn = _unit(np.asarray(x_normals, dtype=np.float64))
    yn = _unit(np.asarray(y_normals, dtype=np.float64))
    acc = np.abs((xn * yn[np.asarray(i_xy)]).sum(-1)).mean()
    comp = np.abs((yn * xn[np.asarray(i_yx)]).sum(-1)).mean()
    return float(0.5 * (acc + comp))


# --- normal-aware F-score ----------------------------------------------------------------------
# A point counts as reconstructed only when its nearest point on the other side is closer than the
# distance threshold *and* the two unoriented normals agree within NORMAL_FSCORE_ANGLE_DEG degrees.
# This toolkit's definition (named ``normal_fscore``): the F-score of metrics.fscore (strict ``d < τ``)
# with the normal condition |cos| >= cos(angle) added on both sides; zero-length normals never agree.
NORMAL_FSCORE_ANGLE_DEG = 30.0


def normal_fscore_from_nn(d2_xy, i_xy, d2_yx, i_yx, x_normals, y_normals, threshold: float,
                          max_angle_deg: float = NORMAL_FSCORE_ANGLE_DEG) -> tuple[float, float, float]:
    """(F1, precision, recall) of one pair from nearest-neighbour results.

    d2_xy : (N,) float64 squared distance of each x point to its nearest y point, i_xy : (N,) int64 its index
    d2_yx : (M,) float64, i_yx : (M,) int64 the other direction
    x_normals : (N, 3) float, y_normals : (M, 3) float (normalised here; unoriented)
    precision = share of x points matched, recall = share of y points matched (x = prediction).
    """
    if not threshold > 0:
        raise ValueError(f"threshold must be positive, got {threshold!r}")
    if not 0.0 <= float(max_angle_deg) <= 90.0:
        raise ValueError(f"max_angle_deg must be in [0, 90], got {max_angle_deg!r}")
    xn = _unit(np.asarray(x_normals, dtype=np.float64))
    yn = _unit(np.asarray(y_normals, dtype=np.float64))
    cos_min = np.cos(np.deg2rad(float(max_angle_deg)))
    t2 = float(threshold) ** 2
    i_xy = np.asarray(i_xy, dtype=np.int64)
    i_yx = np.asarray(i_yx, dtype=np.int64)

    def good(cos: np.ndarray) -> np.ndarray:  # unoriented agreement; a zero normal never agrees
        return (np.abs(cos) >= cos_min - 1e-12) & (np.abs(cos) > 0)

    px = (np.asarray(d2_xy) < t2) & good((xn * yn[i_xy]).sum(-1))
    ry = (np.asarray(d2_yx) < t2) & good((yn * xn[i_yx]).sum(-1))
    p, r = float(px.mean()), float(ry.mean())
    f = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    return f, p, r


def normal_fscore(x, x_normals, y, y_normals, *, threshold: float, max_angle_deg: float = NORMAL_FSCORE_ANGLE_DEG,
                  backend: str | None = None, device=None) -> float:
    """Normal-aware F-score of one pair (see :func:`normal_fscore_from_nn`).

    x : (N, 3) float prediction points, x_normals : (N, 3); y : (M, 3) reference, y_normals : (M, 3)
    Returns F1 (float) in [0, 1].
    """
    xa, ya, _, _, batched = as_point_pair(x, y)
    if batched:
        raise ValueError(f"normal_fscore takes one pair of (N, 3) clouds, got x {describe(x)}")
    xn, _, _ = as_batched_points(x_normals, "x_normals")
    yn, _, _ = as_batched_points(y_normals, "y_normals")
    if xn.shape != xa.shape:
        raise ValueError(f"x_normals must match x, got x_normals {describe(x_normals)} and x {describe(x)}")
    if yn.shape != ya.shape:
        raise ValueError(f"y_normals must match y, got y_normals {describe(y_normals)} and y {describe(y)}")
    d_xy, i_xy = nearest_neighbor(xa[0], ya[0], backend=backend, device=device)
    d_yx, i_yx = nearest_neighbor(ya[0], xa[0], backend=backend, device=device)
    return normal_fscore_from_nn(d_xy, i_xy, d_yx, i_yx, xn[0], yn[0], threshold, max_angle_deg)[0]
