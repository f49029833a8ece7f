"""First-hit ray casting against a triangle mesh, behind one interface over two backends.

Backends (each optional, see :func:`available_backends`):

* ``embree`` — Intel Embree through ``embreex`` (the library trimesh's
  ``trimesh.ray.ray_pyembree.RayMeshIntersector`` wraps). Called directly: trimesh's
  ``intersects_first`` returns only triangle ids, and its ``intersects_location`` does
  a multi-hit pass; we need the hit distance, which ``EmbreeScene.run(output=1)``
  gives as ``tfar``. ``run`` releases the GIL, so chunks run on a thread pool.
* ``open3d`` — ``open3d.t.geometry.RaycastingScene`` (Embree 3/4 inside, its own
  thread pool).

Both work in float32 (as Embree does); distances are returned as float64 Euclidean
distances along the *normalised* directions, ``inf`` where the ray misses.

Default backend (``backend="auto"``): the faster one by measurement. ``bench/medial.py``
times both on the same 2048 × 1000 ray targets (fixed_top.ply) on the 2-core machine
shared with other jobs. Single-threaded, three runs: embree 6.0 / 4.5 / 1.7 M rays/s,
open3d 3.9 / 3.6 / 1.9 M rays/s (the last run under a load average of ~4, within noise);
with 2 threads both 4–9 M rays/s. A preprocessing worker runs one per core, so
single-threaded speed decides: ``auto`` prefers embree and falls back to open3d.
"""
from __future__ import annotations

import importlib.util
import os
from concurrent.futures import ThreadPoolExecutor

import numba as nb
import numpy as np

BACKENDS = ("embree", "open3d")  # in order of preference for "auto" (see module docstring)
_CHUNK = 1 << 19  # rays per backend call: bounds temporary memory (embree returns 7 arrays)
_EMBREE_MISS = np.float32(1e37)  # embreex's initial tfar, kept by rays that hit nothing
# Issue #24: callers trace large batches of rays in the Morton order of a point each ray belongs to
# (``ray_order``: its sample, target or origin), so that rays walking similar paths through the BVH follow one
# another (raypairs' 800k patch rays: 2.4x fewer CPU seconds, bench/profile_stages.py --baseline coherent; a ray's
# result does not depend on the order).
# False: input order, the previous path, kept as the reference (the same results bit for bit, tested).
COHERENT_RAYS = True
ORDER_MIN = 4096  # fewer rays than this are traced in input order (sorting would cost more than it saves)
# Issue #24 (third round): first_hit validates, normalises, rounds to float32 and permutes its rays in one compiled
# pass (``_prepare_rays``: the numpy path's operations in its order) and puts the results back with one scatter;
# the numpy passes cost about 150 ns a ray (40 ms of 155 for 262k rays). False: the numpy path, kept as the
# reference (the same rays and results bit for bit, and the same errors, tested).
FUSED_RAY_PREP = True


def available_backends() -> list[str]:
    """Names of the installed backends, in order of preference."""
    out = []
    for name, module in (("embree", "embreex"), ("open3d", "open3d")):
        if importlib.util.find_spec(module) is not None:
            out.append(name)
    return out


def _default_threads() -> int:
    # a preprocessing worker asks its kernels for one thread through OMP_NUM_THREADS (pipelines/executors.py)
    env = os.environ.get("OMP_NUM_THREADS", "")
    if env.isdigit() and int(env) >= 1:
        return int(env)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(getattr(mesh, "vertices", None) if not isinstance(mesh, tuple) else mesh[0])
    f = np.asarray(getattr(mesh, "faces", None) if not isinstance(mesh, tuple) else mesh[1])
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise ValueError(f"mesh vertices must have shape (V, 3) with V > 0, got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ValueError(f"mesh faces must have shape (F, 3) with F > 0, got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"mesh faces must be integers, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"mesh faces index outside [0, {len(v)}): range [{f.min()}, {f.max()}]")
    if not np.isfinite(v).all():
        raise ValueError("mesh vertices contain NaN or inf")
    return v, f


def _ray_arrays(origins, directions) -> tuple[np.ndarray, np.ndarray]:
    """origins, directions → the same as arrays, both (N, 3) (ValueError naming the shapes otherwise)."""
    o = np.asarray(origins)
    d = np.asarray(directions)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"origins must have shape (N, 3), got {o.shape}")
    if d.shape != o.shape:
        raise ValueError(f"directions must have the shape of origins {o.shape}, got {d.shape}")
    return o, d


def _check_rays(origins, directions) -> tuple[np.ndarray, np.ndarray]:
    o, d = _ray_arrays(origins, directions)
    d = _unit_directions(d)
    return _as_origins(o), d


def _unit_directions(d) -> np.ndarray:
    """(N, 3) → (N, 3) float32 unit rows (normalised in float64, row by row)."""
    d = np.asarray(d, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"directions must have shape (D, 3), got {d.shape}")
    norm = np.linalg.norm(d, axis=1)
    if len(d) and not (np.isfinite(norm).all() and norm.min() > 0):
        raise ValueError("directions must be finite and non-zero")
    return np.ascontiguousarray(d / norm[:, None], dtype=np.float32)


def _check_ends(max_distance, n: int) -> np.ndarray:
    """(n,) float → (n,) float32 ray ends, each > 0 and not NaN."""
    t = np.asarray(max_distance, dtype=np.float64)
    if t.shape != (n,):
        raise ValueError(f"max_distance must have shape ({n},), one end per ray, got {t.shape}")
    if n and not (t > 0).all():
        raise ValueError("max_distance must be > 0 (and not NaN) for every ray")
    return t.astype(np.float32)


def _as_origins(o) -> np.ndarray:
    o = np.ascontiguousarray(o, dtype=np.float32)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"origins must have shape (N, 3), got {o.shape}")
    if not np.isfinite(o).all():
        raise ValueError("origins contain NaN or inf")
    return o


class _Raycaster:
    """Common front end: validation, chunking, threading. Subclasses implement ``_cast``."""

    backend = ""

    def __init__(self, nthreads: int | None):
        if nthreads is not None and nthreads < 1:
            raise ValueError(f"nthreads must be >= 1 or None, got {nthreads}")
        self.nthreads = _default_threads() if nthreads is None else int(nthreads)

    def first_hit(self, origins, directions, *, max_distance=None, return_index: bool = False, order=None):
        """Distance to the first surface hit along each ray.

        origins : (N, 3) float, directions : (N, 3) float, non-zero (normalised here)
        max_distance : None, or (N,) float > 0: rays end there; a first hit that is not nearer than
            its ray's end counts as a miss. The same answer as the unbounded cast with the far hits
            masked, but the traversal skips everything beyond the end (segments inside a mesh
            cost a fraction of a full ray)
        return_index : also return the hit face index
        order : None, or (N,) int permutation (e.g. :func:`ray_order`): the order the rays are traced in.
            Results come back in input order; each ray's result does not depend on the order, so only the
            speed changes (rays that follow one another walk similar paths through the BVH)

        Returns distances (N,) float64 (``inf`` for misses), hit (N,) bool and, with
        ``return_index``, face (N,) int64 (-1 for misses).
        """
        if FUSED_RAY_PREP and np.asarray(origins).dtype in (np.float32, np.float64):
            return self._first_hit_fused(origins, directions, max_distance, return_index, order)
        o, d = _check_rays(origins, directions)
        n = len(o)
        tfar = None if max_distance is None else _check_ends(max_distance, n)
        dist = np.full(n, np.inf, dtype=np.float64)
        face = np.full(n, -1, dtype=np.int64) if return_index else None
        if order is not None:
            perm = np.asarray(order)
            if (perm.shape != (n,) or not np.issubdtype(perm.dtype, np.integer)
                    or (n and (perm.min() < 0 or perm.max() >= n or np.bincount(perm, minlength=n).max() > 1))):
                raise ValueError(f"order must be a permutation of range({n}), got {perm.dtype} array of shape "
                                 f"{perm.shape}")
            o, d = o[perm], d[perm]
            tfar = None if tfar is None else tfar[perm]
        if n:
            self._run_chunks(o, d, dist, face, tfar)
        if order is not None:  # back to input order
            back = np.empty(n, dtype=np.int64)
            back[perm] = np.arange(n)
            dist = dist[back]
            face = None if face is None else face[back]
        hit = np.isfinite(dist)
        return (dist, hit, face) if return_index else (dist, hit)

    def _first_hit_fused(self, origins, directions, max_distance, return_index: bool, order):
        """first_hit with the rays prepared by ``_prepare_rays`` (the same checks, messages and values)."""
        o, d = _ray_arrays(origins, directions)
        n = len(o)
        t = np.zeros(0)
        if max_distance is not None:
            t = np.asarray(max_distance, dtype=np.float64)
            if t.shape != (n,):
                raise ValueError(f"max_distance must have shape ({n},), one end per ray, got {t.shape}")
        perm = np.zeros(0, dtype=np.int64)
        if order is not None:
            perm = np.asarray(order)
            if perm.shape != (n,) or not np.issubdtype(perm.dtype, np.integer):
                raise ValueError(f"order must be a permutation of range({n}), got {perm.dtype} array of shape "
                                 f"{perm.shape}")
        o32, d32, t32, bad = _prepare_rays(np.asarray(o, dtype=np.float64), np.asarray(d, dtype=np.float64), t,
                                           np.asarray(perm, dtype=np.int64), order is not None)
        if bad == 1:
            raise ValueError("directions must be finite and non-zero")
        if bad == 2:
            raise ValueError("origins contain NaN or inf")
        if bad == 3:
            raise ValueError("max_distance must be > 0 (and not NaN) for every ray")
        if bad == 4:
            raise ValueError(f"order must be a permutation of range({n}), got {perm.dtype} array of shape "
                             f"{perm.shape}")
        dist = np.full(n, np.inf, dtype=np.float64)
        face = np.full(n, -1, dtype=np.int64) if return_index else None
        if n:
            self._run_chunks(o32, d32, dist, face, None if max_distance is None else t32)
        if order is not None:  # back to input order
            back = np.empty(n, dtype=np.float64)
            back[perm] = dist
            dist = back
            if face is not None:
                fb = np.empty(n, dtype=np.int64)
                fb[perm] = face
                face = fb
        hit = np.isfinite(dist)
        return (dist, hit, face) if return_index else (dist, hit)

    def first_hit_prepared(self, origins, units, ends=None) -> np.ndarray:
        """``first_hit``'s distances for rays already in the casters' form (for callers that build their rays
        in a compiled loop, e.g. ``pipelines/stages/rayclamp.patch_casts``, ``geometry/ray_build.py``).

        origins : (N, 3) float32, finite; units : (N, 3) float32, what ``first_hit`` traces for its
        directions: each row normalised in float64 (the row over its ``np.linalg.norm``), then rounded to float32;
        ends : None, or (N,) float32 > 0, what ``first_hit`` traces for its ``max_distance`` (rounded to float32)

        Returns distances (N,) float64 (``inf`` for misses), the values of ``first_hit(origins, d,
        max_distance=e)[0]`` for any float64 directions d whose normalised rows round to ``units`` (and ends e that
        round to ``ends``).
        """
        o, d = np.asarray(origins), np.asarray(units)
        if o.dtype != np.float32 or d.dtype != np.float32 or o.ndim != 2 or o.shape[1] != 3 or d.shape != o.shape:
            raise ValueError(f"origins and units must both be (N, 3) float32, got {o.dtype} {o.shape} and "
                             f"{d.dtype} {d.shape}")
        t = None if ends is None else np.asarray(ends)
        if t is not None and (t.dtype != np.float32 or t.shape != (len(o),) or (len(t) and not (t > 0).all())):
            raise ValueError(f"ends must be ({len(o)},) float32 > 0, got {t.dtype} {t.shape}")
        dist = np.full(len(o), np.inf, dtype=np.float64)
        if len(o):
            self._run_chunks(np.ascontiguousarray(o), np.ascontiguousarray(d), dist, None,
                             None if t is None else np.ascontiguousarray(t))
        return dist

    def any_hit(self, origins, directions, max_distance) -> np.ndarray:
        """Whether each segment ``origin + t · unit(direction)``, ``0 < t < max_distance``, meets the surface.

        origins : (N, 3) float, directions : (N, 3) float, non-zero; max_distance : (N,) float > 0

        Returns (N,) bool: ``first_hit(..., max_distance=max_distance)[1]``, through an occlusion
        query (any hit ends the traversal).
        """
        o, d = _check_rays(origins, directions)
        tfar = _check_ends(max_distance, len(o))
        out = np.zeros(len(o), dtype=bool)
        for sl in [slice(s, min(s + _CHUNK, len(o))) for s in range(0, len(o), _CHUNK)]:
            out[sl] = self._occluded(o[sl], d[sl], tfar[sl])
        return out

    def _occluded(self, o, d, tfar):
        t = np.full(len(o), np.inf)
        self._cast_into(o, d, t, None, slice(0, len(o)), tfar)
        return np.isfinite(t)

    def first_hit_grid(self, points, directions):
        """First-hit distances from every point along every direction: ``first_hit`` of all pairs.

        points : (M, 3) float ; directions : (D, 3) float, non-zero (normalised here)

        Returns distances (M, D) float64 (``inf`` for misses) and hit (M, D) bool, the values of
        ``first_hit(np.repeat(points, D, 0), np.tile(directions, (M, 1)))`` (each ray is traced
        on its own: order does not change its result). The D directions are normalised once,
        and rays are traced point by point (Morton order) with the directions in Morton order
        on the sphere, so consecutive rays walk similar paths through the BVH (~10-20% fewer
        CPU seconds on 2048 x 1000 rays, ``bench/profile_stages.py``).
        """
        from .sampling import morton_order

        dn = _unit_directions(directions)
        p = _as_origins(points)
        m, nd = len(p), len(dn)
        dist = np.full((m, nd), np.inf, dtype=np.float64)
        if m and nd:
            po = morton_order(p.astype(np.float64))
            do = morton_order(dn.astype(np.float64))
            dsort = dn[do]
            step = max(1, _CHUNK // nd)  # whole points per call
            for s in range(0, m, step):
                rows = po[s:s + step]
                o = np.repeat(p[rows], nd, axis=0)
                out = np.full(len(o), np.inf, dtype=np.float64)
                self._run_chunks(o, np.tile(dsort, (len(rows), 1)), out, None)
                dist[rows[:, None], do[None, :]] = out.reshape(len(rows), nd)
        return dist, np.isfinite(dist)

    def _pieces(self, n: int) -> list[slice]:
        # at least nthreads pieces so every thread has work, at most _CHUNK rays each
        step = max(1, min(_CHUNK, -(-n // self.nthreads)))
        return [slice(s, min(s + step, n)) for s in range(0, n, step)]

    def _run_chunks(self, o, d, dist, face, tfar=None):
        """Trace rays o, d (N, 3) float32 (ending at tfar (N,) float32 or at infinity) into dist (N,) and
        face (N,), or distances only when face is None."""
        for sl in [slice(s, min(s + _CHUNK, len(o))) for s in range(0, len(o), _CHUNK)]:
            self._cast_into(o[sl], d[sl], dist, face, sl, tfar)

    def _cast_into(self, o, d, dist, face, sl, tfar=None):
        tf = None if tfar is None else tfar[sl]
        if face is None:
            dist[sl] = self._cast_distance(o, d) if tf is None else self._cast_distance_bounded(o, d, tf)
        else:
            t, f = self._cast(o, d) if tf is None else self._cast_bounded(o, d, tf)
            dist[sl], face[sl] = t, f

    def _cast_distance(self, o, d):
        return self._cast(o, d)[0]

    def _cast_bounded(self, o, d, tfar):
        # generic: the full cast, far hits masked (a backend with ray ends overrides it)
        t, f = self._cast(o, d)
        far = ~(t < tfar)
        t[far] = np.inf
        f[far] = -1
        return t, f

    def _cast_distance_bounded(self, o, d, tfar):
        return self._cast_bounded(o, d, tfar)[0]


class EmbreeRaycaster(_Raycaster):
    """Embree via embreex; chunks run on ``nthreads`` Python threads (``run`` drops the GIL)."""

    backend = "embree"

    def __init__(self, mesh, *, nthreads: int | None = None):
        super().__init__(nthreads)
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        v, f = _mesh_arrays(mesh)
        self._scene = rtcore_scene.EmbreeScene()
        # the indexed form builds in about half the time of the (F, 3, 3) triangle soup, with the same
        # triangles and bit-identical hits (bench/profile_stages.py)
        TriangleMesh(self._scene, np.ascontiguousarray(v, dtype=np.float32), np.ascontiguousarray(f, dtype=np.int32))

    def _cast(self, o, d, tfar=None):
        res = self._scene.run(o, d, output=1) if tfar is None else self._scene.run(o, d, dists=tfar.copy(),
                                                                                   output=1)
        miss = res["geomID"] < 0
        if tfar is not None:  # only hits strictly nearer than the ray's end count (as in the other paths)
            miss |= ~(res["tfar"] < tfar)
        t = res["tfar"].astype(np.float64)
        t[miss] = np.inf
        f = res["primID"].astype(np.int64)
        f[miss] = -1
        return t, f

    def _cast_distance(self, o, d):
        # the DISTANCE query fills only tfar (the same values, ~10% faster); a miss keeps the
        # initial tfar = 1e37, farther than any hit in a normalised frame
        t = self._scene.run(o, d, query="DISTANCE").astype(np.float64)
        t[t >= _EMBREE_MISS] = np.inf
        return t

    def _cast_bounded(self, o, d, tfar):
        return self._cast(o, d, tfar)

    def _cast_distance_bounded(self, o, d, tfar):
        # a miss keeps its ray's end: only hits strictly nearer than the end count
        t = self._scene.run(o, d, dists=tfar.copy(), query="DISTANCE").astype(np.float64)
        t[~(t < tfar)] = np.inf
        return t

    def _occluded(self, o, d, tfar):
        return self._scene.run(o, d, dists=tfar.copy(), query="OCCLUDED") >= 0

    def _run_chunks(self, o, d, dist, face, tfar=None):
        if self.nthreads == 1 or len(o) < 16384:
            return super()._run_chunks(o, d, dist, face, tfar)

        def work(sl):
            self._cast_into(o[sl], d[sl], dist, face, sl, tfar)

        with ThreadPoolExecutor(self.nthreads) as ex:
            list(ex.map(work, self._pieces(len(o))))


class Open3DRaycaster(_Raycaster):
    """open3d.t.geometry.RaycastingScene (Embree 3/4 with open3d's thread pool)."""

    backend = "open3d"

    def __init__(self, mesh, *, nthreads: int | None = None):
        super().__init__(nthreads)
        import open3d as o3d

        v, f = _mesh_arrays(mesh)
        self._o3c = o3d.core
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(f, dtype=np.uint32)),
        )

    def _cast(self, o, d):
        rays = self._o3c.Tensor(np.concatenate([o, d], axis=1))
        ans = self._scene.cast_rays(rays, nthreads=self.nthreads)
        t = ans["t_hit"].numpy().astype(np.float64)
        miss = ~np.isfinite(t)
        t[miss] = np.inf
        f = ans["primitive_ids"].numpy().astype(np.int64)
        f[miss] = -1
        return t, f


_CLASSES = {"embree": EmbreeRaycaster, "open3d": Open3DRaycaster}


def ray_order(points, per: int = 1) -> np.ndarray | None:
    """A coherent trace order for rays grouped by points, for ``first_hit(..., order=)``.

    points : (M, 3) float, the point of each group (a ray's sample, target or origin); rays ``i·per`` …
    ``i·per + per − 1`` belong to point i. Returns (M·per,) int64: the groups along the points' Morton curve,
    each group's rays in their order; or None (input order) when :data:`COHERENT_RAYS` is off or there are
    fewer than :data:`ORDER_MIN` rays.
    """
    perm = point_order(points, per)
    return perm if perm is None or per == 1 else (perm[:, None] * per + np.arange(per)).reshape(-1)


def point_order(points, per: int = 1) -> np.ndarray | None:
    """The points' order in :func:`ray_order` (M,) int64, or None where it keeps input order: for callers that lay
    out each point's ``per`` rays themselves (``ray_order(points, per)[::per] // per``, without the (M·per,) array).
    """
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {p.shape}")
    if per < 1:
        raise ValueError(f"per must be >= 1, got {per}")
    if not COHERENT_RAYS or len(p) * per < ORDER_MIN or not np.isfinite(p).all():
        return None
    return _morton_perm(p)


@nb.njit(cache=True, nogil=True)
def _prepare_rays(o, d, t, perm, permuted):  # pragma: no cover - compiled
    """The rays as first_hit's numpy path traces them, in trace order (``perm`` when ``permuted``): origins
    (N, 3) float32, unit directions (N, 3) float32 (each row over its float64 norm ``sqrt((x·x + y·y) + z·z)``,
    then rounded), ends (N,) float32 (t (N,) float64, or empty: none) and an error code: 0 none, 1 a direction
    not finite or zero, 2 an origin not finite in float32, 3 an end not > 0, 4 ``perm`` not a permutation (the
    numpy path's checks, in its order of precedence)."""
    n = o.shape[0]
    o32 = np.empty((n, 3), dtype=np.float32)
    d32 = np.empty((n, 3), dtype=np.float32)
    has_t = t.shape[0] > 0 or n == 0
    t32 = np.empty(n if has_t else 0, dtype=np.float32)
    bad_dir = bad_orig = bad_end = bad_perm = False
    seen = np.zeros(n if permuted else 0, dtype=np.bool_)
    for r in range(n):
        i = r
        if permuted:
            i = perm[r]
            if i < 0 or i >= n or seen[i]:
                bad_perm = True
                break
            seen[i] = True
        x, y, z = d[i, 0], d[i, 1], d[i, 2]
        nrm = np.sqrt(x * x + y * y + z * z)
        if np.isfinite(nrm) and nrm > 0:
            d32[r, 0], d32[r, 1], d32[r, 2] = np.float32(x / nrm), np.float32(y / nrm), np.float32(z / nrm)
        else:
            bad_dir = True
        a, b, c = np.float32(o[i, 0]), np.float32(o[i, 1]), np.float32(o[i, 2])
        if not (np.isfinite(a) and np.isfinite(b) and np.isfinite(c)):
            bad_orig = True
        o32[r, 0], o32[r, 1], o32[r, 2] = a, b, c
        if has_t:
            if not t[i] > 0:
                bad_end = True
            t32[r] = np.float32(t[i])
    if bad_perm:  # the numpy path tests the order last: the rest of the rays decide the other errors
        for i in range(n):
            x, y, z = d[i, 0], d[i, 1], d[i, 2]
            nrm = np.sqrt(x * x + y * y + z * z)
            if not (np.isfinite(nrm) and nrm > 0):
                bad_dir = True
            if not (np.isfinite(np.float32(o[i, 0])) and np.isfinite(np.float32(o[i, 1]))
                    and np.isfinite(np.float32(o[i, 2]))):
                bad_orig = True
            if has_t and not t[i] > 0:
                bad_end = True
    code = 1 if bad_dir else 2 if bad_orig else 3 if bad_end else 4 if bad_perm else 0
    return o32, d32, t32, code


def morton_perm(points) -> np.ndarray:
    """points : (M, 3) float, finite → (M,) int64 permutation along a Morton curve (1024³ grid over their
    bounding cube; ties keep input order): a coherent order for per-point queries (rays, closest points)."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("points contain NaN or inf")
    return _morton_perm(p)


@nb.njit(cache=True, nogil=True)
def _morton_perm(p):  # pragma: no cover - compiled
    """(M, 3) float64, finite → (M,) int64: the points along a Morton curve on a 1024³ grid over their bounding
    cube (an LSD radix sort of the 30-bit codes, two passes of 15 bits; ties keep input order). Any order gives
    the casters the same results: 10 bits an axis are only what coherence needs."""
    m = p.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = p[0, a] if m else 0.0
        hi[a] = lo[a]
    for i in range(m):
        for a in range(3):
            lo[a] = min(lo[a], p[i, a])
            hi[a] = max(hi[a], p[i, a])
    ext = max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2])
    scale = 1024.0 / ext if ext > 0 else 0.0
    code = np.empty(m, dtype=np.int64)
    for i in range(m):
        c = 0
        for a in range(3):
            q = min(max(int((p[i, a] - lo[a]) * scale), 0), 1023)
            for b in range(10):
                c |= ((q >> b) & 1) << (3 * b + a)
        code[i] = c
    src = np.arange(m)
    dst = np.empty(m, dtype=np.int64)
    for shift in (0, 15):
        count = np.zeros(32769, dtype=np.int64)
        for i in range(m):
            count[((code[src[i]] >> shift) & 32767) + 1] += 1
        for b in range(32768):
            count[b + 1] += count[b]
        for i in range(m):
            key = (code[src[i]] >> shift) & 32767
            dst[count[key]] = src[i]
            count[key] += 1
        src, dst = dst, src
    return src


def make_raycaster(mesh, backend: str = "auto", *, nthreads: int | None = None) -> _Raycaster:
    """Build a first-hit ray caster for a triangle mesh.

    mesh : trimesh.Trimesh (or a ``(vertices (V, 3), faces (F, 3) int)`` tuple)
    backend : ``"auto"`` (the faster installed one, see module docstring), ``"embree"`` or ``"open3d"``
    nthreads : threads per call (None = ``OMP_NUM_THREADS`` where set, as in preprocessing workers, else the
        cores this process may use)

    Returns an object with ``backend`` (str) and ``first_hit(origins, directions)``.
    """
    avail = available_backends()
    if backend == "auto":
        if not avail:
            raise RuntimeError("no ray casting backend installed (need open3d or embreex)")
        backend = avail[0]
    if backend not in _CLASSES:
        raise ValueError(f"backend must be 'auto' or one of {sorted(_CLASSES)}, got {backend!r}")
    if backend not in avail:
        raise ValueError(f"backend {backend!r} is not installed (available: {avail})")
    return _CLASSES[backend](mesh, nthreads=nthreads)
