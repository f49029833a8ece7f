"""Incremental re-runs: keep the columns of unchanged stages, recompute the changed ones.

The update of a dataset to a new config (same listing, dataset settings, seed and shard size; see
:mod:`.fingerprint` for which stages change) runs as a normal, resumable run:

1. the manifest is written with the new config and an ``update`` record (the actions per stage and where the
   previous shards are), then ``shapes/`` and ``failures/`` are moved to ``.previous/<old config hash>/``
   (each move happens once; a resume after a kill between them finishes it);
2. each shape is a task as in a fresh run; its worker reads the shape's previous row (same shard, same
   plan), rebuilds what the recomputed stages read (:data:`RESTORERS`), runs the changed stages and writes
   a row whose kept columns are the previous Arrow values, byte for byte;
3. when every shard is assembled, ``.previous`` is removed and the manifest says ``complete``.

A shape that failed before keeps its failure row when the stage it failed in is kept (and it is not
re-queued by ``--retry-failed``); otherwise it runs from scratch.
"""
from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..store.schema import decode_array_column
from ..store.writer import shard_name

PREVIOUS = ".previous"


# ---- rebuilding what later stages read, from a kept stage's stored columns -----------------------------
def _restore_watertight(ctx, cfg, row: dict) -> None:
    import trimesh

    # the stage itself hands on the float32-rounded mesh it stores, so this is the same mesh
    ctx.mesh = trimesh.Trimesh(np.asarray(row["mesh_vertices"], np.float64),
                               np.asarray(row["mesh_faces"], np.int64), process=False, validate=False)


def _restore_surface(ctx, cfg, row: dict) -> None:
    from ..geometry.sampling import sample_surface

    # the stage's first draw from its generator: the same mesh and seed give the same dense sample
    pts, nrm, _ = sample_surface(ctx.mesh, cfg.dense_points, ctx.rng("surface"))
    ctx.data["dense_sample"] = (pts, nrm)


def _restore_medial(ctx, cfg, row: dict) -> None:
    from ..geometry.raycast import make_raycaster

    ctx.data["medial_points"] = np.asarray(row["medial_points"], np.float64)
    ctx.data["raycaster"] = (ctx.mesh, make_raycaster(ctx.mesh, cfg.backend))


def _nothing(ctx, cfg, row: dict) -> None:
    """Nothing later reads beyond the stage's own columns (already in ``ctx.row``)."""


RESTORERS = {"watertight": _restore_watertight, "surface": _restore_surface, "medial": _restore_medial,
             "dense": _nothing, "raycast": _nothing, "raypairs": _nothing}
# the stored columns each restorer reads; a dataset without them (stages.watertight.store_mesh=false) replays
# the stage instead (fingerprint.plan_actions' ``restorable``). They are read from the previous row even when
# this run does not store them (an update that turns store_mesh off restores from the mesh stored before).
RESTORE_COLUMNS = {"watertight": ("mesh_vertices", "mesh_faces"), "medial": ("medial_points",)}


def restorable_in(stored_columns) -> Callable[[str], bool]:
    """stage → whether a dataset whose shapes table has ``stored_columns`` (names) holds what its restorer reads."""
    have = set(stored_columns)
    return lambda stage: all(c in have for c in RESTORE_COLUMNS.get(stage, ()))


# ---- the previous generation of shards ---------------------------------------------------------------
def previous_dir(out: Path, update: dict) -> Path:
    return Path(out) / update["previous"]


def start_update(out: Path, update: dict) -> None:
    """Move the previous shards aside (idempotent: each folder is moved once, before any new shard exists)."""
    prev = previous_dir(out, update)
    prev.mkdir(parents=True, exist_ok=True)
    for sub in ("shapes", "failures"):
        if not (prev / sub).exists() and (Path(out) / sub).exists():
            (Path(out) / sub).rename(prev / sub)


def finish_update(out: Path) -> None:
    shutil.rmtree(Path(out) / PREVIOUS, ignore_errors=True)


def _one(path: Path, shape_id: str) -> pa.Table | None:
    if not path.is_file():
        return None
    t = pq.read_table(path, filters=[("shape_id", "==", shape_id)])
    return t if t.num_rows == 1 else None


def previous_rows(out: Path, update: dict, shard: int, n_shards: int, shape_id: str):
    """(``"ok"``, 1-row shapes table) or (``"fail"``, 1-row failures table) or (None, None)."""
    prev = previous_dir(out, update)
    t = _one(prev / "shapes" / shard_name(shard, n_shards), shape_id)
    if t is not None:
        return "ok", t
    t = _one(prev / "failures" / shard_name(shard, n_shards), shape_id)
    if t is not None:
        return "fail", t
    return None, None


def decode_row(table: pa.Table, names: list[str]) -> dict:
    """Values of a 1-row table's columns as the stages write them (numpy arrays, Python scalars)."""
    out = {}
    for name in names:
        field = table.schema.field(name)
        meta = field.metadata or {}
        if b"gem3d.shape" in meta:
            v = decode_array_column(table.column(name), field)
            out[name] = v[0]
        else:
            out[name] = table.column(name)[0].as_py()
    return out


def failure_is_kept(row: dict, actions: dict[str, str], retry_failed: bool) -> bool:
    """A previous failure stays when the stage it failed in is kept and ``--retry-failed`` does not re-queue it."""
    if retry_failed and row.get("retryable"):
        return False
    stage = row.get("stage")
    return stage in actions and actions[stage] != "run"


class Previous:
    """The previous row of one shape and the per-stage actions of the update, for ``ShapePipeline.process``."""

    def __init__(self, table: pa.Table, actions: dict[str, str], stage_columns: dict[str, list[str]]):
        self.table = table.replace_schema_metadata(None)
        self.actions = actions
        self.stage_columns = stage_columns

    def values(self, stage: str) -> dict:
        return decode_row(self.table, self.stage_columns[stage])

    def restore_values(self, stage: str) -> dict:
        """The stage's columns as this run stores them, and what its restorer reads (stored before)."""
        return self.values_of(dict.fromkeys([*self.stage_columns[stage], *RESTORE_COLUMNS.get(stage, ())]))

    def values_of(self, names) -> dict:
        return decode_row(self.table, [n for n in names if n in self.table.column_names])

    def arrays(self, names) -> dict[str, pa.Array]:
        return {n: self.table.column(n).combine_chunks() for n in names if n in self.table.column_names}
