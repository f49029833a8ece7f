"""Meshing as the released GEM3D code does it (``--meshing released``), beside today's rule in :mod:`.meshing`.

Read from the released ``utils/reconstruction.py`` (``get_disps``, ``get_if_values_on_queries_spheres``,
``get_mesh_from_latent_combination``), ``utils/spatial.py`` (``fibonacci_sphere``) and the scripts that
call them (``reconstruct_dataset.py`` with ``bash_scripts/reconstruct_shapenet.sh``; ``generate_shapes.py``
with ``bash_scripts/generate_shapes.sh``):

* **Directions** of the bound radii: the released Fibonacci set (:func:`fibonacci_sphere_released`), spiral
  along the **y** axis with both poles included (y_i = 1 − 2i/(n−1), θ_i = π(√5 − 1)·i), 1000 of them;
  R_i = the 0.8-quantile (linear) of the predicted radii over them.
* **Per-candidate band rule**: per query the ``k`` medial points of smallest b_j = ‖x − s_j‖ − R_j; candidate j
  contributes f_j(x) = ‖x − s_j‖ − r̂_j(dir) when its own b_j ≤ band (0.02) and b_j otherwise; F = min_j.
  ``k`` = 2 for reconstruction (``--ball_nn=2``), 3 for generation (``--ball_nn=3``).
* **Grid**: a vertex grid ``np.arange(lo − p·Δ, hi + p·Δ, Δ)`` per axis with lo/hi = ∓h·scale, Δ = 2h·scale / R,
  padding p (5 for reconstruction with scale 1.02; 8 for generation with scale 1), marching cubes at level 0
  without further padding, vertices mapped by ``(idx − L/2) · 2h·scale / (L − 2p)`` (L samples per axis).
  The released generation script then multiplies the vertices by 2 (its [−1, 1] output frame); here every
  mesh stays in the dataset frame.

Evaluated coarse to fine (:func:`.meshing._coarse_to_fine`): blocks whose lower bound of b exceeds
band + Δ hold that bound. Marching cubes reads a value only on an edge whose two ends differ in sign, and a
negative sample has a candidate with b ≤ band, so both ends of such an edge have b ≤ band + Δ (b is
1-Lipschitz) and are evaluated exactly: the mesh equals that of the full released grid
(:func:`released_field_naive` on every sample), which the tests check.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .meshing import (DEFAULT_CHUNK, RadiusFn, _check_band, _check_bounds, _check_half_extent, _check_medial,
                      _check_points, _check_resolution, _coarse_to_fine, bound_radii)

# the released scripts' settings, per use
RELEASED = {
    "reconstruct": {"num_candidates": 2, "band": 0.02, "padding": 5, "shape_scale": 1.02},
    "generate": {"num_candidates": 3, "band": 0.02, "padding": 8, "shape_scale": 1.0},
}
RELEASED_DIRS = 1000
RELEASED_QUANTILE = 0.8


def fibonacci_sphere_released(n: int, device=None) -> torch.Tensor:
    """The released direction set: (n, 3) float32, y from 1 to −1 (both included), x = cos θ·ρ, z = sin θ·ρ."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    i = np.arange(n, dtype=np.float64)
    y = 1.0 - (i / float(n - 1)) * 2.0 if n > 1 else np.ones(1)
    rad = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    theta = np.pi * (np.sqrt(5.0) - 1.0) * i
    pts = np.stack([np.cos(theta) * rad, y, np.sin(theta) * rad], axis=1)
    return torch.as_tensor(pts, dtype=torch.float32, device=device)


def released_axis(resolution: int, half_extent: float = 0.5, padding: int = 5, shape_scale: float = 1.02) -> np.ndarray:
    """The released sample positions along one axis: (L,) float64, ``np.arange(lo − pΔ, hi + pΔ, Δ)``."""
    res = _check_resolution(resolution)
    h = _check_half_extent(half_extent)
    if isinstance(padding, bool) or not isinstance(padding, (int, np.integer)) or padding < 0:
        raise ValueError(f"padding must be an int >= 0, got {padding!r}")
    scale = float(shape_scale)
    if not math.isfinite(scale) or scale <= 0:
        raise ValueError(f"shape_scale must be a positive number, got {shape_scale!r}")
    lo, hi = -h * scale, h * scale
    spacing = (hi - lo) / res
    return np.arange(lo - spacing * padding, hi + spacing * padding, spacing)


def released_field_naive(radius_fn: RadiusFn, medial: torch.Tensor, points: torch.Tensor, bounds: torch.Tensor,
                         num_candidates: int = 2, band: float = 0.02) -> torch.Tensor:
    """The released per-candidate field, straightforwardly: every (point, medial) bound, argsort, the first
    ``num_candidates``, f_j where b_j ≤ band. points (P, 3) -> (P,) float32 (the reference of the tests)."""
    medial = _check_medial(medial)
    points = _check_points(points, medial.device)
    bounds = _check_bounds(bounds, medial.shape[0], medial.device)
    out = torch.empty(points.shape[0], dtype=torch.float32)
    k = min(int(num_candidates), medial.shape[0])
    for a in range(0, points.shape[0], 4096):
        q = points[a:a + 4096]
        vec = q[:, None, :] - medial[None]
        dist = torch.linalg.norm(vec, dim=-1)
        est = dist - bounds[None]
        sel = torch.argsort(est, dim=1)[:, :k]
        vals = torch.gather(est, 1, sel)
        rows, cols = torch.nonzero(vals <= band, as_tuple=True)
        if rows.numel():
            mi = sel[rows, cols]
            d = vec[rows, mi]
            dn = torch.linalg.norm(d, dim=-1)
            vals[rows, cols] = dn - radius_fn(mi, d / dn[:, None])
        out[a:a + 4096] = vals.amin(1)
    return out


def released_grid(radius_fn: RadiusFn, medial: torch.Tensor, resolution: int = 128, half_extent: float = 0.5, *,
                  use: str = "reconstruct", bounds: torch.Tensor | None = None, num_dirs: int = RELEASED_DIRS,
                  quantile: float = RELEASED_QUANTILE, block: int | None = None,
                  chunk: int = DEFAULT_CHUNK) -> tuple[torch.Tensor, np.ndarray]:
    """The released field on the released grid: ``(field (L, L, L) float32, axis (L,) float64)``.

    use : "reconstruct" (2 candidates, padding 5, scale 1.02) or "generate" (3 candidates, padding 8,
    scale 1); bounds default: :func:`.meshing.bound_radii` over the released directions. Exact on every
    sample with b ≤ band + Δ (see the module docstring); the others hold a lower bound > band + Δ.
    """
    if use not in RELEASED:
        raise ValueError(f"use must be one of {sorted(RELEASED)}, got {use!r}")
    cfg = RELEASED[use]
    medial = _check_medial(medial)
    dev = medial.device
    band = _check_band(cfg["band"])
    if bounds is None:
        bounds = bound_radii(radius_fn, medial.shape[0], num_dirs, quantile, device=dev, chunk=chunk,
                             directions=fibonacci_sphere_released(num_dirs))
    bounds = _check_bounds(bounds, medial.shape[0], dev)
    axis = released_axis(resolution, half_extent, cfg["padding"], cfg["shape_scale"])
    step = float(axis[1] - axis[0])
    xs = torch.as_tensor(axis, dtype=torch.float32, device=dev)
    # refine every block that may hold a sample with b <= band + step (a neighbour of a sign change)
    field = _coarse_to_fine(radius_fn, medial, xs, 0.0, float(axis[0]), step, bounds, band,
                            band + step * (1.0 + 1e-4), cfg["num_candidates"], block, False, chunk,
                            per_candidate=True)
    return field, axis


def mesh_from_released_field(field, axis: np.ndarray, half_extent: float = 0.5, *, use: str = "reconstruct"):
    """Marching cubes (level 0, no padding) of a released-grid field, vertices mapped as released."""
    import trimesh
    from skimage.measure import marching_cubes

    cfg = RELEASED[use]
    f = field.detach().cpu().numpy() if torch.is_tensor(field) else np.asarray(field)
    if not float(np.nanmin(f)) < 0:
        raise ValueError(f"the envelope has no surface on the released grid: no sample is inside (field minimum "
                         f"{float(np.nanmin(f)):.4g} >= 0)")
    if not float(np.nanmax(f)) > 0:
        raise ValueError("the envelope fills the released grid: no sample is outside")
    verts, faces, _, _ = marching_cubes(f.astype(np.float32), level=0.0, spacing=(1.0, 1.0, 1.0))
    n = len(axis)
    h = _check_half_extent(half_extent)
    verts = (verts.astype(np.float64) - n / 2.0) * (2.0 * h * cfg["shape_scale"]) / (n - 2 * cfg["padding"])
    return trimesh.Trimesh(vertices=verts, faces=faces.astype(np.int64), process=False)


def mesh_envelope_released(radius_fn: RadiusFn, medial: torch.Tensor, resolution: int = 128,
                           half_extent: float = 0.5, *, use: str = "reconstruct",
                           bounds: torch.Tensor | None = None, num_dirs: int = RELEASED_DIRS,
                           block: int | None = None, chunk: int = DEFAULT_CHUNK):
    """``--meshing released``: :func:`released_grid` then :func:`mesh_from_released_field` → ``trimesh.Trimesh``
    in the dataset frame. Raises ValueError when no sample is inside."""
    field, axis = released_grid(radius_fn, medial, resolution, half_extent, use=use, bounds=bounds,
                                num_dirs=num_dirs, block=block, chunk=chunk)
    return mesh_from_released_field(field, axis, half_extent, use=use)
