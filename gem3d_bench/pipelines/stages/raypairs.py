"""Stage ``raypairs``: pairs of medial points whose rays reach the same surface point.

For the autoencoder's ray-pair consistency term (the released loss's second part): per shape, sample
``num_samples`` surface points x (from the ``surface`` stage's dense sample when present, else from the
mesh; seeded by ``ctx.rng("raypairs")``); for each, take its ``k`` nearest medial points s among the first
``min(medial_num_full, n)`` stored ones (the distinct ones: the rest are the medial stage's padding), cast a
ray from each s towards x and call s *visible* from x when the first hit lies within ``tolerance`` of x.
Every two distinct visible medial points of one x make a pair (i, j, x); up to ``num_pairs`` pairs are kept
(a seeded random subset when there are more), sorted by sample, then medial indices.

Columns: ``ray_pair_medial (P, 2) int32`` (indices into ``medial_points``), ``ray_pair_points (P, 3)
float32`` (the shared x), ``ray_pair_count`` (distinct pairs; rows past it repeat the first ones, or are
zeros when there is none) and ``visibility_coverage`` float64. P = ``num_pairs`` for every shape, so the
column has a fixed shape.

``visibility_coverage`` is what the envelope decoder needs: the share of dense surface samples visible
(first ray hit within ``tolerance``, one voxel = 1/256 of the longest side) from at least one of their
``k = 8`` nearest distinct medial points. It is measured on the ``surface`` stage's dense sample (its
first ``coverage_samples`` points, 100k by default: all of it), else on as many fresh samples of the mesh
(seeded by ``ctx.rng("raypairs_coverage")``); never on the medial stage's own selection samples.

The training data layer turns a pair into two rays from s_i and s_j with directions (x − s)/‖x − s‖ and
targets ‖x − s‖ (see ``gem3d_bench/model/data.py``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry.medial_coverage import visibility_coverage, visible_candidates
from ...geometry.raycast import make_raycaster
from ...store.schema import Column
from ..stage import ShapeContext, StageError, StageSpec, register_stage


@dataclass(frozen=True)
class RaypairsConfig:
    num_samples: int = 2048  # surface points x
    k: int = 8  # nearest medial points tried per x
    num_pairs: int = 16384  # stored pairs P (fixed per config): ~1000 usable when 512 of 2048 medial points are drawn
    # visibility tolerance as a fraction of the mesh's longest side: 1/256 = one voxel of a 256³ grid over
    # the shape, whatever the frame
    tolerance: float = 1.0 / 256
    coverage_samples: int = 100_000  # dense surface samples visibility_coverage is measured on
    backend: str = "auto"  # ray casting backend (reuses the medial stage's when it matches)

    def __post_init__(self):
        if self.num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {self.num_samples}")
        if self.k < 2:
            raise ValueError(f"k must be >= 2 (a pair needs two medial points), got {self.k}")
        if self.coverage_samples < 1:
            raise ValueError(f"coverage_samples must be >= 1, got {self.coverage_samples}")
        if self.num_pairs < 1:
            raise ValueError(f"num_pairs must be >= 1, got {self.num_pairs}")
        if not self.tolerance > 0:
            raise ValueError(f"tolerance must be > 0, got {self.tolerance}")
        if self.backend not in ("auto", "embree", "open3d"):
            raise ValueError(f"backend must be auto, embree or open3d, got {self.backend!r}")


def visible_pairs(idx: np.ndarray, visible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs of two distinct visible candidates of the same point.

    idx, visible : (S, k) from :func:`visible_candidates`

    Returns pairs (Q, 2) int64 (medial indices, first < second column order as in idx) and sample (Q,) int64,
    ordered by sample then candidate rank.
    """
    kk = idx.shape[1]
    a, b = np.triu_indices(kk, 1)
    both = visible[:, a] & visible[:, b]  # (S, k(k-1)/2)
    sample, combo = np.nonzero(both)
    pairs = np.stack([idx[sample, a[combo]], idx[sample, b[combo]]], axis=1)
    return pairs, sample.astype(np.int64)


def run(ctx: ShapeContext, cfg: RaypairsConfig) -> None:
    pts = ctx.data.get("medial_points")
    if pts is None or "medial_num_full" not in ctx.row:
        raise StageError("raypairs needs the medial stage's points (enable stage 'medial')")
    if ctx.mesh is None or len(getattr(ctx.mesh, "faces", ())) == 0:
        raise StageError("raypairs needs a mesh with faces")
    n_valid = int(min(ctx.row["medial_num_full"], len(pts)))
    rng = ctx.rng("raypairs")
    dense = ctx.data.get("dense_sample")
    if dense is not None and len(dense[0]) >= cfg.num_samples:
        x = np.asarray(dense[0], dtype=np.float64)[np.sort(rng.choice(len(dense[0]), cfg.num_samples,
                                                                      replace=False))]
    else:
        from ...geometry.sampling import sample_surface

        try:
            x = sample_surface(ctx.mesh, cfg.num_samples, rng)[0].astype(np.float64)
        except ValueError as e:
            raise StageError(f"cannot sample surface: {e}") from None
    cached = ctx.data.get("raycaster")
    if cached is not None and cached[0] is ctx.mesh and cfg.backend in ("auto", cached[1].backend):
        rc = cached[1]
    else:
        rc = make_raycaster(ctx.mesh, cfg.backend)
    extent = float(np.ptp(np.asarray(ctx.mesh.vertices), axis=0).max())
    medial = np.asarray(pts, dtype=np.float64)[:n_valid]
    if n_valid >= 2:
        idx, vis = visible_candidates(x, medial, cfg.k, rc, cfg.tolerance * extent)
        pairs, sample = visible_pairs(idx, vis)
    else:  # a single medial point cannot form a pair
        pairs, sample = np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    coverage = visibility_coverage(_coverage_points(ctx, dense, cfg.coverage_samples), medial, rc,
                                   cfg.tolerance * extent, k=cfg.k)
    if len(pairs) > cfg.num_pairs:
        keep = np.sort(rng.choice(len(pairs), cfg.num_pairs, replace=False))  # sorted: keeps sample order
        pairs, sample = pairs[keep], sample[keep]
    count = len(pairs)
    out_pairs = np.zeros((cfg.num_pairs, 2), np.int32)
    out_points = np.zeros((cfg.num_pairs, 3), np.float32)
    if count:
        rep = np.resize(np.arange(count), cfg.num_pairs)  # pad by repeating the first pairs
        out_pairs[:] = pairs[rep]
        out_points[:] = x[sample[rep]]
    ctx.row["ray_pair_medial"] = out_pairs
    ctx.row["ray_pair_points"] = out_points
    ctx.row["ray_pair_count"] = int(count)
    ctx.row["visibility_coverage"] = coverage


def _coverage_points(ctx: ShapeContext, dense, n: int) -> np.ndarray:
    """(n, 3) float64 dense surface samples for the coverage: the stored dense sample's first n, else fresh."""
    if dense is not None and len(dense[0]) >= n:
        return np.asarray(dense[0][:n], dtype=np.float64)  # uniform i.i.d. samples: any n of them are uniform
    from ...geometry.sampling import sample_surface

    try:
        return sample_surface(ctx.mesh, n, ctx.rng("raypairs_coverage"))[0].astype(np.float64)
    except ValueError as e:
        raise StageError(f"cannot sample surface: {e}") from None


def columns(cfg: RaypairsConfig) -> list[Column]:
    p = cfg.num_pairs
    return [
        Column("ray_pair_medial", "int32", (p, 2), doc="pairs of medial_points indices whose rays reach the same "
               "surface point (rows past ray_pair_count repeat)"),
        Column("ray_pair_points", "float32", (p, 3), doc="the surface point each pair's rays reach"),
        Column("ray_pair_count", "int64", doc="number of distinct ray pairs stored"),
        Column("visibility_coverage", "float64", doc=f"share of {cfg.coverage_samples} dense surface samples "
               f"visible from at least one of their {cfg.k} nearest medial points: the first ray hit lies within "
               f"{cfg.tolerance:.6g} x the longest side (1/256 = one voxel) of the sample"),
    ]


register_stage(StageSpec("raypairs", RaypairsConfig, run, columns,
                         doc="medial-point pairs whose rays reach the same surface point (ray-pair term)"))
