"""Density-aware Chamfer distance (DCD; Wu, Pan, Zhang, Wang, Liu, Lin, NeurIPS 2021).

For the two directions A→B (x→y and y→x), every point a of A with nearest point b̂ in B contributes

    1 − exp(−α · d(a, b̂)) · frac / n_b̂^λ,

where ``n_b̂`` is the number of points of A whose nearest point in B is b̂ (how crowded b̂ is),
``frac = |A| / |B|`` (the expected crowd size; ``non_reg=True`` uses ``max(1, |A| / |B|)``) and the
direction's value is the mean over A; DCD is the mean of the two directions, in [0, 1] (0 for identical
sets with one-to-one nearest neighbours), lower is better.

Named settings (the defaults of the authors' ``calc_dcd``, ``utils_v2/model_utils.py`` of
wutong16/Density_aware_Chamfer_Distance): ``alpha`` = :data:`DCD_ALPHA` (1000), ``n_lambda`` =
:data:`DCD_N_LAMBDA` (1), and ``distance = "squared"``: the reference code feeds the *squared* nearest
distances of its Chamfer kernel to the exponential (the paper writes ‖x − y‖₂); ``distance = "unsquared"``
follows the paper's formula. The reference adds 1e-6 to the crowd count before inverting it; this module
does not (relative difference ≤ 1e-6). α is in the units of the coordinates: α = 1000 was chosen for
unit-scale completion clouds, so results are comparable only in the same frame and with the same α.

:func:`density_aware_chamfer_reference` is the brute-force numpy version the kernel is tested against.
"""
from __future__ import annotations

import numpy as np

from ._validate import as_point_pair, check_choice, finish
from .chamfer import nearest_neighbor

DCD_ALPHA = 1000.0
DCD_N_LAMBDA = 1.0
DCD_DISTANCES = ("squared", "unsquared")


def _check(alpha, n_lambda, distance) -> tuple[float, float]:
    check_choice(distance, "distance", DCD_DISTANCES)
    if isinstance(alpha, bool) or not np.isfinite(float(alpha)) or float(alpha) <= 0:
        raise ValueError(f"alpha must be a positive finite number, got {alpha!r}")
    if isinstance(n_lambda, bool) or not np.isfinite(float(n_lambda)) or float(n_lambda) < 0:
        raise ValueError(f"n_lambda must be a finite number >= 0, got {n_lambda!r}")
    return float(alpha), float(n_lambda)


def dcd_direction(sqdist, index, n_other: int, *, alpha: float = DCD_ALPHA, n_lambda: float = DCD_N_LAMBDA,
                  distance: str = "squared", non_reg: bool = False) -> float:
    """One direction A→B of DCD from nearest-neighbour results.

    sqdist : (|A|,) float64 squared distance of each point of A to its nearest point of B
    index : (|A|,) int64 index of that nearest point in B; n_other : |B|
    Returns the mean over A of 1 − exp(−α d) · frac / n^λ (float).
    """
    alpha, n_lambda = _check(alpha, n_lambda, distance)
    d2 = np.asarray(sqdist, dtype=np.float64)
    idx = np.asarray(index, dtype=np.int64)
    n_a = d2.size
    if n_a == 0 or n_other < 1:
        raise ValueError(f"both sets need points, got |A| = {n_a}, |B| = {n_other}")
    d = d2 if distance == "squared" else np.sqrt(d2)
    crowd = np.bincount(idx, minlength=n_other).astype(np.float64)[idx]
    frac = n_a / n_other
    if non_reg:
        frac = max(1.0, frac)
    return float(np.mean(1.0 - np.exp(-alpha * d) * frac / crowd ** n_lambda, dtype=np.float64))


def density_aware_chamfer(x, y, *, alpha: float = DCD_ALPHA, n_lambda: float = DCD_N_LAMBDA,
                          distance: str = "squared", non_reg: bool = False, x_lengths=None, y_lengths=None,
                          backend: str | None = None, device=None) -> np.ndarray:
    """Density-aware Chamfer distance.

    x : (B, N, 3) or (N, 3) float points (prediction); y : (B, M, 3) or (M, 3) float (reference)
    alpha, n_lambda, distance, non_reg : see the module docstring
    backend, device : the nearest-neighbour backend of :func:`metrics.chamfer.nearest_neighbor`

    Returns (B,) float64 or 0-d float64 in [0, 1].
    """
    _check(alpha, n_lambda, distance)
    xa, ya, xl, yl, batched = as_point_pair(x, y, x_lengths, y_lengths)
    d_xy, i_xy = nearest_neighbor(xa, ya, x_lengths=xl, y_lengths=yl, backend=backend, device=device)
    d_yx, i_yx = nearest_neighbor(ya, xa, x_lengths=yl, y_lengths=xl, backend=backend, device=device)
    out = np.empty(len(xa))
    kw = dict(alpha=alpha, n_lambda=n_lambda, distance=distance, non_reg=non_reg)
    for b in range(len(xa)):
        nx, ny = int(xl[b]), int(yl[b])
        out[b] = 0.5 * (dcd_direction(d_xy[b, :nx], i_xy[b, :nx], ny, **kw)
                        + dcd_direction(d_yx[b, :ny], i_yx[b, :ny], nx, **kw))
    return finish(out, batched)


def density_aware_chamfer_reference(x, y, *, alpha: float = DCD_ALPHA, n_lambda: float = DCD_N_LAMBDA,
                                    distance: str = "squared", non_reg: bool = False) -> float:
    """x : (N, 3), y : (M, 3) float → DCD (float) by brute force and plain loops (the test reference)."""
    alpha, n_lambda = _check(alpha, n_lambda, distance)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)

    def direction(a, b):
        d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
        nn = d2.argmin(axis=1)
        frac = len(a) / len(b)
        if non_reg:
            frac = max(1.0, frac)
        total = 0.0
        for i in range(len(a)):
            crowd = float((nn == nn[i]).sum())
            d = d2[i, nn[i]] if distance == "squared" else np.sqrt(d2[i, nn[i]])
            total += 1.0 - np.exp(-alpha * d) * frac / crowd ** n_lambda
        return total / len(a)

    return 0.5 * (direction(x, y) + direction(y, x))


__all__ = ["DCD_ALPHA", "DCD_DISTANCES", "DCD_N_LAMBDA", "dcd_direction", "density_aware_chamfer",
           "density_aware_chamfer_reference"]
