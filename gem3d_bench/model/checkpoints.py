"""Checkpoints of training runs: safetensors weights, JSON config, optimiser state — no pickle.

A run folder holds::

    config.json                      the resolved run config (network, train, data), versions, seeds
    log.jsonl                        one JSON record per logged step
    checkpoints/step-SSSSSSSS/       model.safetensors, [ema.safetensors], optim-<name>.safetensors,
                                     state.json (step, epoch, optimiser non-tensor state, versions)
    checkpoints/latest               name of the newest complete checkpoint (written last, atomically)
    model.safetensors                the final weights (EMA weights where EMA is on), with the config in
                                     the safetensors metadata

Every file is written to a temporary name and renamed, and ``latest`` is updated only after the whole
checkpoint folder is complete, so a run killed at any moment resumes from a complete checkpoint.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch

from ..errors import UserError
from ..store.writer import atomic_file

CHECKPOINT_FORMAT = 1


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_file(Path(path)) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def atomic_write_json(path: Path, obj) -> None:
    _atomic_write_bytes(Path(path), (json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n").encode())


def save_tensors(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    """Write ``tensors`` (name → tensor) as safetensors atomically (tensors are made contiguous, on CPU)."""
    from safetensors.torch import save

    flat = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    _atomic_write_bytes(Path(path), save(flat, metadata=metadata))


def load_tensors(path: Path, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device=str(device))
    except Exception as e:  # a truncated or foreign file: the user's file, not our bug
        raise UserError(f"cannot read checkpoint tensors {path}: {e}") from None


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


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], rest: dict) -> None:
    state: dict[int, dict] = {}
    for name, val in tensors.items():
        _, idx, key = name.split(".", 2)
        state.setdefault(int(idx), {})[key] = val
    for idx, vals in rest.get("scalars", {}).items():
        state.setdefault(int(idx), {}).update(vals)
    opt.load_state_dict({"state": state, "param_groups": rest["param_groups"]})


# -- run checkpoints -------------------------------------------------------------------------------
def checkpoint_dir(run: Path, step: int) -> Path:
    return Path(run) / "checkpoints" / f"step-{step:08d}"


def save_checkpoint(run: Path, step: int, *, model: torch.nn.Module, optimizers: dict[str, torch.optim.Optimizer],
                    state: dict, ema: dict[str, torch.Tensor] | None = None, keep: int = 2) -> Path:
    """Write a complete checkpoint of ``step`` and point ``checkpoints/latest`` at it.

    state : JSON-able training state (epoch, config hash, versions, …); ``keep`` newest checkpoints stay.
    """
    run = Path(run)
    final = checkpoint_dir(run, step)
    tmp = final.with_name(final.name + f".tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    save_tensors(tmp / "model.safetensors", model_state(model))
    if ema is not None:
        save_tensors(tmp / "ema.safetensors", ema)
    opt_rest = {}
    for name, opt in optimizers.items():
        tensors, rest = optimizer_tensors(opt)
        save_tensors(tmp / f"optim-{name}.safetensors", tensors)
        opt_rest[name] = rest
    atomic_write_json(tmp / "state.json", {**state, "step": step, "format": CHECKPOINT_FORMAT,
                                           "optimizers": opt_rest})
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    _atomic_write_bytes(run / "checkpoints" / "latest", final.name.encode())
    done = sorted(p for p in (run / "checkpoints").glob("step-*") if p.is_dir() and ".tmp-" not in p.name)
    for old in done[:-keep] if keep > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    for stale in (run / "checkpoints").glob("step-*.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    return final


def latest_checkpoint(run: Path) -> Path | None:
    p = Path(run) / "checkpoints" / "latest"
    if not p.is_file():
        return None
    d = p.parent / p.read_text().strip()
    return d if (d / "state.json").is_file() else None


def load_checkpoint(ckpt: Path, *, model: torch.nn.Module, optimizers: dict[str, torch.optim.Optimizer],
                    device: str | torch.device = "cpu") -> tuple[dict, dict[str, torch.Tensor] | None]:
    """Restore model and optimisers from a checkpoint folder. Returns (state, ema tensors or None)."""
    ckpt = Path(ckpt)
    state = json.loads((ckpt / "state.json").read_text())
    unwrap(model).load_state_dict(load_tensors(ckpt / "model.safetensors", device))
    for name, opt in optimizers.items():
        rest = state["optimizers"].get(name)
        if rest is None:
            raise UserError(f"checkpoint {ckpt} has no optimiser state {name!r}")
        load_optimizer(opt, load_tensors(ckpt / f"optim-{name}.safetensors", device), rest)
    ema_path = ckpt / "ema.safetensors"
    ema = load_tensors(ema_path, device) if ema_path.is_file() else None
    return state, ema


# -- finished runs ----------------------------------------------------------------------------------
def save_final(run: Path, tensors: dict[str, torch.Tensor], config: dict) -> Path:
    """The run's final weights with its config in the safetensors metadata (``gem3d_bench.config``)."""
    path = Path(run) / "model.safetensors"
    save_tensors(path, tensors, metadata={"gem3d_bench.config": json.dumps(config, sort_keys=True, default=str),
                                          "gem3d_bench.format": str(CHECKPOINT_FORMAT)})
    return path


def read_run_config(run: Path) -> dict:
    """The ``config.json`` of a run folder (UserError naming the folder when it is not a run)."""
    run = Path(run)
    p = run / "config.json"
    if not p.is_file():
        raise UserError(f"not a gem3d-bench training run (no config.json): {run}")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"corrupt run config {p}: {e}") from None


def load_trained(run: Path, kind: str, device: str | torch.device = "cpu", *, weights: str = "auto"):
    """Build the network of a finished (or checkpointed) run and load its weights.

    kind : the expected network kind ("autoencoder", "skeleton", "latent"); another run's kind → UserError.
    weights : "auto" (final ``model.safetensors``, else the latest checkpoint's EMA or model weights).
    Returns ``(module in eval mode, run config dict)``.
    """
    from . import build

    run = Path(run)
    cfg = read_run_config(run)
    if cfg.get("kind") != kind:
        raise UserError(f"{run} is a {cfg.get('kind')!r} run, expected a {kind!r} run")
    model = build(kind, cfg["network"], device="cpu")
    final = run / "model.safetensors"
    if weights == "auto" and final.is_file():
        path = final
    else:
        ck = latest_checkpoint(run)
        if ck is None:
            raise UserError(f"{run} has no model.safetensors and no checkpoint yet")
        path = ck / ("ema.safetensors" if (ck / "ema.safetensors").is_file() else "model.safetensors")
    tensors = load_tensors(path)
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    if missing or unexpected:
        raise UserError(f"{path} does not match the run's {kind} config: missing {sorted(missing)[:5]}, "
                        f"unexpected {sorted(unexpected)[:5]}")
    return model.to(device).eval(), cfg
