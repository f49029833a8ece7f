"""Stage ``raycast``: the decoder's ray targets (GEM3D Eq. 3-4).

For every medial point and each of D fixed unit directions (one set per dataset,
stored once in the manifest as ``ray_directions`` (D, 3) float32): the distance to the
first surface hit (``ray_distances``, float16, ``inf`` where the ray missed) and
whether it hit (``ray_hit``, packed bits). Medial points are inside the closed mesh,
so misses only come from leaks. ``ray_distances`` is stored in the layout the store chooses for it
(``store.schema.STORED_FORMATS``; since schema version 5 ``tour_entropy``, :mod:`gem3d_bench.store.tour_entropy`:
its columns and rows along tours of similar ones, the float16 bit patterns coded by a 2-D prediction and the
residuals Huffman-coded per context): readers get the same float16 values back, bit for bit, in the manifest's
direction order (``bench/storage.py``: 0.81x the bytes of the ``tour_delta`` layout of schema 3-4, itself 0.72x
the byte-split float16 column of schema 2; readers still read both).

Optional clamp (``clamp=True``, off by default; our reading of the released code,
which clamps each medial point's distances at the 0.99-quantile of its hits toward
nearby surface samples): for medial point ``s`` let ``c`` be the ``clamp_quantile``
quantile of the distances from ``s`` to its ``clamp_neighbors`` nearest surface samples
(a 100k uniform sample, the ``surface`` stage's when present); distances above ``c``
and misses become ``c``; ``ray_hit`` is unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry.medial import fibonacci_directions, random_directions
from ...geometry.raycast import make_raycaster
from ...store.schema import Column
from ..stage import ShapeContext, StageError, StageSpec, derive_seed, register_stage


@dataclass(frozen=True)
class RaycastConfig:
    num_points: int = 2048  # must equal medial.num_points
    num_directions: int = 1000
    directions: str = "random"  # random (seeded, uniform on the sphere) | fibonacci
    clamp: bool = False
    clamp_quantile: float = 0.99
    clamp_neighbors: int = 256
    backend: str = "auto"  # auto | embree | open3d (reuses the medial stage's when it matches)

    def __post_init__(self):
        if self.num_points < 1 or self.num_directions < 1:
            raise ValueError(f"num_points and num_directions must be >= 1, got {self.num_points}, "
                             f"{self.num_directions}")
        if self.directions not in ("random", "fibonacci"):
            raise ValueError(f"directions must be random or fibonacci, got {self.directions!r}")
        if not 0.0 < self.clamp_quantile <= 1.0:
            raise ValueError(f"clamp_quantile must be in (0, 1], got {self.clamp_quantile}")
        if self.clamp_neighbors < 1:
            raise ValueError(f"clamp_neighbors must be >= 1, got {self.clamp_neighbors}")
        if self.backend not in ("auto", "embree", "open3d"):
            raise ValueError(f"backend must be auto, embree or open3d, got {self.backend!r}")


def ray_directions(cfg: RaycastConfig, seed: int) -> np.ndarray:
    """The dataset's D unit directions. Returns (D, 3) float32 (a function of cfg and seed only)."""
    if cfg.directions == "fibonacci":
        d = fibonacci_directions(cfg.num_directions)
    else:
        d = random_directions(cfg.num_directions, np.random.default_rng(derive_seed(seed, "", "ray_directions")))
    d = d.astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def ray_targets(raycaster, points, directions) -> tuple[np.ndarray, np.ndarray]:
    """First-hit distances from every point along every direction.

    points : (M, 3) float; directions : (D, 3) float, unit

    Returns distances (M, D) float64 (inf for misses) and hit (M, D) bool.
    """
    # the values of first_hit over np.repeat(points, D) / np.tile(directions, M), traced in a
    # coherent order (geometry/raycast.py); ray_targets_reference is that plain call
    return raycaster.first_hit_grid(np.asarray(points, dtype=np.float64), np.asarray(directions, dtype=np.float64))


def ray_targets_reference(raycaster, points, directions) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ray_targets` as one ``first_hit`` call over every (point, direction) pair (test/bench baseline)."""
    pts = np.asarray(points, dtype=np.float64)
    dirs = np.asarray(directions, dtype=np.float64)
    m, d = len(pts), len(dirs)
    dist, hit = raycaster.first_hit(np.repeat(pts, d, axis=0), np.tile(dirs, (m, 1)))
    return dist.reshape(m, d), hit.reshape(m, d)


def clamp_distances(dist, points, surface_points, *, quantile: float, neighbors: int) -> np.ndarray:
    """Clamp each row of ``dist`` (M, D) at a quantile of its point's distances to nearby samples.

    points : (M, 3); surface_points : (S, 3). Returns (M, D) float64 (misses become the clamp).
    """
    from pykdtree.kdtree import KDTree

    kk = min(neighbors, len(surface_points))
    nd, _ = KDTree(np.ascontiguousarray(surface_points, dtype=np.float64)).query(
        np.ascontiguousarray(points, dtype=np.float64), k=kk)
    c = np.quantile(np.asarray(nd, dtype=np.float64).reshape(len(points), kk), quantile, axis=1)
    return np.minimum(dist, c[:, None])


def run(ctx: ShapeContext, cfg: RaycastConfig) -> None:
    pts = ctx.data.get("medial_points")
    if pts is None:
        raise StageError("raycast needs the medial stage's points (enable stage 'medial')")
    if len(pts) != cfg.num_points:
        raise StageError(f"raycast.num_points={cfg.num_points} but the medial stage made {len(pts)} points")
    dirs = ctx.dataset_arrays.get("ray_directions")
    if dirs is None:  # run outside the runner: build them the same way
        dirs = ray_directions(cfg, ctx.seed)
    if dirs.shape != (cfg.num_directions, 3):
        raise StageError(f"ray_directions has shape {dirs.shape}, expected ({cfg.num_directions}, 3)")
    cached = ctx.data.get("raycaster")
    if cached is not None and cached[0] is ctx.mesh and cfg.backend in ("auto", cached[1].backend):
        rc = cached[1]
    else:
        rc = make_raycaster(ctx.mesh, cfg.backend)
    dist, hit = ray_targets(rc, pts, dirs)
    if cfg.clamp:
        dense = ctx.data.get("dense_sample")
        if dense is None:
            from ...geometry.sampling import sample_surface

            dense = sample_surface(ctx.mesh, 100_000, ctx.rng("raycast"))[:2]
        dist = clamp_distances(dist, pts, dense[0], quantile=cfg.clamp_quantile, neighbors=cfg.clamp_neighbors)
    ctx.row["ray_distances"] = dist.astype(np.float16)
    ctx.row["ray_hit"] = hit


def columns(cfg: RaycastConfig) -> list[Column]:
    shape = (cfg.num_points, cfg.num_directions)
    return [
        Column("ray_distances", "float16", shape,  # layout and encoding: the store's choice (STORED_FORMATS)
               doc="first-hit distance from each medial point along each manifest ray_directions entry "
                   "(inf = miss" + (", clamped" if cfg.clamp else "") + ")"),
        Column("ray_hit", "bits", shape, doc="whether that ray hit the surface"),
    ]


register_stage(StageSpec("raycast", RaycastConfig, run, columns,
                         dataset_arrays=lambda cfg, seed: {"ray_directions": ray_directions(cfg, seed)},
                         doc="ray-cast surface targets from the medial points"))
