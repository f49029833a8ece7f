"""Keeping medial points inside a closed mesh (``geometry/medial.py``, steps 4b and 5).

On walls thinner than the kernel of Algorithm 1 (σ ≈ 0.045 against one-voxel shells of ≈ 0.004) the
kernel SDF's gradient does not vanish at the mid-plane and a step can jump the wall; outside, the
gradient pushes the point further out. These helpers start every point inside, take back a step whose
segment crosses the surface, and re-centre points that ended on a face to the mid-plane of their chord.
All of them are ray casts through ``geometry.raycast`` (embree or open3d).
"""
from __future__ import annotations

import numpy as np
from pykdtree.kdtree import KDTree

# per-point status in medial_iterations (geometry/medial.py); take_back_crossings sets the first two
ACTIVE, CONVERGED, FROZEN, REQUERY = 0, 1, 2, 3


def take_back_crossings(act, q_old, q, g_prev, step_mult, crossed, status, raycaster, lam_eff, tol2) -> int:
    """Undo the steps of points ``act`` whose segment q_old → q meets the mesh (in place).

    A step is a straight segment, so a point that starts inside and never crosses the surface stays
    inside. Returns the number of steps taken back.
    """
    d = q[act] - q_old
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    moved = np.flatnonzero(length > 0)
    if len(moved) == 0:
        return 0
    # float32 ray casting: a hit up to a hair beyond the end still counts (the end is then on the surface);
    # a segment query: the traversal stops at its end, and at the first hit
    back = moved[raycaster.any_hit(q_old[moved], d[moved], length[moved] * (1 + 1e-6) + 1e-7)]
    if len(back) == 0:
        return 0
    ids = act[back]
    q[ids] = q_old[back]
    step_mult[ids] *= 0.5
    crossed[ids] = True
    g2 = np.minimum(1.0, np.einsum("ij,ij->i", g_prev[ids], g_prev[ids]))
    status[ids] = np.where((lam_eff * step_mult[ids]) ** 2 * g2 < tol2, CONVERGED, ACTIVE)
    return len(ids)


_INSIDE_DIRS = np.array([[0.5774, 0.5774, 0.5774], [-0.8018, 0.2673, 0.5345], [0.2673, -0.8018, -0.5345]])


def inside_mask(points, mesh, raycaster) -> np.ndarray:
    """Points inside a closed, outward-oriented mesh: the first hit along a ray is a back face.

    Three fixed directions, majority vote (one ray grazing an edge cannot flip the answer);
    a ray that escapes counts as outside.

    points : (N, 3) float. Returns (N,) bool.
    """
    pts = np.asarray(points, dtype=np.float64)
    dirs = _INSIDE_DIRS / np.linalg.norm(_INSIDE_DIRS, axis=1, keepdims=True)
    o = np.repeat(pts, len(dirs), axis=0)
    d = np.tile(dirs, (len(pts), 1))
    _, hit, face = raycaster.first_hit(o, d, return_index=True)
    fn = np.asarray(mesh.face_normals, dtype=np.float64)
    back = hit & (np.einsum("ij,ij->i", fn[np.maximum(face, 0)], d) > 0)
    return back.reshape(len(pts), len(dirs)).sum(axis=1) >= 2


def start_inside(p, n, q0, mesh, raycaster, offset: float = 1e-5) -> tuple[np.ndarray, int]:
    """Initial points moved inside where ``p − ½ β n`` is outside (the cone's mean chord overshoots
    thin or curved parts): they restart at the midpoint of the straight inward chord from p along −n,
    which lies inside a closed mesh. Returns q0 (N, 3) float64 and how many were moved.
    """
    out = np.flatnonzero(~inside_mask(q0, mesh, raycaster))
    if len(out) == 0:
        return q0, 0
    t, hit = raycaster.first_hit(p[out] - offset * n[out], -n[out])
    out, t = out[hit], t[hit]  # a ray escaping a leaky mesh: leave the point (it is dropped at the end)
    q0 = q0.copy()
    q0[out] = p[out] - (offset + 0.5 * t)[:, None] * n[out]
    return q0, int(len(out))


NEAR_SURFACE = 0.25  # a point closer to the surface than this times β is re-centred (see recentre)


def recentre(q, p, n, beta, tau, raycaster) -> tuple[np.ndarray, int]:
    """Points that ended near the surface move to the midpoint of the chord through them: the
    mid-plane of a thin wall.

    On walls much thinner than the kernel the kernel SDF's minimum is not the mid-plane (the 20
    neighbours are rarely split evenly between the two faces, and the imbalance outweighs the weak
    restoring term), so points drift onto a face, where step 4b stops them. A point is moved when a
    chord end is closer than ``NEAR_SURFACE · β`` (a medial point is ≈ β/2 deep) and the chord is no
    longer than the sample's own diameter allows (half-chord ≤ τ β); the midpoint of two first hits
    from an inside point is inside. The chord runs along the sample's normal ``±n_i``; points not moved
    that way (e.g. from a rim sample, whose normal lies in the wall's plane) try the normal of the
    nearest surface sample. Two rays per try: a closest-point query instead costs seconds for 6000
    points deep inside a 200k-face mesh.

    q, p, n : (N, 3) float64 points, their samples and outward normals; beta : (N,) float64
    Returns q (N, 3) float64 (a copy when changed) and how many moved.
    """
    q = q.copy()
    moved = _to_chord_midpoint(q, n, beta, tau, raycaster, np.arange(len(q)))
    rest = np.flatnonzero(~moved)
    if len(rest):
        _, j = KDTree(p).query(q[rest], k=1)
        moved[rest] = _to_chord_midpoint(q, n[np.asarray(j, dtype=np.int64).reshape(-1)], beta, tau, raycaster,
                                         rest)
    return q, int(moved.sum())


def _to_chord_midpoint(q, u, beta, tau, raycaster, ids) -> np.ndarray:
    """Move q[ids] (in place) to the midpoint of their chord along ±u (len(ids), 3) where _recentre's
    rule allows; returns (len(ids),) bool: which of them moved."""
    t_out, h_out = raycaster.first_hit(q[ids], u)
    t_in, h_in = raycaster.first_hit(q[ids], -u)
    ok = (h_out & h_in & (np.minimum(t_out, t_in) < NEAR_SURFACE * beta[ids])
          & (0.5 * (t_out + t_in) <= tau * beta[ids]))
    q[ids[ok]] += (0.5 * (t_out[ok] - t_in[ok]))[:, None] * u[ok]
    return ok
