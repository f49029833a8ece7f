"""Visibility coverage of a medial point set, and a final selection that keeps it high.

Visibility (what GEM3D's envelope decoder needs): a surface point x is *visible* from a medial point s
when the first hit of the ray from s towards x lies within ``tol`` of x (``tol`` = one voxel of a 256³
grid over the shape, 1/256 of its longest side). The *visibility coverage* of a set S is the share of
dense surface samples visible from at least one of their ``k = 8`` nearest points of S.

Why a selection step (measured on the 41 ShapeNet fixtures): on one-voxel shells (bathtubs, a car,
chairs) the coverage of an FPS of 2048 points is limited by their spacing (≈ 0.02 on a shell the size
of the frame) against a wall ≈ 0.004 thick: a medial point sees its own wall only at shallow angles,
and over a crease, a bend or the facets of a marching-cubes surface such a ray leaves the wall early.
The invisible samples sit on creases, bends and between parallel walls a few voxels apart, where
their 8 nearest medial points belong to the neighbouring wall. FPS spacing does not adapt to that;
:func:`select_for_coverage` keeps an FPS core and spends the rest of the budget where samples are not
covered.

What it cannot fix: a face of a thick part that faces a thin part across a gap narrower than the thick
part's half-thickness (a mug's filled inside next to its wall, a rifle's stock): its 8 nearest medial
points all lie in the thin part, behind the gap, while the thick part's own medial points, which see the
face, are farther away than that (on those fixtures the face is seen from one of the 32 or 128 nearest).
Only points that are not medial could enter the 8 nearest there.

:func:`extend_for_coverage` runs the same rounds from a finished selection (the medial stage's ``max_points``
cap). The decoder's own rule (3 candidates of smallest bound, not the 8 nearest) is in ``medial_envelope.py``.
"""
from __future__ import annotations

import numba as nb
import numpy as np
from pykdtree.kdtree import KDTree

from .affected import affected, affected_reference
from .raycast import ray_order

# Issue #24 (fourth round): sees() builds its segments in one compiled pass (``geometry/ray_build.py``: float32
# origins, unit directions and ends in the targets' Morton order) and casts them with ``first_hit_prepared``.
# False: the numpy arrays through ``first_hit``, the previous path, kept as the reference (the same answers, tested).
FUSED_SEES = True
# Issue #24 (fourth round): the FPS fill continues on buckets of the pool along its Morton curve
# (``_fps_continue_buckets``: the same picks). False: the plain kernel over the whole pool, the previous path,
# kept as the reference (tested).
BUCKET_FILL = True
FILL_BUCKET = 64
FILL_BUCKET_MIN = 512  # smaller pools: the plain kernel
# Issue #24 (fifth round): the samples a round's picks may affect are found by a compiled filter and pykdtree asked
# only for those (``geometry/affected.py``: the same samples). False: pykdtree's nearest pick of every sample so far,
# the previous path, kept as the reference (tested).
FILTERED_AFFECTED = True
# Issue #24 (fifth round): a re-checked sample whose nearest chosen point is the one of its previous check (the same
# index: the chosen points only grow at the end) keeps that point's answer instead of casting the same segment again.
# False: every re-check casts it, the previous path, kept as the reference (the same results, tested).
REUSE_NEAREST_SEES = True


def visible_candidates(points, medial, k: int, raycaster, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest medial points of each surface point and whether each sees it.

    points : (S, 3) float — surface points x
    medial : (n, 3) float — distinct medial points, n >= 1
    k : candidates per point (at most n are used)
    raycaster : ``geometry.raycast`` ray caster of the mesh
    tol : absolute distance between the first hit and x under which s sees x

    Returns idx (S, k') int64 indices into ``medial`` (nearest first) and visible (S, k') bool, k' = min(k, n).
    """
    x = np.ascontiguousarray(points, dtype=np.float64)
    s = np.ascontiguousarray(medial, dtype=np.float64)
    kk = min(k, len(s))
    _, idx = KDTree(s).query(x, k=kk)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(x), kk)
    return idx, sees(s[idx].reshape(-1, 3), np.repeat(x, kk, axis=0), raycaster, tol).reshape(len(x), kk)


def sees(origins, targets, raycaster, tol: float) -> np.ndarray:
    """Whether the first hit from each origin towards its target lies within ``tol`` of the target.

    origins, targets : (R, 3) float. Returns (R,) bool (False where origin = target: no direction).
    With ``FUSED_SEES`` the segments are built by ``ray_build.visibility_rays`` (the same rays and answers).
    """
    o = np.asarray(origins, dtype=np.float64)
    x = np.asarray(targets, dtype=np.float64)
    if FUSED_SEES and o.ndim == 2 and o.shape[1] == 3 and x.shape == o.shape and np.isfinite(tol) and tol >= 0:
        out = _sees_fused(np.ascontiguousarray(o), np.ascontiguousarray(x), raycaster, float(tol))
        if out is not None:
            return out
    v = x - o
    length = np.linalg.norm(v, axis=1)
    ok = length > 0
    out = np.zeros(len(o), dtype=bool)
    if ok.any():
        # the ray may end just past the target: a first hit beyond length + tol never counts. Traced in the
        # targets' Morton order (issue #24; the same results as in input order, geometry/raycast.py)
        t, hit = raycaster.first_hit(o[ok], v[ok], max_distance=(length[ok] + tol) * (1 + 1e-5),
                                     order=ray_order(x[ok]))
        out[ok] = hit & (np.abs(t - length[ok]) <= tol)
    return out


def _sees_fused(o, x, raycaster, tol: float):
    """sees() through ``ray_build.visibility_rays`` and ``first_hit_prepared``; None where the numpy path must
    decide (a ray it would reject: it raises)."""
    from .ray_build import segment_lengths, visibility_rays

    length, finite = segment_lengths(o, x)
    if not finite:
        return None
    rows = np.flatnonzero(length > 0)
    out = np.zeros(len(o), dtype=bool)
    if len(rows) == 0:
        return out
    order = ray_order(x[rows])
    if order is not None:
        rows = rows[order]
    o32, d32, t32 = visibility_rays(o, x, length, rows, tol)
    t = raycaster.first_hit_prepared(o32, d32, t32)
    out[rows] = np.isfinite(t) & (np.abs(t - length[rows]) <= tol)
    return out


def covered(points, medial, k: int, raycaster, tol: float, *, dist: str = "exact") -> tuple[np.ndarray, np.ndarray]:
    """Whether each point is visible from one of its k nearest medial points, and its k-th nearest distance.

    points : (S, 3) float; medial : (n, 3) float, n >= 1
    dist : what the second result holds: ``"exact"`` the k-th nearest distance ``d_k`` of every point;
        ``"bound"`` ``d_k`` where the point is not seen from its nearest medial point, and elsewhere an
        upper bound ``d_1 + r_k(s_1)`` (``r_k(s_1)``: the radius around the nearest medial point s_1 that
        holds k medial points, s_1 among them); ``"none"`` NaN. With "bound" and "none" only the points
        not seen from their nearest medial point, about a tenth, get a k-nearest query (that query is
        most of the cost).

    Returns covered (S,) bool and dist_k (S,) float64. The same covered as
    ``visible_candidates(...)[1].any(axis=1)``, with one ray per point and candidate rank only while the
    point is still unseen (most are seen from their nearest medial point).
    """
    return _covered(points, medial, k, raycaster, tol, dist)[:2]


def _covered(points, medial, k: int, raycaster, tol: float, dist: str, known=None) -> tuple:
    """:func:`covered`, plus seer (S,) int64: the nearest medial point that sees each point (-1 if none), and
    (nearest (S,) int64, sees (S,) bool): each point's nearest medial point and whether that one saw it (None for
    ``dist="exact"``), to pass as ``known`` to a later call.

    known : None, or that pair from a previous call on the same ``medial`` grown at its end (nearest -1: none);
    where the nearest is the same index, its answer is taken (the same segment) instead of cast again.
    """
    if dist not in ("exact", "bound", "none"):
        raise ValueError(f"dist must be 'exact', 'bound' or 'none', got {dist!r}")
    x = np.ascontiguousarray(points, dtype=np.float64)
    s = np.ascontiguousarray(medial, dtype=np.float64)
    kk = min(k, len(s))
    tree = KDTree(s)
    if dist == "exact":
        return *_covered_ranks(x, s, kk, raycaster, tol, tree, 0), None
    d1, nn = tree.query(x, k=1)
    nn = np.asarray(nn, dtype=np.int64).reshape(-1)
    if known is None:
        seen = sees(s[nn], x, raycaster, tol)
    else:
        prev_nn, prev_seen = known
        seen = np.array(prev_seen, dtype=bool)
        new = np.flatnonzero(nn != prev_nn)
        seen[new] = sees(s[nn[new]], x[new], raycaster, tol)
    nearest = (nn, seen.copy())  # before the other ranks' answers are added to seen
    seer = np.where(seen, nn, -1)
    d_k = np.full(len(x), np.nan)
    if dist == "bound":
        # the kk medial points nearest to s_1 lie within r of s_1, hence within d_1 + r of x (the margin
        # covers rounding: the bound only decides which points are re-checked, never a result)
        r = np.asarray(tree.query(s, k=kk)[0], dtype=np.float64).reshape(len(s), kk)[:, -1]
        d_k = (np.asarray(d1, dtype=np.float64).reshape(-1) + r[nn]) * (1 + 1e-9) + 1e-12
    rest = np.flatnonzero(~seen)
    if kk > 1 and len(rest):  # rank 0 is the nearest just tried
        seen[rest], dk_rest, seer[rest] = _covered_ranks(x[rest], s, kk, raycaster, tol, tree, 1)
        if dist == "bound":
            d_k[rest] = dk_rest
    elif dist == "bound" and len(rest):
        d_k[rest] = np.asarray(d1, dtype=np.float64).reshape(-1)[rest]
    return seen, d_k, seer, nearest


def _covered_ranks(x, s, kk, raycaster, tol, tree, first: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """_covered() from candidate rank ``first`` on, with the k-nearest query of every point."""
    dist, idx = tree.query(x, k=kk)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(x), kk)
    dist = np.asarray(dist, dtype=np.float64).reshape(len(x), kk)
    seen = np.zeros(len(x), dtype=bool)
    seer = np.full(len(x), -1, dtype=np.int64)
    for j in range(first, kk):
        todo = np.flatnonzero(~seen)
        if len(todo) == 0:
            break
        ok = sees(s[idx[todo, j]], x[todo], raycaster, tol)
        seen[todo] = ok
        seer[todo[ok]] = idx[todo[ok], j]
    return seen, dist[:, -1], seer


def visibility_coverage(points, medial, raycaster, tol: float, k: int = 8) -> float:
    """Share of ``points`` (S, 3) visible from at least one of their k nearest ``medial`` (n, 3) points."""
    if len(medial) == 0 or len(points) == 0:
        return 0.0
    return float(np.mean(covered(points, medial, k, raycaster, tol, dist="none")[0], dtype=np.float64))


@nb.njit(cache=True)
def _fps_continue_kernel(pool, d, m):
    """Greedy FPS from initial distances d (P,) float64 (modified); ties go to the first index (np.argmax)."""
    out = np.empty(m, dtype=np.int64)
    for i in range(m):
        j = 0
        best = d[0]
        for t in range(1, len(d)):
            if d[t] > best:
                best = d[t]
                j = t
        out[i] = j
        cx, cy, cz = pool[j, 0], pool[j, 1], pool[j, 2]
        for t in range(len(d)):
            dx = pool[t, 0] - cx
            dy = pool[t, 1] - cy
            dz = pool[t, 2] - cz
            e = np.sqrt(dx * dx + dy * dy + dz * dz)  # the same sum order as np.linalg.norm(axis=1)
            if e < d[t]:
                d[t] = e
        d[j] = -1.0  # never again (an exact duplicate of a chosen point has d = 0 > -1)
    return out


@nb.njit(cache=True, nogil=True)
def _fps_continue_buckets(pool, d, m, perm, bucket):  # pragma: no cover - compiled
    """_fps_continue_kernel on buckets: the pool in the Morton order ``perm`` cut into runs of ``bucket`` points
    with their boxes; a new point can only lower the distances of a bucket whose box is nearer than the bucket's
    largest distance, the others keep theirs (and their largest). The same distances at every step, so the same
    picks (ties: the lowest pool index, as np.argmax)."""
    n = pool.shape[0]
    nb_ = (n + bucket - 1) // bucket
    q = np.empty((n, 3))
    dq = np.empty(n)
    for t in range(n):
        q[t, 0], q[t, 1], q[t, 2] = pool[perm[t], 0], pool[perm[t], 1], pool[perm[t], 2]
        dq[t] = d[perm[t]]
    lo = np.empty((nb_, 3))
    hi = np.empty((nb_, 3))
    bmax = np.empty(nb_)
    barg = np.empty(nb_, dtype=np.int64)  # position in q of the bucket's largest distance (lowest index at ties)
    for b in range(nb_):
        a, e = b * bucket, min(n, (b + 1) * bucket)
        for c in range(3):
            lo[b, c] = q[a, c]
            hi[b, c] = q[a, c]
        bt = a
        for t in range(a, e):
            for c in range(3):
                lo[b, c] = min(lo[b, c], q[t, c])
                hi[b, c] = max(hi[b, c], q[t, c])
            if dq[t] > dq[bt] or (dq[t] == dq[bt] and perm[t] < perm[bt]):
                bt = t
        bmax[b], barg[b] = dq[bt], bt
    out = np.empty(m, dtype=np.int64)
    for i in range(m):
        bt = barg[0]
        for b in range(1, nb_):
            u = barg[b]
            if bmax[b] > dq[bt] or (bmax[b] == dq[bt] and perm[u] < perm[bt]):
                bt = u
        out[i] = perm[bt]
        dq[bt] = -1.0  # never again (the kernel's order: its own distance 0 is not below -1)
        cx, cy, cz = q[bt, 0], q[bt, 1], q[bt, 2]
        for b in range(nb_):
            if b != bt // bucket:
                dx = max(lo[b, 0] - cx, 0.0, cx - hi[b, 0])
                dy = max(lo[b, 1] - cy, 0.0, cy - hi[b, 1])
                dz = max(lo[b, 2] - cz, 0.0, cz - hi[b, 2])
                # the box distance is a lower bound of every point's (margin for rounding): nothing would change
                if np.sqrt(dx * dx + dy * dy + dz * dz) > bmax[b] * (1.0 + 1e-9):
                    continue
            a, e = b * bucket, min(n, (b + 1) * bucket)
            best = a
            for t in range(a, e):
                dx = q[t, 0] - cx
                dy = q[t, 1] - cy
                dz = q[t, 2] - cz
                v = np.sqrt(dx * dx + dy * dy + dz * dz)  # the same sum order as the kernel
                if v < dq[t]:
                    dq[t] = v
                if dq[t] > dq[best] or (dq[t] == dq[best] and perm[t] < perm[best]):
                    best = t
            bmax[b], barg[b] = dq[best], best
    return out


def _fps_continue(pool, chosen, m: int) -> np.ndarray:
    """Indices of ``m`` more points of ``pool`` (P, 3), farthest first from ``chosen`` (C, 3) and each other."""
    if m <= 0 or len(pool) == 0:
        return np.zeros(0, dtype=np.int64)
    d, _ = KDTree(np.ascontiguousarray(chosen, dtype=np.float64)).query(pool, k=1)
    d = np.array(d, dtype=np.float64).reshape(-1)
    pool = np.ascontiguousarray(pool, dtype=np.float64)
    if BUCKET_FILL and len(pool) >= FILL_BUCKET_MIN and np.isfinite(pool).all():
        from .raycast import morton_perm

        return _fps_continue_buckets(pool, d, min(m, len(pool)), morton_perm(pool), FILL_BUCKET)
    return _fps_continue_kernel(pool, d, min(m, len(pool)))


def _greedy_cover(cand_of: np.ndarray, valid: np.ndarray, limit: int) -> np.ndarray:
    """Greedy set cover by initial gain: candidate ids, best first, each covering at least one new sample.

    cand_of : (U, C) int64 candidate id per uncovered sample and slot; valid : (U, C) bool
    (that candidate would cover that sample). At most ``limit`` ids.
    """
    rows, cols = np.nonzero(valid)
    if len(rows) == 0 or limit <= 0:
        return np.zeros(0, dtype=np.int64)
    cid = cand_of[rows, cols]
    order = np.argsort(cid, kind="stable")
    cid, rows = cid[order], rows[order]
    ids, start, gain = np.unique(cid, return_index=True, return_counts=True)
    done = np.zeros(valid.shape[0], dtype=bool)
    left = valid.shape[0]
    picked = []
    # a candidate's gain only shrinks as others are taken: walk them by initial gain and take each one
    # that still covers a new sample
    for j in np.argsort(-gain, kind="stable"):
        g = rows[start[j]:start[j] + gain[j]]
        new = g[~done[g]]
        if len(new) == 0:
            continue
        picked.append(ids[j])
        done[new] = True
        left -= len(new)
        if len(picked) >= limit or left == 0:
            break
    return np.asarray(picked, dtype=np.int64)


def select_for_coverage(points, samples, normals, raycaster, *, num_points: int, tol: float, start: int,
                        k: int = 8, budget: float = 0.5, rounds: int = 8, candidates: int = 16,
                        offset: float = 1e-5, shallow: bool = True, repairs: int = 4) -> tuple[np.ndarray, dict]:
    """FPS core plus points chosen to make ``samples`` visible (module docstring).

    points : (N, 3) float64 — the converged medial set (inside the mesh), N > num_points
    samples, normals : (S, 3) float64 — surface samples used to find uncovered places, outward unit normals
    raycaster : ``geometry.raycast`` ray caster of the mesh; tol : visibility tolerance (absolute)
    num_points : size of the result; start : FPS start index into ``points``
    k : nearest medial points a sample may be seen from (as in the coverage); budget : share of
    ``num_points`` that may go to uncovered places (the rest is the FPS core); rounds : add-and-recheck
    rounds (measured on a bathtub: 4 → 8 rounds, coverage 0.9952 → 0.9958); candidates : nearest candidates tried
    per uncovered sample

    Round r brings in the r-th of ``rounds`` equal shares of the samples; then, for the samples so far
    not seen from any of their k nearest chosen points (at most an even share of the remaining budget
    per round), candidates for each are
    the unused points of the set and the midpoint of the sample's inward chord along −n (on a thin wall,
    the mid-plane point right under it, which sees it head-on); a candidate covers a sample when it sees it
    and is nearer than the sample's k-th nearest chosen point (so it enters that sample's k nearest);
    a greedy set cover picks among them. What the rounds leave of the budget goes to FPS.
    ``shallow`` (default): where the chord midpoint is farther from the sample than ``d_k / 2`` (a face of
    a thick part whose k nearest medial points lie in a thin part across a gap: no medial point can
    enter them), also the point of the chord at depth ``d_k / 2`` — not a medial point, but inside, it
    sees the face head-on and enters the k nearest of the samples around it (counted as ``added_shallow``).

    Returns chosen (num_points, 3) float64 — the FPS core in selection order first, then the added
    points, then the FPS fill — and counts (``core``, ``added_set``, ``added_chord``, ``added_shallow``, ``filled``,
    ``rounds``).
    """
    from .sampling import farthest_point_sample

    pts = np.ascontiguousarray(points, dtype=np.float64)
    x = np.ascontiguousarray(samples, dtype=np.float64)
    nx = np.ascontiguousarray(normals, dtype=np.float64)
    if not 0.0 <= budget < 1.0:
        raise ValueError(f"budget must be in [0, 1), got {budget}")
    if not 1 <= num_points < len(pts):
        raise ValueError(f"num_points must be in [1, {len(pts)}) for {len(pts)} points, got {num_points}")
    if x.shape != nx.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"samples and normals must both have shape (S, 3), got {x.shape} and {nx.shape}")
    core = num_points - int(budget * num_points)
    used = np.zeros(len(pts), dtype=bool)
    order = farthest_point_sample(pts, core, start=start)
    used[order] = True
    counts = {"core": core, "added_set": 0, "added_chord": 0, "added_shallow": 0, "filled": 0, "rounds": 0}
    # FPS order first: any prefix up to ``core`` is itself an FPS
    chosen, seer, d_k = _coverage_rounds(pts, used, [pts[order]], x, nx, raycaster, num_points, tol, k, rounds,
                                         candidates, offset, shallow, counts)
    cur = np.concatenate(chosen)
    fragile = np.flatnonzero(seer >= core)  # samples seen from a pick (and from no nearer point)
    fill, counts["fill_banned"] = _fill_keeping_coverage(pts, np.flatnonzero(~used), cur, num_points - len(cur),
                                                          x, fragile, d_k, k, raycaster, tol, repairs)
    counts["filled"] = int(len(fill))
    return np.concatenate([cur, pts[fill]]), counts


def _coverage_rounds(pts, used, chosen: list, x, nx, raycaster, total: int, tol: float, k: int, rounds: int,
                     candidates: int, offset: float, shallow: bool, counts: dict) -> tuple[list, np.ndarray, np.ndarray]:
    """The add-and-recheck rounds of :func:`select_for_coverage`, from the points ``chosen`` (a list of (C_j, 3)
    arrays) up to ``total`` points; ``used`` (N,) bool marks the points of ``pts`` already chosen (updated, as are
    ``counts``). Returns the new list of chosen arrays, seer (S,) int64 (index into their concatenation of the
    nearest point that sees each sample, -1 if none) and d_k (S,) float64 (exact where unseen, else an upper bound).
    """
    cur = np.concatenate(chosen)
    # each round brings in a fresh share of the samples: fixes made for the earlier ones are then
    # tested on places they were not made for (the fixes are local; on one sample set alone they cover
    # that set and leave gaps between its samples)
    chunk = np.linspace(0, len(x), rounds + 1).astype(np.int64)
    seen = np.zeros(len(x), dtype=bool)
    seer = np.full(len(x), -1, dtype=np.int64)  # index into cur (which only grows at its end)
    d_k = np.zeros(len(x))
    reuse = REUSE_NEAREST_SEES
    last_nn = np.full(len(x), -1, dtype=np.int64)  # each sample's nearest in cur at its last check (-1: none yet)
    last_sees = np.zeros(len(x), dtype=bool)  # and whether that point saw it
    for r in range(rounds):
        # d_k exact where a sample is unseen (it decides which candidates would enter its k nearest), an
        # upper bound where it is seen (only to find the samples a new point may change: a superset, so
        # the same results as exact distances everywhere, for a tenth of the k-nearest queries)
        sl = slice(chunk[r], chunk[r + 1])
        known = (last_nn[sl], last_sees[sl]) if reuse else None
        seen[sl], d_k[sl], seer[sl], (last_nn[sl], last_sees[sl]) = _covered(x[sl], cur, k, raycaster, tol, "bound",
                                                                             known)
        # an even share of what is left per round: picks made together push each other out of the
        # samples' k nearest, which only the next round's check sees
        room = -(-(total - len(cur)) // (rounds - r))
        un = np.flatnonzero(~seen[:chunk[r + 1]])
        if room == 0:
            break
        if len(un) == 0:
            continue
        counts["rounds"] += 1
        xu = x[un]
        # chord midpoints of the uncovered samples (where the inward ray hits: always on a closed mesh)
        nu = nx[un]
        t, hit = raycaster.first_hit(xu - offset * nu, -nu)
        xh, nh, half = xu[hit], nu[hit], 0.5 * t[hit]
        chord = xh - (offset + half)[:, None] * nh
        n_chord = len(chord)
        if shallow:
            depth = 0.5 * d_k[un][hit]
            deep = np.flatnonzero(half > depth)
            chord = np.concatenate([chord, xh[deep] - (offset + depth[deep])[:, None] * nh[deep]])
        free = np.flatnonzero(~used)
        pool = np.concatenate([pts[free], chord])
        kc = min(candidates, len(pool))
        dist, cand = KDTree(pool).query(xu, k=kc)
        dist = np.asarray(dist, dtype=np.float64).reshape(len(un), kc)
        cand = np.asarray(cand, dtype=np.int64).reshape(len(un), kc)
        near = dist < d_k[un, None]
        valid = np.zeros_like(near)
        valid[near] = sees(pool[cand[near]], np.repeat(xu[:, None, :], kc, axis=1)[near], raycaster, tol)
        pick = _greedy_cover(cand, valid, room)
        if len(pick) == 0:
            continue
        from_set = pick[pick < len(free)]
        used[free[from_set]] = True
        counts["added_set"] += len(from_set)
        n_shallow = int((pick >= len(free) + n_chord).sum())
        counts["added_chord"] += len(pick) - len(from_set) - n_shallow
        counts["added_shallow"] += n_shallow
        chosen.append(pool[pick])
        cur = np.concatenate(chosen)
        # only samples with a new point nearer than their k-th nearest can change status
        find = affected if FILTERED_AFFECTED else affected_reference
        aff = find(x[:chunk[r + 1]], d_k[:chunk[r + 1]], pool[pick])
        known = (last_nn[aff], last_sees[aff]) if reuse else None
        seen[aff], d_k[aff], seer[aff], (last_nn[aff], last_sees[aff]) = _covered(x[aff], cur, k, raycaster, tol,
                                                                                   "bound", known)
    return chosen, seer, d_k


def _fill_keeping_coverage(pts, free, cur, m: int, x, fragile, d_k, k: int, raycaster, tol: float,
                           repairs: int) -> tuple[np.ndarray, int]:
    """Indices into ``pts`` of ``m`` FPS fill points from ``free`` that do not undo the coverage picks.

    A fill point can push the one point that sees a sample out of that sample's k nearest: on a mug
    whose filled inside faces its thin wall, the FPS fill put wall points next to the face and undid
    the picks made for it (coverage 0.9998 before the fill, 0.993 after). The ``fragile`` samples
    (indices into ``x``: seen from a pick first) that a fill point comes nearer than their k-th nearest
    (``d_k``, or an upper bound of it) are re-checked with the fill; fill points among the k nearest of a sample that lost
    its view are banned and the fill is redone, at most ``repairs`` times. Returns (m,) int64 (fewer
    only if ``free`` is short) and how many were banned.
    """
    pool = free
    fill = pool[_fps_continue(pts[pool], cur, m)]
    if repairs <= 0 or len(fill) == 0:
        return fill, 0
    banned = np.zeros(len(pts), dtype=bool)
    for _ in range(repairs):
        if len(fragile) == 0:
            break
        tree = KDTree(pts[fill])
        d_f = np.asarray(tree.query(x[fragile], k=1)[0], dtype=np.float64).reshape(-1)
        aff = fragile[d_f < d_k[fragile]]
        if len(aff) == 0:
            break
        lost = aff[~covered(x[aff], np.concatenate([cur, pts[fill]]), k, raycaster, tol, dist="none")[0]]
        if len(lost) == 0:
            break
        kk = min(k, len(fill))
        dd, ii = tree.query(x[lost], k=kk)
        dd = np.asarray(dd, dtype=np.float64).reshape(len(lost), kk)
        ii = np.asarray(ii, dtype=np.int64).reshape(len(lost), kk)
        ban = fill[np.unique(ii[dd < d_k[lost, None]])]
        if (~banned[pool]).sum() - len(ban) < m:  # not enough points left to fill without them
            break
        banned[ban] = True
        pool = free[~banned[free]]
        fill = pool[_fps_continue(pts[pool], cur, m)]
    return fill, int(banned.sum())


def extend_for_coverage(points, chosen, samples, normals, raycaster, *, extra: int, tol: float, k: int = 8,
                        rounds: int = 8, candidates: int = 16, offset: float = 1e-5,
                        shallow: bool = True) -> tuple[np.ndarray, dict]:
    """Up to ``extra`` more points where ``samples`` are still not visible from their k nearest ``chosen`` points.

    points : (N, 3) float64 — the converged medial set; chosen : (M, 3) float64 — a selection (e.g.
    :func:`select_for_coverage`'s), kept as it is, first; samples, normals : (S, 3) float64 surface samples and
    outward unit normals; the other parameters as in :func:`select_for_coverage`, whose rounds this runs
    again from ``chosen`` (candidates: unused points of the set, chord midpoints and, with ``shallow``, chord
    points at depth ``d_k / 2``). Nothing is added where every sample is seen; there is no fill.
    Returns (M + a, 3) float64, a ≤ extra, and counts (``added_set``, ``added_chord``, ``added_shallow``, ``rounds``).
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    cur = np.ascontiguousarray(chosen, dtype=np.float64)
    x = np.ascontiguousarray(samples, dtype=np.float64)
    nx = np.ascontiguousarray(normals, dtype=np.float64)
    if cur.ndim != 2 or cur.shape[1] != 3 or len(cur) == 0:
        raise ValueError(f"chosen must have shape (M, 3) with M > 0, got {cur.shape}")
    if x.shape != nx.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"samples and normals must both have shape (S, 3), got {x.shape} and {nx.shape}")
    if extra < 0:
        raise ValueError(f"extra must be >= 0, got {extra}")
    counts = {"added_set": 0, "added_chord": 0, "added_shallow": 0, "rounds": 0}
    if extra == 0 or len(x) == 0:
        return cur.copy(), counts
    d0 = np.asarray(KDTree(cur).query(pts, k=1)[0], dtype=np.float64).reshape(-1)
    used = d0 == 0  # the set's points already chosen
    out, _, _ = _coverage_rounds(pts, used, [cur], x, nx, raycaster, len(cur) + int(extra), tol, k, rounds,
                                 candidates, offset, shallow, counts)
    return np.concatenate(out), counts
