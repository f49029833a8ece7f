"""The CPU meshing path (``--meshing cpu``, issue 20): today's envelope mesh with fewer radius evaluations.

Today's rule (:func:`.meshing.envelope_grid`) evaluates, on every shell sample x whose smallest bound
b(x) = min_i (‖x − s_i‖ − R_i) is ≤ band, all k candidates (the k smallest bounds) and keeps
F̃(x) = min_j f_j(x). Marching cubes reads only

* the *sign* of every sample (which cubes a surface crosses), and
* the *value* of the samples at the two ends of an axis edge whose signs differ (where a vertex goes),
  the grid's faces counting as next to a positive sample (the closing pad of :func:`.meshing.mesh_from_field`).

:func:`envelope_grid_lazy` computes exactly that, in three passes over the shell of
:func:`.meshing.coarse_shell` (the same coarse-to-fine blocks as today):

1. the first candidate (smallest bound) of every sample with b ≤ band: f_1(x);
2. where f_1(x) ≥ 0, the other k − 1 candidates: F̃(x) exactly (a non-negative sample's sign needs all k);
3. where f_1(x) < 0 (the sign is already known: F̃ ≤ f_1 < 0) and a 6-neighbour is non-negative or the
   sample lies on the grid's face (:func:`boundary_samples`), the other k − 1 candidates: F̃(x) exactly.

The signs after pass 2 are final (pass 3 only lowers negative values), so every value marching cubes reads
equals today's F̃ (up to the radius function's float rounding for another batch composition) and the mesh is
today's. Negative samples away from the surface keep f_1 ≥ F̃ (still negative). Interior samples of a thick
part need one evaluation instead of k; thin shells gain less (the bench: ``bench/model_meshing.py --compare``).

Passes 2 and 3 can also skip a candidate j that cannot lower the value found so far: f_j(x) ≥
‖x − s_j‖ − R_max,j when R_max,j (the largest radius over the bound directions, :func:`bound_radii_and_max`,
from the same evaluations as R) bounds r̂_j. A sampled maximum can be exceeded between the directions, so
:func:`mesh_envelope_cpu` skips only past a margin of :data:`SKIP_MARGIN_VOXELS` voxels (exact with true
maxima, tested; within tolerance otherwise, measured).

The other lever is the number of bound directions (``num_dirs``; today 1000): the bound radii cost
N · num_dirs radius evaluations, the largest single cost at N = 2048; fewer directions change the bounds
slightly, hence the candidates and the band, and so the mesh (measured, not exact).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .meshing import (DEFAULT_CHUNK, RadiusFn, _call_radius, _check_band, _check_bounds, _check_half_extent,
                      _check_medial, _check_resolution, _unit, bound_radii, coarse_shell, fibonacci_sphere,
                      grid_coordinates, mesh_from_field, smallest_bounds)


# passes 2-3 skip a candidate only when its lower bound (with the sampled maximum radius) exceeds the value
# found so far by this many voxels: 1/8 voxel kept the bench chair's tiny-decoder grid exact at 128^3, where
# 0 moved read values by up to 0.09 voxel (the maximum over 250 directions is exceeded between them)
SKIP_MARGIN_VOXELS = 0.125


def boundary_samples(inside: torch.Tensor) -> torch.Tensor:
    """inside (R, R, R) bool → (R, R, R) bool: the inside samples with a 6-neighbour outside, samples on
    the grid's faces counting as next to an outside sample (the positive pad of marching cubes)."""
    if not torch.is_tensor(inside) or inside.dtype != torch.bool or inside.dim() != 3:
        raise ValueError(f"inside must be a 3-D bool tensor, got {type(inside).__name__} "
                         f"{tuple(getattr(inside, 'shape', ()))} {getattr(inside, 'dtype', '')}")
    a, b, c = inside.shape
    p = torch.zeros((a + 2, b + 2, c + 2), dtype=torch.bool, device=inside.device)
    p[1:-1, 1:-1, 1:-1] = inside
    all_in = (p[:-2, 1:-1, 1:-1] & p[2:, 1:-1, 1:-1] & p[1:-1, :-2, 1:-1] & p[1:-1, 2:, 1:-1]
              & p[1:-1, 1:-1, :-2] & p[1:-1, 1:-1, 2:])
    return inside & ~all_in


def boundary_samples_naive(inside: torch.Tensor) -> torch.Tensor:
    """:func:`boundary_samples` sample by sample (the reference of the tests; small grids only)."""
    m = inside.cpu().numpy()
    out = torch.zeros(m.shape, dtype=torch.bool)
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            for k in range(m.shape[2]):
                if not m[i, j, k]:
                    continue
                for di, dj, dk in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
                    a, b, c = i + di, j + dj, k + dk
                    if not (0 <= a < m.shape[0] and 0 <= b < m.shape[1] and 0 <= c < m.shape[2]) or not m[a, b, c]:
                        out[i, j, k] = True
                        break
    return out


def _candidates_min(radius_fn, medial, points, index, rows, c0: int, c1: int, chunk: int) -> torch.Tensor:
    """min over candidates c0..c1−1 of f_j at the points ``rows`` (S,): (S,) float32 (as envelope_field)."""
    out = torch.empty(rows.shape[0], dtype=torch.float32, device=points.device)
    per = max(1, chunk // max(1, c1 - c0))
    for a in range(0, rows.shape[0], per):
        sel = rows[a:a + per]
        ci = index[sel, c0:c1]                                       # (p, c)
        dist, dirs = _unit(points[sel][:, None, :] - medial[ci])
        r = _call_radius(radius_fn, ci.reshape(-1), dirs.reshape(-1, 3), chunk).reshape(ci.shape)
        out[a:a + per] = (dist - r).amin(1)
    return out


def _pairs_into(radius_fn, medial, points, index, rows, cols, out, chunk: int) -> None:
    """out[rows] = min(out[rows], f at candidate ``cols`` of those rows), for (S,) int64 pairs (in place)."""
    for a in range(0, rows.shape[0], chunk):
        r, c = rows[a:a + chunk], cols[a:a + chunk]
        mi = index[r, c]
        dist, dirs = _unit(points[r] - medial[mi])
        f = dist - _call_radius(radius_fn, mi, dirs, chunk)
        out.scatter_reduce_(0, r, f, reduce="amin")


def bound_radii_and_max(radius_fn: RadiusFn, num_medial: int, num_dirs: int = 1000, quantile: float = 0.8,
                        device=None, chunk: int = DEFAULT_CHUNK) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`.meshing.bound_radii` and, from the same radius evaluations, the maximum over the directions:
    ``(R (N,) float32, R_max (N,) float32)``; R equals ``bound_radii`` with the same arguments."""
    if isinstance(num_medial, bool) or not isinstance(num_medial, (int, np.integer)) or num_medial < 1:
        raise ValueError(f"num_medial must be a positive int, got {num_medial!r}")
    if not 0.0 <= float(quantile) <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {quantile}")
    dirs = fibonacci_sphere(num_dirs, device)
    num_medial = int(num_medial)
    per = max(1, chunk // num_dirs)
    out = torch.empty(num_medial, dtype=torch.float32, device=dirs.device)
    top = torch.empty(num_medial, dtype=torch.float32, device=dirs.device)
    for a in range(0, num_medial, per):
        b = min(a + per, num_medial)
        idx = torch.arange(a, b, device=dirs.device).repeat_interleave(num_dirs)
        r = _call_radius(radius_fn, idx, dirs.repeat(b - a, 1), chunk).reshape(b - a, num_dirs)
        top[a:b] = r.amax(1)
        out[a:b] = top[a:b] if float(quantile) == 1.0 else torch.quantile(r, float(quantile), dim=1)
    return out, top


def envelope_grid_lazy(radius_fn: RadiusFn, medial: torch.Tensor, resolution: int = 128, half_extent: float = 0.5,
                       bounds: torch.Tensor | None = None, band: float = 0.02, num_candidates: int = 3,
                       num_dirs: int = 1000, quantile: float = 0.8, block: int | None = None,
                       chunk: int = DEFAULT_CHUNK, stats: dict | None = None, *,
                       bounds_max: torch.Tensor | None = None, max_margin: float = 0.0) -> torch.Tensor:
    """Today's field where marching cubes reads it, in fewer radius evaluations (module docstring).

    medial : (N, 3) float32. Returns (R, R, R) float32 like :func:`.meshing.envelope_grid` with the same
    arguments: equal on every sample that is non-negative or next to one (or on the grid's faces), negative
    (an upper bound of today's value) on the other negative samples. ``stats``, when a dict, receives the
    radius evaluations of each pass (``bound_queries``, ``first_queries``, ``rest_queries``,
    ``boundary_queries``) and the sample counts (``shell``, ``active``, ``boundary``).

    ``bounds_max`` (N,) float32, the largest radius of each medial point (:func:`bound_radii_and_max`), lets
    passes 2 and 3 skip candidate j where ‖x − s_j‖ − R_max,j ≥ the value found so far: f_j cannot lower it
    when R_max,j bounds r̂_j. A maximum over sampled directions is not quite a bound (a smooth decoder can
    exceed it between them), so this is exact only up to that; None (the default) skips nothing.
    ``max_margin`` (≥ 0, frame units) skips only where that lower bound exceeds the value by more.
    """
    medial = _check_medial(medial)
    dev = medial.device
    res = _check_resolution(resolution)
    h = _check_half_extent(half_extent)
    band = _check_band(band)
    k = int(num_candidates)
    if k < 1:
        raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
    margin = float(max_margin)
    if not math.isfinite(margin) or margin < 0:
        raise ValueError(f"max_margin must be a finite number >= 0, got {max_margin!r}")
    st = stats if stats is not None else {}
    st.update(bound_queries=0, first_queries=0, rest_queries=0, boundary_queries=0, shell=0, active=0,
              boundary=0)
    if bounds is None:
        bounds = bound_radii(radius_fn, medial.shape[0], num_dirs, quantile, device=dev, chunk=chunk)
        st["bound_queries"] = int(medial.shape[0]) * int(num_dirs)
    bounds = _check_bounds(bounds, medial.shape[0], dev)
    gap = None
    if bounds_max is not None:
        if not torch.is_tensor(bounds_max) or tuple(bounds_max.shape) != (medial.shape[0],):
            raise ValueError(f"bounds_max must be a tensor of shape ({medial.shape[0]},) (one radius per medial "
                             f"point), got {type(bounds_max).__name__} {tuple(getattr(bounds_max, 'shape', ()))}")
        gap = (bounds_max.to(device=dev, dtype=torch.float32) - bounds).clamp_min(0.0)  # R_max − R ≥ 0
    xs = grid_coordinates(res, h).to(dev)
    step = 2.0 * h / res
    field, ijk, whole = coarse_shell(medial, xs, 0.5, -h, step, bounds, band, block)
    st["shell"] = int(ijk.shape[0])
    if ijk.shape[0] == 0:
        return field
    pts = xs[ijk]
    values, index = smallest_bounds(medial, pts, bounds, k, None if whole else 3 * step)
    k = index.shape[1]
    out = values[:, 0].clone()
    act = torch.nonzero(out <= band)[:, 0]
    st["active"] = int(act.shape[0])
    done = torch.zeros(out.shape[0], dtype=torch.bool, device=dev)  # every candidate that matters evaluated

    def rest_of(rows):
        """(rows, cols) of the candidates 1..k−1 still to evaluate at ``rows``."""
        if gap is None:
            cols = torch.arange(1, k, device=dev)
            return rows.repeat_interleave(k - 1), cols.repeat(rows.shape[0])
        lower = values[rows, 1:] - gap[index[rows, 1:]] - margin       # ‖x − s_j‖ − R_max,j − margin
        r, c = torch.nonzero(lower < out[rows][:, None], as_tuple=True)
        return rows[r], c + 1

    if act.numel():
        # pass 1: the first candidate everywhere in the band
        out[act] = _candidates_min(radius_fn, medial, pts, index, act, 0, 1, chunk)
        st["first_queries"] = int(act.shape[0])
        if k > 1:
            # pass 2: a non-negative first value needs every candidate for its sign
            rest = act[out[act] >= 0]
            rows, cols = rest_of(rest)
            _pairs_into(radius_fn, medial, pts, index, rows, cols, out, chunk)
            st["rest_queries"] = int(rows.shape[0])
            done[rest] = True
    field[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = out
    if act.numel() and k > 1:
        # pass 3: negative samples next to a non-negative one (or on the grid's faces) need their exact value
        near = boundary_samples(field < 0)
        need = act[(out[act] < 0) & ~done[act]]
        need = need[near[ijk[need, 0], ijk[need, 1], ijk[need, 2]]]
        rows, cols = rest_of(need)
        if rows.numel():
            _pairs_into(radius_fn, medial, pts, index, rows, cols, out, chunk)
            field[ijk[need, 0], ijk[need, 1], ijk[need, 2]] = out[need]
        st["boundary"] = int(need.shape[0])
        st["boundary_queries"] = int(rows.shape[0])
    return field


def mesh_envelope_cpu(radius_fn: RadiusFn, medial: torch.Tensor, resolution: int = 128, half_extent: float = 0.5,
                      bounds: torch.Tensor | None = None, band: float = 0.02, num_candidates: int = 3,
                      num_dirs: int = 1000, quantile: float = 0.8, block: int | None = None,
                      chunk: int = DEFAULT_CHUNK, stats: dict | None = None, *, skip: bool = True,
                      bounds_max: torch.Tensor | None = None):
    """``--meshing cpu``: :func:`envelope_grid_lazy` then :func:`.meshing.mesh_from_field` → ``trimesh.Trimesh``.

    ``skip`` (default): the bound radii come with their maxima (:func:`bound_radii_and_max`, no extra
    evaluations; or ``bounds_max`` when ``bounds`` is given) and passes 2-3 skip the candidates whose lower
    bound exceeds the value found so far by more than :data:`SKIP_MARGIN_VOXELS` voxels: today's mesh up to
    a sampled maximum exceeded by more than that margin. ``skip=False``: today's mesh for the same
    ``num_dirs``. Raises ValueError when no grid point is inside the envelope.
    """
    step = 2.0 * _check_half_extent(half_extent) / _check_resolution(resolution)
    if skip and bounds is None:
        medial = _check_medial(medial)
        bounds, bounds_max = bound_radii_and_max(radius_fn, int(medial.shape[0]), num_dirs, quantile,
                                                 device=medial.device, chunk=chunk)
        queries = int(medial.shape[0]) * int(num_dirs)
    else:
        queries = 0
    field = envelope_grid_lazy(radius_fn, medial, resolution, half_extent, bounds, band, num_candidates, num_dirs,
                               quantile, block, chunk, stats, bounds_max=bounds_max if skip else None,
                               max_margin=SKIP_MARGIN_VOXELS * step)
    if stats is not None and queries:
        stats["bound_queries"] = queries
    return mesh_from_field(field, half_extent)
