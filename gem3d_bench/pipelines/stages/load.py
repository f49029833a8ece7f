"""Stage ``load``: read the source file into one triangle mesh, with size caps."""
from __future__ import annotations

from dataclasses import dataclass

from ...geometry.io import MeshLoadError, file_sha256, load_mesh
from ...store.schema import Column
from ..stage import ShapeContext, StageError, StageSpec, register_stage


@dataclass(frozen=True)
class LoadConfig:
    max_faces: int = 2_000_000  # refuse larger inputs (per-shape memory cap) with a clear reason
    max_file_mb: float = 1024.0


def run(ctx: ShapeContext, cfg: LoadConfig) -> None:
    try:
        mesh = load_mesh(ctx.source.source_path, max_faces=cfg.max_faces,
                         max_bytes=int(cfg.max_file_mb * 2**20))
    except MeshLoadError as e:
        raise StageError(str(e)) from None
    ctx.row["source_sha256"] = file_sha256(ctx.source.source_path)
    dropped_v = int(mesh.metadata.get("num_dropped_vertices", 0))
    dropped_f = int(mesh.metadata.get("num_dropped_faces", 0))
    ctx.row["input_num_vertices"] = int(len(mesh.vertices)) + dropped_v  # as in the file
    ctx.row["input_num_faces"] = int(len(mesh.faces)) + dropped_f
    ctx.row["input_dropped_faces"] = dropped_f
    ctx.mesh = mesh


def columns(cfg: LoadConfig) -> list[Column]:
    return [
        Column("input_num_vertices", "int64", doc="vertices in the source file"),
        Column("input_num_faces", "int64", doc="triangles in the source file (after triangulation)"),
        Column("input_dropped_faces", "int64", doc="source triangles dropped for touching a NaN/inf vertex"),
    ]


register_stage(StageSpec("load", LoadConfig, run, columns, doc="read the source mesh"))
