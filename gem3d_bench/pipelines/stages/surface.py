"""Stage ``surface``: FPS of a dense uniform surface sample (the encoder's / metrics' point cloud).

Samples the current mesh (the watertight one when that stage ran). The dense
sample is kept in ``ctx.data['dense_sample']`` for the ``dense`` stage to reuse.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry.sampling import farthest_point_sample, sample_surface
from ...store.schema import Column
from ..stage import ShapeContext, StageError, StageSpec, register_stage


@dataclass(frozen=True)
class SurfaceConfig:
    num_points: int = 2048  # FPS size
    dense_points: int = 100_000  # uniform sample the FPS is taken from

    def __post_init__(self):
        if not 1 <= self.num_points <= self.dense_points:
            raise ValueError(f"need 1 <= num_points <= dense_points, got {self.num_points}, {self.dense_points}")


def run(ctx: ShapeContext, cfg: SurfaceConfig) -> None:
    rng = ctx.rng("surface")
    try:
        pts, nrm, _ = sample_surface(ctx.mesh, cfg.dense_points, rng)
    except ValueError as e:
        raise StageError(f"cannot sample surface: {e}") from None
    idx = farthest_point_sample(pts, cfg.num_points, start=int(rng.integers(len(pts))))
    ctx.data["dense_sample"] = (pts, nrm)
    ctx.row["surface_points"] = pts[idx].astype(np.float32)
    ctx.row["surface_normals"] = nrm[idx].astype(np.float32)


def columns(cfg: SurfaceConfig) -> list[Column]:
    n = cfg.num_points
    return [
        Column("surface_points", "float32", (n, 3), doc="FPS of a dense uniform surface sample"),
        Column("surface_normals", "float32", (n, 3), doc="unit normals at surface_points"),
    ]


register_stage(StageSpec("surface", SurfaceConfig, run, columns, doc="FPS surface points"))
