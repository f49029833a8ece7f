"""The one training loop of the three GEM3D networks.

``train(kind, data, out, config=...)`` resolves and validates the run config (network, ``train``, ``data``
sections; unknown keys rejected), prints and saves it, then trains with checkpoints that ``resume=True``
continues. Seeds: the initial weights come from ``derive_seed(seed, "", "init")``, every optimiser step's
noise from a generator seeded by ``(seed, rank, step)`` and every shape's data choices from
``(seed, shape_id, epoch)`` — so a resumed CPU run continues the loss curve of an uninterrupted one exactly.

Multi-GPU / multi-node: start it under ``torchrun`` (``RANK``/``WORLD_SIZE`` set): DDP over NCCL on GPUs,
gloo on CPU; rank 0 writes the log and checkpoints, every rank writes ``ranks/rank-R.json`` with a checksum of
its parameters at the end.

Released settings (``paper``): autoencoder Adam, lr 7e-5, batch 20; diffusions AdamW with
lr = base_lr · batch / 256 (base 2e-4 skeleton, 1e-4 latent), one warm-up epoch, half-cycle cosine to 1e-6,
fp32, no EMA, no gradient clipping.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from ..errors import UserError
from ..common.config import coerce as _coerce, set_by_path
from ..common.seeds import derive_seed
from ..store.writer import atomic_file
from . import checkpoints as ck
from .tasks import DATA_CLASSES, TASKS, data_to_dict

KINDS = ("autoencoder", "skeleton", "latent")


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 200_000
    batch_size: int = 20  # per process and micro-batch
    grad_accum: int = 1
    optimizer: str = "adam"  # adam | adamw
    lr: float = 7e-5
    lr_batch_scaling: bool = False  # lr · (batch · grad_accum · world) / 256 (released rule of the diffusions)
    weight_decay: float = 0.0
    betas: tuple[float, ...] = (0.9, 0.999)
    schedule: str = "constant"  # constant | cosine (half cycle to min_lr after the warm-up)
    warmup_steps: int = 0  # -1: one epoch
    min_lr: float = 1e-6
    ema_decay: float = 0.0  # 0 = no EMA
    grad_clip: float = 0.0  # 0 = none
    precision: str = "fp32"  # fp32 | bf16 (autocast, CUDA only)
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 5000
    keep_checkpoints: int = 2
    num_workers: int = 0  # DataLoader worker processes (batches are identical for any count)

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1 or self.grad_accum < 1:
            raise ValueError(f"steps, batch_size and grad_accum must be >= 1, got {self.steps}, "
                             f"{self.batch_size}, {self.grad_accum}")
        if self.optimizer not in ("adam", "adamw"):
            raise ValueError(f"optimizer must be adam or adamw, got {self.optimizer!r}")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"schedule must be constant or cosine, got {self.schedule!r}")
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {self.precision!r}")
        if not (self.lr > 0 and 0 <= self.ema_decay < 1 and self.grad_clip >= 0 and len(self.betas) == 2):
            raise ValueError("need lr > 0, 0 <= ema_decay < 1, grad_clip >= 0 and two betas")
        if self.log_every < 1 or self.checkpoint_every < 1 or self.warmup_steps < -1 or self.num_workers < 0:
            raise ValueError("log_every and checkpoint_every must be >= 1, warmup_steps >= -1, num_workers >= 0")


_DIFFUSION_PAPER = dict(optimizer="adamw", lr_batch_scaling=True, weight_decay=0.01, schedule="cosine",
                        warmup_steps=-1, min_lr=1e-6, batch_size=32, steps=400_000)
TRAIN_PRESETS: dict[str, dict[str, dict]] = {
    "autoencoder": {
        "paper": {},
        "tiny": dict(steps=300, batch_size=4, lr=2e-3, log_every=25, checkpoint_every=100),
    },
    "skeleton": {
        "paper": dict(_DIFFUSION_PAPER, lr=2e-4),
        "tiny": dict(optimizer="adamw", steps=300, batch_size=4, lr=1e-3, log_every=25, checkpoint_every=100),
    },
    "latent": {
        "paper": dict(_DIFFUSION_PAPER, lr=1e-4),
        "tiny": dict(optimizer="adamw", steps=300, batch_size=4, lr=1e-3, log_every=25, checkpoint_every=100),
    },
}
DATA_PRESETS: dict[str, dict[str, dict]] = {
    "autoencoder": {"paper": {}, "tiny": dict(num_medial=128, num_surface=512, num_rays=1024, num_pairs=128)},
    "skeleton": {"paper": {}, "tiny": dict(num_medial=256)},
    "latent": {"paper": {}, "tiny": dict(num_medial=256, num_surface=512, vae_steps=50, vae_lr=1e-3)},
}


@dataclass(frozen=True)
class RunSpec:
    kind: str
    preset: str
    network: object  # the network config dataclass of configs.py
    train: TrainConfig
    data: object  # AutoencoderData | SkeletonData | LatentData

    def to_dict(self) -> dict:
        t = asdict(self.train)
        t["betas"] = list(t["betas"])
        return {"kind": self.kind, "preset": self.preset, "network": self.network.to_dict(), "train": t,
                "data": data_to_dict(self.data)}

    def hash(self) -> str:
        d = self.to_dict()
        d["train"] = {k: v for k, v in d["train"].items() if k not in ("log_every", "num_workers")}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def resolve_run_config(kind: str, config: str | dict | os.PathLike = "paper", overrides=()) -> RunSpec:
    """Validate a run config: a preset name (``paper``/``tiny``), a JSON/TOML file, or a dict.

    A dict/file has sections ``preset`` (str), ``network``, ``train``, ``data``; each section overrides the
    preset's values; ``overrides`` are ``section.key=value`` strings (``--set``). Unknown keys → UserError.
    """
    from .configs import network_config

    if kind not in KINDS:
        raise UserError(f"unknown network kind {kind!r}; expected one of {list(KINDS)}")
    raw = _read_config(config)
    for ov in overrides:
        if "=" not in ov:
            raise UserError(f"--set expects section.key=value, got {ov!r}")
        key, value = ov.split("=", 1)
        set_by_path(raw, key, value)
    unknown = sorted(set(raw) - {"preset", "network", "train", "data", "kind"})
    if unknown:
        raise UserError(f"run config: unknown section(s) {unknown}; allowed: data, network, preset, train")
    if raw.get("kind", kind) != kind:
        raise UserError(f"run config is for {raw['kind']!r}, not {kind!r}")
    preset = raw.get("preset", "paper")
    if preset not in TRAIN_PRESETS[kind]:
        raise UserError(f"unknown preset {preset!r}; expected one of {sorted(TRAIN_PRESETS[kind])}")
    try:
        net = network_config(kind, {"preset": preset, **(raw.get("network") or {})})
    except UserError:
        raise
    except ValueError as e:
        raise UserError(f"network: {e}") from None
    train = _coerce(TrainConfig, {**TRAIN_PRESETS[kind][preset], **(raw.get("train") or {})}, "train")
    data = _coerce(DATA_CLASSES[kind], {**DATA_PRESETS[kind][preset], **(raw.get("data") or {})}, "data")
    return RunSpec(kind, preset, net, train, data)


def _read_config(config) -> dict:
    if isinstance(config, dict):
        return json.loads(json.dumps(config))
    s = str(config)
    if s in ("paper", "tiny"):
        return {"preset": s}
    p = Path(s)
    if not p.is_file():
        raise UserError(f"--config: {s!r} is neither a preset (paper, tiny) nor a file")
    text = p.read_text()
    try:
        if p.suffix.lower() == ".toml":
            import tomllib

            return tomllib.loads(text)
        return json.loads(text)
    except Exception as e:
        raise UserError(f"cannot parse config file {p}: {e}") from None


# -- distributed ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_kind: str) -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return DistInfo(rank, world, local)


def pick_device(device: str, dist: DistInfo | None = None) -> torch.device:
    if device not in ("auto", "cpu", "cuda") and not device.startswith("cuda:"):
        raise UserError(f"--device must be auto, cpu or cuda, got {device!r}")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UserError("--device cuda: no CUDA device is available (this torch build: "
                            f"{torch.__version__})")
        if device == "cuda" and dist is not None and dist.world_size > 1:
            device = f"cuda:{dist.local_rank}"
    return torch.device(device)


# -- schedule, EMA ----------------------------------------------------------------------------------
def lr_at(step: int, train: TrainConfig, base_lr: float, warmup: int) -> float:
    """Learning rate of optimiser step ``step`` (0-based): linear warm-up, then constant or half cosine."""
    if warmup > 0 and step < warmup:
        return base_lr * (step + 1) / warmup
    if train.schedule == "constant":
        return base_lr
    span = max(1, train.steps - warmup)
    t = min(1.0, (step - warmup) / span)
    return train.min_lr + (base_lr - train.min_lr) * 0.5 * (1.0 + math.cos(math.pi * t))


def param_checksum(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, t in sorted(ck.unwrap(model).state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().to("cpu").contiguous().numpy().tobytes())
    return h.hexdigest()


def _versions() -> dict:
    import numpy

    from ..common.version import __version__

    return {"gem3d_bench": __version__, "torch": torch.__version__, "numpy": numpy.__version__,
            "python": platform.python_version()}


# -- the loop ---------------------------------------------------------------------------------------
def train(kind: str, data, out, *, config="paper", overrides=(), autoencoder=None, resume: bool = False,
          overwrite: bool = False, device: str = "auto", progress: bool = True, stop_after: int | None = None,
          log=None) -> dict:
    """Train one network; returns a summary dict (final losses, steps, seconds, paths).

    data : a preprocessed dataset folder (or ``Dataset``); out : the run folder
    autoencoder : the trained autoencoder run (needed by ``latent``)
    stop_after : end after this many steps of this call without finishing (tests of resume)
    """
    from ..store.reader import open_dataset
    from . import build
    from torch.utils.data import DataLoader
    from torch.utils.data import default_collate as collate

    from .data import RowGroupSampler, ShapeDataset, category_vocabulary, require_columns

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    spec = resolve_run_config(kind, config, overrides)
    dev = pick_device(device)
    dist = init_distributed(dev.type)
    dev = pick_device(device, dist)
    tr = spec.train
    if tr.precision == "bf16" and dev.type != "cuda":
        raise UserError("precision bf16 needs a CUDA device (autocast); use fp32 on CPU")
    try:
        ds = data if hasattr(data, "manifest") else open_dataset(data)
    except ValueError as e:
        raise UserError(str(e)) from None

    context: dict = {"sigma_data": getattr(spec.network, "sigma_data", 1.0)}
    ae_info = None
    if kind == "latent":
        if autoencoder is None:
            raise UserError("train latent needs --autoencoder RUN (a trained autoencoder run folder)")
        ae_model, ae_cfg = ck.load_trained(autoencoder, "autoencoder", dev)
        ae_width, want = _latent_width(ae_cfg["network"]), _latent_width(spec.network.to_dict())
        if ae_width is not None and want is not None and ae_width != want:
            raise UserError(f"the autoencoder run {autoencoder} has latents of width {ae_width}, the latent "
                            f"config expects {want} (set network.latent_dim)")
        context["autoencoder"] = ae_model
        ae_info = {"path": str(Path(autoencoder).resolve()), "config_hash": ae_cfg.get("config_hash")}

    task = TASKS[kind](spec.data, device=dev, context=context)
    require_columns(ds, kind, **({"num_pairs": spec.data.num_pairs} if kind == "autoencoder" else {}))
    vocab = category_vocabulary(ds, spec.network.num_categories) if kind != "autoencoder" else None
    categories = list(spec.data.categories) or None
    dataset = ShapeDataset(ds, kind, split=spec.data.split or None, categories=categories, seed=tr.seed,
                           vocabulary=vocab, **task.dataset_options())

    out = Path(out)
    run_cfg = {**spec.to_dict(), "config_hash": spec.hash(), "dataset": {"path": str(Path(ds.path).resolve()),
               "config_hash": ds.manifest.get("config_hash"), "frame": ds.frame,
               "frame_half_extent": ds.frame_half_extent, "num_shapes": len(dataset)},
               "vocabulary": vocab, "autoencoder": ae_info, "world_size": dist.world_size, "versions": _versions()}
    _prepare_run_folder(out, run_cfg, resume=resume, overwrite=overwrite, main=dist.main)
    if dist.main:
        log(json.dumps({"run_config": run_cfg}, indent=1, default=str))
    if kind == "latent" and dist.main:
        _copy_autoencoder(Path(autoencoder), out / "autoencoder")

    torch.manual_seed(derive_seed(tr.seed, "", "init"))
    model = build(kind, spec.network, device="cpu").to(dev)
    groups = task.optimizer_groups(model)
    eff_batch = tr.batch_size * tr.grad_accum * dist.world_size
    base_lr = tr.lr * eff_batch / 256 if tr.lr_batch_scaling else tr.lr
    opts = {name: _make_optimizer(tr, params, base_lr if name == "main" else spec.data.vae_lr)
            for name, params in groups.items() if params}
    ema = None
    start = 0
    latest = ck.latest_checkpoint(out) if resume else None
    if latest is not None:
        state, ema = ck.load_checkpoint(latest, model=model, optimizers=opts, device=dev)
        start = int(state["step"])
        log(f"resuming {out} from step {start}")
        if dist.main:
            _truncate_log(out / "log.jsonl", start)
    if tr.ema_decay > 0 and ema is None:
        ema = {k: v.detach().clone().float() for k, v in model.state_dict().items() if v.dtype.is_floating_point}
    if dist.world_size > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        model = DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None,
                    find_unused_parameters=(kind == "latent"))

    sampler = RowGroupSampler(dataset, shuffle=True, seed=tr.seed, rank=dist.rank, world_size=dist.world_size,
                              drop_last=len(dataset) >= dist.world_size)
    per_epoch_items = len(sampler)
    per_step = tr.batch_size * tr.grad_accum
    steps_per_epoch = max(1, per_epoch_items // per_step)
    if per_epoch_items < per_step:
        log(f"note: {per_epoch_items} shapes per process per epoch < batch {per_step}: batches repeat shapes")
    warmup = steps_per_epoch if tr.warmup_steps == -1 else tr.warmup_steps

    log_f = open(out / "log.jsonl", "a") if dist.main else None
    tb = _tensorboard(out) if dist.main else None
    autocast = torch.autocast(device_type="cuda", dtype=torch.bfloat16) if tr.precision == "bf16" else None
    t0, last_t, last_step = time.monotonic(), time.monotonic(), start
    epoch_cached, order, batches = -1, [], iter(())
    end = tr.steps if stop_after is None else min(tr.steps, start + stop_after)
    metrics_hist: list[dict] = []
    step = start
    model.train()
    for step in range(start, end):
        epoch, pos = divmod(step, steps_per_epoch)
        if epoch != epoch_cached:
            sampler.set_epoch(epoch)
            dataset.set_epoch(epoch)
            order = list(sampler)
            while len(order) < per_step * steps_per_epoch:  # fewer shapes than one batch: repeat them
                order += order
            epoch_cached = epoch
            # this epoch's micro-batches from the current position on (a resumed run starts mid-epoch);
            # items depend only on (seed, shape, epoch), so any number of loader workers gives the same batches
            micro = [order[k * tr.batch_size:(k + 1) * tr.batch_size]
                     for k in range(pos * tr.grad_accum, steps_per_epoch * tr.grad_accum)]
            batches = iter(DataLoader(dataset, batch_sampler=micro, num_workers=tr.num_workers,
                                      collate_fn=collate, pin_memory=dev.type == "cuda"))
        lr = lr_at(step, tr, base_lr, warmup)
        gen = torch.Generator(device=dev).manual_seed(derive_seed(tr.seed, f"rank{dist.rank}", f"step:{step}"))
        total, agg, opt_name = 0.0, {}, "main"
        for micro in range(tr.grad_accum):
            batch = next(batches)
            sync = micro == tr.grad_accum - 1 or dist.world_size == 1
            ctx = model.no_sync() if (not sync and hasattr(model, "no_sync")) else _Null()
            with ctx:
                if autocast is not None:
                    with autocast:
                        loss, mets, opt_name = task.loss(model, batch, step, gen)
                else:
                    loss, mets, opt_name = task.loss(model, batch, step, gen)
                (loss / tr.grad_accum).backward()
            total += float(loss.detach()) / tr.grad_accum
            for k, v in mets.items():
                agg[k] = agg.get(k, 0.0) + v / tr.grad_accum
        opt = opts[opt_name]
        for g in opt.param_groups:
            g["lr"] = lr if opt_name == "main" else spec.data.vae_lr
        if tr.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], tr.grad_clip)
        if not math.isfinite(total):
            raise FloatingPointError(f"loss is {total} at step {step}: lower the learning rate or check the data")
        opt.step()
        for o in opts.values():
            o.zero_grad(set_to_none=True)
        if ema is not None:
            _ema_update(ema, ck.unwrap(model), tr.ema_decay)
        rec = {"step": step + 1, "loss": total, "lr": lr, "optimizer": opt_name, **agg}
        metrics_hist.append(rec)
        done = step + 1
        if dist.main and (done % tr.log_every == 0 or done == end or done == start + 1):
            now = time.monotonic()
            rate = (done - last_step) / max(now - last_t, 1e-9)
            rec.update(steps_per_s=rate, seconds_eta=(tr.steps - done) / rate if rate > 0 else None,
                       seconds_elapsed=now - t0)
            log_f.write(json.dumps(rec) + "\n")
            log_f.flush()
            if tb is not None:
                for k, v in rec.items():
                    if isinstance(v, float):
                        tb.add_scalar(k, v, done)
            if progress:
                extra = " ".join(f"{k} {v:.4g}" for k, v in agg.items())
                eta = "?" if rec["seconds_eta"] is None else f"{rec['seconds_eta']:.0f}s"
                log(f"[{kind}] step {done}/{tr.steps} loss {total:.5g} {extra} lr {lr:.3g} "
                    f"{rate:.2f} steps/s ETA {eta}")
            last_t, last_step = now, done
        if dist.main and (done % tr.checkpoint_every == 0 or done == end):
            ck.save_checkpoint(out, done, model=model, optimizers=opts, ema=ema, keep=tr.keep_checkpoints,
                               state={"epoch": epoch, "config_hash": spec.hash(), "versions": _versions(),
                                      "seed": tr.seed, "config": run_cfg})
        if dist.world_size > 1 and (done % tr.checkpoint_every == 0 or done == end):
            import torch.distributed as tdist

            tdist.barrier()
    finished = end >= tr.steps
    final_path = None
    if dist.main and finished:
        weights = ema if ema is not None else ck.model_state(model)
        if ema is not None:  # non-float buffers are not averaged: take them from the model
            weights = {**ck.model_state(model), **ema}
        final_path = ck.save_final(out, weights, run_cfg)
    checksum = param_checksum(model)
    (out / "ranks").mkdir(exist_ok=True)
    ck.atomic_write_json(out / "ranks" / f"rank-{dist.rank}.json", {"rank": dist.rank, "step": end,
                                                                    "param_sha256": checksum})
    if log_f is not None:
        log_f.close()
    if tb is not None:
        tb.close()
    summary = {"kind": kind, "run": str(out), "steps": end, "finished": finished, "start_step": start,
               "seconds_total": time.monotonic() - t0, "first": metrics_hist[0] if metrics_hist else None,
               "last": metrics_hist[-1] if metrics_hist else None, "model": str(final_path) if final_path else None,
               "num_parameters": sum(p.numel() for p in ck.unwrap(model).parameters()),
               "world_size": dist.world_size, "device": str(dev), "param_sha256": checksum}
    if dist.world_size > 1:
        import torch.distributed as tdist

        tdist.barrier()
        tdist.destroy_process_group()
    return summary


def _truncate_log(path: Path, step: int) -> None:
    """Drop log records past ``step`` (written after the checkpoint a resumed run restarts from)."""
    if not path.is_file():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln).get("step", 0) <= step]
    with atomic_file(path) as tmp:
        tmp.write_text("".join(ln + "\n" for ln in keep))


def _latent_width(net: dict):
    for key in ("latent_dim", "width"):  # the latent network's, else the autoencoder's
        if key in net:
            return int(net[key])
    return None


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def _make_optimizer(tr: TrainConfig, params, lr: float) -> torch.optim.Optimizer:
    cls = torch.optim.AdamW if tr.optimizer == "adamw" else torch.optim.Adam
    return cls(params, lr=lr, betas=tuple(tr.betas), weight_decay=tr.weight_decay)


@torch.no_grad()
def _ema_update(ema: dict, model: torch.nn.Module, decay: float) -> None:
    for k, v in model.state_dict().items():
        if k in ema:
            ema[k].mul_(decay).add_(v.detach().float(), alpha=1.0 - decay)


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard not installed: the JSONL log is the record
        return None
    return SummaryWriter(str(out / "tensorboard"))


def _prepare_run_folder(out: Path, run_cfg: dict, *, resume: bool, overwrite: bool, main: bool) -> None:
    """Rank 0 checks and creates the run folder; the other ranks wait for it (and never judge it)."""
    if not main:
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            import torch.distributed as tdist

            tdist.barrier()
        return
    existing = out / "config.json"
    if existing.is_file() and not overwrite:
        old = ck.read_run_config(out)
        if not resume:
            raise UserError(f"{out} already holds a training run: pass --resume to continue it or --overwrite "
                            "to start again")
        if old.get("config_hash") != run_cfg["config_hash"] or old.get("kind") != run_cfg["kind"]:
            raise UserError(f"--resume: {out} was trained with another config (hash {old.get('config_hash')}, "
                            f"now {run_cfg['config_hash']}); use the same --config/--set or --overwrite")
    else:
        if overwrite and out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True, exist_ok=True)
        ck.atomic_write_json(existing, run_cfg)
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        import torch.distributed as tdist

        tdist.barrier()


def _copy_autoencoder(src: Path, dst: Path) -> None:
    """Keep the autoencoder a latent run was trained on inside the run (sampling needs its decoder)."""
    dst.mkdir(parents=True, exist_ok=True)
    weights = src / "model.safetensors"
    if not weights.is_file():
        latest = ck.latest_checkpoint(src)
        if latest is None:
            raise UserError(f"autoencoder run {src} has no weights yet")
        weights = latest / "model.safetensors"
    shutil.copyfile(src / "config.json", dst / "config.json")
    shutil.copyfile(weights, dst / "model.safetensors")
