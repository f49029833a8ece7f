"""Meshing GEM3D's neural envelope: the implicit field F, its accelerated evaluation, marching cubes.

A *radius function* of one shape is ``radius_fn(index (Q,) int64, dirs (Q, 3) float32) -> r (Q,) float32``:
the predicted distance from medial point ``index`` along the unit direction ``dirs`` (torch tensors on one
device; every function here computes on the device of ``medial``). The envelope field (paper Eq. 2) is

    F(x) = min_i f_i(x),   f_i(x) = ‖x − s_i‖ − r̂_i((x − s_i)/‖x − s_i‖),

negative inside. At ``x = s_i`` the direction is undefined; it is taken as (0, 0, 1).

Accelerated evaluation (the released rule): each medial point gets a bound radius R_i (:func:`bound_radii`,
the 0.8-quantile of r̂_i over 1000 Fibonacci directions), giving the lower bounds b_i(x) = ‖x − s_i‖ − R_i.
:func:`envelope_field` finds, per query, the k = 3 medial points of smallest b_i (exactly, with a
grid of cells and per-cell candidate lists, see :func:`smallest_bounds`), runs the radius function only
where b(x) = min_i b_i(x) ≤ band, and returns F̃(x) = min over those k of f_i(x) there and b(x) elsewhere.

What is exact, and where. Call R *true bounds* when R_i ≥ r̂_i(d) for every direction d (``quantile=1.0``
bounds the 1000 sampled directions only; between them a smooth decoder can exceed R_i slightly). Then
b_i ≤ f_i, so b ≤ F everywhere, and:

* every x with F(x) ≤ band has b(x) ≤ band, so it is evaluated; where b(x) > band, F̃ = b ≤ F and both
  are > band > 0 (the sign is right, the value is a lower bound);
* with the top-k rule, F̃(x) ≥ F(x) where evaluated (a minimum over a subset), with equality whenever a
  minimising envelope is among the k smallest bounds; it can miss a medial point whose R_i is large but
  whose radius towards x is small;
* with ``exact=True`` every medial point with b_i(x) < F̃(x) is evaluated as well, and then F̃ = F exactly
  wherever b ≤ band.

With the released 0.8-quantile R_i is not a bound: b_i can exceed f_i in ~20 % of the directions, so a point
inside an envelope can be left unevaluated (F̃ = b > band) and a minimising envelope can be left out of the
candidates. F̃ ≥ F still holds wherever the radius function ran.

:func:`envelope_grid` evaluates F̃ on the ``resolution³`` cell centres of [−h, h]³ coarse to fine: blocks of
``block³`` samples whose centre bound says every sample has b > band are not refined and hold the lower
bound b(c) − ρ (> band) of b; active blocks are halved and tested again down to side 2, and the samples
left get :func:`envelope_field`. With true bounds and a band of at least one voxel the mesh does not depend
on the unrefined values: b is 1-Lipschitz, so they and their grid neighbours are all positive.
:func:`mesh_envelope` runs marching cubes.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch

from ..geometry.medial import fibonacci_directions

RadiusFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

DEFAULT_CHUNK = 1 << 18     # radius-function queries per call
_PAIR_BUDGET = 1 << 22      # (point, medial) pairs held at once by the distance computations
_UP = torch.tensor([0.0, 0.0, 1.0])


# ---------------------------------------------------------------------------------------------------------
# validation


def _check_medial(medial) -> torch.Tensor:
    if not torch.is_tensor(medial) or medial.dim() != 2 or medial.shape[1] != 3 or not medial.is_floating_point():
        raise ValueError(f"medial must be a float tensor of shape (N, 3), got {type(medial).__name__} "
                         f"{tuple(getattr(medial, 'shape', ()))} {getattr(medial, 'dtype', '')}")
    if medial.shape[0] == 0:
        raise ValueError("medial has no points (shape (0, 3))")
    return medial.float()


def _check_points(points, device) -> torch.Tensor:
    if not torch.is_tensor(points) or points.dim() != 2 or points.shape[1] != 3 or not points.is_floating_point():
        raise ValueError(f"points must be a float tensor of shape (P, 3), got {type(points).__name__} "
                         f"{tuple(getattr(points, 'shape', ()))} {getattr(points, 'dtype', '')}")
    return points.to(device=device, dtype=torch.float32)


def _check_bounds(bounds, n: int, device) -> torch.Tensor:
    if not torch.is_tensor(bounds) or tuple(bounds.shape) != (n,):
        raise ValueError(f"bounds must be a tensor of shape ({n},) (one radius per medial point), got "
                         f"{type(bounds).__name__} {tuple(getattr(bounds, 'shape', ()))}")
    return bounds.to(device=device, dtype=torch.float32)


def _check_band(band) -> float:
    band = float(band)
    if not math.isfinite(band) or band < 0:
        raise ValueError(f"band must be a finite number >= 0, got {band}")
    return band


def _call_radius(radius_fn: RadiusFn, index: torch.Tensor, dirs: torch.Tensor, chunk: int) -> torch.Tensor:
    """index (Q,) int64, dirs (Q, 3) float32 → r (Q,) float32, in calls of at most ``chunk`` queries."""
    out = torch.empty(index.shape[0], dtype=torch.float32, device=index.device)
    for a in range(0, index.shape[0], chunk):
        b = min(a + chunk, index.shape[0])
        r = radius_fn(index[a:b], dirs[a:b])
        if not torch.is_tensor(r) or tuple(r.shape) != (b - a,):
            raise ValueError(f"radius_fn must return a tensor of shape (Q,) = ({b - a},), got "
                             f"{type(r).__name__} {tuple(getattr(r, 'shape', ()))}")
        out[a:b] = r
    return out


def _distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(A, 3), (B, 3) → (A, B) Euclidean distances from coordinate differences: the matmul expansion
    ‖a‖² + ‖b‖² − 2a·b loses ~1e-4 near zero distance in float32, too much for bound comparisons."""
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")


def _distances_batched(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(G, A, 3), (G, B, 3) → (G, A, B) distances, coordinate by coordinate (no matmul expansion)."""
    d2 = (a[:, :, None, 0] - b[:, None, :, 0]).square()
    d2 += (a[:, :, None, 1] - b[:, None, :, 1]).square()
    d2 += (a[:, :, None, 2] - b[:, None, :, 2]).square()
    return d2.sqrt_()


def _unit(diff: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """diff (..., 3) → (distance (...), unit direction (..., 3)); (0, 0, 1) where the distance is 0."""
    dist = diff.norm(dim=-1)
    zero = dist == 0
    dirs = diff / dist.clamp_min(1e-30).unsqueeze(-1)
    if bool(zero.any()):
        dirs[zero] = _UP.to(diff.device)
    return dist, dirs


# ---------------------------------------------------------------------------------------------------------
# bound radii


def fibonacci_sphere(n: int, device=None) -> torch.Tensor:
    """Fibonacci-spiral directions (those of :func:`geometry.medial.fibonacci_directions`). Returns (n, 3) float32."""
    return torch.as_tensor(fibonacci_directions(n), dtype=torch.float32, device=device)


def bound_radii(radius_fn: RadiusFn, num_medial: int, num_dirs: int = 1000, quantile: float = 0.8,
                device=None, chunk: int = DEFAULT_CHUNK, *, directions: torch.Tensor | None = None) -> torch.Tensor:
    """Per-medial-point bound radius R_i over ``num_dirs`` Fibonacci directions.

    Returns (num_medial,) float32 on ``device``: the ``quantile`` (linear interpolation between order
    statistics) of r̂_i over the directions. 0.8 is the released rule; ``quantile=1.0`` is the maximum, the
    paper's description ("the largest value for the radius across all directions"), a true bound on the
    sampled directions. ``directions`` (D, 3) replaces the Fibonacci set (``num_dirs`` is then D), e.g.
    the released set of :func:`.meshing_released.fibonacci_sphere_released`.
    """
    if isinstance(num_medial, bool) or not isinstance(num_medial, (int, np.integer)) or num_medial < 1:
        raise ValueError(f"num_medial must be a positive int, got {num_medial!r}")
    if not 0.0 <= float(quantile) <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {quantile}")
    if directions is None:
        dirs = fibonacci_sphere(num_dirs, device)
    else:
        if not torch.is_tensor(directions) or directions.dim() != 2 or directions.shape[1] != 3:
            raise ValueError(f"directions must be a (D, 3) tensor, got {type(directions).__name__} "
                             f"{tuple(getattr(directions, 'shape', ()))}")
        dirs = directions.to(device=device, dtype=torch.float32)
        num_dirs = int(dirs.shape[0])
    per = max(1, chunk // num_dirs)           # medial points per radius_fn call
    out = torch.empty(num_medial, dtype=torch.float32, device=dirs.device)
    for a in range(0, num_medial, per):
        b = min(a + per, num_medial)
        idx = torch.arange(a, b, device=dirs.device).repeat_interleave(num_dirs)
        r = _call_radius(radius_fn, idx, dirs.repeat(b - a, 1), chunk).reshape(b - a, num_dirs)
        out[a:b] = r.amax(1) if float(quantile) == 1.0 else torch.quantile(r, float(quantile), dim=1)
    return out


# ---------------------------------------------------------------------------------------------------------
# the field, naive


def envelope_field_naive(radius_fn: RadiusFn, medial: torch.Tensor, points: torch.Tensor,
                         chunk: int = DEFAULT_CHUNK) -> torch.Tensor:
    """F(x) = min_i (‖x − s_i‖ − r̂_i(d_i(x))) over all medial points: the reference.

    medial : (N, 3) float32; points : (P, 3) float32. Returns F (P,) float32. ``chunk`` bounds the
    (point, medial) pairs per radius-function call, so memory stays O(chunk) for any P.
    """
    medial = _check_medial(medial)
    points = _check_points(points, medial.device)
    n = medial.shape[0]
    per = max(1, chunk // n)
    out = torch.empty(points.shape[0], dtype=torch.float32, device=medial.device)
    idx_all = torch.arange(n, device=medial.device)
    for a in range(0, points.shape[0], per):
        p = points[a:a + per]
        dist, dirs = _unit(p[:, None, :] - medial[None])            # (p, N), (p, N, 3)
        r = _call_radius(radius_fn, idx_all.repeat(p.shape[0]), dirs.reshape(-1, 3), chunk)
        out[a:a + per] = (dist - r.reshape(p.shape[0], n)).amin(1)
    return out


# ---------------------------------------------------------------------------------------------------------
# the k smallest bounds


def smallest_bounds(medial: torch.Tensor, points: torch.Tensor, bounds: torch.Tensor, k: int = 3,
                    cell: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The k smallest lower bounds b_i(x) = ‖x − s_i‖ − R_i per point, exactly.

    medial : (N, 3); points : (P, 3); bounds : (N,) float32. Returns ``values`` (P, k) float32 ascending and
    ``index`` (P, k) int64 (k is capped at N).

    Points are bucketed into cubic cells of side ``cell`` (default: about 64 points per cell over the
    points' bounding box; at least 2⁻²⁰ of it). For a cell with centre c and circumradius ρ, |b_i(x) − b_i(c)| ≤ ρ, so the k
    smallest bounds of any x in the cell are among {i : b_i(c) ≤ b_(k)(c) + 2ρ}; each point is compared
    with its cell's candidates only (cells are grouped by candidate count to keep padding small).
    """
    medial = _check_medial(medial)
    dev = medial.device
    points = _check_points(points, dev)
    bounds = _check_bounds(bounds, medial.shape[0], dev)
    n, p_num = medial.shape[0], points.shape[0]
    k = max(1, min(int(k), n))
    values = torch.empty(p_num, k, dtype=torch.float32, device=dev)
    index = torch.empty(p_num, k, dtype=torch.int64, device=dev)
    if p_num == 0:
        return values, index
    lo = points.amin(0)
    extent = float((points.amax(0) - lo).max())
    if cell is None:
        cell = max(extent / max(1.0, (p_num / 64.0) ** (1.0 / 3.0)), 1e-6)
    cell = float(cell)
    if not (math.isfinite(cell) and cell > 0):
        raise ValueError(f"cell must be a positive number, got {cell}")
    cell = max(cell, extent / 2.0 ** 20)  # ≤ 2^20 + 1 cells per axis keeps the int64 cell keys exact
    dims = (torch.floor((points - lo) / cell).long().clamp_min(0))
    span = dims.amax(0) + 1
    key = (dims[:, 0] * span[1] + dims[:, 1]) * span[2] + dims[:, 2]
    uniq, inv = torch.unique(key, return_inverse=True)
    order = torch.argsort(inv)                                       # points sorted by cell
    counts = torch.bincount(inv, minlength=uniq.shape[0])
    starts = torch.cumsum(counts, 0) - counts
    cz = uniq % span[2]
    cy = (uniq // span[2]) % span[1]
    cx = uniq // (span[1] * span[2])
    centres = lo + (torch.stack([cx, cy, cz], 1).float() + 0.5) * cell
    rho = cell * math.sqrt(3.0) / 2.0
    slack = 2.0 * rho + 1e-6 * (1.0 + extent)                        # float32 rounding of the distances
    per_cells = max(1, _PAIR_BUDGET // n)
    for c0 in range(0, uniq.shape[0], per_cells):
        c1 = min(c0 + per_cells, uniq.shape[0])
        bc = _distances(centres[c0:c1], medial) - bounds           # (C, N)
        kth = torch.topk(bc, k, dim=1, largest=False).values[:, -1:]
        mask = bc <= kth + slack
        ncand = mask.sum(1)
        # candidate lists: the masked medial indices of each cell in increasing order (a compaction of the
        # mask, row-major nonzero: linear, where a sort of the (C, N) mask was the costliest step), padded
        rows, cols = torch.nonzero(mask, as_tuple=True)
        first = torch.cumsum(ncand, 0) - ncand
        cand_sorted = torch.zeros(c1 - c0, int(ncand.max()), dtype=torch.int64, device=dev)
        cand_sorted[rows, torch.arange(rows.shape[0], device=dev) - first[rows]] = cols
        by_len = torch.argsort(ncand)
        g = 0
        while g < by_len.shape[0]:
            # a group of cells, padded to (G, most points, longest list) within the pair budget
            lens = ncand[by_len[g:]]
            pts = counts[c0 + by_len[g:]]
            num = torch.arange(1, lens.shape[0] + 1, device=dev)
            cost = num * torch.cummax(pts, 0).values * lens
            take = max(1, int((cost <= _PAIR_BUDGET).sum()))
            cells = by_len[g:g + take]
            lmax = int(ncand[cells].max())
            pc = counts[c0 + cells]
            pmax = int(pc.max())
            cand = cand_sorted[cells, :lmax]                         # (G, L)
            # padding entries get R = −inf, so their bounds are +inf and never among the k smallest
            rad = bounds[cand].masked_fill(torch.arange(lmax, device=dev)[None] >= ncand[cells][:, None],
                                           float("-inf"))
            slot = torch.arange(pmax, device=dev)[None]
            has = slot < pc[:, None]                                 # (G, pmax) real points
            pid = order[(starts[c0 + cells][:, None] + slot).clamp_max(p_num - 1)]
            # broadcasting per cell instead of gathering per point: (G, pmax, L) bounds
            b = _distances_batched(points[pid], medial[cand]).sub_(rad[:, None, :])
            top = torch.topk(b, k, dim=2, largest=False)
            sel = pid[has]
            values[sel] = top.values[has]
            index[sel] = torch.gather(cand[:, None, :].expand(-1, pmax, -1), 2, top.indices)[has]
            g += take
    return values, index


def min_bound(medial: torch.Tensor, points: torch.Tensor, bounds: torch.Tensor) -> torch.Tensor:
    """b(x) = min_i (‖x − s_i‖ − R_i) per point, by brute force in chunks: (P,) float32.

    medial (N, 3), points (P, 3), bounds (N,). For the coarse blocks' centres (few points spread over the
    whole frame) this is several times faster than the cell lists of :func:`smallest_bounds`, whose cells
    are then large and whose candidate lists hold most medial points; the value is the same minimum.
    """
    out = torch.empty(points.shape[0], dtype=torch.float32, device=medial.device)
    per = max(1, _PAIR_BUDGET // medial.shape[0])
    for a in range(0, points.shape[0], per):
        out[a:a + per] = (_distances(points[a:a + per], medial) - bounds).amin(1)
    return out


# ---------------------------------------------------------------------------------------------------------
# the field, accelerated


def envelope_field(radius_fn: RadiusFn, medial: torch.Tensor, points: torch.Tensor, bounds: torch.Tensor,
                   num_candidates: int = 3, band: float = 0.02, exact: bool = False,
                   chunk: int = DEFAULT_CHUNK, cell: float | None = None, *,
                   per_candidate: bool = False) -> torch.Tensor:
    """The accelerated envelope field F̃ (see the module docstring for what is exact where).

    medial : (N, 3); points : (P, 3); bounds : (N,) float32 (:func:`bound_radii`). Returns (P,) float32:
    the minimum of f_i over the ``num_candidates`` smallest bounds b_i where min_i b_i ≤ ``band``, and
    min_i b_i elsewhere. ``exact=True`` also evaluates every i with b_i(x) below that minimum, which makes
    F̃ = F wherever b ≤ band when ``bounds`` are true bounds (:func:`.meshing_exact.exact_pass`).
    ``exact="shrinking"`` stops each sample early (:func:`.meshing_exact.exact_pass_shrinking`; not exact
    under the released bounds, for measurements).

    ``per_candidate=True`` is the released rule (``utils/reconstruction.py``,
    ``get_if_values_on_queries_spheres``): over the ``num_candidates`` smallest bounds, candidate j
    contributes f_j(x) when its own b_j(x) ≤ band and b_j(x) otherwise, F̃ = min_j of those; the decoder
    runs only for the candidates inside the band (``exact`` is ignored).
    """
    medial = _check_medial(medial)
    dev = medial.device
    points = _check_points(points, dev)
    bounds = _check_bounds(bounds, medial.shape[0], dev)
    band = _check_band(band)
    if int(num_candidates) < 1:
        raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
    values, index = smallest_bounds(medial, points, bounds, int(num_candidates), cell)
    if per_candidate:
        return _per_candidate_field(radius_fn, medial, points, values, index, band, chunk)
    out = values[:, 0].clone()
    act = torch.nonzero(out <= band)[:, 0]
    if act.numel() == 0:
        return out
    per = max(1, chunk // index.shape[1])
    for a in range(0, act.shape[0], per):
        sel = act[a:a + per]
        ci = index[sel]                                              # (p, k)
        dist, dirs = _unit(points[sel][:, None, :] - medial[ci])
        r = _call_radius(radius_fn, ci.reshape(-1), dirs.reshape(-1, 3), chunk).reshape(ci.shape)
        out[sel] = (dist - r).amin(1)
    if exact:
        from . import meshing_exact  # exact_pass: _exact_pass's values, streamed (tested equal)

        run = meshing_exact.exact_pass_shrinking if exact == "shrinking" else meshing_exact.exact_pass
        run(radius_fn, medial, points, bounds, act, out, chunk)
    return out


def _per_candidate_field(radius_fn, medial, points, values, index, band, chunk) -> torch.Tensor:
    """min_j (f_j if b_j ≤ band else b_j) over the candidates ``index`` (P, k) with bounds ``values`` (P, k)."""
    vals = values.clone()
    rows, cols = torch.nonzero(values <= band, as_tuple=True)
    per = max(1, chunk)
    for a in range(0, rows.shape[0], per):
        r, c = rows[a:a + per], cols[a:a + per]
        mi = index[r, c]
        dist, dirs = _unit(points[r] - medial[mi])
        vals[r, c] = dist - _call_radius(radius_fn, mi, dirs, chunk)
    return vals.amin(1)


def _exact_pass(radius_fn, medial, points, bounds, act, out, chunk) -> None:
    """Lower ``out[act]`` to the minimum over every i with b_i(x) < out(x) (in place): the reference of
    :func:`.meshing_exact.exact_pass` (which ``exact=True`` runs), with the dense (p, N) bound matrix."""
    n = medial.shape[0]
    per = max(1, _PAIR_BUDGET // n)
    for a in range(0, act.shape[0], per):
        sel = act[a:a + per]
        p = points[sel]
        b = _distances(p, medial) - bounds                         # (p, N)
        rows, cols = torch.nonzero(b < out[sel][:, None], as_tuple=True)
        if rows.numel() == 0:
            continue
        dist, dirs = _unit(p[rows] - medial[cols])
        f = dist - _call_radius(radius_fn, cols, dirs, chunk)
        best = out[sel].clone()
        best.scatter_reduce_(0, rows, f, reduce="amin")
        out[sel] = best


# ---------------------------------------------------------------------------------------------------------
# grid and mesh


def grid_coordinates(resolution: int, half_extent: float = 0.5) -> torch.Tensor:
    """Cell-centre coordinates of the grid: (resolution,) float32, ``-h + (j + 0.5)·2h/resolution``."""
    res = _check_resolution(resolution)
    h = _check_half_extent(half_extent)
    return ((torch.arange(res, dtype=torch.float64) + 0.5) * (2.0 * h / res) - h).float()


def _check_resolution(resolution) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or not 2 <= resolution <= 2048:
        raise ValueError(f"resolution must be an integer in [2, 2048], got {resolution!r}")
    return int(resolution)


def _check_half_extent(half_extent) -> float:
    h = float(half_extent)
    if not math.isfinite(h) or h <= 0:
        raise ValueError(f"half_extent must be a positive number, got {half_extent!r}")
    return h


def envelope_grid(radius_fn: RadiusFn, medial: torch.Tensor, resolution: int = 128, half_extent: float = 0.5,
                  bounds: torch.Tensor | None = None, band: float = 0.02, num_candidates: int = 3,
                  num_dirs: int = 1000, quantile: float = 0.8, block: int | None = None, exact: bool = False,
                  chunk: int = DEFAULT_CHUNK) -> torch.Tensor:
    """F̃ on the ``resolution³`` cell centres of [−h, h]³, coarse to fine.

    Returns (R, R, R) float32 on medial's device, ``[i, j, k]`` at ``(x_i, x_j, x_k)`` of
    :func:`grid_coordinates`. ``bounds`` default: :func:`bound_radii` with ``num_dirs``, ``quantile``.
    Blocks of ``block³`` samples (default ``max(2, R // 32)``; 1 turns the coarse pass off) with centre c
    and sample circumradius ρ are refined when b(c) − ρ ≤ band (b is 1-Lipschitz, so b ≥ b(c) − ρ on the
    block); the others hold b(c) − ρ, a lower bound of b (and of F under true bounds) that is > band.
    Refined blocks are halved while their side is even and > 2 and tested again the same way; the samples
    of the blocks left get :func:`envelope_field`.
    """
    medial = _check_medial(medial)
    dev = medial.device
    res = _check_resolution(resolution)
    h = _check_half_extent(half_extent)
    band = _check_band(band)
    if bounds is None:
        bounds = bound_radii(radius_fn, medial.shape[0], num_dirs, quantile, device=dev, chunk=chunk)
    bounds = _check_bounds(bounds, medial.shape[0], dev)
    xs = grid_coordinates(res, h).to(dev)
    step = 2.0 * h / res
    return _coarse_to_fine(radius_fn, medial, xs, 0.5, -h, step, bounds, band, band, num_candidates, block,
                           exact, chunk, per_candidate=False)


def _coarse_to_fine(radius_fn, medial, xs, offset: float, origin: float, step: float, bounds, band: float,
                    refine_band: float, num_candidates: int, block, exact: bool, chunk: int,
                    per_candidate: bool) -> torch.Tensor:
    """The field on the axis samples ``xs`` (L,) (sample j at ``(j + offset)·step + origin``) per axis, coarse
    to fine: blocks whose lower bound b(c) − ρ exceeds ``refine_band`` hold it, the samples of the others
    get :func:`envelope_field` (see :func:`envelope_grid`). Returns (L, L, L) float32."""
    field, ijk, whole = coarse_shell(medial, xs, offset, origin, step, bounds, refine_band, block)
    if ijk.shape[0]:
        pts = xs[ijk]                                                # (A, 3)
        # the refined samples are a thin shell: size the candidate cells by the voxel (3 voxels measured
        # fastest at 128^3), not by the shell's bounding box
        vals = envelope_field(radius_fn, medial, pts, bounds, num_candidates, band, exact, chunk,
                              cell=None if whole else 3 * step, per_candidate=per_candidate)
        field[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = vals
    return field


def coarse_shell(medial, xs, offset: float, origin: float, step: float, bounds, refine_band: float,
                 block=None) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """The coarse passes of :func:`envelope_grid` on the axis samples ``xs`` (L,) float32 (sample j at
    ``(j + offset)·step + origin``): ``(field (L, L, L) float32, ijk (M, 3) int64, whole)``.

    ``field`` holds, on every sample outside the shell, the lower bound b(c) − ρ > ``refine_band`` of its
    block; ``ijk`` lists the shell's samples (those of the blocks no test rejected; their field entries are
    to be filled). ``whole`` is True when ``block`` = 1 turned the coarse pass off (``ijk`` = every sample).
    """
    dev = medial.device
    res = int(xs.shape[0])
    s = max(2, res // 32) if block is None else int(block)
    if s < 1:
        raise ValueError(f"block must be >= 1, got {block}")
    field = torch.empty((res, res, res), dtype=torch.float32, device=dev)
    if s == 1:
        ar = torch.arange(res, device=dev)
        ijk = torch.stack(torch.meshgrid(ar, ar, ar, indexing="ij"), -1).reshape(-1, 3)
        return field, ijk, True
    nb = -(-res // s)
    # block centres: the middle of their s samples (the last block may overhang the grid; harmless)
    bc = (torch.arange(nb, dtype=torch.float32, device=dev) * s + (s - 1) / 2.0 + offset) * step + origin
    rho = (s - 1) / 2.0 * step * math.sqrt(3.0)
    centres = torch.stack(torch.meshgrid(bc, bc, bc, indexing="ij"), -1).reshape(-1, 3)
    bmin = min_bound(medial, centres, bounds) - rho
    lower = bmin.reshape(nb, nb, nb).repeat_interleave(s, 0).repeat_interleave(s, 1).repeat_interleave(s, 2)
    field.copy_(lower[:res, :res, :res])
    coords = torch.nonzero((bmin <= refine_band).reshape(nb, nb, nb))  # active blocks (A, 3), origin coords·s
    # halve the active blocks while they are even-sized and > 2: children whose own test says every sample
    # has b > refine_band take their (tighter) lower bound, the rest go on; the shell that reaches
    # envelope_field shrinks from b ≤ band + 2ρ(s) towards b ≤ band + 2ρ(2)
    corner = torch.stack(torch.meshgrid(*[torch.arange(2, device=dev)] * 3, indexing="ij"), -1).reshape(-1, 3)
    while s > 2 and s % 2 == 0 and coords.shape[0]:
        s //= 2
        child = (coords[:, None, :] * 2 + corner[None]).reshape(-1, 3)
        child = child[(child * s < res).all(1)]
        cc = (child.float() * s + (s - 1) / 2.0 + offset) * step + origin
        bm = min_bound(medial, cc, bounds) - (s - 1) / 2.0 * step * math.sqrt(3.0)
        rej = bm > refine_band
        _fill_blocks(field, child[rej], s, bm[rej])
        coords = child[~rej]
    if coords.shape[0] == 0:
        return field, torch.empty((0, 3), dtype=torch.int64, device=dev), False
    return field, _block_samples(coords, s, res), False


def _block_samples(coords: torch.Tensor, s: int, res: int) -> torch.Tensor:
    """Blocks (A, 3) int64 of side s → the grid indices (M, 3) of their samples inside the grid."""
    off = torch.stack(torch.meshgrid(*[torch.arange(s, device=coords.device)] * 3, indexing="ij"), -1)
    ijk = (coords[:, None, :] * s + off.reshape(1, -1, 3)).reshape(-1, 3)
    return ijk[(ijk < res).all(1)]


def _fill_blocks(field: torch.Tensor, coords: torch.Tensor, s: int, values: torch.Tensor) -> None:
    """field[samples of block a] = values[a] for blocks (A, 3) of side s (in place)."""
    if coords.shape[0] == 0:
        return
    res = field.shape[0]
    off = torch.stack(torch.meshgrid(*[torch.arange(s, device=coords.device)] * 3, indexing="ij"), -1)
    ijk = (coords[:, None, :] * s + off.reshape(1, -1, 3))          # (A, s³, 3)
    val = values[:, None].expand(-1, ijk.shape[1]).reshape(-1)
    ijk = ijk.reshape(-1, 3)
    keep = (ijk < res).all(1)
    ijk, val = ijk[keep], val[keep]
    field[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = val


def mesh_from_field(field: torch.Tensor | np.ndarray, half_extent: float = 0.5):
    """Marching cubes at level 0 of a cell-centre field (R, R, R) over [−h, h]³ → ``trimesh.Trimesh``.

    Negative is inside; faces are oriented outwards. The field is padded with one positive layer so the
    mesh is closed where the shape reaches the frame; vertices on those caps are clamped onto [−h, h]³,
    so every vertex lies in the frame. Raises ValueError when no sample is negative (no surface).
    """
    import trimesh
    from skimage.measure import marching_cubes

    f = field.detach().cpu().numpy() if torch.is_tensor(field) else np.asarray(field)
    if f.ndim != 3 or len(set(f.shape)) != 1 or f.shape[0] < 2:
        raise ValueError(f"field must be a cubic (R, R, R) grid with R >= 2, got shape {f.shape}")
    h = _check_half_extent(half_extent)
    res = f.shape[0]
    fmin = float(np.nanmin(f)) if f.size else float("nan")
    if not fmin < 0:
        raise ValueError(f"the envelope has no surface in the frame: no grid point is inside (field minimum "
                         f"{fmin:.4g} >= 0 on the {res}^3 grid over [-{h}, {h}]^3)")
    step = 2.0 * h / res
    pad = np.pad(f.astype(np.float32), 1, mode="constant", constant_values=max(step, 1e-6))
    # with skimage's default 'descent' winding and the inside negative, the faces point outwards (tested)
    verts, faces, _, _ = marching_cubes(pad, level=0.0, spacing=(step, step, step), gradient_direction="descent")
    verts = np.clip(verts.astype(np.float64) + (-h - 0.5 * step), -h, h)
    return trimesh.Trimesh(vertices=verts, faces=faces.astype(np.int64), process=False)


def mesh_envelope(radius_fn: RadiusFn, medial: torch.Tensor, resolution: int = 128, half_extent: float = 0.5,
                  bounds: torch.Tensor | None = None, band: float = 0.02, num_candidates: int = 3,
                  num_dirs: int = 1000, quantile: float = 0.8, block: int | None = None, exact: bool = False,
                  chunk: int = DEFAULT_CHUNK):
    """The envelope's zero level set as a ``trimesh.Trimesh`` in the dataset frame.

    medial : (N, 3) float32. Marching cubes runs on the ``resolution³`` *cell centres* of
    [−half_extent, half_extent]³ (:func:`envelope_grid`, then :func:`mesh_from_field`): outward faces,
    vertices within the frame. Raises ValueError when no grid point is inside the envelope.
    """
    field = envelope_grid(radius_fn, medial, resolution, half_extent, bounds, band, num_candidates, num_dirs,
                          quantile, block, exact, chunk)
    return mesh_from_field(field, half_extent)
