"""Per-shape processing (runs inside a worker): stages in order, one row or one failure out.

Each finished shape is written by the worker as a one-row Arrow IPC file under
``OUT/.work/part-SSSSS/`` (temp file, then rename), so a killed run loses at
most the shapes in flight; the runner assembles complete shards from these.
"""
from __future__ import annotations

import json
import os
import time
import traceback
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pyarrow as pa

from ..store.writer import recode_layouts, work_file, write_ipc_atomic  # noqa: F401 (re-exported)
from ..store.schema import BASE_COLUMNS, FAILURE_COLUMNS, Column, arrow_schema
from .config import RunConfig, resolve_config
from .fingerprint import mesh_stage, stage_fingerprints
from .incremental import RESTORERS, Previous, failure_is_kept, previous_rows
from .failures import describe_os_error, is_retryable, is_stage_machine_error
from .stage import STAGES, ShapeContext, ShapeSource, StageError

PROCESSED_COLUMNS = [
    Column("num_vertices", "int64", doc="vertices of the processed mesh"),
    Column("num_faces", "int64", doc="faces of the processed mesh"),
    Column("genus", "int64", doc="genus of the processed mesh (-1 when not closed)"),
    Column("num_components", "int64", doc="connected components of the processed mesh"),
    Column("is_watertight", "bool", doc="processed mesh is closed and edge-manifold"),
]


# base columns written by the load stage, not the listing: the input's hash, and the attribution a glTF's
# asset.extras gives where the dataset does not
LOAD_BASE_COLUMNS = ("source_sha256", "source_title", "source_author", "source_url")


def shapes_columns(cfg: RunConfig) -> list[Column]:
    """All columns of the shapes table for a resolved config (order is the table's order)."""
    cols = list(BASE_COLUMNS)
    for name, scfg in cfg.stages.items():
        cols += STAGES[name].columns(scfg)
    cols += PROCESSED_COLUMNS
    cols += [Column(f"seconds_{name}", "float64", doc=f"wall time of stage {name}") for name in cfg.stages]
    cols.append(Column("seconds_total", "float64", doc="wall time of all stages"))
    cols.append(Column("stage_fingerprints", "string", doc="JSON: stage → fingerprint of the settings and code "
                                                           "its columns were computed with"))
    names = [c.name for c in cols]
    assert len(set(names)) == len(names), f"duplicate columns: {names}"
    return cols


def stage_columns(cfg: RunConfig) -> dict[str, list[str]]:
    """Stage → the names of the columns it writes (its ``seconds_<stage>`` included); ``finalize`` → the
    processed-mesh columns (they follow the stage that left the final mesh)."""
    out = {name: [c.name for c in STAGES[name].columns(scfg)] + [f"seconds_{name}"]
           for name, scfg in cfg.stages.items()}
    if "load" in out:  # base columns the load stage fills (an update that copies it keeps them)
        out["load"] += list(LOAD_BASE_COLUMNS)
    out["finalize"] = [c.name for c in PROCESSED_COLUMNS]
    return out


def unstored_columns(stages: dict) -> list[str]:
    """The columns a saved config's stages (stage name → settings, a manifest's ``config.stages``) leave out
    through their storage options (``STORAGE_OPTIONS``: ``stages.watertight.store_mesh=false`` → the mesh,
    ``stages.dense.store_normals=false`` → ``dense_normals``), in stage order."""
    import dataclasses

    from ..common.config import coerce
    from ..common.errors import ConfigError
    from .config import load_stage_modules

    load_stage_modules()
    out = []
    for name, raw in stages.items():
        spec = STAGES.get(name)
        opts = getattr(spec.config_cls, "STORAGE_OPTIONS", ()) if spec is not None else ()
        if not opts or not isinstance(raw, dict):
            continue
        try:
            cfg = coerce(spec.config_cls, raw, f"stages.{name}")
        except ConfigError:  # a config saved by another version (keys since renamed): nothing to say about it
            continue
        full = dataclasses.replace(cfg, **{k: True for k in opts})
        have = {c.name for c in spec.columns(cfg)}
        out += [c.name for c in spec.columns(full) if c.name not in have]
    return out


def mesh_summary(mesh, known: tuple | None = None) -> dict:
    """Size and topology of the processed mesh; ``known`` = (mesh, topology) a stage already computed."""
    from ..geometry.topology import mesh_topology

    topo = known[1] if known is not None and known[0] is mesh else mesh_topology(mesh)
    return {
        "num_vertices": int(len(mesh.vertices)),
        "num_faces": int(len(mesh.faces)),
        "genus": int(topo["genus"]),
        "num_components": int(topo["num_components"]),
        "is_watertight": bool(topo["is_watertight"]),
    }


class ShapePipeline:
    """The enabled stages of one run config, applied to one shape at a time."""

    def __init__(self, cfg: RunConfig, dataset_arrays: dict[str, np.ndarray], max_memory_mb: float | None = None):
        self.cfg = cfg
        self.max_memory_mb = max_memory_mb
        self.dataset_arrays = dataset_arrays
        self.columns = shapes_columns(cfg)
        self.schema = arrow_schema(self.columns)
        self.failure_schema = arrow_schema(FAILURE_COLUMNS)
        self.stage_columns = stage_columns(cfg)
        self.fingerprints = json.dumps(stage_fingerprints(cfg.stages, cfg.seed), sort_keys=True)

    def process(self, source: ShapeSource, previous: Previous | None = None
                ) -> tuple[dict | None, dict | None, dict[str, float]]:
        """Returns (row, None, seconds) on success or (None, failure, seconds).

        previous : the shape's row in the dataset being updated (:mod:`.incremental`): stages whose action
            is not ``run`` keep its columns (``row["__kept__"]``: name → Arrow array, used by :meth:`table`);
            ``seconds`` then holds only the stages that ran.
        """
        ctx = ShapeContext(source=source, seed=self.cfg.seed, dataset_arrays=self.dataset_arrays)
        seconds: dict[str, float] = {}
        t_all = time.perf_counter()
        stage = "load"
        actions = previous.actions if previous is not None else {}
        try:
            for stage, scfg in self.cfg.stages.items():
                act = actions.get(stage, "run")
                t0 = time.perf_counter()
                if act in ("run", "replay"):
                    STAGES[stage].run(ctx, scfg)
                    seconds[stage] = time.perf_counter() - t0
                elif act == "restore":
                    stored = previous.restore_values(stage)
                    ctx.row.update({k: stored[k] for k in previous.stage_columns[stage] if k in stored})
                    RESTORERS[stage](ctx, scfg, stored)
                if self.max_memory_mb:
                    # the parent also polls, but a short-lived peak can slip between its polls
                    rss = current_rss_mb()
                    if rss > self.max_memory_mb:
                        raise MemoryLimitError(f"worker memory {rss:.0f} MB over the cap of "
                                               f"{self.max_memory_mb:g} MB after stage {stage}")
            stage = "finalize"
            last_mesh = mesh_stage(list(self.cfg.stages), None)
            if actions.get(last_mesh, "run") == "run":
                ctx.row.update(mesh_summary(ctx.mesh, ctx.data.get("topology")))
        except Exception as e:  # one bad shape never kills a batch
            if is_stage_machine_error(e):
                raise  # disk full / EIO inside a stage: the machine's fault, the worker reports it
            msg = str(e) if isinstance(e, (StageError, MemoryLimitError)) else f"{e}\n{_short_tb()}"
            if isinstance(e, MemoryLimitError):
                stage = "memory"
            etype = {StageError: "StageError", MemoryLimitError: "MemoryLimit"}.get(type(e), type(e).__name__)
            failure = {
                "shape_id": source.shape_id, "dataset": source.dataset, "category": source.category,
                "split": source.split, "source_path": source.source_path, "stage": stage, "error_type": etype,
                "message": msg.strip() or type(e).__name__, "seconds_total": time.perf_counter() - t_all,
                "retryable": is_retryable(etype),
            }
            return None, failure, seconds
        row = {k: v for k, v in asdict(source).items()}
        row.update(ctx.row)
        for name, s in seconds.items():
            row[f"seconds_{name}"] = s
        row["seconds_total"] = time.perf_counter() - t_all
        row["stage_fingerprints"] = self.fingerprints
        if previous is not None:
            kept = [n for st, names in self.stage_columns.items()
                    if actions.get(st if st != "finalize" else last_mesh, "run") != "run" for n in names]
            # kept columns stored in an older layout (a dataset of an earlier schema version) are re-coded into
            # this run's: a cast would keep the old codes under the new label (planar keeps the Arrow type)
            prev = recode_layouts(previous.table.select([n for n in kept if n in previous.table.column_names]),
                                  self.schema)
            row["__kept__"] = {n: prev.column(n).combine_chunks() for n in prev.column_names}
            # the compute behind the row: the kept stages' stored times plus this run's
            old = previous.values_of([f"seconds_{s}" for s in self.cfg.stages])
            row["seconds_total"] = float(sum(seconds[s] if actions.get(s) == "run" else
                                             (old.get(f"seconds_{s}") or 0.0) for s in self.cfg.stages))
        return row, None, seconds

    def table(self, rows: list[dict]) -> pa.Table:
        """rows : one dict per shape (column → value); ``row["__kept__"]`` columns are taken as stored."""
        arrays = []
        for c, f in zip(self.columns, self.schema):
            kept = [r.get("__kept__", {}).get(c.name) for r in rows]
            if rows and all(k is not None for k in kept):
                arrays.append(pa.concat_arrays([k.cast(f.type) if k.type != f.type else k for k in kept]))
            else:
                arrays.append(c.encode([r.get(c.name) for r in rows]))
        return pa.Table.from_arrays(arrays, schema=self.schema)

    def failure_table(self, rows: list[dict]) -> pa.Table:
        arrays = [c.encode([r.get(c.name) for r in rows]) for c in FAILURE_COLUMNS]
        return pa.Table.from_arrays(arrays, schema=self.failure_schema)


class MemoryLimitError(Exception):
    """The worker's resident memory went over the per-worker cap."""


def current_rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return 0.0


def _short_tb(limit: int = 3) -> str:
    tb = traceback.format_exc(limit=-limit).strip().splitlines()
    return " | ".join(line.strip() for line in tb[-2 * limit:])


# ---- worker entry points (module level: picklable for spawn/ray) ------------------------------
def worker_init(init: dict) -> dict:
    cfg = resolve_config(init["config"])
    arrays = {k: np.asarray(v["data"], dtype=v["dtype"]).reshape(v["shape"])
              for k, v in init["dataset_arrays"].items()}
    return {"pipeline": ShapePipeline(cfg, arrays, cfg.runner.max_memory_mb), "out": Path(init["out"]),
            "update": init.get("update")}


def _previous_for(state: dict, task: dict, src: ShapeSource):
    """(Previous or None, kept failure table or None) of a shape in a dataset being updated."""
    update = state.get("update")
    if not update:
        return None, None
    kind, t = previous_rows(state["out"], update, task["shard"], update["num_shards"], src.shape_id)
    if kind == "ok":
        return Previous(t, update["actions"], update["stage_columns"]), None
    if kind == "fail" and failure_is_kept(t.to_pylist()[0], update["actions"], update.get("retry_failed", False)):
        return None, t
    return None, None  # failed in a recomputed stage (or unknown): from scratch


def machine_error_result(task: dict, e: OSError, doing: str) -> dict:
    """The result of a task stopped by the machine (no failure row: the runner stops, a re-run retries it)."""
    return {"key": task["key"], "machine_error": describe_os_error(e, doing), "errno": e.errno}


def worker_process(state: dict, task: dict) -> dict:
    pipe: ShapePipeline = state["pipeline"]
    src = ShapeSource(**task["source"])
    try:
        previous, kept_failure = _previous_for(state, task, src)
        if kept_failure is not None:
            row, failure, seconds = None, kept_failure.to_pylist()[0], {}
        else:
            row, failure, seconds = pipe.process(src, previous)
    except OSError as e:  # only machine errnos get here (the pipeline records the shape's own errors)
        return machine_error_result(task, e, f"processing {src.shape_id}")
    ok = row is not None
    table = pipe.table([row]) if ok else pipe.failure_table([failure])
    path = work_file(state["out"], task["shard"], task["index"], ok)
    try:
        write_ipc_atomic(table, path)
    except OSError as e:  # EFBIG / ENOSPC / EIO / EACCES writing the work file: never a shape failure
        return machine_error_result(task, e, "writing a work file")
    import resource

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    return {"key": task["key"], "ok": ok, "seconds": seconds, "peak_rss_mb": peak,
            "stage": None if ok else failure["stage"], "message": None if ok else failure["message"]}


def lost_task_failure(out: Path, task: dict, stage: str, message: str,
                      seconds: float) -> dict:
    """Record a shape whose worker was killed (timeout, memory) or crashed, from the parent."""
    src = task["source"]
    failure = {"shape_id": src["shape_id"], "dataset": src["dataset"], "category": src.get("category"),
               "split": src.get("split"), "source_path": src["source_path"], "stage": stage,
               "error_type": {"timeout": "Timeout", "memory": "MemoryLimit"}.get(stage, "WorkerCrash"),
               "message": message, "seconds_total": seconds}
    failure["retryable"] = is_retryable(failure["error_type"])
    arrays = [c.encode([failure.get(c.name)]) for c in FAILURE_COLUMNS]
    write_ipc_atomic(pa.Table.from_arrays(arrays, schema=arrow_schema(FAILURE_COLUMNS)),
                     work_file(out, task["shard"], task["index"], False))
    return {"key": task["key"], "ok": False, "seconds": {}, "stage": stage, "message": message}
