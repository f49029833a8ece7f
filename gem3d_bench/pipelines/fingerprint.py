"""Per-stage fingerprints and the plan of an incremental re-run.

A stage's fingerprint is a hash of what decides its columns:

* its name and code version (:data:`STAGE_VERSIONS`: bump a stage's number when a change of its code changes
  its output, so datasets made before recompute it),
* its own resolved config and the run seed (every stage draws from ``ctx.rng``),
* the fingerprints of what it reads (:data:`READS`): ``"mesh"`` is the last enabled of load / normalize /
  watertight before it; ``(stage, fields)`` reads only those fields of that stage (e.g. raycast reads the
  surface stage's dense sample, which depends on ``dense_points`` but not on ``num_points``); a dependency that
  is not enabled is recorded as absent, so enabling it later changes the reader's fingerprint.

On a re-run with changed stage settings, the stages whose fingerprint is unchanged keep their columns (copied
from the existing shards, byte for byte) and the others are recomputed. :func:`plan_actions` says what happens
to each stage:

``run``      recomputed (its fingerprint changed, or it is new)
``restore``  kept; its stored columns rebuild what later stages read (the watertight mesh, the dense sample,
             the medial points) — see :mod:`.incremental`
``replay``   kept, but what later stages read is not stored (the loaded and normalised input mesh): re-run,
             and its stored columns are kept
``copy``     kept and nothing recomputed reads it

Storage options (a stage config's ``STORAGE_OPTIONS``: ``stages.watertight.store_mesh``,
``stages.dense.store_normals``) choose which columns a stage stores, not their values, so they are left out of
its fingerprint: turning one off keeps the stage (an update copies the other columns), turning one on recomputes
the stage (its stored columns are then not what it writes: ``kept_types_ok``) and nothing that reads it. A kept
stage whose restorer needs a column the dataset does not store (the watertight mesh of a training store) is
replayed instead of restored (``restorable``): re-run, its stored columns kept; the stage is deterministic, so it
hands later stages the same mesh.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json

from ..common.config import plain
from .stage import STAGE_ORDER

MESH_STAGES = ("load", "normalize", "watertight")

# Bump a stage's number when its code changes its output (datasets made before then recompute it).
STAGE_VERSIONS = {"load": 1, "normalize": 1, "watertight": 1, "surface": 1, "dense": 1, "medial": 2,
                  "raycast": 2, "raypairs": 1}  # raycast 2: ray_distances in the tour_delta layout (#24)

# What each stage reads from earlier stages (ctx.mesh, ctx.data, ctx.row).
READS: dict[str, tuple] = {
    "load": (),
    "normalize": ("mesh",),
    "watertight": ("mesh", ("normalize", ("frame",))),  # (frame: the clamp box; padding is in the mesh)
    "surface": ("mesh",),
    "dense": ("mesh", ("surface", ("dense_points",))),
    "medial": ("mesh",),
    "raycast": ("mesh", "medial", ("surface", ("dense_points",))),
    "raypairs": ("mesh", "medial", ("surface", ("dense_points",))),
}

# Kept stages whose columns rebuild what later stages read (functions in .incremental), and what that
# rebuilding itself reads: the watertight mesh comes from its stored columns; the dense sample is re-drawn on
# the mesh (same seed, same draw); the medial points come from their column, their ray caster from the mesh.
RESTORE_READS: dict[str, tuple] = {"watertight": (), "surface": ("mesh",), "dense": (), "medial": ("mesh",),
                                   "raycast": (), "raypairs": ()}


def stage_config_dict(cfg, *, hashed: bool = False, fingerprint: bool = False) -> dict:
    """A resolved stage config (dataclass) as a plain dict.

    ``fingerprint`` leaves out its ``STORAGE_OPTIONS`` (module docstring); ``hashed`` (the saved and hashed run
    config) leaves them out only at their default, so datasets made before an option existed keep their config
    hash (and a changed option is a changed config: a resume of an unfinished run with another value is refused).
    """
    d = plain(dataclasses.asdict(cfg))
    for k in getattr(type(cfg), "STORAGE_OPTIONS", ()):
        if fingerprint or (hashed and d[k] == getattr(type(cfg), k)):
            d.pop(k)
    return d


def mesh_stage(enabled: list[str], before: str | None) -> str | None:
    """The stage that left ``ctx.mesh`` for stage ``before`` (None: after all stages): the last enabled mesh
    stage ahead of it."""
    pos = STAGE_ORDER.index(before) if before is not None else len(STAGE_ORDER)
    last = None
    for s in STAGE_ORDER[:pos]:
        if s in enabled and s in MESH_STAGES:
            last = s
    return last


def _deps(name: str, enabled: list[str]) -> list[tuple[str, str | None, tuple | None]]:
    """(key, stage or None, fields or None) for each thing stage ``name`` reads."""
    out = []
    for r in READS.get(name, ()):
        if r == "mesh":
            out.append(("mesh", mesh_stage(enabled, name), None))
        elif isinstance(r, str):
            out.append((r, r if r in enabled else None, None))
        else:
            s, fields = r
            out.append((f"{s}[{','.join(fields)}]", s if s in enabled else None, tuple(fields)))
    return out


def stage_fingerprints(stages: dict, seed: int) -> dict[str, str]:
    """Fingerprint of every enabled stage.

    stages : stage name → resolved stage config (dataclass), in execution order
    seed : the run seed
    Returns stage name → 16 hex digits.
    """
    enabled = list(stages)
    memo: dict[tuple, str] = {}

    def fp(name: str, fields: tuple | None) -> str:
        key = (name, fields)
        if key in memo:
            return memo[key]
        cfg = stage_config_dict(stages[name], fingerprint=True)
        if fields is not None:
            cfg = {k: cfg[k] for k in fields}
        reads = {k: (fp(s, f) if s is not None else None) for k, s, f in _deps(name, enabled)}
        blob = {"stage": name, "version": STAGE_VERSIONS.get(name, 1), "config": cfg, "seed": seed,
                "reads": reads}
        h = hashlib.sha256(json.dumps(blob, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]
        memo[key] = h
        return h

    return {name: fp(name, None) for name in enabled}


def plan_actions(new: dict[str, str], old: dict[str, str], kept_types_ok=lambda stage: True,
                 restorable=lambda stage: True) -> dict[str, str]:
    """What happens to each enabled stage on a re-run over a dataset whose stages had fingerprints ``old``.

    new, old : stage → fingerprint (the run's and the dataset's)
    kept_types_ok : stage → False when its stored columns' Arrow types differ from what the stage writes now
        (a stage must then be recomputed even with an equal fingerprint)
    restorable : stage → False when the dataset lacks a column its restorer reads (the watertight mesh of a
        dataset preprocessed with ``stages.watertight.store_mesh=false``): it is replayed instead
    Returns stage → ``run | restore | replay | copy`` (module docstring), in execution order.
    """
    enabled = list(new)
    actions = {s: ("copy" if old.get(s) == fp and kept_types_ok(s) else "run") for s, fp in new.items()}
    todo = [s for s, a in actions.items() if a == "run"]
    done: set[str] = set()
    while todo:  # what the recomputed stages read, and what rebuilding that reads in turn
        s = todo.pop()
        if s in done:
            continue
        done.add(s)
        if actions[s] == "run" or actions[s] == "replay":
            reads = _deps(s, enabled)
        else:
            reads = [d for d in _deps(s, enabled) if d[0] in RESTORE_READS[s]]
        for _, d, _ in reads:
            if d is not None and actions[d] == "copy":
                actions[d] = "restore" if d in RESTORE_READS and restorable(d) else "replay"
            if d is not None:
                todo.append(d)
    return actions


def reuses_something(actions: dict[str, str]) -> bool:
    """Whether an update saves work over recomputing: a stage is kept without re-running it, or none runs."""
    return any(a in ("restore", "copy") for a in actions.values()) or "run" not in actions.values()
