"""The preprocessing runner: plan shards, resume, execute, assemble, summarise.

Resumability: shapes are assigned to shards by their sorted shape_id, so the plan
is a function of the dataset listing and ``shard_size``. Finished shapes are
per-shape work files; a shard whose shapes are all finished is merged into its
Parquet files atomically. Re-running the same command skips finished shards and
shapes, so a run killed at any point (SIGKILL included) and restarted ends with
every shape exactly once. A different config (or a changed listing) than the one
recorded in ``manifest.json`` is refused unless ``overwrite=True``.

Failure handling (see :mod:`.failures`): one run per output folder (``OUT/.lock``, :mod:`..store.lock`);
a machine error (disk full, unwritable output, EIO, a lost lock) stops the run with a
:class:`~gem3d_bench.errors.MachineError` and records no failure for the shapes it hit; an interrupt
or error leaves the manifest as it was (or ``interrupted`` when shards changed meanwhile); on resume,
stale temp files are removed, a finished shard that no longer opens is rebuilt from its shapes (their
work files where they still exist, else by re-running them), and ``retry_failed`` re-runs the
retryable failures (timeouts, memory cap, crashed workers).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..common.version import __version__
from ..datasets import list_dataset
from ..common.atomic import remove_stale_temps
from ..common.runfolder import RunFolder
from ..store.manifest import (MANIFEST, CorruptDatasetError, dependency_versions, encode_array, provenance,
                              read_manifest, write_json_atomic)
from ..store.schema import FAILURE_COLUMNS, SCHEMA_VERSION, arrow_schema
from ..store.writer import assemble_shard, check_shard, reopen_shard, shard_name
from .config import ConfigError, RunConfig, resolve_config
from .executors import InlineExecutor, LocalProcessExecutor, RayExecutor
from .failures import machine_error
from .fingerprint import plan_actions, reuses_something, stage_fingerprints
from .incremental import PREVIOUS, finish_update, restorable_in, start_update
from .process import (ShapePipeline, lost_task_failure, shapes_columns, stage_columns, work_file, worker_init,
                      worker_process)
from .progress import Progress
from .stage import STAGES


@dataclass
class RunSummary:
    out: str
    total: int
    ok: int = 0
    failed: int = 0
    skipped: int = 0  # already done before this run
    failed_by_stage: dict[str, int] = field(default_factory=dict)
    seconds_by_stage: dict[str, dict[str, float]] = field(default_factory=dict)
    wall_seconds: float = 0.0
    shapes_per_second: float = 0.0
    workers: int = 1
    peak_worker_rss_mb: float = 0.0  # high-water mark of a worker's resident memory
    nodes: dict[str, int] = field(default_factory=dict)  # ray: shapes finished per cluster node id
    missing_from_disk: dict[str, int] = field(default_factory=dict)
    unreadable_folders: list[list[str]] = field(default_factory=list)  # [path, reason] the listing could not read
    broken_links: list[list[str]] = field(default_factory=list)  # [path, reason] symlinks that lead nowhere
    split_overlaps: dict[str, int] = field(default_factory=dict)  # shapenet: models in two split lists, per pair
    split_overlap_models: int = 0
    split_overlap_examples: list[str] = field(default_factory=list)
    retried: int = 0  # failures re-queued by retry_failed
    rebuilt_shards: list[str] = field(default_factory=list)  # finished shards that did not open, rebuilt
    removed_temp_files: int = 0  # stale temp files of a killed run, removed
    stage_runs: dict[str, int] = field(default_factory=dict)  # stage → shapes it ran for in this run
    stage_actions: dict[str, str] = field(default_factory=dict)  # an update: stage → run|restore|replay|copy
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _listing_hash(sources) -> str:
    h = hashlib.sha256()
    for s in sources:
        h.update(json.dumps(s.hash_dict(), sort_keys=True).encode())  # (new None fields left out)
    return h.hexdigest()[:16]


def _config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return out


def dataset_arrays_for(cfg: RunConfig) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {}
    for name, scfg in cfg.stages.items():
        fn = STAGES[name].dataset_arrays
        if fn is not None:
            arrays.update(fn(scfg, cfg.seed))
    return arrays


def run_preprocess(config: dict | RunConfig, out: str | os.PathLike, *, overwrite: bool = False,
                   retry_failed: bool = False, progress: bool | None = None, log=None) -> RunSummary:
    """Preprocess a dataset into ``out`` (or resume a run there).

    config : raw config dict (validated here) or a resolved RunConfig
    out : output folder (created)
    overwrite : replace an existing dataset made with a different config (or whose manifest is corrupt)
    retry_failed : re-run the shapes whose failure is retryable (timeout, memory cap, crashed worker)

    Raises ConfigError / DatasetError (UserErrors) for user mistakes, UserError when another run holds
    ``out``, MachineError (a UserError) when the output cannot be written or the machine fails.
    """
    t_start = time.monotonic()
    cfg = config if isinstance(config, RunConfig) else resolve_config(config)
    log = log or (lambda msg: print(msg, file=sys.stderr))
    out = Path(out)
    ds = cfg.dataset
    listing = list_dataset(ds.kind, ds.root, **ds.reader_options())
    inputs = [ds.root, ds.splits, ds.metadata, ds.uids]
    folder = dataset_folder(out, inputs, log).open()
    try:
        return _locked(cfg, out, listing, overwrite, retry_failed, progress, log, folder, t_start)
    except OSError as e:  # the output or the machine, never a shape (those are failure rows)
        raise machine_error(e) from None
    finally:
        folder.close()


DATASET_OWNED = (MANIFEST, "shapes", "failures", ".work", PREVIOUS)


def dataset_folder(out, inputs=(), log=None) -> RunFolder:
    """The output folder of ``preprocess`` (lock, marker, owned entries; see :mod:`gem3d_bench.common.runfolder`);
    a dataset written before markers is recognised by its manifest."""
    return RunFolder(out, "dataset", command="preprocess", owned=DATASET_OWNED, inputs=inputs,
                     legacy=lambda p: (p / MANIFEST).is_file(), log=log)


def _locked(cfg, out, listing, overwrite, retry_failed, progress, log, folder, t_start) -> RunSummary:
    if cfg.dataset.strict_splits:  # (the CLI checks before --out exists; this covers the Python API)
        from ..datasets.shapenet import check_strict_splits

        check_strict_splits(listing, cfg.dataset.splits)
    sources = listing.sources
    lhash = _listing_hash(sources)
    chash = cfg.hash()
    try:
        old = read_manifest(out)
    except CorruptDatasetError as e:
        if not overwrite:
            raise
        log(f"overwriting {out} ({e})")
        old = {"config_hash": None}
    update = None
    if old is not None and (old.get("config_hash") != chash or old.get("listing_hash") != lhash):
        if not overwrite:
            update = update_plan(old, cfg, lhash, out)  # or ConfigError: why nothing can be kept
            kept = [f"{k} ({a})" if a != "copy" else k for k, a in update["actions"].items() if a != "run"]
            log(f"updating {out}: recomputing {', '.join(k for k, a in update['actions'].items() if a == 'run')}"
                f"; keeping {', '.join(kept) or 'nothing'} (stage fingerprints; --overwrite recomputes all)")
        else:
            if old.get("config_hash") is not None:
                log(f"overwriting {out} (config changed)")
            folder.clear()  # only what preprocess wrote: unrelated files in --out stay
            old = None
    elif old is not None and old.get("update"):
        update = old["update"]  # the same update, interrupted: finish it
    arrays = dataset_arrays_for(cfg)
    ray_started = False
    if cfg.runner.executor == "ray":  # connect before the manifest says "running": a bad address is a UserError
        from .ray_backend import connect

        ray_started = connect(cfg.runner.address)
    try:
        return _run(cfg, out, listing, sources, lhash, chash, old, arrays, progress, t_start,
                    retry_failed=retry_failed, log=log, lock=folder.lock, update=update)
    finally:
        if ray_started:
            import ray

            ray.shutdown()


def _refuse(out, old, cfg, lhash, why: str = "") -> ConfigError:
    if old.get("listing_hash") != lhash and old.get("config_hash") == cfg.hash():
        what = "the dataset listing changed (files added or removed)"
    else:
        diff = _config_diff(old.get("config", {}), cfg.to_dict(runner=False))
        what = "; ".join(diff[:6]) if diff else "the dataset listing changed (files added or removed)"
    return ConfigError(f"{out} holds a dataset made with a different config ({what}){why}; "
                       "use --overwrite to replace it or another --out")


def _types_ok(old: dict, cfg: RunConfig):
    """stage → whether its columns' stored dtype and shape are what it writes now."""
    stored = {c["name"]: (c["dtype"], c.get("shape")) for c in old.get("columns", [])}

    def ok(stage: str) -> bool:
        cols = STAGES[stage].columns(cfg.stages[stage])
        return all(stored.get(c.name) == (c.dtype, list(c.shape) if c.shape else None) for c in cols)
    return ok


def update_plan(old: dict, cfg: RunConfig, lhash: str, out) -> dict:
    """The ``update`` record of a re-run that keeps the unchanged stages of the dataset in ``out``.

    Raises ConfigError (naming the difference and why nothing can be kept) when the listing, the dataset
    settings, the seed or the shard size changed, the dataset predates stage fingerprints or is unfinished,
    another update is unfinished, or every kept stage would have to re-run anyway.
    """
    if old.get("update"):
        raise ConfigError(f"{out}: an update to another config (hash {old.get('config_hash')}) was "
                          "interrupted; re-run that command to finish it, or use --overwrite")
    if old.get("listing_hash") != lhash:
        raise _refuse(out, old, cfg, lhash)
    new = cfg.to_dict(runner=False)
    prev = old.get("config", {})
    same = [k for k in ("dataset", "seed", "shard_size") if prev.get(k) != new[k]]
    if same:
        raise _refuse(out, old, cfg, lhash, f"; no stage can be kept when {' and '.join(same)} change")
    old_fp = old.get("stage_fingerprints")
    if not old_fp:
        raise _refuse(out, old, cfg, lhash, "; it was made before per-stage fingerprints, so none can be kept")
    if old.get("status") != "complete":
        raise _refuse(out, old, cfg, lhash, f"; its run is {old.get('status')} (re-run its own command to "
                                            "finish it before changing stages)")
    if cfg.runner.executor == "ray":
        raise _refuse(out, old, cfg, lhash, "; keeping stages of an existing dataset runs with --executor "
                                            "local or inline (the workers read the previous shards)")
    new_fp = stage_fingerprints(cfg.stages, cfg.seed)
    actions = plan_actions(new_fp, old_fp, _types_ok(old, cfg),
                           restorable_in(c["name"] for c in old.get("columns", [])))  # (no mesh stored: replay)
    if not reuses_something(actions):
        changed = [k for k in new_fp if old_fp.get(k) != new_fp[k]]
        raise _refuse(out, old, cfg, lhash, f"; nothing can be kept: stage(s) {', '.join(changed)} changed and "
                                            "every other stage reads their output or re-runs anyway")
    return {"previous": f"{PREVIOUS}/{old['config_hash']}", "from_config_hash": old["config_hash"],
            "actions": actions, "previous_fingerprints": old_fp,
            "stage_columns": stage_columns(cfg)}


def _rows_in(files) -> int:
    import pyarrow.parquet as pq

    n = 0
    for f in files:
        try:
            n += pq.ParquetFile(f).metadata.num_rows
        except Exception:  # a damaged shard is rebuilt by the run; the dry run just does not count it
            pass
    return n


def plan_preprocess(config: dict | RunConfig, out: str | os.PathLike) -> dict:
    """What ``run_preprocess(config, out)`` would do, without writing anything (``preprocess --dry-run``).

    Returns ``{"mode": new | resume | update | complete | refused, "shapes": listed, "stages": {stage:
    {"action": run | restore | replay | copy, "shapes": how many shapes it runs (or keeps) for}},
    "fingerprints": {stage: fingerprint}, "reason": why refused (only when refused)}``.
    """
    import pyarrow.parquet as pq

    cfg = config if isinstance(config, RunConfig) else resolve_config(config)
    out = Path(out)
    ds = cfg.dataset
    listing = list_dataset(ds.kind, ds.root, **ds.reader_options())
    n = len(listing.sources)
    fps = stage_fingerprints(cfg.stages, cfg.seed)
    rep = {"mode": "new", "shapes": n, "fingerprints": fps,
           "stages": {s: {"action": "run", "shapes": n} for s in cfg.stages}}
    try:
        old = read_manifest(out) if out.is_dir() else None
    except CorruptDatasetError as e:
        return {**rep, "mode": "refused", "reason": str(e)}
    if old is None:
        return rep
    lhash = _listing_hash(listing.sources)
    if old.get("config_hash") == cfg.hash() and old.get("listing_hash") == lhash:
        done = _rows_in(sorted((out / "shapes").glob("part-*.parquet"))) + \
            _rows_in(sorted((out / "failures").glob("part-*.parquet")))
        done += sum(1 for _ in out.glob(".work/part-*/*.arrow"))
        left = max(0, n - done)
        upd = old.get("update")
        rep["mode"] = "complete" if left == 0 and old.get("status") == "complete" else (
            "update" if upd else "resume")
        for s in cfg.stages:
            a = upd["actions"].get(s, "run") if upd else "run"
            rep["stages"][s] = {"action": a, "shapes": left}
        return rep
    try:
        upd = update_plan(old, cfg, lhash, out)
    except ConfigError as e:
        return {**rep, "mode": "refused", "reason": str(e)}
    ok = int(old.get("counts", {}).get("shapes", 0))
    rerun = 0
    for f in sorted((out / "failures").glob("part-*.parquet")):
        for r in pq.read_table(f, columns=["stage"]).to_pylist():
            rerun += upd["actions"].get(r["stage"], "run") == "run"
    rep["mode"] = "update"
    rep["stages"] = {s: {"action": a, "shapes": ok + rerun if a == "run" else ok} for s, a in upd["actions"].items()}
    rep["failures_rerun"] = rerun
    return rep


def remove_stale_temp_files(out: Path) -> int:
    """Delete temp files a killed run left (``.part-….tmp``, ``.NNNNNN.ok.arrow.PID.tmp``, manifest temps).

    Only called under the output lock, so no live writer owns them. Returns how many were removed.
    """
    work = [str(d.relative_to(out)) for d in sorted(out.glob(".work/part-*")) if d.is_dir()]
    return remove_stale_temps(out, ("", "shapes", "failures", *work))


def _failure_is_retryable(row: dict) -> bool:
    return bool(row.get("retryable"))


def _work_failure_retryable(path: Path) -> bool:
    import pyarrow as pa
    import pyarrow.ipc as ipc

    with pa.memory_map(str(path)) as src:
        t = ipc.open_file(src).read_all()
    if "retryable" in t.column_names:
        return bool(t.column("retryable")[0].as_py())
    from .failures import is_retryable

    return is_retryable(t.column("error_type")[0].as_py())


def _plan(cfg, out, shards, n_shards, retry_failed, summary, log) -> tuple[list[dict], dict[int, int]]:
    """The tasks still to run and the shapes left per unfinished shard (repairing and reopening shards)."""
    remaining: dict[int, int] = {}
    tasks = []
    for i, shard in enumerate(shards):
        if (out / "shapes" / shard_name(i, n_shards)).is_file():
            problem = check_shard(out, i, n_shards, len(shard))
            if problem is None and retry_failed:
                import pyarrow.parquet as pq

                fails = pq.read_table(out / "failures" / shard_name(i, n_shards))
                flags = fails.column("retryable").to_pylist() if "retryable" in fails.column_names else None
                if flags is None or any(flags):
                    index_of = {src.shape_id: j for j, src in enumerate(shard)}
                    shutil.rmtree(out / ".work" / f"part-{i:05d}", ignore_errors=True)
                    # (a legacy shard without the column is reopened whole and reassembled with it)
                    summary.retried += len(reopen_shard(out, i, n_shards, index_of, _failure_is_retryable))
            elif problem is None:
                summary.skipped += len(shard)
                shutil.rmtree(out / ".work" / f"part-{i:05d}", ignore_errors=True)  # leftovers of a kill
                continue
            else:
                have = sum(work_file(out, i, j, ok).is_file() for j in range(len(shard)) for ok in (True, False))
                log(f"warning: {problem}; rebuilding shard {i} ({have} of its {len(shard)} shapes from work files, "
                    f"re-running the other {len(shard) - have})")
                summary.rebuilt_shards.append(shard_name(i, n_shards))
                for sub in ("shapes", "failures"):  # the shapes file (the "done" mark) first
                    (out / sub / shard_name(i, n_shards)).unlink(missing_ok=True)
            if (out / "shapes" / shard_name(i, n_shards)).is_file():
                summary.skipped += len(shard)  # reopened nothing
                continue
        todo = 0
        for j, src in enumerate(shard):
            if work_file(out, i, j, True).is_file():
                summary.skipped += 1
                continue
            fail = work_file(out, i, j, False)
            if fail.is_file():
                if not (retry_failed and _work_failure_retryable(fail)):
                    summary.skipped += 1
                    continue
                fail.unlink()
                summary.retried += 1
            todo += 1
            tasks.append({"key": [i, j], "shard": i, "index": j, "source": dataclasses.asdict(src)})
        remaining[i] = todo
    return tasks, remaining


def _run(cfg, out, listing, sources, lhash, chash, old, arrays, progress, t_start, *, retry_failed=False,
         log=print, lock=None, update=None) -> RunSummary:
    n_shards = max(1, -(-len(sources) // cfg.shard_size))
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "toolkit_version": __version__,
        "created": (old or {}).get("created") or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": cfg.to_dict(runner=False),
        "config_hash": chash,
        "listing_hash": lhash,
        "stage_fingerprints": stage_fingerprints(cfg.stages, cfg.seed),
        "runner": dataclasses.asdict(cfg.runner),
        "dependencies": dependency_versions(),
        "num_shards": n_shards,
        "columns": [{"name": c.name, "dtype": c.dtype, "shape": list(c.shape) if c.shape else None, "doc": c.doc}
                    for c in shapes_columns(cfg)],
        "dataset_arrays": {k: encode_array(v) for k, v in arrays.items()},
        "listing": {"dataset": listing.dataset, "root": listing.root, "num_sources": len(sources),
                    "missing_from_disk": listing.missing_from_disk,
                    "missing_examples": listing.missing_examples, "notes": listing.notes,
                    "unreadable_folders": [list(u) for u in listing.unreadable],
                    "broken_links": [list(b) for b in listing.broken_links],
                    "split_overlaps": listing.split_overlaps, "split_overlap_models": listing.split_overlap_models,
                    "split_overlap_examples": listing.split_overlap_examples},
        "status": "running",
        "counts": (old or {}).get("counts", {}),
    }
    if update is not None:
        manifest["update"] = update
    summary = RunSummary(out=str(out), total=len(sources), missing_from_disk=listing.missing_from_disk,
                         notes=list(listing.notes), unreadable_folders=[list(u) for u in listing.unreadable],
                         broken_links=[list(b) for b in listing.broken_links],
                         split_overlaps=dict(listing.split_overlaps),
                         split_overlap_models=listing.split_overlap_models,
                         split_overlap_examples=list(listing.split_overlap_examples))
    summary.removed_temp_files = remove_stale_temp_files(out)
    if summary.removed_temp_files:
        log(f"removed {summary.removed_temp_files} temp file(s) left by an interrupted run")
    shards = [sources[i * cfg.shard_size:(i + 1) * cfg.shard_size] for i in range(n_shards)]
    if update is not None:
        summary.stage_actions = dict(update["actions"])
    try:
        if update is not None:
            write_json_atomic(out / MANIFEST, manifest)  # first: a resume then knows where the shards went
            manifest["_changed"] = True  # the old manifest no longer describes the folder
            start_update(out, update)
        return _execute(cfg, out, listing, sources, shards, n_shards, manifest, arrays, progress, t_start,
                        retry_failed, summary, log, lock)
    except BaseException:
        # a failed or interrupted run leaves the manifest as it was when it changed nothing on disk;
        # else says "interrupted" (the shards that exist are complete; a re-run finishes the rest)
        if old is not None and manifest["status"] == "running" and not manifest.get("_changed"):
            try:
                write_json_atomic(out / MANIFEST, old)
            except OSError:
                pass
        elif manifest["status"] == "running":
            manifest.pop("_changed", None)
            manifest["status"] = "interrupted"
            try:
                write_json_atomic(out / MANIFEST, manifest)
            except OSError:
                pass
        raise


def _execute(cfg, out, listing, sources, shards, n_shards, manifest, arrays, progress, t_start, retry_failed,
             summary, log, lock) -> RunSummary:
    tasks, remaining = _plan(cfg, out, shards, n_shards, retry_failed, summary, log)
    if summary.rebuilt_shards or summary.retried:
        manifest["_changed"] = True
    write_json_atomic(out / MANIFEST, {k: v for k, v in manifest.items() if k != "_changed"})

    pipe = ShapePipeline(cfg, arrays)
    meta = provenance(manifest)
    failure_schema = arrow_schema(FAILURE_COLUMNS)
    skipped = summary.skipped
    workers = cfg.runner.workers or os.cpu_count() or 1
    summary.workers = workers if cfg.runner.executor == "local" else 1
    stage_times: dict[str, list[float]] = {s: [] for s in cfg.stages}

    def finish_shard(i):
        if lock is not None:
            lock.verify()  # never write a shard into a folder another run has taken
        assemble_shard(out, i, n_shards, pipe.schema, failure_schema, meta)
        manifest["_changed"] = True

    for i, left in list(remaining.items()):
        if left == 0:
            finish_shard(i)
            remaining.pop(i)

    init_arg = {"config": cfg.to_dict(), "out": str(out),
                "dataset_arrays": {k: encode_array(v) for k, v in arrays.items()}}
    if manifest.get("update"):
        init_arg["update"] = {**manifest["update"], "num_shards": n_shards, "retry_failed": retry_failed}

    def on_lost(task, stage, message, seconds):
        return lost_task_failure(out, task, stage, message, seconds)

    if tasks:
        if cfg.runner.executor == "inline":
            ex = InlineExecutor(worker_init, init_arg, worker_process, on_lost)
        elif cfg.runner.executor == "ray":
            from . import ray_backend

            ex = RayExecutor(worker_init, init_arg, ray_backend.process_task, on_lost, timeout=cfg.runner.timeout,
                             max_memory_mb=cfg.runner.max_memory_mb, workers=cfg.runner.workers,
                             address=cfg.runner.address, ship_inputs=cfg.runner.ship_inputs,
                             on_result=lambda task, res: ray_backend.store_result(out, task, res))
            summary.workers = ex.n
        else:
            ex = LocalProcessExecutor(worker_init, init_arg, worker_process, on_lost, workers=workers,
                                      timeout=cfg.runner.timeout, max_memory_mb=cfg.runner.max_memory_mb)
        show = cfg.runner.progress if progress is None else progress
        prog = Progress(len(sources), already=skipped, enabled=show)
        finished = False
        try:
            for res in ex.run(tasks):
                if res.get("machine_error"):  # no failure row: the shape is retried on resume
                    raise machine_error(res["machine_error"], code=res.get("errno"))
                i = res["key"][0]
                prog.update(res["ok"])
                if res["ok"]:
                    summary.ok += 1
                else:
                    summary.failed += 1
                    summary.failed_by_stage[res["stage"]] = summary.failed_by_stage.get(res["stage"], 0) + 1
                summary.peak_worker_rss_mb = max(summary.peak_worker_rss_mb, res.get("peak_rss_mb", 0.0))
                if res.get("node_id"):
                    summary.nodes[res["node_id"]] = summary.nodes.get(res["node_id"], 0) + 1
                for s, sec in res["seconds"].items():
                    stage_times.setdefault(s, []).append(sec)
                    summary.stage_runs[s] = summary.stage_runs.get(s, 0) + 1
                remaining[i] -= 1
                if remaining[i] == 0:
                    finish_shard(i)
                    remaining.pop(i)
            finished = True
        finally:
            prog.close()
            if finished:
                ex.close()
            else:
                ex.abort()  # Ctrl-C or a machine error: stop the workers now, not after their shapes
    assert not remaining, f"unfinished shards: {sorted(remaining)}"
    if lock is not None:
        lock.verify()

    summary.seconds_by_stage = {
        s: {"median": statistics.median(v), "mean": statistics.fmean(v), "max": max(v), "total": sum(v),
            "n": len(v)}
        for s, v in stage_times.items() if v}
    summary.wall_seconds = time.monotonic() - t_start
    done_now = summary.ok + summary.failed
    summary.shapes_per_second = done_now / summary.wall_seconds if summary.wall_seconds > 0 else 0.0
    manifest.pop("_changed", None)
    manifest["counts"] = _count_outputs(out)
    manifest["status"] = "complete"
    update = manifest.pop("update", None)
    write_json_atomic(out / MANIFEST, manifest)
    if update is not None:
        finish_update(out)  # after the manifest: a kill before this leaves only a folder to delete
    return summary


def _count_outputs(out: Path) -> dict:
    import pyarrow.parquet as pq

    n_ok = n_fail = 0
    for f in sorted((out / "shapes").glob("part-*.parquet")):
        n_ok += pq.ParquetFile(f).metadata.num_rows
    for f in sorted((out / "failures").glob("part-*.parquet")):
        n_fail += pq.ParquetFile(f).metadata.num_rows
    return {"shapes": n_ok, "failures": n_fail}
