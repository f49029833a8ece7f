"""Compiled builders of the medial stage's ray batches, in the casters' form and in trace order.

Why (issue #24, fourth round): the shape diameter's 300k cone rays, the visibility tests' segments
(``medial_coverage.sees``: about 175k a shape) and the bound radii's 262k rays (``medial_envelope.true_bound_radii``)
were built in numpy (broadcast (N, R, 3) directions, norms, masks, gathers, repeats), then validated, normalised,
rounded and permuted again by ``first_hit``: about 45, 50 and 30 ms a shape.
Here one numba pass writes float32 origins and unit directions (and float32 ray ends) straight in the trace
order, and ``first_hit_prepared`` casts them.

Every value is the numpy path's: the same float64 operations in the same order (no fast-math), each direction
normalised by ``sqrt((x·x + y·y) + z·z)`` (``raycast._unit_directions``' ``np.linalg.norm``), then rounded to
float32; rays that the numpy path would reject (a direction not finite or zero, an origin not finite) are
reported, and the callers then take the numpy path, which raises its error. Tested bit for bit against it.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .raycast import point_order


@nb.njit(cache=True, nogil=True)
def cone_rays(p, n, u1, u2, axis, cap, offset, perm):  # pragma: no cover - compiled
    """The shape diameter's rays (``medial.shape_diameter``), traced point by point in the order ``perm``.

    p, n, u1, u2, axis : (N, 3) float64 (samples, normals, the twisted frame and −n); cap : (R, 3) float64 the cone
    pattern around +z; offset : origins at p − offset·n; perm : (N,) int64 the order of the points.
    Row a·R + j is point perm[a]'s j-th ray: origin float32(p − offset·n), unit direction of
    ``cap_j0·u1 + cap_j1·u2 + cap_j2·axis`` (float64, normalised, then float32). Returns origins (N·R, 3)
    float32, units (N·R, 3) float32 and ok (False: a direction not finite or zero, or an origin not finite).
    """
    m, nr = perm.shape[0], cap.shape[0]
    o32 = np.empty((m * nr, 3), dtype=np.float32)
    d32 = np.empty((m * nr, 3), dtype=np.float32)
    ok = True
    for a in range(m):
        i = perm[a]
        ox = np.float32(p[i, 0] - offset * n[i, 0])
        oy = np.float32(p[i, 1] - offset * n[i, 1])
        oz = np.float32(p[i, 2] - offset * n[i, 2])
        if not (np.isfinite(ox) and np.isfinite(oy) and np.isfinite(oz)):
            ok = False
        for j in range(nr):
            r = a * nr + j
            c0, c1, c2 = cap[j, 0], cap[j, 1], cap[j, 2]
            dx = c0 * u1[i, 0] + c1 * u2[i, 0] + c2 * axis[i, 0]
            dy = c0 * u1[i, 1] + c1 * u2[i, 1] + c2 * axis[i, 1]
            dz = c0 * u1[i, 2] + c1 * u2[i, 2] + c2 * axis[i, 2]
            nrm = np.sqrt(dx * dx + dy * dy + dz * dz)
            if np.isfinite(nrm) and nrm > 0:
                d32[r, 0], d32[r, 1], d32[r, 2] = np.float32(dx / nrm), np.float32(dy / nrm), np.float32(dz / nrm)
            else:
                ok = False
                d32[r, 0], d32[r, 1], d32[r, 2] = np.float32(1.0), np.float32(0.0), np.float32(0.0)
            o32[r, 0], o32[r, 1], o32[r, 2] = ox, oy, oz
    return o32, d32, ok


@nb.njit(cache=True, nogil=True)
def segment_lengths(o, x):  # pragma: no cover - compiled
    """o, x : (R, 3) float64 → ‖x − o‖ (R,) float64 (``np.linalg.norm(x - o, axis=1)``) and whether every length
    and every origin (rounded to float32, as ``first_hit`` checks it) is finite."""
    length = np.empty(o.shape[0])
    finite = True
    for i in range(o.shape[0]):
        vx, vy, vz = x[i, 0] - o[i, 0], x[i, 1] - o[i, 1], x[i, 2] - o[i, 2]
        length[i] = np.sqrt(vx * vx + vy * vy + vz * vz)
        if not (np.isfinite(length[i]) and np.isfinite(np.float32(o[i, 0])) and np.isfinite(np.float32(o[i, 1]))
                and np.isfinite(np.float32(o[i, 2]))):
            finite = False
    return length, finite


@nb.njit(cache=True, nogil=True)
def visibility_rays(o, x, length, rows, tol):  # pragma: no cover - compiled
    """The rays of ``medial_coverage.sees`` for the rows ``rows`` (R',) int64 (length > 0, in trace order).

    o, x : (R, 3) float64 origins and targets; length : (R,) float64 ‖x − o‖; tol : the visibility tolerance.
    Returns origins (R', 3) float32, unit directions of x − o (R', 3) float32 and ray ends (R',) float32
    ``float32((length + tol) · (1 + 1e-5))``, the values ``first_hit`` traces for sees' arguments.
    """
    m = rows.shape[0]
    o32 = np.empty((m, 3), dtype=np.float32)
    d32 = np.empty((m, 3), dtype=np.float32)
    t32 = np.empty(m, dtype=np.float32)
    for a in range(m):
        i = rows[a]
        vx, vy, vz = x[i, 0] - o[i, 0], x[i, 1] - o[i, 1], x[i, 2] - o[i, 2]
        nrm = np.sqrt(vx * vx + vy * vy + vz * vz)
        d32[a, 0], d32[a, 1], d32[a, 2] = np.float32(vx / nrm), np.float32(vy / nrm), np.float32(vz / nrm)
        o32[a, 0], o32[a, 1], o32[a, 2] = np.float32(o[i, 0]), np.float32(o[i, 1]), np.float32(o[i, 2])
        t32[a] = np.float32((length[i] + tol) * (1 + 1e-5))
    return o32, d32, t32


def cone_casts(p, n, u1, u2, axis, cap, offset, raycaster):
    """``medial.shape_diameter``'s first-hit distances (N·R,) float64 (``inf``: a miss) in input order, the rays
    built by :func:`cone_rays` in the samples' Morton order (``raycast.point_order``) and cast by
    ``first_hit_prepared``; None where the numpy path must decide (a ray it would reject: it raises).

    p, n, u1, u2, axis : (N, 3) float64; cap : (R, 3) float64; offset : float (see :func:`cone_rays`).
    """
    nr = len(cap)
    perm = point_order(p, per=nr)
    o32, d32, ok = cone_rays(p, n, *(np.ascontiguousarray(a) for a in (u1, u2, axis, cap)), float(offset),
                             np.arange(len(p)) if perm is None else perm)
    if not ok:
        return None
    return _input_order(raycaster.first_hit_prepared(o32, d32), perm, nr)


def grid_casts(points, directions, raycaster):
    """First-hit distances from every point along every direction, (M·D,) float64 (``inf``: a miss), row i·D + j
    for point i and direction j: ``first_hit(np.repeat(points, D, 0), np.tile(directions, (M, 1)),
    order=ray_order(points, per=D))[0]``, with the D directions normalised and rounded once (the same float32
    rows) and the rays laid out in trace order as float32; None where the numpy path must decide (an origin not
    finite in float32: it raises).

    points : (M, 3) float64; directions : (D, 3) float, finite and non-zero (ValueError otherwise, as first_hit).
    """
    from .raycast import _unit_directions

    units = _unit_directions(directions)
    o32 = np.ascontiguousarray(points, dtype=np.float32)
    if not np.isfinite(o32).all():
        return None
    nd = len(units)
    perm = point_order(points, per=nd)
    t = raycaster.first_hit_prepared(np.repeat(o32 if perm is None else o32[perm], nd, axis=0),
                                     np.tile(units, (len(o32), 1)))
    return _input_order(t, perm, nd)


def _input_order(t, perm, per):
    """t : (M·per,) float64 per-ray results, the rays of point perm[a] in rows a·per … a·per + per − 1 → the
    same results with point i's rays in rows i·per …; perm None: already in input order."""
    if perm is None:
        return t
    dist = np.empty(len(t))
    dist.reshape(len(perm), per)[perm] = t.reshape(len(perm), per)
    return dist
