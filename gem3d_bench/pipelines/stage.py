"""The stage interface: small composable units that a config turns on and parameterises.

A stage is a function ``run(ctx, cfg)`` plus a frozen dataclass ``Config`` and a
declaration of the columns it adds to the shapes table. Stages run in the order
of :data:`STAGE_ORDER` (those enabled by the config); each reads what earlier
stages left on the :class:`ShapeContext` (``ctx.mesh``, ``ctx.data``) and writes
its outputs into ``ctx.row`` under its declared column names.

Adding a stage = one module in ``gem3d_bench/pipelines/stages/`` that calls
:func:`register_stage`; readers keep working because columns are only added.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..common.seeds import derive_seed
from ..datasets.base import ShapeSource
from ..store.schema import Column

__all__ = ["STAGES", "STAGE_ORDER", "ShapeContext", "ShapeSource", "StageError", "StageSpec", "derive_seed",
           "register_stage"]


class StageError(Exception):
    """A per-shape failure with a readable reason (becomes a failures row)."""


@dataclass
class ShapeContext:
    """Mutable per-shape state passed through the stages.

    mesh : trimesh.Trimesh or None — the current mesh (loaded, then normalised, then watertight)
    source_mesh : trimesh.Trimesh or None — the normalised input mesh, kept for quality figures
    data : dict — intermediate arrays shared between stages (e.g. ``medial_points``)
    row : dict — output column values (scalars, numpy arrays)
    dataset_arrays : dict — read-only dataset-level arrays (e.g. ``ray_directions`` (D, 3) float32)
    """

    source: ShapeSource
    seed: int
    dataset_arrays: dict[str, np.ndarray] = field(default_factory=dict)
    mesh: Any = None
    source_mesh: Any = None
    data: dict[str, Any] = field(default_factory=dict)
    row: dict[str, Any] = field(default_factory=dict)

    def rng(self, stage: str) -> np.random.Generator:
        """A generator seeded from (run seed, shape_id, stage): independent of order and workers."""
        return np.random.default_rng(derive_seed(self.seed, self.source.shape_id, stage))


@dataclass(frozen=True)
class StageSpec:
    name: str
    config_cls: type
    run: Callable[[ShapeContext, Any], None]
    columns: Callable[[Any], list[Column]]  # columns added for a given config
    # dataset-level arrays this stage needs, built once per run from (cfg, seed)
    dataset_arrays: Callable[[Any, int], dict[str, np.ndarray]] | None = None
    enabled_by_default: bool = True
    doc: str = ""


STAGES: dict[str, StageSpec] = {}

# Fixed execution order; a stage not in the config's ``stages`` list is skipped.
STAGE_ORDER = ["load", "normalize", "watertight", "surface", "dense", "medial", "raycast", "raypairs"]


def register_stage(spec: StageSpec) -> StageSpec:
    assert spec.name in STAGE_ORDER, f"add {spec.name!r} to STAGE_ORDER"
    assert dataclasses.is_dataclass(spec.config_cls)
    STAGES[spec.name] = spec
    return spec
