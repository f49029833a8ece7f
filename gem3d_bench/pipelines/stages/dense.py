"""Stage ``dense``: a uniform surface sample for the encoder (like Occupancy Networks' pointcloud.npz).

Reuses the ``surface`` stage's dense sample when it has the same size (same
seed stream), else draws its own.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry.sampling import sample_surface
from ...store.schema import Column
from ..stage import ShapeContext, StageError, StageSpec, register_stage


@dataclass(frozen=True)
class DenseConfig:
    num_points: int = 100_000
    dtype: str = "float16"  # float16 (like pointcloud.npz) or float32
    store_normals: bool = True  # False: no dense_normals column (a training store: the model never reads it)

    STORAGE_OPTIONS = ("store_normals",)  # chooses the stored columns, not their values (pipelines/fingerprint.py)

    def __post_init__(self):
        if self.dtype not in ("float16", "float32"):
            raise ValueError(f"dtype must be float16 or float32, got {self.dtype!r}")
        if self.num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {self.num_points}")


def run(ctx: ShapeContext, cfg: DenseConfig) -> None:
    cached = ctx.data.get("dense_sample")
    if cached is not None and len(cached[0]) == cfg.num_points:
        pts, nrm = cached
    else:
        try:
            pts, nrm, _ = sample_surface(ctx.mesh, cfg.num_points, ctx.rng("dense"))
        except ValueError as e:
            raise StageError(f"cannot sample surface: {e}") from None
    ctx.row["dense_points"] = pts.astype(cfg.dtype)
    if cfg.store_normals:
        ctx.row["dense_normals"] = nrm.astype(cfg.dtype)


def columns(cfg: DenseConfig) -> list[Column]:
    cols = [Column("dense_points", cfg.dtype, (cfg.num_points, 3), doc="uniform surface sample")]
    if cfg.store_normals:
        cols.append(Column("dense_normals", cfg.dtype, (cfg.num_points, 3), doc="unit normals at dense_points"))
    return cols


register_stage(StageSpec("dense", DenseConfig, run, columns, doc="dense uniform surface sample"))
