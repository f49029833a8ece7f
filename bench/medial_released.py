"""Reference implementation of the RELEASED GEM3D medial extraction, for timing and comparison.

A plain numpy/open3d transcription of what the released preprocessing does (its skeleton script
followed by the point filter of its ray-target script), written from the released algorithm's
description, with its constants. It is slow on purpose: it is the baseline ``bench/medial.py`` times in
the same run as ``gem3d_bench.geometry.medial.extract_medial``; nothing in the package imports it.

Steps (mesh in GEM3D's unit frame):

1. **Initial points** = the vertices of the mesh subdivided until no edge is longer than 0.05
   (``trimesh.Trimesh.subdivide_to_size(max_edge=0.05, max_iter=50)``), with trimesh's vertex normals.
2. **Ray origins.** Each vertex is jittered 500 times (N(0, 0.0005²) per axis); the candidate with the
   smallest signed distance (the deepest inside) is the ray origin.
3. **Local shape diameter** ``β``: 50 rays per vertex into a 30° cone around ``−n``. One set of cone
   directions (``z = cos θ`` uniform in [cos 30°, 1], azimuth uniform) is drawn for all vertices and
   rotated onto ``−n`` by Rodrigues' formula ``R = I + K + K² (1 − c) / (s² + 1e-8)``. That formula
   degenerates to ``R = I`` when ``−n = −z`` exactly (``s = 0``, ``c = −1``): vertices whose normal is
   exactly +z cast their rays outwards, as the released code does (counted in ``info['upward_normals']``).
   Misses are replaced by the median of all hits; ``β`` = mean distance.
4. ``q = v − ½ β n``.
5. **50 iterations.** For every still-active point: 20 neighbours ``q + ε``, ``ε = min(N(0, 0.003²), 0.01)``
   per axis (clipped from above only, as released); their *mesh* signed distances ``f_j`` (open3d);
   ``F(q) = Σ_j w_j f_j`` with ``w = softmax(−‖q − n_j‖² / σ²)``, ``σ² = 0.002``; the gradient is taken
   through the weights only (the ``f_j`` are constants): ``∇F = −(2/σ²) Σ_j w_j (f_j − F)(q − n_j)``;
   ``q ← q − 0.1 ∇F``. From iteration 10 on, a point whose *current* position is at least
   ``0.6 β`` from its vertex is no longer updated, and stays where it is (it is not moved back).
6. **Output.** Points rounded to a 0.002 grid and de-duplicated (``unique(round(q / 2, 3)) · 2``),
   cast to float32; the ray-target script keeps those with signed distance < 0 and takes a
   farthest-point sample (random start, Euclidean) of ``num_points``.

Every signed-distance call builds a new open3d ``RaycastingScene`` from the mesh, as the released
helper does, so the timing includes those builds. Differences, none of which changes the algorithm: one
explicit numpy ``Generator`` replaces the released code's global torch/numpy random state; queries go
to open3d in pieces of at most 2^20 points (memory); the gradient is the closed form of what the
released code gets from torch autograd (float64, as there); the FPS returns ``min(num_points, kept)``
points where the released one would repeat points of a smaller set.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

SIGMA2 = 0.002
STEP = 0.1  # the released "alpha" (the paper's λ)
JITTER = 0.003
JITTER_CLIP = 0.01
K_NEIGHBOURS = 20
INIT_JITTER = 0.0005
INIT_CANDIDATES = 500
NUM_RAYS = 50
CONE_RAD = np.pi / 6
FREE_ITERATIONS = 10  # iterations before the 0.6 β test is applied
_CHUNK = 1 << 20  # signed-distance queries per open3d call (memory bound only)


@dataclass
class ReleasedResult:
    """Output of :func:`released_medial`.

    points : (M, 3) float64 — FPS of the kept points, M = min(num_points, num_full)
    num_init : int — initial points (vertices of the subdivided mesh)
    num_unique : int — points after rounding to the 0.002 grid and de-duplicating
    num_full : int — of those, the ones with signed distance < 0
    info : dict — ``iterations``, ``active_at_end``, ``upward_normals``, ``ray_miss_fraction``, ``seconds_*``
    """

    points: np.ndarray
    num_init: int
    num_unique: int
    num_full: int
    info: dict = field(default_factory=dict)


def _scene(mesh):
    import open3d as o3d

    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
                                       o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)))
    legacy.compute_vertex_normals()  # the released helper does this on every call too
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
    return scene


def signed_distance(points, mesh, scene=None) -> np.ndarray:
    """Mesh signed distance (negative inside), a fresh open3d scene per call as released.

    points : (N, 3) float; scene : reuse this one (one released call done in pieces). Returns (N,) float32.
    """
    import open3d as o3d

    pts = np.ascontiguousarray(points, dtype=np.float32)
    scene = _scene(mesh) if scene is None else scene
    out = np.empty(len(pts), dtype=np.float32)
    for a in range(0, len(pts), _CHUNK):
        out[a:a + _CHUNK] = scene.compute_signed_distance(o3d.core.Tensor(pts[a:a + _CHUNK])).numpy()
    return out


def cone_rotations(target) -> np.ndarray:
    """Rodrigues rotations taking +z onto each unit ``target``, in the released formula.

    target : (N, 3) float. Returns (N, 3, 3) float64; the identity where ``target = −z`` (see step 3).
    """
    t = np.asarray(target, dtype=np.float64)
    v = np.cross(np.array([0.0, 0.0, 1.0]), t)
    s = np.linalg.norm(v, axis=1)
    c = t[:, 2]
    k = np.zeros((len(t), 3, 3))
    k[:, 0, 1], k[:, 0, 2] = -v[:, 2], v[:, 1]
    k[:, 1, 0], k[:, 1, 2] = v[:, 2], -v[:, 0]
    k[:, 2, 0], k[:, 2, 1] = -v[:, 1], v[:, 0]
    return np.eye(3)[None] + k + (k @ k) * ((1.0 - c) / (s * s + 1e-8))[:, None, None]


def weights_gradient(q, nbrs, f, sigma2: float = SIGMA2) -> np.ndarray:
    """Gradient of ``Σ_j w_j(q) f_j`` in q with fixed values f (the released Monte-Carlo estimate).

    q : (A, 3) float64; nbrs : (A, K, 3) float64 jittered neighbours; f : (A, K) float signed distances
    Returns (A, 3) float64.
    """
    d = q[:, None, :] - nbrs
    r2 = np.einsum("akc,akc->ak", d, d)
    a = np.exp(-(r2 - r2.min(axis=1, keepdims=True)) / sigma2)  # shift cancels in the normalisation
    w = a / a.sum(axis=1, keepdims=True)
    f = np.asarray(f, dtype=np.float64)
    fbar = np.einsum("ak,ak->a", w, f)
    return -(2.0 / sigma2) * np.einsum("ak,akc->ac", w * (f - fbar[:, None]), d)


def farthest_points(points, k: int, rng: np.random.Generator) -> np.ndarray:
    """Farthest-point sample with a random start (Euclidean). points (N, 3); returns (min(k, N),) int64."""
    pts = np.asarray(points, dtype=np.float64)
    k = min(k, len(pts))
    idx = np.empty(k, dtype=np.int64)
    idx[0] = rng.integers(len(pts))
    dist = np.linalg.norm(pts - pts[idx[0]], axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(pts - pts[idx[i]], axis=1))
    return idx


def released_medial(mesh, *, rng: np.random.Generator, num_points: int = 2048, iterations: int = 50,
                    lsds_mult: float = 0.6, max_edge: float = 0.05) -> ReleasedResult:
    """The released medial extraction (module docstring) on a closed mesh in the unit frame.

    mesh : trimesh.Trimesh, closed and outward-oriented; rng : numpy Generator (all randomness)
    Returns a :class:`ReleasedResult`.
    """
    import open3d as o3d

    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    t0 = time.perf_counter()
    sub = mesh.subdivide_to_size(max_edge=max_edge, max_iter=50)
    verts = np.asarray(sub.vertices, dtype=np.float64)
    normals = np.asarray(sub.vertex_normals, dtype=np.float64)
    n = len(verts)
    t1 = time.perf_counter()
    # ray origins: the deepest of 500 jittered copies of each vertex
    origins = np.empty_like(verts)
    per = max(1, _CHUNK // INIT_CANDIDATES)  # vertices per piece (memory); one scene, as one released call
    scene = _scene(sub)
    for a in range(0, n, per):
        m = len(verts[a:a + per])
        cand = verts[a:a + per, None, :] + INIT_JITTER * rng.standard_normal((m, INIT_CANDIDATES, 3))
        sd = signed_distance(cand.reshape(-1, 3), sub, scene).reshape(cand.shape[:2])
        origins[a:a + per] = cand[np.arange(len(cand)), np.argmin(sd, axis=1)]
    z = rng.random(NUM_RAYS) * (1.0 - np.cos(CONE_RAD)) + np.cos(CONE_RAD)
    phi = 2.0 * np.pi * rng.random(NUM_RAYS)
    cap = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    target = -normals.astype(np.float32).astype(np.float64)
    rot = cone_rotations(target)
    dirs = np.einsum("nij,rj->nri", rot, cap)  # (N, R, 3)
    rays = np.concatenate([np.repeat(origins[:, None, :], NUM_RAYS, axis=1), dirs], axis=2).reshape(-1, 6)
    scene = _scene(sub)  # the released ray casting builds its own scene too
    t_hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy().reshape(n, NUM_RAYS)
    t_hit = t_hit.astype(np.float64)
    finite = np.isfinite(t_hit)
    miss = float(1.0 - finite.mean())
    t_hit[~finite] = np.median(t_hit[finite]) if finite.any() else 0.0
    beta = t_hit.mean(axis=1)
    q = verts - 0.5 * beta[:, None] * normals
    t2 = time.perf_counter()
    active = np.arange(n)
    it = 0
    for it in range(1, iterations + 1):
        cur = q[active]
        eps = np.minimum(JITTER * rng.standard_normal((len(cur), K_NEIGHBOURS, 3)).astype(np.float32), JITTER_CLIP)
        nbrs = cur[:, None, :] + eps
        f = signed_distance(nbrs.reshape(-1, 3), sub).reshape(len(cur), K_NEIGHBOURS)
        new = cur - STEP * weights_gradient(cur, nbrs, f)
        if it - 1 < FREE_ITERATIONS:
            ok = np.ones(len(active), dtype=bool)
        else:  # tested on the position before this step, as released
            ok = np.linalg.norm(cur - verts[active], axis=1) < lsds_mult * beta[active]
        q[active[ok]] = new[ok]
        active = active[ok]
        if len(active) == 0:
            break
    t3 = time.perf_counter()
    uniq = np.unique(np.round(q / 2.0, 3), axis=0) * 2.0
    uniq = uniq.astype(np.float32)
    kept = uniq[signed_distance(uniq, mesh) < 0].astype(np.float64)
    if len(kept) == 0:
        raise ValueError("no released medial point has a negative signed distance: is the mesh closed?")
    pts = kept[farthest_points(kept, num_points, rng)]
    t4 = time.perf_counter()
    up = int(np.sum(np.einsum("ni,ni->n", rot[:, :, 2], target) < 0))  # R = I: cone axis +z, not -n
    info = {"iterations": it, "active_at_end": int(len(active)), "upward_normals": up, "ray_miss_fraction": miss,
            "seconds_subdivide": t1 - t0, "seconds_init": t2 - t1, "seconds_iterate": t3 - t2,
            "seconds_finish": t4 - t3}
    return ReleasedResult(points=pts, num_init=n, num_unique=int(len(uniq)), num_full=int(len(kept)), info=info)


if __name__ == "__main__":  # a few seconds: the reference on a sphere (bench/medial.py is the benchmark)
    import trimesh

    s = trimesh.creation.icosphere(3, radius=0.3)
    t = time.perf_counter()
    r = released_medial(s, rng=np.random.default_rng(0), num_points=256)
    print(f"released reference, sphere r=0.3: {r.num_init} initial, {r.num_full} kept, "
          f"mean |q| {np.linalg.norm(r.points, axis=1).mean():.4f}, {time.perf_counter() - t:.1f} s")
