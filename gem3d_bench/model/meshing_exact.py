"""The exact candidate pass of the envelope field (``exact=True``; ``--candidates exact``).

After the k-candidate field (:func:`.meshing.envelope_field`) every band sample x holds
``out(x) = min_{j ≤ k} f_j(x)`` over its k smallest bounds. The exact pass then lowers it to

    E(x) = min(out(x), min { f_i(x) : b_i(x) < out(x) }),   b_i(x) = ‖x − s_i‖ − R_i,

where ``b_i(x)`` is computed in float32 as ``torch.cdist(x, s_i) − R_i`` and the threshold is the k-candidate
value ``out(x)`` (not the running minimum). :func:`.meshing._exact_pass` is the reference (the dense (p, N)
bound matrix, every pair of a chunk evaluated at once). :func:`exact_pass`, which ``exact=True`` runs, evaluates
the same set of (x, i) pairs (:func:`exact_pairs`) in radius calls of at most ``chunk`` queries.

What is guaranteed: the same (x, i) pairs as the reference, hence the same minimum; the field is equal bit for
bit whenever the radius function returns the same value for a query whatever batch it comes in (the perfect
decoder of :mod:`.perfect_radius` does; a network may differ in the last bits between batch sizes). This holds
for any bound radii — true bounds or the released 0.8-quantile — because no pair is skipped on the strength of
R bounding r̂: R only selects the pairs, through the reference's own comparison.

Where the time goes, and why there is no bit-identical shortcut. The cost is the number of pairs: with the
released bounds a band sample next to a thin part has a large 3-candidate value (its candidates are thick-part
points that do not see it), so every point whose bound is below it is evaluated — on mug 3a7439c at 128³,
766M pairs for 1.85M band samples (median 420 of 2048 medial points per sample), against 5.6M evaluations of
the 3-candidate rule. Finding the pairs is the small part (the dense bounds: 3.5 s per 92,659 samples here);
the cell lists of :func:`exact_pairs` (``cell``: the bound of a cell's centre minus its circumradius prunes
whole cells) find the same pairs but were 4× slower on that shape, because the lists hold most medial points.
Evaluating fewer pairs needs true bounds: once the next bound exceeds the running minimum, no later pair can
lower it. With the released 0.8-quantile b_i is not a lower bound of f_i (about 20 % of directions exceed
R_i), so stopping early can keep a larger value. :func:`exact_pass_shrinking` is that variant
(``exact="shrinking"``), kept to measure the difference (``bench/envelope_ceiling.py --candidates``); the
``--candidates`` option of ``sample`` / ``reconstruct`` does not offer it.
"""
from __future__ import annotations

import math

import torch

from .meshing import RadiusFn, _call_radius, _distances, _unit

_PAIR_BUDGET = 1 << 22   # (sample, medial) pairs held at once by the bound computations


def _cells(p: torch.Tensor, cell: float | None):
    """p (P, 3) → (order (P,) int64 sorting p by cell, cell (P,) int64 of each point, counts (C,), starts (C,),
    centres (C, 3) float32, circumradius ρ, extent of p's bounding box)."""
    lo = p.amin(0)
    extent = float((p.amax(0) - lo).max())
    if cell is None:
        cell = max(extent / max(1.0, (p.shape[0] / 16.0) ** (1.0 / 3.0)), 1e-6)
    cell = float(cell)
    if not (math.isfinite(cell) and cell > 0):
        raise ValueError(f"cell must be a positive number, got {cell}")
    cell = max(cell, extent / 2.0 ** 20)    # ≤ 2^20 + 1 cells per axis keeps the int64 keys exact
    dims = torch.floor((p - lo) / cell).long().clamp_min(0)
    span = dims.amax(0) + 1
    key = (dims[:, 0] * span[1] + dims[:, 1]) * span[2] + dims[:, 2]
    uniq, inv = torch.unique(key, return_inverse=True)
    order = torch.argsort(inv, stable=True)
    counts = torch.bincount(inv, minlength=uniq.shape[0])
    starts = torch.cumsum(counts, 0) - counts
    cz, cy, cx = uniq % span[2], (uniq // span[2]) % span[1], uniq // (span[1] * span[2])
    centres = lo + (torch.stack([cx, cy, cz], 1).float() + 0.5) * cell
    return order, inv, counts, starts, centres, cell * math.sqrt(3.0) / 2.0, extent


def exact_pairs(medial: torch.Tensor, points: torch.Tensor, bounds: torch.Tensor, threshold: torch.Tensor,
                cell: float | None = None):
    """The reference's pairs, in batches: yields ``(rows (S,) int64, cols (S,) int64, b (S,) float32)`` with
    every (sample row, medial col) whose bound ``cdist(points[row], medial[col]) − bounds[col]`` is below
    ``threshold[row]``, each pair once, with that bound. Every sample's pairs come in one batch.

    medial : (N, 3) float32; points : (P, 3) float32; bounds : (N,) float32; threshold : (P,) float32.
    ``cell`` None: the reference's dense (p, N) bounds, a chunk of samples at a time; a side length: the cell
    lists of the module docstring (fewer bound computations where the thresholds are small; where they are
    large — the released bounds' thick-part points — the lists hold most medial points and the gathers cost
    more than the dense matrix: 13.3 s against 3.5 s for 92,659 samples of mug 3a7439c at 3 voxels).
    """
    n, p_num = medial.shape[0], points.shape[0]
    if p_num == 0:
        return
    if cell is None:
        per = max(1, _PAIR_BUDGET // n)
        for a in range(0, p_num, per):
            b = _distances(points[a:a + per], medial) - bounds      # (p, N), the reference's arithmetic
            rows, cols = torch.nonzero(b < threshold[a:a + per, None], as_tuple=True)
            if rows.numel():
                yield rows + a, cols, b[rows, cols]
        return
    yield from _cell_pairs(medial, points, bounds, threshold, cell)


def _cell_pairs(medial, points, bounds, threshold, cell: float):
    """:func:`exact_pairs` through cell lists (same pairs, same bounds)."""
    n, p_num = medial.shape[0], points.shape[0]
    dev = medial.device
    order, inv, counts, starts, centres, rho, extent = _cells(points, cell)
    slack = rho + 1e-6 * (1.0 + extent)
    cmax = torch.full((centres.shape[0],), float("-inf"), device=dev).scatter_reduce_(
        0, inv, threshold, reduce="amax")                            # the largest threshold of each cell
    per_cells = max(1, _PAIR_BUDGET // n)
    for c0 in range(0, centres.shape[0], per_cells):
        c1 = min(c0 + per_cells, centres.shape[0])
        bc = _distances(centres[c0:c1], medial) - bounds             # (C, N)
        mask = bc - slack < cmax[c0:c1, None]
        ncand = mask.sum(1)
        if int(ncand.max()) == 0:
            continue
        rows, cols = torch.nonzero(mask, as_tuple=True)
        first = torch.cumsum(ncand, 0) - ncand
        lists = torch.zeros(c1 - c0, int(ncand.max()), dtype=torch.int64, device=dev)
        lists[rows, torch.arange(rows.shape[0], device=dev) - first[rows]] = cols
        by_len = torch.argsort(ncand)
        by_len = by_len[ncand[by_len] > 0]
        g = 0
        while g < by_len.shape[0]:
            # a group of cells padded to (G, most samples, longest list) within the pair budget
            lens = ncand[by_len[g:]]
            pts = counts[c0 + by_len[g:]]
            cost = torch.arange(1, lens.shape[0] + 1, device=dev) * torch.cummax(pts, 0).values * lens
            take = max(1, int((cost <= _PAIR_BUDGET).sum()))
            cells = by_len[g:g + take]
            g += take
            lmax, pc = int(ncand[cells].max()), counts[c0 + cells]
            pmax = int(pc.max())
            cand = lists[cells, :lmax]                               # (G, L)
            slot = torch.arange(pmax, device=dev)[None]
            sid = order[(starts[c0 + cells][:, None] + slot).clamp_max(p_num - 1)]   # (G, pmax) sample ids
            # the reference's arithmetic entry by entry: cdist of the two points, minus the bound radius
            b = torch.cdist(points[sid], medial[cand], compute_mode="donot_use_mm_for_euclid_dist")
            b = b - bounds[cand][:, None, :]
            real = (slot < pc[:, None])[:, :, None] & (torch.arange(lmax, device=dev) < ncand[cells][:, None])[:, None]
            gi, si, li = torch.nonzero((b < threshold[sid][:, :, None]) & real, as_tuple=True)
            if gi.numel():
                yield sid[gi, si], cand[gi, li], b[gi, si, li]


def _evaluate_into(radius_fn, medial, points, rows, cols, out, chunk: int) -> None:
    """out[rows] = min(out[rows], f_cols(points[rows])) for (S,) int64 pairs, as the reference computes f."""
    dist, dirs = _unit(points[rows] - medial[cols])
    f = dist - _call_radius(radius_fn, cols, dirs, chunk)
    out.scatter_reduce_(0, rows, f, reduce="amin")


def exact_pass(radius_fn: RadiusFn, medial: torch.Tensor, points: torch.Tensor, bounds: torch.Tensor,
               act: torch.Tensor, out: torch.Tensor, chunk: int, cell: float | None = None,
               stats: dict | None = None) -> None:
    """Lower ``out[act]`` to the minimum over every i with b_i(x) < out(x) (in place): the reference
    :func:`.meshing._exact_pass`'s values (module docstring), without its dense (p, N) bound matrix.

    medial : (N, 3) float32; points : (P, 3) float32; bounds : (N,) float32; act : (A,) int64 rows of
    ``points`` / ``out`` ((P,) float32); ``cell`` None: dense bounds, a side length: cell lists
    (:func:`exact_pairs`; the same pairs). ``stats``, when a dict, receives ``pairs`` (radius evaluations).
    """
    if act.numel() == 0:
        return
    p, thr = points[act], out[act].clone()
    best = thr.clone()
    pend_r, pend_c, held, pairs = [], [], 0, 0
    for rows, cols, _ in exact_pairs(medial, p, bounds, thr, cell):
        pend_r.append(rows)
        pend_c.append(cols)
        held += rows.shape[0]
        if held >= chunk:
            _evaluate_into(radius_fn, medial, p, torch.cat(pend_r), torch.cat(pend_c), best, chunk)
            pairs += held
            pend_r, pend_c, held = [], [], 0
    if held:
        _evaluate_into(radius_fn, medial, p, torch.cat(pend_r), torch.cat(pend_c), best, chunk)
        pairs += held
    out[act] = best
    if stats is not None:
        stats["pairs"] = stats.get("pairs", 0) + pairs


def exact_pass_shrinking(radius_fn: RadiusFn, medial: torch.Tensor, points: torch.Tensor, bounds: torch.Tensor,
                         act: torch.Tensor, out: torch.Tensor, chunk: int, cell: float | None = None,
                         rounds: tuple[int, ...] = (8, 16, 32, 64, 128, 256), stats: dict | None = None) -> None:
    """The variant that stops early (not exact under the released bounds; module docstring), in place.

    Same arguments as :func:`exact_pass`. Each sample's pairs of :func:`exact_pairs` are taken in increasing
    bound order, in rounds of ``rounds[0]``, ``rounds[1]``, … pairs (the last size repeats): a pair is
    evaluated only when its bound is below the sample's running minimum at the start of its round. With
    true bounds (b_i ≤ f_i) the result is :func:`exact_pass`'s; otherwise it is ≥ it. ``stats`` receives
    ``pairs`` (evaluations) and ``pairs_exact`` (those :func:`exact_pass` makes).
    """
    if act.numel() == 0:
        return
    p, thr = points[act], out[act].clone()
    best = thr.clone()
    total, done = 0, 0
    for rows, cols, b in exact_pairs(medial, p, bounds, thr, cell):  # all pairs of a sample in one batch
        total += rows.shape[0]
        o = torch.argsort(b, stable=True)
        o = o[torch.argsort(rows[o], stable=True)]                  # by sample, then increasing bound
        rows, cols, b = rows[o], cols[o], b[o]
        first = torch.ones_like(rows, dtype=torch.bool)
        first[1:] = rows[1:] != rows[:-1]
        start = torch.cummax(torch.where(first, torch.arange(rows.shape[0], device=rows.device), 0), 0).values
        rank = torch.arange(rows.shape[0], device=rows.device) - start
        lo, i = 0, 0
        while True:
            size = rounds[min(i, len(rounds) - 1)]
            sel = (rank >= lo) & (rank < lo + size)
            if not bool(sel.any()):
                break
            sel &= b < best[rows]
            r, c = rows[sel], cols[sel]
            for a in range(0, r.shape[0], chunk):
                _evaluate_into(radius_fn, medial, p, r[a:a + chunk], c[a:a + chunk], best, chunk)
            done += int(r.shape[0])
            lo, i = lo + size, i + 1
    out[act] = best
    if stats is not None:
        stats["pairs"] = stats.get("pairs", 0) + done
        stats["pairs_exact"] = stats.get("pairs_exact", 0) + total
