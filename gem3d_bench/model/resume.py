"""The run folder of ``train``: opened through :class:`~gem3d_bench.common.runfolder.RunFolder`, a fresh start or
a checked resume, the checkpoint it resumes from, the log cut back to it.

* The folder (rank 0 only) is locked for the command (a second ``train`` on it — two ``--resume``, an
  ``--overwrite`` while it trains — is refused with one line), carries the toolkit's marker, and
  ``--overwrite`` deletes only the names a training run writes (:data:`OWNED`): a user's files beside them
  stay, a folder holding such names that the toolkit did not write is refused, and an input of the command
  (the dataset, the autoencoder run) is never the output folder. Runs written before markers are recognised
  by their config.json (:func:`is_legacy_run`).
* ``--resume`` checks the fingerprint (:func:`~.runconfig.check_resume`), then continues from the newest
  complete checkpoint; ``checkpoints/latest`` naming a missing or incomplete one is logged and passed over,
  newer incomplete folders are removed; checkpoint folders that exist but none complete → refused. A run
  with no checkpoint yet starts at step 0. ``log.jsonl`` is cut back to the checkpoint's step.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from ..common.atomic import remove_stale_temps, write_json_atomic
from ..common.machine import machine_errors
from ..common.runfolder import RunFolder
from ..errors import UserError
from . import checkpoints as ck
from .configs import KINDS as KIND_NAMES
from .runconfig import check_resume

OWNED = ("config.json", "log.jsonl", "checkpoints", "model.safetensors", "model.json", "ranks", "autoencoder",
         "tensorboard")
RESUME_HINT = "re-run the same command with --resume"


@dataclass(frozen=True)
class Start:
    """Where a run starts: ``step`` (0 = fresh) and the checkpoint folder to load (None = none)."""

    step: int = 0
    checkpoint: str | None = None
    resumed: bool = False


def is_legacy_run(path: Path) -> bool:
    """A training run written before markers: config.json is a JSON table with a known kind and a network."""
    try:
        cfg = json.loads((Path(path) / "config.json").read_bytes().decode("utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(cfg, dict) and cfg.get("kind") in KIND_NAMES and isinstance(cfg.get("network"), dict)


def run_folder(out, inputs=(), log=None) -> RunFolder:
    return RunFolder(out, "train", command="train", owned=OWNED, inputs=inputs, legacy=is_legacy_run, log=log)


def open_run(out: Path, run_cfg: dict, *, resume: bool, overwrite: bool, inputs, max_step: int, log,
             autoencoder=None) -> tuple[RunFolder, Start]:
    """Open (lock) ``out`` and decide the start; write config.json (and the autoencoder copy).

    autoencoder : ``(weights path, sha256, config.json path)`` of a latent run's autoencoder, copied into
    ``out/autoencoder`` (sampling needs its decoder). Returns the open folder (the caller closes it).
    """
    out = Path(out)
    folder = run_folder(out, inputs, log).open(overwrite=overwrite)
    try:
        with machine_errors(f"preparing the run folder {out}", resume=RESUME_HINT):
            remove_stale_temps(out, ("", "checkpoints", "ranks", "autoencoder"))
            start = _decide(out, run_cfg, resume=resume, overwrite=overwrite, max_step=max_step, log=log)
            if start.resumed:
                cut = ck.truncate_log(out / "log.jsonl", start.step)
                if cut["damaged"]:
                    log(f"log.jsonl: dropped {cut['damaged']} damaged line(s) (a run killed while writing it)")
            write_json_atomic(out / "config.json", run_cfg)
            if autoencoder is not None:
                _copy_autoencoder(out / "autoencoder", *autoencoder)
    except BaseException:
        folder.close()
        raise
    return folder, start


def _decide(out: Path, run_cfg: dict, *, resume: bool, overwrite: bool, max_step: int, log) -> Start:
    if (out / "config.json").exists() and not overwrite:
        old = ck.read_run_config(out)
        if not resume:
            raise UserError(f"{out} already holds a training run: pass --resume to continue it or --overwrite "
                            "to start again")
        check_resume(old, run_cfg, out)
        return resume_point(out, max_step, log)
    left = [n for n in OWNED if (out / n).exists()]
    if left:  # the toolkit's (RunFolder refused them otherwise) but not a run that ever started
        raise UserError(f"{out} holds {', '.join(left)} of a training run but no config.json; start again with "
                        "--overwrite")
    return Start()


def resume_point(out: Path, max_step: int, log) -> Start:
    """The newest complete checkpoint of ``out`` as a :class:`Start` (see the module docstring)."""
    best, skipped = ck.scan_checkpoints(out, max_step)
    if best is None:
        if skipped:
            name, why = skipped[0]
            raise UserError(f"--resume: {out}/checkpoints holds no complete checkpoint ({name}: {why}); start "
                            "again with --overwrite")
        log(f"resuming {out}: no checkpoint yet, training from step 0")
        return Start(0, None, resumed=True)
    for name, why in skipped:  # newer than ``best`` and incomplete: rotation must not keep them over it
        log(f"checkpoint {name} is incomplete ({why}): removed")
        shutil.rmtree(out / "checkpoints" / name, ignore_errors=True)
    named = ck.named_latest(out)
    if named != best.name:
        log(f"checkpoints/latest names {named or '(nothing)'}, missing or incomplete; resuming from {best.name}, "
            "the newest complete checkpoint")
    step = ck.read_state(best, max_step)["step"]
    log(f"resuming {out} from step {step}")
    return Start(step, str(best), resumed=True)


def _copy_autoencoder(dst: Path, weights: Path, sha256: str, config: Path) -> None:
    try:
        have = json.loads((dst / "model.json").read_text()).get("sha256")
    except (OSError, ValueError, AttributeError):
        have = None
    if have != sha256 or not (dst / "model.safetensors").is_file():  # a resumed run keeps its copy
        ck.copy_weights(Path(weights), sha256, Path(config), dst)
