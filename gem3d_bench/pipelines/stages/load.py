"""Stage ``load``: read the source file into one triangle mesh, with size caps.

For glTF / GLB scenes it also records the scene's size (nodes reached, distinct meshes, mesh
placements) and the primitives dropped for not being triangles (points, lines); where the listing
gave no licence or attribution, the file's ``asset.extras`` fills them.
"""
from __future__ import annotations

from dataclasses import dataclass

from ...datasets.licenses import attribution_from_extras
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
    md = mesh.metadata
    dropped_v = int(md.get("num_dropped_vertices", 0))
    dropped_f = int(md.get("num_dropped_faces", 0))
    ctx.row["input_num_vertices"] = int(len(mesh.vertices)) + dropped_v  # as in the file
    ctx.row["input_num_faces"] = int(len(mesh.faces)) + dropped_f
    ctx.row["input_dropped_faces"] = dropped_f
    ctx.row["input_dropped_primitives"] = int(md.get("num_dropped_primitives", 0))
    for key in ("scene_nodes", "scene_meshes", "scene_placements"):
        ctx.row[key] = int(md[key]) if key in md else None
    for k, v in attribution_from_extras(md.get("gltf_extras")).items():
        if getattr(ctx.source, k, None) is None:
            ctx.row[k] = v
    ctx.mesh = mesh


def columns(cfg: LoadConfig) -> list[Column]:
    return [
        Column("input_num_vertices", "int64", doc="vertices in the source file"),
        Column("input_num_faces", "int64", doc="triangles in the source file (after triangulation)"),
        Column("input_dropped_faces", "int64", doc="source triangles dropped for touching a NaN/inf vertex"),
        Column("input_dropped_primitives", "int64", doc="glTF primitives dropped for not being triangles "
                                                        "(points, lines; per placement), else 0"),
        Column("scene_nodes", "int64", doc="glTF: scene nodes reached from the scene's roots, else null"),
        Column("scene_meshes", "int64", doc="glTF: distinct meshes drawn, else null"),
        Column("scene_placements", "int64", doc="glTF: mesh placements (nodes x GPU instances), else null"),
    ]


register_stage(StageSpec("load", LoadConfig, run, columns, doc="read the source mesh"))
