"""The perfect-decoder envelope of a medial point set: bound radii, the envelope gap, and selections for it.

GEM3D's meshing (``model/meshing.py``, paper Eq. 2) evaluates, at a query x, only the 3 medial points s_i of
smallest bound ``‖x − s_i‖ − R_i`` (R_i: the 0.8-quantile of s_i's radii): with a perfect decoder (true
first-hit radii) a surface point is on the envelope only where one of those 3 *sees* it, i.e. a patch needs a
medial point that sees it *and* bounds it. :func:`envelope_gap` measures how far inside the envelope a surface
point is left (the medial stage's ``medial_envelope_miss``), :func:`repair_envelope` swaps FPS-fill points for
points that fix it and :func:`extend_for_envelope` appends such points (the medial stage's ``max_points`` cap).
"""
from __future__ import annotations

import numpy as np
from pykdtree.kdtree import KDTree

from .medial_coverage import _greedy_cover, sees
from .raycast import ray_order

# Issue #24 (fourth round): envelope_gap takes its candidates from one compiled search over blocks of the medial
# points (``geometry/bound_search.py``: the same sets; near ties are answered by smallest_bounds), and
# true_bound_radii lays its rays out as float32 in trace order (``geometry/ray_build.grid_casts``). False: the
# k-d trees of smallest_bounds for every point and the rays through first_hit, the previous path, kept as the
# reference (the same radii and gaps, tested).
FAST_BOUNDS = True


def true_bound_radii(medial, raycaster, *, num_dirs: int = 128, quantile: float = 0.8) -> np.ndarray:
    """Bound radii R_i of a perfect decoder: the ``quantile`` of the first-hit distances from each point.

    medial : (N, 3) float; raycaster : ``geometry.raycast`` ray caster of the mesh. Directions are the first
    ``num_dirs`` of the Fibonacci pattern the meshing uses (``model/meshing.bound_radii`` takes 1000; 128 give
    the same candidate rule up to the quantile's sampling noise). Misses count as 0.
    Returns (N,) float64.
    """
    from .medial import fibonacci_directions

    s = np.ascontiguousarray(medial, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3 or len(s) == 0:
        raise ValueError(f"medial must have shape (N, 3) with N > 0, got {s.shape}")
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {quantile}")
    d = fibonacci_directions(num_dirs)
    t = None
    if FAST_BOUNDS:  # the rays laid out in trace order as float32 (geometry/ray_build.py: the same distances)
        from .ray_build import grid_casts

        t = grid_casts(s, d, raycaster)
    if t is None:
        # traced in the points' Morton order (issue #24: the same distances, geometry/raycast.py)
        t, _ = raycaster.first_hit(np.repeat(s, num_dirs, axis=0), np.tile(d, (len(s), 1)),
                                   order=ray_order(s, per=num_dirs))
    t = np.where(np.isfinite(t), t, 0.0).reshape(len(s), num_dirs)
    return np.quantile(t, quantile, axis=1)


def smallest_bounds(points, medial, bounds, k: int = 3, *, bins: int = 16, near: int = 8,
                    chunk: int = 1 << 22) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest bounds ``b_i(x) = ‖x − s_i‖ − R_i`` of each point over *every* medial point, exactly.

    points : (S, 3) float; medial : (N, 3) float; bounds : (N,) float R_i. Returns values (S, k') float64
    ascending and index (S, k') int64, k' = min(k, N). Needed because a far medial point with a large R_i (a
    thick part's) can have the smallest bound: on a ShapeNet airplane the 32 nearest held the meshing's 3
    candidates for only part of the surface (lost share 1.0 % with them, 5.1 % with the exact search).

    How: the medial points are split into ``bins`` groups of equal size by R; in each group the ``near`` nearest
    of each point are searched (a k-d tree per group), which is exact for that group where the ``near``-th
    distance minus the group's largest R is not below the k-th smallest bound found over all groups (every
    other point of the group has a bound at least that); for the points where it is not, that group is searched
    by brute force (in blocks of about ``chunk`` pairs). :func:`smallest_bounds_reference` is the plain search.
    """
    x = np.ascontiguousarray(points, dtype=np.float64)
    s = np.ascontiguousarray(medial, dtype=np.float64)
    r = np.asarray(bounds, dtype=np.float64).reshape(-1)
    kk = min(int(k), len(s))
    if len(s) <= max(bins * near, 64):
        return _brute_bounds(x, s, r, kk, chunk)
    groups = np.array_split(np.argsort(r, kind="stable"), bins)
    vals_l, idx_l, dlast = [], [], []
    for g in groups:
        kn = min(near, len(g))
        dist, ii = KDTree(s[g]).query(x, k=kn)
        dist = np.asarray(dist, dtype=np.float64).reshape(len(x), kn)
        ii = g[np.asarray(ii, dtype=np.int64).reshape(len(x), kn)]
        vals_l.append(dist - r[ii])
        idx_l.append(ii)
        dlast.append(dist[:, -1] - r[g].max() if kn < len(g) else np.full(len(x), np.inf))
    vals, idx = _merge(np.concatenate(vals_l, axis=1), np.concatenate(idx_l, axis=1), kk)
    for g, floor in zip(groups, dlast):
        # points of g beyond its near list have bounds >= floor: only where floor < the k-th can one of them enter
        unsure = np.flatnonzero(floor < vals[:, -1])
        if len(unsure) == 0:
            continue
        bv, bi = _brute_bounds(x[unsure], s[g], r[g], min(kk, len(g)), chunk)
        vals[unsure], idx[unsure] = _merge(np.concatenate([vals[unsure], bv], axis=1),
                                           np.concatenate([idx[unsure], g[bi]], axis=1), kk, unique=True)
    return vals, idx


def _merge(vals, idx, kk: int, unique: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The kk smallest of each row of vals (S, C) with their idx, ascending (ties: lower column first);
    ``unique``: an index that appears twice in a row counts once."""
    if unique:
        o = np.argsort(idx, axis=1, kind="stable")
        si = np.take_along_axis(idx, o, axis=1)
        dup = np.zeros_like(si, dtype=bool)
        dup[:, 1:] = si[:, 1:] == si[:, :-1]
        v = np.take_along_axis(vals, o, axis=1)
        v = np.where(dup, np.inf, v)
        vals, idx = v, si
    o = np.argsort(vals, axis=1, kind="stable")[:, :kk]
    return np.take_along_axis(vals, o, axis=1), np.take_along_axis(idx, o, axis=1)


def _brute_bounds(x, s, r, kk: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """smallest_bounds over every medial point, in blocks: (S, kk) values ascending and indices."""
    vals = np.empty((len(x), kk))
    idx = np.empty((len(x), kk), dtype=np.int64)
    step = max(1, int(chunk) // max(1, len(s)))
    for a in range(0, len(x), step):
        xa = x[a:a + step]
        b = np.linalg.norm(xa[:, None, :] - s[None, :, :], axis=2) - r[None, :]
        sel = np.argpartition(b, kk - 1, axis=1)[:, :kk] if kk < len(s) else np.broadcast_to(np.arange(kk), b.shape)
        bv = np.take_along_axis(b, sel, axis=1)
        o = np.argsort(bv, axis=1, kind="stable")
        vals[a:a + step] = np.take_along_axis(bv, o, axis=1)
        idx[a:a + step] = np.take_along_axis(sel, o, axis=1)
    return vals, idx


def smallest_bounds_reference(points, medial, bounds, k: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """:func:`smallest_bounds`, one point at a time over every medial point (the plain reference)."""
    x = np.asarray(points, dtype=np.float64)
    s = np.asarray(medial, dtype=np.float64)
    r = np.asarray(bounds, dtype=np.float64)
    kk = min(int(k), len(s))
    vals, idx = np.empty((len(x), kk)), np.empty((len(x), kk), dtype=np.int64)
    for a in range(len(x)):
        b = np.linalg.norm(x[a] - s, axis=1) - r
        o = np.argsort(b, kind="stable")[:kk]
        vals[a], idx[a] = b[o], o
    return vals, idx


def envelope_gap(points, medial, bounds, raycaster, *, num_candidates: int = 3, pool: int | None = None) -> np.ndarray:
    """How far inside its envelope candidates a surface point is left by a perfect decoder (the meshing rule).

    points : (S, 3) float surface points x; medial : (N, 3) float; bounds : (N,) float R_i
    (:func:`true_bound_radii`). The meshing (``model/meshing.envelope_field``) evaluates, at x, the
    ``num_candidates`` medial points of smallest bound ``‖x − s_i‖ − R_i``; with true first-hit radii
    ``f_i(x) = ‖x − s_i‖ − t_i(x̂) ≥ 0`` on the surface, 0 exactly when s_i sees x. The gap is
    ``min`` over those candidates of ``f_i(x)``: 0 where a medial point sees x *and* bounds it, and about the
    depth of the envelope under x elsewhere. The candidates are searched over every medial point
    (:func:`smallest_bounds`, as the meshing does; with ``FAST_BOUNDS`` the same sets from
    ``bound_search.smallest_bound_sets``, near ties from :func:`smallest_bounds`); ``pool`` = an int takes them
    among that many nearest instead (an approximation, the rule before: a far point with a large bound is missed).
    Returns (S,) float64.
    """
    x = np.ascontiguousarray(points, dtype=np.float64)
    s = np.ascontiguousarray(medial, dtype=np.float64)
    r = np.asarray(bounds, dtype=np.float64).reshape(-1)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"points must have shape (S, 3), got {x.shape}")
    if r.shape != (len(s),):
        raise ValueError(f"bounds must have shape ({len(s)},) (one per medial point), got {r.shape}")
    if pool is None:
        finite = np.isfinite(x).all() and np.isfinite(s).all() and np.isfinite(r).all()
        if FAST_BOUNDS and len(x) and len(s) and finite:
            from .bound_search import smallest_bound_sets

            ci2, tie = smallest_bound_sets(x, s, r, num_candidates)
            if tie.any():  # the other search may break a tie at the k-th the other way: it decides
                ci2[tie] = smallest_bounds(x[tie], s, r, num_candidates)[1]
        else:
            _, ci2 = smallest_bounds(x, s, r, num_candidates)
        kc = ci2.shape[1]
        ci = ci2.reshape(-1)
        cd = np.linalg.norm(np.repeat(x, kc, axis=0) - s[ci], axis=1)
    else:
        kp = min(pool, len(s))
        kc = min(num_candidates, kp)
        dist, idx = KDTree(s).query(x, k=kp)
        dist = np.asarray(dist, dtype=np.float64).reshape(len(x), kp)
        idx = np.asarray(idx, dtype=np.int64).reshape(len(x), kp)
        b = dist - r[idx]
        sel = (np.argpartition(b, kc - 1, axis=1)[:, :kc] if kc < kp
               else np.broadcast_to(np.arange(kp), (len(x), kp)))
        ci = np.take_along_axis(idx, sel, axis=1).reshape(-1)
        cd = np.take_along_axis(dist, sel, axis=1).reshape(-1)
    o = s[ci]
    v = np.repeat(x, kc, axis=0) - o
    ok = cd > 0
    t = np.zeros(len(ci))
    if ok.any():
        th, hit = raycaster.first_hit(o[ok], v[ok])
        t[ok] = np.where(hit, th, 0.0)
    gap = np.where(ok, cd - t, 0.0)
    return np.maximum(gap, 0.0).reshape(len(x), kc).min(axis=1)


def envelope_gap_reference(points, medial, bounds, raycaster, *, num_candidates: int = 3) -> np.ndarray:
    """:func:`envelope_gap` with the candidates searched over every medial point, one point at a time (the
    plain reference: points (S, 3), medial (N, 3), bounds (N,); returns (S,) float64)."""
    x = np.asarray(points, dtype=np.float64)
    s = np.asarray(medial, dtype=np.float64)
    r = np.asarray(bounds, dtype=np.float64)
    out = np.zeros(len(x))
    for a in range(len(x)):
        dist = np.linalg.norm(x[a] - s, axis=1)
        cand = np.argsort(dist - r, kind="stable")[:num_candidates]
        best = np.inf
        for i in cand:
            if dist[i] == 0:
                best = 0.0
                continue
            t, hit = raycaster.first_hit(s[i:i + 1], (x[a] - s[i])[None])
            best = min(best, max(dist[i] - (t[0] if hit[0] else 0.0), 0.0))
        out[a] = best
    return out


def _envelope_candidates(cur, r_cur, x, nx, pool, raycaster, *, voxel: float, left: int, candidates: int,
                         max_lost: int, pool_near: int, offset: float):
    """One round of :func:`repair_envelope`: (lost sample count, picked points (a, 3), their bound radii (a,))."""
    gap = envelope_gap(x, cur, r_cur, raycaster)
    lost = np.flatnonzero(gap > voxel)
    if len(lost) == 0 or left <= 0:
        return len(lost), np.zeros((0, 3)), np.zeros(0)
    xl, nl = x[lost[:max_lost]], nx[lost[:max_lost]]  # samples are in random order: an even subset
    b3 = smallest_bounds(xl, cur, r_cur, 3)[0][:, -1]  # x's 3rd smallest bound: a candidate must beat it
    t, hit = raycaster.first_hit(xl - offset * nl, -nl)
    chord = xl[hit] - (offset + 0.5 * t[hit])[:, None] * nl[hit]
    near = np.unique(np.asarray(KDTree(pool).query(xl, k=min(pool_near, len(pool)))[1]).reshape(-1))
    cand = np.concatenate([chord, pool[near]])
    d0 = np.asarray(KDTree(cur).query(cand, k=1)[0]).reshape(-1)
    cand = cand[d0 > 0]  # not a point already chosen
    if len(cand) == 0:
        return len(lost), np.zeros((0, 3)), np.zeros(0)
    r_cand = true_bound_radii(cand, raycaster)
    kc = min(candidates, len(cand))
    dc, ic = KDTree(cand).query(xl, k=kc)
    dc = np.asarray(dc, dtype=np.float64).reshape(len(xl), kc)
    ic = np.asarray(ic, dtype=np.int64).reshape(len(xl), kc)
    ok = dc - r_cand[ic] < b3[:, None]
    valid = np.zeros_like(ok)
    valid[ok] = sees(cand[ic[ok]], np.repeat(xl[:, None, :], kc, axis=1)[ok], raycaster, 0.5 * voxel)
    pick = _greedy_cover(ic, valid, left)
    return len(lost), cand[pick], r_cand[pick]


def repair_envelope(chosen, removable: int, pool, samples, normals, raycaster, *, voxel: float, budget: int,
                    rounds: int = 2, candidates: int = 8, max_lost: int = 512, pool_near: int = 2,
                    offset: float = 1e-5
                    ) -> tuple[np.ndarray, dict]:
    """Swap FPS-fill points for points that put unseen surface back on the perfect-decoder envelope.

    chosen : (M, 3) float64, its last ``removable`` rows the FPS fill (last in FPS order last); pool : (P, 3)
    float64 other inside points (the converged medial set); samples, normals : (S, 3) float64 surface samples
    and outward unit normals; voxel : the gap (``envelope_gap``) above which a sample counts as lost; budget :
    at most this many swaps in all.

    The 8-nearest visibility rule is not the decoder's: the meshing evaluates, at x, only the 3 medial points of
    smallest bound ``‖x − s‖ − R_s``, so a patch needs a point that sees it *and* bounds it. A thick part's
    point (large R) next to a thin part takes those 3 slots on the thin part's surface without seeing it (on
    the ShapeNet airplanes 1–1.4 % of the surface, all of it seen by one of the 32 nearest). Per round: the lost
    samples; candidates for each are the midpoint of its inward chord along −n and the pool points near it;
    a candidate c covers x when it sees x and ``‖x − c‖ − R_c`` is below x's 3rd smallest bound (it enters
    the 3 and its f is 0 there); a greedy set cover picks, and as many fill points leave from the end.
    ``pool_near``: pool points per lost sample (its nearest). At most ``max_lost`` lost samples a round get
    candidates (the candidates' bound radii are most of the cost).
    Returns the new (M, 3) set (same size) and counts ``envelope_lost`` (samples lost before), ``envelope_swapped``.
    """
    cur = np.array(chosen, dtype=np.float64)
    x = np.ascontiguousarray(samples, dtype=np.float64)
    nx = np.ascontiguousarray(normals, dtype=np.float64)
    pool = np.ascontiguousarray(pool, dtype=np.float64)
    r_cur = true_bound_radii(cur, raycaster)
    counts = {"envelope_lost": 0, "envelope_swapped": 0}
    left = min(int(budget), int(removable))
    for r in range(rounds):
        n_lost, new, r_new = _envelope_candidates(cur, r_cur, x, nx, pool, raycaster, voxel=voxel, left=left,
                                                  candidates=candidates, max_lost=max_lost, pool_near=pool_near,
                                                  offset=offset)
        if r == 0:
            counts["envelope_lost"] = int(n_lost)
        if len(new) == 0:
            break
        end = len(cur) - (int(removable) - counts["envelope_swapped"])  # the fill still in place starts here
        keep = np.ones(len(cur), dtype=bool)
        keep[len(cur) - len(new):] = False  # the last fill points (last in FPS order)
        assert len(cur) - len(new) >= end
        cur = np.concatenate([cur[keep], new])
        r_cur = np.concatenate([r_cur[keep], r_new])
        # the swapped-in points now sit at the end: keep them out of the removable tail
        cur = np.concatenate([cur[:end], cur[len(cur) - len(new):], cur[end:len(cur) - len(new)]])
        r_cur = np.concatenate([r_cur[:end], r_cur[len(r_cur) - len(new):], r_cur[end:len(r_cur) - len(new)]])
        counts["envelope_swapped"] += len(new)
        left -= len(new)
    return cur, counts


def extend_for_envelope(chosen, pool, samples, normals, raycaster, *, voxel: float, extra: int, rounds: int = 2,
                        candidates: int = 8, max_lost: int = 512, pool_near: int = 2,
                        offset: float = 1e-5) -> tuple[np.ndarray, dict]:
    """:func:`repair_envelope` that appends instead of swapping: up to ``extra`` more points after ``chosen``.

    chosen : (M, 3) float64, kept as it is, first; pool, samples, normals, voxel and the rest as in
    :func:`repair_envelope`. Returns (M + a, 3) float64, a ≤ extra, and counts ``envelope_lost`` (samples lost
    before) and ``envelope_added``.
    """
    cur = np.array(chosen, dtype=np.float64)
    if cur.ndim != 2 or cur.shape[1] != 3 or len(cur) == 0:
        raise ValueError(f"chosen must have shape (M, 3) with M > 0, got {cur.shape}")
    if extra < 0:
        raise ValueError(f"extra must be >= 0, got {extra}")
    x = np.ascontiguousarray(samples, dtype=np.float64)
    nx = np.ascontiguousarray(normals, dtype=np.float64)
    pool = np.ascontiguousarray(pool, dtype=np.float64)
    r_cur = true_bound_radii(cur, raycaster)
    counts = {"envelope_lost": 0, "envelope_added": 0}
    left = int(extra)
    for r in range(rounds):
        n_lost, new, r_new = _envelope_candidates(cur, r_cur, x, nx, pool, raycaster, voxel=voxel, left=left,
                                                  candidates=candidates, max_lost=max_lost, pool_near=pool_near,
                                                  offset=offset)
        if r == 0:
            counts["envelope_lost"] = int(n_lost)
        if len(new) == 0:
            break
        cur = np.concatenate([cur, new])
        r_cur = np.concatenate([r_cur, r_new])
        counts["envelope_added"] += len(new)
        left -= len(new)
    return cur, counts
