"""Checkpoints of training runs: safetensors weights, JSON config, optimiser state — no pickle, all verified.

A run folder holds::

    .gem3d-bench.json                the toolkit's marker (common.runfolder): this folder is a training run
    config.json                      the resolved run config (network, train, data), inputs, versions, seeds
    log.jsonl                        one JSON record per logged step
    checkpoints/step-SSSSSSSS/       model.safetensors, [ema.safetensors], optim-<name>.safetensors,
                                     state.json (step, epoch, optimiser non-tensor state, versions, and the
                                     SHA-256 and size of every other file of the checkpoint)
    checkpoints/latest               name of the newest checkpoint written (a hint: see below)
    model.safetensors                the final weights (EMA weights where EMA is on), with the config in
                                     the safetensors metadata
    model.json                       SHA-256 and size of model.safetensors, its step and config hash

A checkpoint folder is written under a temporary name and renamed when complete (``common.atomic``), so a run
killed at any moment leaves complete checkpoints only; resuming takes the newest complete one
(``latest`` naming a missing or incomplete folder falls back to it). Everything read back is checked: the
SHA-256 of every file, the ``state.json`` fields (``step`` an int in ``[0, train.steps]``, equal to the
folder's number; its own checksum), every tensor's name and shape against the network and the optimiser.
A file that fails is a one-line :class:`UserError` naming it. JSON files use the toolkit's one format
(``common.atomic.write_json_atomic``).
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from pathlib import Path

import torch

from ..common.atomic import (atomic_dir, atomic_file, dumps_json, file_sha256, write_bytes_atomic, write_json_atomic,
                             write_text_atomic)
from ..common.runfolder import MARKER
from ..errors import UserError

CHECKPOINT_FORMAT = 2  # 2: state.json lists the SHA-256 of every file and checks itself
_STEP_DIR = re.compile(r"^step-(\d+)$")
OPTIMIZER_STATE_KEYS = ("exp_avg", "exp_avg_sq", "max_exp_avg_sq")  # Adam/AdamW: one per parameter, its shape

atomic_write_json = write_json_atomic  # the old name (generate.py): one JSON format for every file


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


sha256_file = file_sha256  # the one file hasher (common.atomic)


def _json_checksum(obj: dict) -> str:
    return sha256_bytes(json.dumps(obj, sort_keys=True, default=str).encode())


def _tensor_bytes(tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> bytes:
    from safetensors.torch import save

    return save({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}, metadata=metadata)


def save_tensors(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> dict:
    """Write ``tensors`` (name → tensor, made contiguous on CPU) as safetensors atomically.

    Returns ``{"sha256": ..., "bytes": ...}`` of the file written.
    """
    data = _tensor_bytes(tensors, metadata)
    write_bytes_atomic(Path(path), data)
    return {"sha256": sha256_bytes(data), "bytes": len(data)}


def load_tensors(path: Path, device: str | torch.device = "cpu", *, sha256: str | None = None
                 ) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file; with ``sha256`` the file must have that digest.

    A missing, truncated, foreign or altered file is a UserError naming it.
    """
    from safetensors.torch import load

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise UserError(f"cannot read checkpoint tensors {path}: {e.strerror or e}") from None
    if sha256 is not None and sha256_bytes(data) != sha256:
        raise UserError(f"{path} was altered or damaged after it was written (SHA-256 differs from the one "
                        "recorded with it); restore it, or start again with --overwrite")
    try:
        tensors = load(data)
    except Exception as e:  # a truncated or foreign file: the user's file, not our bug
        raise UserError(f"cannot read checkpoint tensors {path}: {type(e).__name__}: {e}") from None
    return {k: v.to(device) for k, v in tensors.items()} if str(device) != "cpu" else tensors


def read_metadata(path: Path) -> dict[str, str]:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {})


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The module under a DistributedDataParallel wrapper (or the module itself)."""
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


def model_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Parameters and persistent buffers of ``model`` (unwrapped from DDP)."""
    return dict(unwrap(model).state_dict())


def check_tensors(tensors: dict[str, torch.Tensor], expected: dict[str, torch.Size], path: Path,
                  *, subset: bool = False) -> None:
    """UserError naming ``path`` unless ``tensors`` has exactly the names (a subset with ``subset``) and
    shapes of ``expected``."""
    missing = [] if subset else sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise UserError(f"{path} does not fit this network: "
                        + "; ".join(s for s in (f"missing tensor(s) {missing[:4]}" if missing else "",
                                                f"unexpected tensor(s) {extra[:4]}" if extra else "") if s))
    for k, t in tensors.items():
        if tuple(t.shape) != tuple(expected[k]):
            raise UserError(f"{path} does not fit this network: tensor {k!r} has shape {tuple(t.shape)}, the "
                            f"network's is {tuple(expected[k])}")


def load_model_tensors(model: torch.nn.Module, tensors: dict[str, torch.Tensor], path: Path) -> None:
    """Load checked ``tensors`` into ``model`` (unwrapped from DDP)."""
    m = unwrap(model)
    check_tensors(tensors, {k: v.shape for k, v in m.state_dict().items()}, path)
    m.load_state_dict(tensors, strict=True)


# -- optimiser state ------------------------------------------------------------------------------
def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Split ``opt.state_dict()`` into safetensors-able tensors and a JSON-able rest.

    Returns ``(tensors, rest)``: tensors named ``state.<param index>.<key>``; rest holds the param groups
    and every non-tensor per-parameter value.
    """
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict] = {}
    for idx, st in sd["state"].items():
        for key, val in st.items():
            if torch.is_tensor(val):
                tensors[f"state.{idx}.{key}"] = val
            else:
                scalars.setdefault(str(idx), {})[key] = val
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _param_index(text, n: int, where: str) -> int:
    try:
        idx = int(text)
    except (TypeError, ValueError):
        idx = -1
    if not 0 <= idx < n:
        raise UserError(f"{where}: parameter index {text!r} is not one of this optimiser's {n} parameters")
    return idx


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], rest: dict,
                   path: Path | str = "optimiser state") -> None:
    """Restore ``opt`` from :func:`optimizer_tensors`' two parts, checking them against its parameters
    (groups, parameter counts, tensor names and shapes): a mismatch is a UserError naming ``path``."""
    params = [p for g in opt.param_groups for p in g["params"]]
    groups = rest.get("param_groups") if isinstance(rest, dict) else None
    if (not isinstance(groups, list) or len(groups) != len(opt.param_groups)
            or any(not isinstance(g, dict) or not isinstance(g.get("params"), list)
                   or len(g["params"]) != len(mine["params"]) for g, mine in zip(groups, opt.param_groups))):
        raise UserError(f"{path} holds the state of another optimiser (parameter groups differ)")
    state: dict[int, dict] = {}
    for name, val in tensors.items():
        parts = name.split(".", 2)
        if len(parts) != 3 or parts[0] != "state":
            raise UserError(f"{path}: unexpected tensor {name!r}")
        idx = _param_index(parts[1], len(params), str(path))
        if parts[2] in OPTIMIZER_STATE_KEYS:
            if tuple(val.shape) != tuple(params[idx].shape):
                raise UserError(f"{path}: tensor {name!r} has shape {tuple(val.shape)}, its parameter's is "
                                f"{tuple(params[idx].shape)}")
        elif parts[2] != "step" or val.numel() != 1:
            raise UserError(f"{path}: unexpected tensor {name!r} of shape {tuple(val.shape)}")
        state.setdefault(idx, {})[parts[2]] = val
    scalars = rest.get("scalars", {})
    if not isinstance(scalars, dict):
        raise UserError(f"{path}: optimiser scalars must be a table")
    for idx, vals in scalars.items():
        if not isinstance(vals, dict):
            raise UserError(f"{path}: optimiser scalars of parameter {idx!r} must be a table")
        state.setdefault(_param_index(idx, len(params), str(path)), {}).update(vals)
    try:
        opt.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        raise UserError(f"{path}: cannot restore the optimiser: {e}") from None


# -- run checkpoints -------------------------------------------------------------------------------
def checkpoint_dir(run: Path, step: int) -> Path:
    return Path(run) / "checkpoints" / f"step-{step:08d}"


def _write_file(path: Path, data: bytes) -> dict:
    """Write a new file inside a checkpoint's temporary folder (renamed as a whole later), fsync'ed."""
    with open(path, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    return {"sha256": sha256_bytes(data), "bytes": len(data)}


def save_checkpoint(run: Path, step: int, *, model: torch.nn.Module, optimizers: dict[str, torch.optim.Optimizer],
                    state: dict, ema: dict[str, torch.Tensor] | None = None, keep: int = 2) -> Path:
    """Write a complete checkpoint of ``step`` (a temporary folder renamed when complete) and point
    ``checkpoints/latest`` at it; the ``keep`` newest checkpoints stay (0 = all).

    state : JSON-able training state (epoch, config hash, versions, ...). An OSError removes the temporary
    folder and propagates (callers turn the machine's into MachineErrors).
    """
    run = Path(run)
    final = checkpoint_dir(run, step)
    with atomic_dir(final) as tmp:
        files = {"model.safetensors": _write_file(tmp / "model.safetensors", _tensor_bytes(model_state(model)))}
        if ema is not None:
            files["ema.safetensors"] = _write_file(tmp / "ema.safetensors", _tensor_bytes(ema))
        opt_rest = {}
        for name, opt in optimizers.items():
            tensors, rest = optimizer_tensors(opt)
            files[f"optim-{name}.safetensors"] = _write_file(tmp / f"optim-{name}.safetensors", _tensor_bytes(tensors))
            opt_rest[name] = rest
        body = {**state, "step": step, "format": CHECKPOINT_FORMAT, "optimizers": opt_rest, "files": files}
        body = json.loads(dumps_json(body))  # the checksum is of what a reader parses back
        body["checksum"] = _json_checksum(body)
        write_json_atomic(tmp / "state.json", body)
    write_text_atomic(run / "checkpoints" / "latest", final.name)
    done = sorted(p for p in (run / "checkpoints").glob("step-*") if _STEP_DIR.match(p.name) and p.is_dir())
    for old in done[:-keep] if keep > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    for stale in (run / "checkpoints").glob("step-*.tmp-*"):  # temp folders of older versions
        shutil.rmtree(stale, ignore_errors=True)
    return final


def _bad_state(p: Path, why: str) -> UserError:
    return UserError(f"checkpoint state {p} {why}; delete {p.parent.name} to resume from the checkpoint "
                     "before it, or start again with --overwrite")


def read_state(ckpt: Path, max_step: int | None = None) -> dict:
    """The checked ``state.json`` of a checkpoint folder (UserError naming it when it is damaged).

    ``step`` must be an int in ``[0, max_step]`` equal to the folder's number; format 2 states list their
    files and carry their own checksum.
    """
    p = Path(ckpt) / "state.json"
    try:
        st = json.loads(p.read_bytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise _bad_state(p, f"is not valid JSON (truncated or damaged: {e})") from None
    except OSError as e:
        raise _bad_state(p, f"cannot be read ({e.strerror or e})") from None
    if not isinstance(st, dict):
        raise _bad_state(p, f"is a JSON {type(st).__name__}, not a table")
    step = st.get("step")
    if isinstance(step, bool) or not isinstance(step, int):
        raise _bad_state(p, f"has no integer step (step={step!r})")
    if step < 0 or (max_step is not None and step > max_step):
        raise _bad_state(p, f"has step={step}, outside [0, {max_step if max_step is not None else '…'}]")
    m = _STEP_DIR.match(p.parent.name)
    if m and int(m.group(1)) != step:
        raise _bad_state(p, f"has step={step} in folder {p.parent.name}")
    if st.get("format") not in (1, CHECKPOINT_FORMAT) or not isinstance(st.get("optimizers"), dict):
        raise _bad_state(p, f"is not a gem3d-bench checkpoint state (format {st.get('format')!r})")
    if st["format"] >= 2:
        files = st.get("files")
        if not isinstance(files, dict) or not all(isinstance(v, dict) and isinstance(v.get("sha256"), str)
                                                  for v in files.values()):
            raise _bad_state(p, "has no valid file list")
        if st.get("checksum") != _json_checksum({k: v for k, v in st.items() if k != "checksum"}):
            raise _bad_state(p, "was altered after it was written (its checksum differs)")
    return st


def checkpoint_files(st: dict) -> list[str]:
    """The file names a checkpoint state says its folder holds (besides state.json)."""
    if st.get("format", 1) >= 2:
        return sorted(st["files"])
    return ["model.safetensors"] + [f"optim-{n}.safetensors" for n in st["optimizers"]]


def scan_checkpoints(run: Path, max_step: int | None = None) -> tuple[Path | None, list[tuple[str, str]]]:
    """The newest complete checkpoint of a run (None if none) and the newer incomplete ones skipped.

    A folder without ``state.json`` or without a file its state lists is incomplete (a step folder partly
    deleted); one whose ``state.json`` is damaged is a UserError (:func:`read_state`). Returns
    ``(path or None, [(folder name, what is missing), ...])``.
    """
    root = Path(run) / "checkpoints"
    dirs = sorted((p for p in root.glob("step-*") if _STEP_DIR.match(p.name) and p.is_dir()), reverse=True)
    skipped = []
    for d in dirs:
        if not (d / "state.json").is_file():
            skipped.append((d.name, "no state.json"))
            continue
        st = read_state(d, max_step)
        absent = [f for f in checkpoint_files(st) if not (d / f).is_file()]
        if absent:
            skipped.append((d.name, f"no {absent[0]}"))
            continue
        return d, skipped
    return None, skipped


def named_latest(run: Path) -> str | None:
    """What ``checkpoints/latest`` names (None when it is absent or unreadable)."""
    try:
        return (Path(run) / "checkpoints" / "latest").read_text().strip() or None
    except (OSError, UnicodeDecodeError):
        return None


def latest_checkpoint(run: Path, max_step: int | None = None) -> Path | None:
    """The newest complete checkpoint folder of a run, or None."""
    return scan_checkpoints(run, max_step)[0]


def load_checkpoint(ckpt: Path, *, model: torch.nn.Module, optimizers: dict[str, torch.optim.Optimizer],
                    device: str | torch.device = "cpu", max_step: int | None = None,
                    config_hash: str | None = None) -> tuple[dict, dict[str, torch.Tensor] | None]:
    """Restore model and optimisers from a checkpoint folder, verifying every file (module docstring).

    config_hash : the run's; a checkpoint of another config is refused. Returns (state, ema tensors or None).
    """
    ckpt = Path(ckpt)
    st = read_state(ckpt, max_step)
    if config_hash is not None and st.get("format", 1) >= 2 and st.get("config_hash") != config_hash:
        raise UserError(f"{ckpt} belongs to another run config (hash {st.get('config_hash')}, this run's is "
                        f"{config_hash}); delete it or start again with --overwrite")
    digest = (lambda name: st["files"][name]["sha256"]) if st.get("format", 1) >= 2 else (lambda name: None)
    m = ckpt / "model.safetensors"
    load_model_tensors(model, load_tensors(m, device, sha256=digest("model.safetensors")), m)
    for name, opt in optimizers.items():
        rest = st["optimizers"].get(name)
        p = ckpt / f"optim-{name}.safetensors"
        if rest is None or not p.is_file():
            raise UserError(f"checkpoint {ckpt} has no optimiser state {name!r}")
        load_optimizer(opt, load_tensors(p, device, sha256=digest(p.name)), rest, p)
    ema_path = ckpt / "ema.safetensors"
    ema = None
    if ema_path.is_file():
        ema = load_tensors(ema_path, device, sha256=digest("ema.safetensors"))
        check_tensors(ema, {k: v.shape for k, v in unwrap(model).state_dict().items()}, ema_path, subset=True)
    return st, ema


# -- finished runs ----------------------------------------------------------------------------------
def save_final(run: Path, tensors: dict[str, torch.Tensor], config: dict, step: int | None = None) -> Path:
    """The run's final weights with its config in the safetensors metadata (``gem3d_bench.config``), and
    ``model.json`` beside them (SHA-256, size, step, config hash)."""
    path = Path(run) / "model.safetensors"
    info = save_tensors(path, tensors, metadata={"gem3d_bench.config": json.dumps(config, sort_keys=True,
                                                                                  default=str),
                                                 "gem3d_bench.format": str(CHECKPOINT_FORMAT)})
    write_json_atomic(Path(run) / "model.json", {**info, "file": path.name, "step": step,
                                                 "config_hash": config.get("config_hash"),
                                                 "format": CHECKPOINT_FORMAT})
    return path


def copy_weights(src: Path, sha256: str, config_src: Path, dst: Path) -> None:
    """Copy a run's weights file and config into ``dst`` (``model.safetensors``, ``config.json``,
    ``model.json`` with the digest), each atomically."""
    dst.mkdir(parents=True, exist_ok=True)
    for a, b in ((config_src, dst / "config.json"), (src, dst / "model.safetensors")):
        with atomic_file(b) as tmp:
            shutil.copyfile(a, tmp)
    write_json_atomic(dst / "model.json", {"sha256": sha256, "bytes": (dst / "model.safetensors").stat().st_size,
                                           "file": "model.safetensors", "copied_from": str(src),
                                           "format": CHECKPOINT_FORMAT})


def read_run_config(run: Path) -> dict:
    """The checked ``config.json`` of a run folder: a JSON table with ``kind``, ``network`` and ``train``
    tables (UserError naming the file otherwise)."""
    run = Path(run)
    p = run / "config.json"
    if not p.is_file():
        raise UserError(f"not a gem3d-bench training run (no config.json): {run}")
    try:
        cfg = json.loads(p.read_bytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise UserError(f"corrupt run config {p}: {e}") from None
    if not isinstance(cfg, dict):
        raise UserError(f"corrupt run config {p}: a JSON {type(cfg).__name__}, not a table")
    bad = [k for k in ("network", "train") if not isinstance(cfg.get(k), dict)]
    if bad or not isinstance(cfg.get("kind"), str):
        raise UserError(f"corrupt run config {p}: no {(bad or ['kind'])[0]!r} table; not a gem3d-bench run config")
    return cfg


def trained_weights(run: Path, weights: str = "auto", max_step: int | None = None) -> tuple[Path, str | None]:
    """The weights file a finished (or checkpointed) run is used with, and its verified SHA-256.

    weights : "auto" (final ``model.safetensors``, else the newest complete checkpoint's EMA or model weights)
    or "checkpoint". The final file is checked against ``model.json``, which a run of this toolkit (with
    its marker) must have; a checkpoint file against its ``state.json``. The digest is None only for files
    of older runs that recorded none.
    """
    run = Path(run)
    final = run / "model.safetensors"
    info_path = run / "model.json"
    if weights == "auto" and final.is_file() and (info_path.is_file() or not (run / MARKER).exists()):
        if not info_path.is_file():
            return final, None  # a run of an older version: nothing recorded to check against
        try:
            info = json.loads(info_path.read_bytes().decode("utf-8"))
            want = info["sha256"]
        except (ValueError, UnicodeDecodeError, TypeError, KeyError) as e:
            raise UserError(f"{info_path} is damaged ({type(e).__name__}: {e}); delete it to use the run's "
                            "latest checkpoint") from None
        return final, want
    ckpt = latest_checkpoint(run, max_step)
    if ckpt is None:
        raise UserError(f"{run} has no model.safetensors and no checkpoint yet")
    st = read_state(ckpt, max_step)
    name = "ema.safetensors" if (ckpt / "ema.safetensors").is_file() else "model.safetensors"
    return ckpt / name, (st["files"][name]["sha256"] if st.get("format", 1) >= 2 else None)


def load_trained_source(run: Path, kind: str, device: str | torch.device = "cpu", *, weights: str = "auto"):
    """:func:`load_trained` plus the weights file used and its SHA-256: ``(module, config, path, sha256)``."""
    from .kinds import get as kind_entry
    from .configs import network_config

    run = Path(run)
    cfg = read_run_config(run)
    if cfg.get("kind") != kind:
        raise UserError(f"{run} is a {cfg.get('kind')!r} run, expected a {kind!r} run")
    try:
        net = network_config(kind, cfg["network"])
    except UserError as e:
        raise UserError(f"run config {run / 'config.json'}: {e}") from None
    model = kind_entry(kind).build(net, device="cpu")
    steps = cfg["train"].get("steps")
    path, want = trained_weights(run, weights, steps if isinstance(steps, int) and not isinstance(steps, bool)
                                 else None)
    tensors = load_tensors(path, sha256=want)
    load_model_tensors(model, tensors, path)
    return model.to(device).eval(), cfg, path, want if want is not None else sha256_file(path)


def load_trained(run: Path, kind: str, device: str | torch.device = "cpu", *, weights: str = "auto"):
    """Build the network of a finished (or checkpointed) run and load its verified weights.

    kind : the expected network kind ("autoencoder", "skeleton", "latent"); another run's kind → UserError.
    weights : "auto" (final ``model.safetensors``, else the latest checkpoint's EMA or model weights).
    A damaged or foreign config.json, weights file or checkpoint is a UserError naming the file.
    Returns ``(module in eval mode, run config dict)``.
    """
    model, cfg, _, _ = load_trained_source(run, kind, device, weights=weights)
    return model, cfg


# -- the log ------------------------------------------------------------------------------------------
def truncate_log(path: Path, step: int) -> dict:
    """Keep the records of ``log.jsonl`` up to ``step``, in increasing step order, once each.

    A resumed run restarts from its checkpoint, so records past it are dropped (they are logged again); a
    partial last line (a run killed mid-write) or any other line that is not a JSON record is dropped too.
    Returns ``{"kept": n, "dropped": n, "damaged": n}``.
    """
    path = Path(path)
    if not path.is_file():
        return {"kept": 0, "dropped": 0, "damaged": 0}
    keep, dropped, damaged, last = [], 0, 0, 0
    for line in path.read_bytes().decode("utf-8", errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            s = rec.get("step") if isinstance(rec, dict) else None
        except ValueError:
            s = None
        if isinstance(s, bool) or not isinstance(s, int):
            damaged += 1
        elif s <= last or s > step:
            dropped += 1
        else:
            keep.append(line)
            last = s
    write_text_atomic(path, "".join(ln + "\n" for ln in keep))
    return {"kept": len(keep), "dropped": dropped, "damaged": damaged}
