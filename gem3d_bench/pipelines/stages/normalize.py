"""Stage ``normalize``: centre the bounding box, scale into the frame's cube; records center/scale."""
from __future__ import annotations

from dataclasses import dataclass

import trimesh

from ...geometry.normalize import FRAMES, apply, normalization
from ...store.schema import Column
from ..stage import ShapeContext, StageError, StageSpec, register_stage


@dataclass(frozen=True)
class NormalizeConfig:
    frame: str = "unit_cube"  # unit_cube = [-0.5,0.5]^3 (GEM3D); sym_unit_cube = [-1,1]^3 (3DShape2VecSet)
    padding: float = 0.0  # fraction of the side left free on each side

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {sorted(FRAMES)}, got {self.frame!r}")
        if not 0.0 <= self.padding < 0.5:
            raise ValueError(f"padding must be in [0, 0.5), got {self.padding}")


def run(ctx: ShapeContext, cfg: NormalizeConfig) -> None:
    try:
        center, scale = normalization(ctx.mesh.vertices, cfg.frame, cfg.padding)
    except ValueError as e:
        raise StageError(str(e)) from None
    mesh = trimesh.Trimesh(apply(ctx.mesh.vertices, center, scale), ctx.mesh.faces, process=False, validate=False)
    ctx.mesh = mesh
    ctx.source_mesh = mesh
    ctx.data["frame_half_extent"] = FRAMES[cfg.frame]
    ctx.row["center"] = center
    ctx.row["scale"] = float(scale)


def columns(cfg: NormalizeConfig) -> list[Column]:
    return [
        Column("center", "float64", (3,), doc="bounding-box centre of the source (source units)"),
        Column("scale", "float64", doc="x_norm = (x_raw - center) * scale"),
    ]


register_stage(StageSpec("normalize", NormalizeConfig, run, columns, doc="into the unit cube"))
