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
