"""Medial points of a closed mesh: GEM3D's Algorithm 1 (supplement), compiled and exact.

Algorithm (paper constants as defaults):

1. Sample ``num_samples`` surface points ``p_i`` with outward unit normals ``n_i``
   (uniform, area-weighted; the released code used the vertices of the mesh
   subdivided to edges ≤ 0.05, about 4.6k–5.8k points on the CAD benchmark meshes).
2. Local shape diameter ``β_i``: mean first-hit distance of ``num_rays = 50`` rays cast
   into the interior inside a ``cone_deg = 30°`` cone around ``−n_i``; misses (leaks of a
   not-quite-closed mesh) are replaced by the median of all hits, as in the released code.
3. Initialise ``q_i = p_i − ½ β_i n_i``.
4. For at most ``iterations = 50`` steps: take the ``k = 20`` nearest surface samples
   ``p_ij`` of ``q_i`` (exact k-NN); the kernel SDF is ``f(q) = Σ_j α_ij f_ij / Σ_j α_ij``
   with ``α_ij = exp(−‖q − p_ij‖² / σ²)``, ``σ² = 0.002`` and ``f_ij = (q − p_ij)·n_ij``
   (the signed distance to p_ij's tangent plane, negative inside). Its exact gradient is
   ``∇f = Σ_j w_j n_ij − (2/σ²) Σ_j w_j (f_ij − f)(q − p_ij)`` with ``w = α / Σα``.
   Step ``q̂ = q − λ_eff ∇f``; accept while ``‖q̂ − p_i‖ ≤ τ β_i`` (``τ = 0.6``), else the
   point stays where it is and is finished (with a deterministic gradient a rejected
   step would be proposed again forever).
4b. Keep inside (``keep_inside=True``, default). The kernel SDF is a local fit: across a
   wall thinner than the kernel (σ ≈ 0.045 against one-voxel shells of ≈ 0.004) its gradient
   does not vanish at the mid-plane, and a step of up to 16 · 1e-3 jumps the wall; outside,
   the gradient pushes the point further out. Without this, 5–30% of the points on thin shells
   ended outside and were dropped (27% on the 0.9%-thick 1002_tray_bottom), so thin parts lost
   their share of the medial set. Now (a) an initial point ``p − ½ β n`` that is outside (the
   cone's mean chord overshoots a thin or curved part) restarts at the midpoint of the inward
   chord from ``p`` along ``−n``; (b) every step is a segment tested against the mesh with one
   ray; a step that would cross the surface is taken back and the point's step halved (as after a
   medial-sheet crossing), so it approaches the surface but stays at its last inside position.
5. Re-centre (with 4b): a point that ended closer to the surface than ``β/4`` moves to the
   midpoint of the chord through it along its sample's normal, or else its nearest sample's
   (``medial_inside.recentre``: on walls thinner than the kernel the kernel SDF's minimum is not the
   mid-plane). Drop points
   that ended outside the mesh (the released ray-target script keeps only SDF < 0; with 4b
   only numerically grazing points remain).
6. Select ``num_points`` of the converged set: ``selection="coverage"`` (default) keeps an FPS
   core of half of them and spends up to the other half on places where surface samples are not
   visible from any of their 8 nearest medial points, the rest on an FPS fill that does not undo those
   picks (``geometry/medial_coverage.py``: on one-voxel shells an FPS of 2048 is too sparse for that).
   Where a thick part's face has its 8 nearest medial points in a thin part across a gap, no medial point
   can be among them: ``coverage_shallow`` (default) may then pick inside points at depth ``d_8 / 2`` under
   the face (not medial; ``info["selection_added_shallow"]`` counts them). ``"fps"`` = plain FPS. Radii =
   exact distance to the mesh.

Step size (why ``λ_eff`` and not ``λ = 0.1``): the paper's ``λ = 0.1`` was tuned on the
released code's gradient, a Monte-Carlo estimate of a Gaussian-smoothed SDF gradient
taken through the kernel weights only, with neighbours jittered around ``q`` by
``s = 0.003`` (std). That estimate equals ``(2 s² / σ²) ∇SDF ≈ 0.009 ∇SDF`` in
expectation, so the released code moves a point by ``≈ λ · 0.009 ≈ 1e-3`` per step.
Our gradient is the exact one of the kernel SDF (unit length near a surface sheet),
so we apply ``λ_eff = λ · grad_scale`` with ``grad_scale = 2 s² / σ²``: the same
effective step, without the Monte-Carlo noise. (``grad_scale=1`` = plain ``λ = 0.1`` on
the exact gradient: steps of ≈ 0.1 that the τβ test must reject; tests/test_medial.py
shows it is less accurate.)

Step control ("stop early when points converge"): a constant step never settles; it
oscillates across the medial sheet with amplitude ≈ the step. With
``step_control=True`` (default) each point keeps a step multiplier: it is halved each
time the point's gradient reverses direction (it crossed the medial sheet), and until
the first crossing it grows by ``growth = 1.5`` per step up to ``max_mult = 16``
(so points initialised far from the axis, e.g. near the edges of blocky parts, reach it
within the 50 iterations instead of travelling at most 50 · 1e-3). A point is finished
once its step is below ``tol``. Near the axis this is a bisection onto the sheet.
``step_control=False`` is the plain fixed step; ``growth=1`` turns off the acceleration.
The iteration stops when no point is left active.

k-NN: each point caches its ``candidates`` nearest samples (pykdtree); the k nearest
are chosen among them while that provably equals the exact k-NN (the k-th candidate
distance is ≤ the cache radius minus the drift since the query), else it is re-queried
(``geometry/knn.py``'s compiled search bounded by the previous candidates, pykdtree's answer bit for bit;
``FAST_REQUERY = False``: pykdtree). The result is identical to querying the tree at every step (tested).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from pykdtree.kdtree import KDTree

from .extent import longest_side
from .knn import build_knn_tree, requery_candidates
from .medial_inside import (ACTIVE, CONVERGED, FROZEN, REQUERY, inside_mask, recentre, start_inside,
                            take_back_crossings)
from .ray_build import cone_casts
from .raycast import morton_perm, ray_order

GRAD_SCALE_RELEASED = 2 * 0.003**2 / 0.002  # 2 s² / σ² of the released code (= 0.009)
# Issue #24: the k-NN cache of medial_iterations is refreshed by the compiled kd-tree of geometry/knn.py, each
# re-query bounded by the point's previous candidates (pykdtree's candidates bit for bit; ties go to pykdtree).
# False: every query through pykdtree, the previous path, kept as the reference (the same points, tested).
FAST_REQUERY = True
# Issue #24 (fourth round): shape_diameter builds its cone rays in one compiled pass in trace order
# (``geometry/ray_build.cone_rays``) and casts them with ``first_hit_prepared``. False: the numpy (N, R, 3) arrays
# through ``first_hit``, the previous path, kept as the reference (the same distances bit for bit, tested).
FUSED_DIAMETER_RAYS = True
REQUERY_LEAF = 64  # leaf size of that tree: a re-query's ball holds 50-150 samples (16: 9.5 µs a re-query, 64: 7.1)


@dataclass
class MedialResult:
    """Output of :func:`extract_medial`.

    points : (M, 3) float64 — selection from the converged set inside the mesh (step 6; all of it
        when smaller); the first half are an FPS in selection order with ``selection="coverage"``
    radii : (M,) float64 — exact distance of each point to the mesh surface
    num_full : int — size of the converged set inside the mesh (M = min(num_points, num_full))
    info : dict — counts and timings (``iterations``, ``converged``, ``frozen``, ``max_iter``,
        ``requeries``, ``backtracked``, ``reinitialised``, ``recentred``, ``dropped_outside``,
        ``ray_miss_fraction``, ``selection_*``, ``seconds_*``)
    """

    points: np.ndarray
    radii: np.ndarray
    num_full: int
    info: dict = field(default_factory=dict)


def fibonacci_directions(num: int) -> np.ndarray:
    """Near-uniform unit directions on the sphere (Fibonacci spiral).

    Returns (num, 3) float64, unit length; deterministic.
    """
    if num < 1:
        raise ValueError(f"num must be >= 1, got {num}")
    i = np.arange(num, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / num
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def random_directions(num: int, rng: np.random.Generator) -> np.ndarray:
    """Uniformly random unit directions. Returns (num, 3) float64."""
    if num < 1:
        raise ValueError(f"num must be >= 1, got {num}")
    d = rng.normal(size=(num, 3))
    n = np.linalg.norm(d, axis=1, keepdims=True)
    while (bad := (n[:, 0] < 1e-12)).any():  # measure-zero, but keep it exact
        d[bad] = rng.normal(size=(int(bad.sum()), 3))
        n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / n


def cone_directions(num: int, cone_deg: float) -> np.ndarray:
    """Fibonacci pattern on the spherical cap of half-angle ``cone_deg`` around +z.

    Uniform in solid angle (z uniform in [cos θ, 1]). Returns (num, 3) float64.
    """
    if num < 1:
        raise ValueError(f"num must be >= 1, got {num}")
    if not 0.0 < cone_deg <= 180.0:
        raise ValueError(f"cone_deg must be in (0, 180], got {cone_deg}")
    i = np.arange(num, dtype=np.float64) + 0.5
    c = np.cos(np.radians(cone_deg))
    z = 1.0 - (1.0 - c) * i / num
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _frames(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal t1, t2 (each (N, 3)) completing unit vectors ``axis`` (Duff et al. 2017)."""
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    s = np.where(z >= 0, 1.0, -1.0)
    a = -1.0 / (s + z)
    b = x * y * a
    t1 = np.stack([1.0 + s * x * x * a, s * b, -s * x], axis=1)
    t2 = np.stack([b, s + y * y * a, -y], axis=1)
    return t1, t2


def shape_diameter(points, normals, raycaster, *, num_rays: int = 50, cone_deg: float = 30.0,
                   rng: np.random.Generator, offset: float = 1e-5) -> tuple[np.ndarray, float]:
    """Local shape diameter by ray casting into the interior.

    points : (N, 3) float, normals : (N, 3) float (outward, unit)
    raycaster : object with ``first_hit(origins, directions)`` (see ``geometry.raycast``)
    offset : origins are moved by ``−offset · n`` so rays do not hit their own triangle

    Returns beta (N,) float64 (mean hit distance, misses replaced by the median of all
    hits) and the fraction of rays that missed.
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    if n.shape != p.shape:
        raise ValueError(f"normals must have the shape of points {p.shape}, got {n.shape}")
    cap = cone_directions(num_rays, cone_deg)  # (R, 3) around +z
    axis = -n
    t1, t2 = _frames(axis)
    # a random twist per point so the fixed cap pattern does not alias with the geometry
    tw = rng.uniform(0.0, 2.0 * np.pi, size=len(p))
    c, s = np.cos(tw)[:, None], np.sin(tw)[:, None]
    u1, u2 = c * t1 + s * t2, -s * t1 + c * t2
    dist = cone_casts(p, n, u1, u2, axis, cap, offset, raycaster) if FUSED_DIAMETER_RAYS else None
    if dist is None:
        dirs = (cap[None, :, 0:1] * u1[:, None, :] + cap[None, :, 1:2] * u2[:, None, :]
                + cap[None, :, 2:3] * axis[:, None, :])  # (N, R, 3)
        orig = np.broadcast_to((p - offset * n)[:, None, :], dirs.shape)
        # traced in the samples' Morton order (issue #24: the same distances, geometry/raycast.py)
        dist, _ = raycaster.first_hit(orig.reshape(-1, 3), dirs.reshape(-1, 3), order=ray_order(p, per=num_rays))
    dist = dist.reshape(len(p), num_rays)
    hit = np.isfinite(dist)
    if not hit.any():
        raise ValueError("no ray cast into the interior hit the mesh: is it closed and oriented outward?")
    dist = np.where(hit, dist, np.median(dist[hit]))
    return dist.mean(axis=1), float(1.0 - hit.mean())


def kernel_sdf_grad(q, nbr_points, nbr_normals, sigma2: float) -> tuple[np.ndarray, np.ndarray]:
    """Kernel SDF of Algorithm 1 and its exact gradient.

    q : (A, 3) float64 query points; nbr_points, nbr_normals : (A, K, 3) float64

    Returns f (A,) float64 and grad (A, 3) float64.
    """
    d = q[:, None, :] - nbr_points  # (A, K, 3)
    fj = np.einsum("akc,akc->ak", d, nbr_normals)
    r2 = np.einsum("akc,akc->ak", d, d)
    # subtract the per-row minimum: the weights are normalised, so this only avoids underflow
    a = np.exp(-(r2 - r2.min(axis=1, keepdims=True)) / sigma2)
    w = a / a.sum(axis=1, keepdims=True)
    f = np.einsum("ak,ak->a", w, fj)
    wf = w * (fj - f[:, None])
    grad = np.einsum("ak,akc->ac", w, nbr_normals) - (2.0 / sigma2) * np.einsum("ak,akc->ac", wf, d)
    return f, grad


@nb.njit(cache=True, nogil=True)
def _step_kernel(idx, q, p, n, lim2, cand, cand_c, cand_r, g_prev, step_mult, crossed, status,
                 k, sigma2, lam_eff, tol2, step_control, growth, max_mult):  # pragma: no cover - compiled
    """One Algorithm-1 step for the points ``idx`` (in place).

    The k nearest samples are chosen among cached candidates ``cand`` (the kc nearest
    of ``cand_c``, the kc-th at distance ``cand_r``). They are the true k nearest of ``q``
    when ``d_k ≤ cand_r − ‖q − cand_c‖`` (any other sample is ≥ that far from ``q``);
    otherwise the point is marked REQUERY and left unchanged.
    """
    kc = cand.shape[1]
    d2 = np.empty(kc)
    order = np.empty(k, dtype=np.int64)
    inv_s2 = 1.0 / sigma2
    for t in range(idx.shape[0]):
        i = idx[t]
        qx, qy, qz = q[i, 0], q[i, 1], q[i, 2]
        ex, ey, ez = qx - cand_c[i, 0], qy - cand_c[i, 1], qz - cand_c[i, 2]
        drift = np.sqrt(ex * ex + ey * ey + ez * ez)
        for j in range(kc):
            c = cand[i, j]
            dx, dy, dz = qx - p[c, 0], qy - p[c, 1], qz - p[c, 2]
            d2[j] = dx * dx + dy * dy + dz * dz
        # insertion sort of the first k slots of ``order`` (the k smallest of kc distances)
        nk = 0
        for j in range(kc):
            v = d2[j]
            if nk == k and v >= d2[order[k - 1]]:
                continue
            pos = nk if nk < k else k - 1
            while pos > 0 and d2[order[pos - 1]] > v:
                order[pos] = order[pos - 1]
                pos -= 1
            order[pos] = j
            if nk < k:
                nk += 1
        if np.sqrt(d2[order[k - 1]]) > cand_r[i] - drift:
            status[i] = REQUERY
            continue
        d2min = d2[order[0]]
        sa = sf = 0.0
        snx = sny = snz = 0.0
        sdx = sdy = sdz = 0.0
        sfx = sfy = sfz = 0.0
        for jj in range(k):
            j = order[jj]
            c = cand[i, j]
            dx, dy, dz = qx - p[c, 0], qy - p[c, 1], qz - p[c, 2]
            fj = dx * n[c, 0] + dy * n[c, 1] + dz * n[c, 2]
            a = np.exp(-(d2[j] - d2min) * inv_s2)  # shifted: weights are normalised anyway
            sa += a
            sf += a * fj
            snx += a * n[c, 0]
            sny += a * n[c, 1]
            snz += a * n[c, 2]
            sdx += a * dx
            sdy += a * dy
            sdz += a * dz
            sfx += a * fj * dx
            sfy += a * fj * dy
            sfz += a * fj * dz
        f = sf / sa
        # grad f = sum w n - (2/s2) sum w (f_j - f) d
        gx = (snx - 2.0 * inv_s2 * (sfx - f * sdx)) / sa
        gy = (sny - 2.0 * inv_s2 * (sfy - f * sdy)) / sa
        gz = (snz - 2.0 * inv_s2 * (sfz - f * sdz)) / sa
        if step_control:
            if gx * g_prev[i, 0] + gy * g_prev[i, 1] + gz * g_prev[i, 2] < 0.0:
                step_mult[i] *= 0.5  # the gradient reversed: the point crossed the medial sheet
                crossed[i] = True
            elif not crossed[i] and step_mult[i] * growth <= max_mult:
                step_mult[i] *= growth  # approach phase: accelerate until the first crossing
        s = lam_eff * step_mult[i]
        nx, ny, nz = qx - s * gx, qy - s * gy, qz - s * gz
        ox, oy, oz = nx - p[i, 0], ny - p[i, 1], nz - p[i, 2]
        g_prev[i, 0], g_prev[i, 1], g_prev[i, 2] = gx, gy, gz
        if ox * ox + oy * oy + oz * oz <= lim2[i]:
            q[i, 0], q[i, 1], q[i, 2] = nx, ny, nz
            status[i] = CONVERGED if s * s * min(1.0, gx * gx + gy * gy + gz * gz) < tol2 else ACTIVE
        else:
            status[i] = FROZEN


def medial_iterations(p, n, beta, q0, *, k: int = 20, sigma2: float = 0.002, lam: float = 0.1,
                      grad_scale: float = GRAD_SCALE_RELEASED, tau: float = 0.6, iterations: int = 50,
                      step_control: bool = True, growth: float = 1.5, max_mult: float = 16.0, tol: float = 1e-5,
                      candidates: int = 48, raycaster=None) -> tuple[np.ndarray, dict]:
    """The iterative phase of Algorithm 1 on all points (exact k-NN, compiled step).

    p, n : (N, 3) float64 surface samples and outward unit normals (the neighbour set)
    beta : (N,) float64 shape diameters; q0 : (N, 3) float64 initial points (q_i belongs to p_i)
    candidates : size of the cached neighbour list per point (re-queried only when the
        cached list can no longer prove that it holds the k nearest)
    raycaster : when given (``geometry.raycast``), a step whose segment crosses the mesh is taken
        back: the point stays at its last position, its step multiplier is halved and it stops
        accelerating (as after a medial-sheet crossing); once the step is below ``tol`` the point is
        finished there. Points that start inside therefore never leave the solid.

    Returns q (N, 3) float64 and counts (``iterations``, ``converged``, ``frozen``,
    ``max_iter`` = points still moving after the last iteration, ``requeries``,
    ``backtracked`` = steps taken back).
    """
    p = np.ascontiguousarray(p, dtype=np.float64)
    n = np.ascontiguousarray(n, dtype=np.float64)
    q = np.array(q0, dtype=np.float64, copy=True, order="C")
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"p must have shape (N, 3), got {p.shape}")
    for name, a, want in (("n", n, p.shape), ("q0", q, p.shape), ("beta", np.shape(beta), (len(p),))):
        got = a if isinstance(a, tuple) else a.shape
        if tuple(got) != tuple(want):
            raise ValueError(f"{name} must have shape {tuple(want)}, got {tuple(got)}")
    nq, ns = len(q), len(p)
    if ns < k:
        raise ValueError(f"need at least k = {k} surface samples, got {ns}")
    kc = min(max(candidates, k), ns)
    tree = KDTree(p)
    ktree = build_knn_tree(p, leaf_size=REQUERY_LEAF) if FAST_REQUERY else None
    cand = np.zeros((nq, kc), dtype=np.int64)
    cand_c = q.copy()
    cand_r = np.zeros(nq)

    def query(ids, warm=True):
        if ktree is not None and kc < ns and (warm or np.isfinite(q[ids]).all()):
            # the compiled search from the cached candidates (or, cold, along a Morton curve from the previous
            # point's); ties are left to pykdtree
            if not warm:
                ids = ids[morton_perm(q[ids])]
            ids = ids[requery_candidates(ktree, q, ids, cand, cand_c, cand_r, warm)]
            if len(ids) == 0:
                return
        dist, nb = tree.query(q[ids], k=kc)
        dist, nb = dist.reshape(len(ids), kc), nb.reshape(len(ids), kc)
        cand[ids] = nb
        cand_c[ids] = q[ids]
        cand_r[ids] = np.inf if kc == ns else dist[:, -1]

    lim2 = (tau * np.asarray(beta, dtype=np.float64)) ** 2
    status = np.full(nq, ACTIVE, dtype=np.int8)
    g_prev = np.zeros((nq, 3))
    step_mult = np.ones(nq)
    crossed = np.zeros(nq, dtype=np.bool_)
    args = (k, float(sigma2), float(lam * grad_scale), float(tol * tol), bool(step_control), float(growth),
            float(max_mult))
    query(np.arange(nq), warm=False)
    it = requeries = backtracked = 0
    for it in range(1, iterations + 1):
        act = np.flatnonzero(status == ACTIVE)
        if len(act) == 0:
            it -= 1
            break
        q_old = q[act]
        _step_kernel(act, q, p, n, lim2, cand, cand_c, cand_r, g_prev, step_mult, crossed, status, *args)
        rq = np.flatnonzero(status == REQUERY)
        if len(rq):
            requeries += len(rq)
            query(rq)
            status[rq] = ACTIVE
            _step_kernel(rq, q, p, n, lim2, cand, cand_c, cand_r, g_prev, step_mult, crossed, status, *args)
            assert not (status == REQUERY).any()
        if raycaster is not None:
            backtracked += take_back_crossings(act, q_old, q, g_prev, step_mult, crossed, status, raycaster,
                                                args[2], args[3])
    counts = {"iterations": it, "converged": int((status == CONVERGED).sum()),
              "frozen": int((status == FROZEN).sum()), "max_iter": int((status == ACTIVE).sum()),
              "requeries": requeries, "backtracked": backtracked}
    return q, counts


class _NearestSurface:
    """Closest-point queries on a triangle mesh; the search structure is built once.

    open3d's RaycastingScene where installed, else libigl's AABB tree (same values up to float32
    rounding). Calling it with points (N, 3) float returns distances (N,) float64 and the nearest
    face (N,) int64.
    """

    def __init__(self, mesh):
        self.v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        self.f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        try:
            import open3d as o3d
        except ImportError:  # pragma: no cover - open3d is a dependency
            self.scene = None
            return
        self.o3c = o3d.core
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.v.astype(np.float32)),
                                 o3d.core.Tensor(self.f.astype(np.uint32)))

    def __call__(self, points) -> tuple[np.ndarray, np.ndarray]:
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if len(pts) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        if self.scene is None:
            import igl

            d2, face, _ = igl.point_mesh_squared_distance(pts, self.v, self.f)
            return np.sqrt(np.asarray(d2, dtype=np.float64)), np.asarray(face, dtype=np.int64)
        ans = self.scene.compute_closest_points(self.o3c.Tensor(pts.astype(np.float32)))
        d = np.linalg.norm(ans["points"].numpy().astype(np.float64) - pts.astype(np.float32), axis=1)
        return d, ans["primitive_ids"].numpy().astype(np.int64)


def surface_distance(points, mesh) -> np.ndarray:
    """Exact unsigned distance from points to a triangle mesh.

    points : (N, 3) float. Returns (N,) float64. open3d's closest-point query where
    installed, else libigl's AABB tree (same values up to float32 rounding).
    """
    return _NearestSurface(mesh)(points)[0]


def _extend(pts, full, xs, xn, raycaster, extra: int, tol: float, k: int, shallow: bool, envelope_samples: int,
            envelope_resolution: int, mesh) -> tuple[np.ndarray, dict]:
    """extract_medial's ``max_points`` step: the visibility extension, then the envelope one with what is left."""
    from .medial_coverage import extend_for_coverage
    from .medial_envelope import extend_for_envelope

    n0 = len(pts)
    pts, c1 = extend_for_coverage(full, pts, xs, xn, raycaster, extra=extra, tol=tol, k=k, shallow=shallow)
    side = longest_side(mesh)
    pts, c2 = extend_for_envelope(pts, full, xs[:envelope_samples], xn[:envelope_samples], raycaster,
                                  voxel=side / envelope_resolution, extra=extra - (len(pts) - n0))
    out = {f"extended_{key}": v for key, v in {**c1, **c2}.items()}
    out["extended"] = len(pts) - n0
    return pts, out


def extract_medial(mesh, *, num_samples: int = 6000, num_points: int | None = 2048, rng: np.random.Generator,
                   raycaster=None, num_rays: int = 50, cone_deg: float = 30.0, k: int = 20, sigma2: float = 0.002,
                   lam: float = 0.1, grad_scale: float = GRAD_SCALE_RELEASED, tau: float = 0.6, iterations: int = 50,
                   step_control: bool = True, growth: float = 1.5, max_mult: float = 16.0, tol: float = 1e-5,
                   candidates: int = 48, drop_outside: bool = True, keep_inside: bool = True,
                   selection: str = "coverage", coverage_samples: int | None = None, coverage_budget: float = 0.5,
                   coverage_k: int = 8, coverage_tolerance: float = 1.0 / 256,
                   coverage_shallow: bool = True, envelope_repair: bool = False, envelope_budget: float = 0.1,
                   envelope_samples: int = 20_000, envelope_resolution: int = 128,
                   max_points: int | None = None) -> MedialResult:
    """Medial points of a closed, outward-oriented triangle mesh (Algorithm 1).

    mesh : trimesh.Trimesh, closed, consistently oriented outward (e.g. the watertight stage's)
    num_samples : surface samples = initial medial points
    num_points : size of the returned set (None = return the whole converged set)
    rng : numpy Generator (surface samples, cone twists, FPS start)
    raycaster : from ``geometry.raycast.make_raycaster(mesh)``; built here when None
    keep_inside : start every point inside and take back steps that would cross the surface
        (module docstring, step 4b); False = the plain iteration, whose escaped points are dropped
    selection : how ``num_points`` are chosen from a larger converged set: ``"fps"`` or ``"coverage"``
        (an FPS core plus points for uncovered places, ``geometry.medial_coverage``, step 6)
    coverage_samples, coverage_budget, coverage_k, coverage_tolerance : the coverage selection's surface
        samples (drawn here, independent of any stored sample; None = 50 per selected point, 102,400 for
        2048: on the two thin-shell fixtures worst off, 50k left 0.5% of the dense samples unseen, 100k 0.3%), share
        of ``num_points`` outside the FPS core, nearest medial points a sample may be seen from, and the
        visibility tolerance as a fraction of the mesh's longest side (1/256: one voxel)
    coverage_shallow : let the coverage selection add non-medial inside points under faces that no
        medial point can cover (step 6); False = medial points and chord midpoints only
    envelope_repair, envelope_budget, envelope_samples, envelope_resolution : after the coverage selection,
        swap up to ``envelope_budget · num_points`` FPS-fill points for points that put surface samples (the
        first ``envelope_samples`` of the selection's) back on the perfect-decoder envelope of the meshing's
        3-candidate rule (``medial_envelope.repair_envelope``: a patch needs a point that sees it *and* bounds
        it; lost = gap over one voxel of ``envelope_resolution``³). Off by default: on 4 ShapeNet fixtures it cut
        the estimated loss by 0.1-0.5 points for +0.5 s a shape, and F1 at 128³ moved by 0.0-0.24 (the grid's own
        ceiling, walls thinner than a voxel, dominates there: ``bench/envelope_ceiling.py``)
    max_points : a cap above ``num_points`` (None = no cap): after the ``num_points`` selection (unchanged: the
        result starts with it), up to ``max_points − num_points`` more points where the selection's samples are
        still not visible from their ``coverage_k`` nearest (``medial_coverage.extend_for_coverage``), then, with
        what is left, where the decoder's 3-candidate rule loses them (``medial_envelope.extend_for_envelope``);
        only as many as those samples need (``info["selection_extended"]``). Coverage selection only.
    other parameters : see the module docstring (paper constants by default)

    Returns a :class:`MedialResult`: ``points`` (M, 3) float64 and ``radii`` (M,) float64
    with M = min(num_points, num_full) (up to ``max_points`` with a cap); ``num_full`` = size of the converged set.
    """
    from .medial_coverage import select_for_coverage
    from .sampling import farthest_point_sample, sample_surface

    if num_samples < k + 1:
        raise ValueError(f"num_samples must be > k = {k}, got {num_samples}")
    if num_points is not None and num_points < 1:
        raise ValueError(f"num_points must be >= 1 or None, got {num_points}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if selection not in ("fps", "coverage"):
        raise ValueError(f"selection must be 'fps' or 'coverage', got {selection!r}")
    if max_points is not None and (num_points is None or max_points < num_points or selection != "coverage"):
        raise ValueError(f"max_points needs num_points <= max_points and selection='coverage', got max_points="
                         f"{max_points}, num_points={num_points}, selection={selection!r}")
    t0 = time.perf_counter()
    p, n, _ = sample_surface(mesh, num_samples, rng)
    keep = np.einsum("ij,ij->i", n, n) > 0.5  # degenerate faces have zero normals
    p, n = p[keep], n[keep]
    if len(p) < k + 1:
        raise ValueError(f"only {len(p)} surface samples on non-degenerate faces, need > {k}")
    if raycaster is None:
        from .raycast import make_raycaster

        raycaster = make_raycaster(mesh)
    t1 = time.perf_counter()
    beta, miss = shape_diameter(p, n, raycaster, num_rays=num_rays, cone_deg=cone_deg, rng=rng)
    q0 = p - 0.5 * beta[:, None] * n
    reinit = 0
    if keep_inside:
        q0, reinit = start_inside(p, n, q0, mesh, raycaster)
    t2 = time.perf_counter()
    q, counts = medial_iterations(p, n, beta, q0, k=k, sigma2=sigma2, lam=lam, grad_scale=grad_scale, tau=tau,
                                  iterations=iterations, step_control=step_control, tol=tol, candidates=candidates,
                                  growth=growth, max_mult=max_mult, raycaster=raycaster if keep_inside else None)
    recentred = 0
    if keep_inside:
        q, recentred = recentre(q, p, n, beta, tau, raycaster)
    t3 = time.perf_counter()
    inside = inside_mask(q, mesh, raycaster) if drop_outside else np.ones(len(q), dtype=bool)
    full = q[inside]
    if len(full) == 0:
        raise ValueError("no medial point ended inside the mesh: is it closed and oriented outward?")
    t4 = time.perf_counter()
    picked = {}
    if num_points is not None and num_points < len(full):
        start = int(rng.integers(len(full)))
        if selection == "coverage":
            xs, xn, _ = sample_surface(mesh, coverage_samples or 50 * num_points, rng)
            good = np.einsum("ij,ij->i", xn, xn) > 0.5  # degenerate faces have zero normals
            xs, xn = xs[good], xn[good]
            tol = coverage_tolerance * longest_side(mesh)
            pts, picked = select_for_coverage(full, xs, xn, raycaster, num_points=num_points, tol=tol, start=start,
                                              k=coverage_k, budget=coverage_budget, shallow=coverage_shallow)
            if envelope_repair and picked["filled"] > 0:
                from .medial_envelope import repair_envelope

                side = longest_side(mesh)
                pts, rep = repair_envelope(pts, picked["filled"], full, xs[:envelope_samples], xn[:envelope_samples],
                                           raycaster, voxel=side / envelope_resolution,
                                           budget=int(envelope_budget * num_points))
                picked.update(rep)
            if max_points is not None and max_points > num_points:
                pts, ext = _extend(pts, full, xs, xn, raycaster, max_points - num_points, tol, coverage_k,
                                   coverage_shallow, envelope_samples, envelope_resolution, mesh)
                picked.update(ext)
        else:
            pts = full[farthest_point_sample(full, num_points, start=start)]
    else:
        pts = full
    radii = _NearestSurface(mesh)(pts)[0]
    t5 = time.perf_counter()
    info = dict(counts, num_samples=int(len(p)), dropped_outside=int((~inside).sum()), ray_miss_fraction=miss,
                reinitialised=reinit, recentred=recentred, **{f"selection_{key}": v for key, v in picked.items()},
                raycast_backend=getattr(raycaster, "backend", "?"),
                seconds_sample=t1 - t0, seconds_diameter=t2 - t1, seconds_iterate=t3 - t2,
                seconds_finish=t5 - t3, seconds_select=t5 - t4)
    return MedialResult(points=pts, radii=radii, num_full=int(len(full)), info=info)
