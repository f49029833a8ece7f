"""The envelope ceiling: GEM3D's envelope meshed with a *perfect decoder*.

A perfect decoder's radius function returns the true first-hit distance from medial point ``s_i`` along the
query direction to the (watertight) mesh. With it, ``f_i(x) = ‖x − s_i‖ − r_i(x̂)`` is ≤ 0 exactly on the part
of the solid that ``s_i`` sees, so the envelope (paper Eq. 2, ``model/meshing.py``) is the union of the
medial points' visibility regions, cut down by the meshing's candidate rule (the ``num_candidates`` smallest
bounds ``‖x − s_i‖ − R_i``): a surface patch is reconstructed only where a medial point *sees* it and *bounds*
it (is among those candidates). What the envelope misses there no decoder can recover: this is the ceiling
of the stored medial points, measured per shape by :func:`envelope_ceiling`.

Scoring follows ``score recon``'s conventions: both meshes in [−1, 1]³ (the unit-cube frame scaled by 2),
``points`` = 100,000 area-weighted samples each, F1 at threshold 0.02, Chamfer "3ds2vs" (unsquared, summed
means). ``far_share`` is the share of reference (watertight-mesh) samples farther than one voxel of the
meshing grid from the envelope mesh.
"""
from __future__ import annotations

import hashlib
import time

import numpy as np
import torch

from ..geometry.sampling import sample_surface
from ..metrics.chamfer import combine, nearest_neighbor
from ..metrics.fscore import fscore_from_sqdist
from . import meshing


class TrueRadius:
    """Radius function of a perfect decoder: first-hit distances from the medial points to the mesh.

    medial : (N, 3) float (the dataset frame); raycaster : ``geometry.raycast`` ray caster of the mesh.
    Called as ``radius_fn(index (Q,) int64, dirs (Q, 3) float32) -> r (Q,) float32`` (``model/meshing.py``).
    Rays that miss (a medial point outside a closed mesh) give 0. A call whose (index, dirs) bytes were seen
    before is answered from a cache of the last ``cache_calls`` calls (a second meshing of the same points, e.g.
    at another setting, asks for the same bound directions); ``rays_cast`` and ``rays_asked`` count. Finding
    repeated rays inside one call (a sort of the Q queries) cost 16x the ray casting itself, so it is not done.
    """

    def __init__(self, medial, raycaster, *, cache_calls: int = 64):
        m = np.asarray(medial, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3 or len(m) == 0:
            raise ValueError(f"medial must have shape (N, 3) with N > 0, got {m.shape}")
        self.medial = m
        self.raycaster = raycaster
        self.cache_calls = int(cache_calls)
        self._cache: dict[bytes, np.ndarray] = {}
        self.rays_cast = 0
        self.rays_asked = 0

    def distances(self, index, dirs) -> np.ndarray:
        """index (Q,) int, dirs (Q, 3) float → first-hit distances (Q,) float64 (0 where the ray misses)."""
        idx = np.asarray(index, dtype=np.int64).reshape(-1)
        d = np.ascontiguousarray(dirs, dtype=np.float32).reshape(-1, 3)
        if len(idx) != len(d):
            raise ValueError(f"index and dirs must have the same length, got {idx.shape} and {d.shape}")
        if len(idx) and (idx.min() < 0 or idx.max() >= len(self.medial)):
            raise ValueError(f"index must lie in [0, {len(self.medial)}), got range [{idx.min()}, {idx.max()}]")
        self.rays_asked += len(idx)
        key = hashlib.blake2b(idx.tobytes() + d.tobytes(), digest_size=16).digest()
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        ok = np.einsum("ij,ij->i", d, d) > 0
        out = np.zeros(len(idx))
        if ok.any():
            dist, got = self.raycaster.first_hit(self.medial[idx[ok]], d[ok])
            out[ok] = np.where(got, dist, 0.0)
        self.rays_cast += int(ok.sum())
        if len(self._cache) >= self.cache_calls:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = out
        return out

    def __call__(self, index: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        r = self.distances(index.detach().cpu().numpy(), dirs.detach().cpu().numpy())
        return torch.as_tensor(r.astype(np.float32), device=index.device)


def score_envelope(pred, ref, *, half_extent: float = 0.5, points: int = 100_000, threshold: float = 0.02,
                   voxel: float, seed: int = 0) -> dict:
    """``score recon``-style metrics of a mesh ``pred`` against the reference mesh ``ref`` (both trimesh).

    Both are scaled from [−half_extent, half_extent]³ to [−1, 1]³; ``voxel`` is in the dataset frame.
    Returns ``chamfer_3ds2vs`` (float), ``fscore`` / ``precision`` / ``recall`` (in [0, 1]) and ``far_share``
    (share of reference samples farther than ``voxel`` from ``pred``'s samples).
    """
    rng = np.random.default_rng(seed)
    s = 1.0 / float(half_extent)
    rp = sample_surface(ref, points, rng)[0] * s
    pp = sample_surface(pred, points, rng)[0] * s
    d_pr, _ = nearest_neighbor(pp, rp)
    d_rp, _ = nearest_neighbor(rp, pp)
    sums = (d_pr.sum(), np.sqrt(d_pr).sum(), d_rp.sum(), np.sqrt(d_rp).sum())
    f, p, r = fscore_from_sqdist(d_pr, d_rp, threshold)
    return {"chamfer_3ds2vs": float(combine(*sums, len(pp), len(rp), "3ds2vs")), "fscore": f, "precision": p,
            "recall": r, "far_share": float(np.mean(d_rp > (voxel * s) ** 2, dtype=np.float64))}


def envelope_ceiling(mesh, medial, raycaster, *, resolution: int = 128, half_extent: float = 0.5,
                     points: int = 100_000, threshold: float = 0.02, seed: int = 0, **mesh_options) -> dict:
    """Perfect-decoder envelope of ``medial`` (N, 3) float in the watertight ``mesh`` (trimesh), scored.

    raycaster : ``geometry.raycast.make_raycaster(mesh)``; ``mesh_options`` go to ``meshing.mesh_envelope``
    (defaults: the released rule, 0.8-quantile bounds, 3 candidates, band 0.02).
    Returns :func:`score_envelope`'s dict plus ``faces`` of the envelope mesh, ``rays_cast``, ``rays_asked``
    and ``seconds_mesh`` / ``seconds_score``; an envelope with no surface scores F1 0 and CD NaN.
    """
    fn = TrueRadius(medial, raycaster)
    t0 = time.perf_counter()
    med = torch.as_tensor(np.asarray(medial, dtype=np.float32))
    try:
        env = meshing.mesh_envelope(fn, med, resolution=resolution, half_extent=half_extent, **mesh_options)
    except ValueError as e:
        if "no surface" not in str(e):
            raise
        env = None
    t1 = time.perf_counter()
    voxel = 2.0 * half_extent / resolution
    if env is None or len(env.faces) == 0:
        out = {"chamfer_3ds2vs": float("nan"), "fscore": 0.0, "precision": 0.0, "recall": 0.0, "far_share": 1.0}
    else:
        out = score_envelope(env, mesh, half_extent=half_extent, points=points, threshold=threshold, voxel=voxel,
                             seed=seed)
    out.update(faces=0 if env is None else int(len(env.faces)), rays_cast=fn.rays_cast, rays_asked=fn.rays_asked,
               seconds_mesh=t1 - t0, seconds_score=time.perf_counter() - t1)
    return out


def solid_ceiling(mesh, *, resolution: int = 128, half_extent: float = 0.5, points: int = 100_000,
                  threshold: float = 0.02, seed: int = 0) -> dict:
    """The grid's own ceiling: the watertight ``mesh``'s signed distance on the same ``resolution``³ cell centres,
    meshed by ``meshing.mesh_from_field`` and scored like :func:`envelope_ceiling` — what any envelope (every
    point of the solid seen and bounded) can reach at that resolution. Walls thinner than a voxel fall between
    the cell centres and are lost here too; the envelope ceiling's shortfall below this one is the medial
    points'. Returns :func:`score_envelope`'s dict plus ``seconds_solid``.
    """
    import open3d as o3d

    t0 = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    xs = meshing.grid_coordinates(resolution, half_extent).numpy().astype(np.float32)
    field = np.empty((resolution,) * 3, dtype=np.float32)
    gy, gz = np.meshgrid(xs, xs, indexing="ij")
    for i, x in enumerate(xs):  # one slab of R² points at a time
        q = np.stack([np.full(gy.size, x, np.float32), gy.reshape(-1), gz.reshape(-1)], axis=1)
        field[i] = scene.compute_signed_distance(o3d.core.Tensor(q)).numpy().reshape(resolution, resolution)
    t1 = time.perf_counter()
    try:
        solid = meshing.mesh_from_field(field, half_extent)
    except ValueError:
        return {"chamfer_3ds2vs": float("nan"), "fscore": 0.0, "precision": 0.0, "recall": 0.0, "far_share": 1.0,
                "seconds_solid": t1 - t0}
    out = score_envelope(solid, mesh, half_extent=half_extent, points=points, threshold=threshold,
                         voxel=2.0 * half_extent / resolution, seed=seed)
    out["seconds_solid"] = t1 - t0
    return out
