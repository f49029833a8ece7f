"""Run configuration: parsing with unknown keys rejected, resolution of defaults, hashing.

A config is a plain dict (from CLI flags, a JSON/TOML file, or Python)::

    {"dataset": {"kind": "shapenet", "root": ..., "splits": ..., "categories": [...], "split": [...]},
     "seed": 0, "shard_size": 32,
     "stages": {"load": {...}, "normalize": {"frame": "unit_cube"}, "surface": {...}, ...}}

``stages`` lists the enabled stages (executed in :data:`STAGE_ORDER`) with their
parameters; omitted parameters take the stage's defaults and the *resolved* config
(every parameter spelled out) is what is printed, hashed and saved. Runner settings
(workers, timeout, memory cap) do not change results and are kept out of the hash.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import typing
from dataclasses import dataclass, field

from ..common.config import check_type as _check_type, coerce as _coerce, plain as _plain, set_by_path
from ..common.errors import ConfigError
from .fingerprint import stage_config_dict
from .stage import STAGE_ORDER, STAGES

__all__ = ["ConfigError", "DatasetConfig", "RunConfig", "RunnerConfig", "resolve_config", "set_by_path"]


@dataclass(frozen=True)
class DatasetConfig:
    kind: str
    root: str
    splits: str | None = None  # shapenet: folder of <synset>/{train,val,test}.lst
    categories: tuple[str, ...] | None = None  # shapenet: names or synset ids
    split: tuple[str, ...] | None = None  # shapenet: keep only these splits
    metadata: str | None = None  # thingi10k: metadata folder; folder: metadata.csv
    category: str | None = None  # folder: one category for all shapes
    # shapenet: refuse split lists that name a model in two splits. It only refuses or does nothing, never
    # changes the output, so it is kept out of the hashed (and saved) config: existing datasets keep their
    # hash and a resume may add or drop the flag
    strict_splits: bool = False
    uids: str | None = None  # objaverse: file of uids to keep (--uids)
    licenses: tuple[str, ...] | None = None  # any kind: licence names / patterns to keep, !pattern to drop

    UNHASHED = ("strict_splits",)
    # added later: left out of the dict (and so the hash) at their default, so older datasets keep their hash
    OPTIONAL = ("uids", "licenses")

    def to_dict(self, *, hashed: bool = False) -> dict:
        """Plain dict; ``hashed`` leaves out the checks that do not change results, the printed form
        leaves them out only at their default (so old configs print as before)."""
        d = _plain(dataclasses.asdict(self))
        for k in self.UNHASHED:
            if hashed or d[k] == getattr(DatasetConfig, k):
                d.pop(k)
        for k in self.OPTIONAL:
            if d[k] is None:
                d.pop(k)
        return d

    def reader_options(self) -> dict:
        """The options of :func:`gem3d_bench.datasets.list_dataset` beyond kind and root."""
        return {"splits": self.splits, "categories": list(self.categories or []) or None,
                "split": list(self.split or []) or None, "metadata": self.metadata, "category": self.category,
                "uids": self.uids, "licenses": list(self.licenses) if self.licenses else None}


@dataclass(frozen=True)
class RunnerConfig:
    """How to run; does not affect results (not hashed)."""

    workers: int = 0  # 0 = as many as cores
    executor: str = "local"  # local | inline | ray
    timeout: float = 1800.0  # seconds per shape
    max_memory_mb: int = 8192  # per worker resident memory; over it the shape fails with stage 'memory'
    progress: bool = True
    address: str | None = None  # ray: cluster address (None = RAY_ADDRESS, else a local cluster)
    ship_inputs: bool = False  # ray: send source file bytes with each task (no shared input folder)


@dataclass
class RunConfig:
    dataset: DatasetConfig
    stages: dict[str, typing.Any]  # name -> stage Config instance, in execution order
    seed: int = 0
    shard_size: int = 32
    runner: RunnerConfig = field(default_factory=RunnerConfig)

    def to_dict(self, *, runner: bool = True) -> dict:
        d = {
            "dataset": self.dataset.to_dict(hashed=not runner),
            "seed": self.seed,
            "shard_size": self.shard_size,
            # (storage options, e.g. stages.watertight.store_mesh, out of the hashed form at their default)
            "stages": {k: stage_config_dict(v, hashed=not runner) for k, v in self.stages.items()},
        }
        if runner:
            d["runner"] = dataclasses.asdict(self.runner)
        return d

    def hash(self) -> str:
        """Hash of everything that affects the output (not runner settings)."""
        blob = json.dumps(self.to_dict(runner=False), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def load_stage_modules() -> None:
    """Import every stage module so that they register themselves."""
    import importlib
    import pkgutil

    from . import stages as pkg

    for m in pkgutil.iter_modules(pkg.__path__):
        importlib.import_module(f"{pkg.__name__}.{m.name}")


def default_stage_names() -> list[str]:
    load_stage_modules()
    return [s for s in STAGE_ORDER if s in STAGES and STAGES[s].enabled_by_default]


def resolve_config(raw: dict) -> RunConfig:
    """Validate a raw config dict and fill every default. Raises ConfigError."""
    load_stage_modules()
    if not isinstance(raw, dict):
        raise ConfigError("config must be a table")
    allowed = {"dataset", "seed", "shard_size", "stages", "runner"}
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ConfigError(f"config: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    if "dataset" not in raw:
        raise ConfigError("config: missing 'dataset'")
    ds = _coerce(DatasetConfig, raw["dataset"], "dataset")
    if ds.kind not in ("shapenet", "thingi10k", "folder", "objaverse"):
        raise ConfigError(f"dataset.kind: expected shapenet, thingi10k, folder or objaverse, got {ds.kind!r}")
    if ds.uids and ds.kind != "objaverse":
        raise ConfigError(f"dataset.uids (--uids) selects Objaverse objects: it needs dataset.kind objaverse, "
                          f"not {ds.kind!r}")
    if ds.strict_splits and (ds.kind != "shapenet" or not ds.splits):
        raise ConfigError("dataset.strict_splits (--strict-splits) checks ShapeNet split lists: it needs "
                          + (f"dataset.kind shapenet, not {ds.kind!r}" if ds.kind != "shapenet" else
                             "dataset.splits (--splits)"))
    runner = _coerce(RunnerConfig, raw.get("runner", {}), "runner")
    stages_raw = raw.get("stages")
    if stages_raw is None:
        stages_raw = {name: {} for name in default_stage_names()}
    if isinstance(stages_raw, (list, tuple)):
        stages_raw = {name: {} for name in stages_raw}
    if not isinstance(stages_raw, dict):
        raise ConfigError("stages: expected a table of stage settings")
    unknown = sorted(set(stages_raw) - set(STAGES))
    if unknown:
        raise ConfigError(f"stages: unknown stage(s) {unknown}; available: {[s for s in STAGE_ORDER if s in STAGES]}")
    for required in ("load", "normalize"):
        if required not in stages_raw:
            stages_raw = {required: {}, **stages_raw}
    stages = {}
    for name in STAGE_ORDER:
        if name in stages_raw:
            stages[name] = _coerce(STAGES[name].config_cls, stages_raw[name], f"stages.{name}")
    seed = _check_type(raw.get("seed", 0), int, "seed")
    shard_size = _check_type(raw.get("shard_size", 32), int, "shard_size")
    if shard_size < 1:
        raise ConfigError(f"shard_size: must be >= 1, got {shard_size}")
    if runner.workers < 0:
        raise ConfigError(f"runner.workers: must be >= 0, got {runner.workers}")
    if not (runner.timeout > 0 and math.isfinite(runner.timeout)):  # -5: every shape "times out"; inf: none
        raise ConfigError(f"runner.timeout (--timeout): must be a positive number of seconds, got {runner.timeout}")
    if runner.max_memory_mb < 1:
        raise ConfigError(f"runner.max_memory_mb (--max-memory-mb): must be >= 1, got {runner.max_memory_mb}")
    if runner.executor not in ("local", "inline", "ray"):
        raise ConfigError(f"runner.executor: expected local, inline or ray, got {runner.executor!r}")
    _check_executor(runner)
    return RunConfig(dataset=ds, stages=stages, seed=seed, shard_size=shard_size, runner=runner)


def _check_executor(runner: RunnerConfig) -> None:
    """Refuse an executor that cannot run here, before any output is written."""
    from .executors import available_executors

    if runner.executor != "ray" and (runner.address is not None or runner.ship_inputs):
        given = "runner.address" if runner.address is not None else "runner.ship_inputs"
        raise ConfigError(f"{given} is a setting of the ray executor, but runner.executor is "
                          f"{runner.executor!r} (use --executor ray)")
    if runner.executor not in available_executors():
        raise ConfigError(f"runner.executor: {runner.executor!r} is not available in this environment "
                          f"(available: {', '.join(available_executors())}); for ray: pip install 'gem3d-bench[ray]'")
