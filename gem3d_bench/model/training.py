"""The one training loop of the three GEM3D networks.

``train(kind, data, out, config=...)`` resolves the run config (:mod:`.runconfig`), the inputs (dataset,
autoencoder), the run folder and its start (:mod:`.resume`), builds the resolved objects of one run
(:class:`Run`: network, optimisers, task, batches) and hands them to :func:`training_loop`, which knows no
kind: what it would branch on, it asks the task (:mod:`.tasks`, registry :mod:`.kinds`).

Seeds: the initial weights come from ``derive_seed(seed, "", "init")``, every optimiser step's noise from a
generator seeded by ``(seed, rank, step)`` and every shape's data choices from ``(seed, shape_id, epoch)`` —
so a resumed CPU run continues the loss curve of an uninterrupted one exactly.

Multi-GPU / multi-node: under ``torchrun`` (``RANK``/``WORLD_SIZE`` set) DDP over NCCL on GPUs, gloo on CPU
(:mod:`.distributed`); rank 0 opens the run folder and writes the log and checkpoints, every rank writes
``ranks/rank-R.json`` with a checksum of its parameters at the end.

Stops: Ctrl-C (SIGINT to the process or its whole group, DataLoader workers ignore it) ends the run at the
next step boundary: a checkpoint of that step is written (the state is consistent there and one checkpoint
costs about one ``checkpoint_every`` save), then :class:`~gem3d_bench.errors.Interrupted` (the CLI prints
the resume line, exit 130); a second Ctrl-C stops at once (the newest checkpoint stays). A non-finite loss
is a UserError naming the step and ``train.lr``, before the step is applied (the checkpoints on disk are of
good steps). Disk full, read-only output, ``ulimit -f`` while writing: a one-line MachineError, no
temporary folder left.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..common.device import pick_device
from ..common.machine import machine_errors
from ..common.progress import Progress
from ..common.seeds import derive_seed
from ..common.version import core_versions
from ..errors import Interrupted, UserError
from . import checkpoints as ck
from . import distributed as D
from . import kinds as K
from .resume import RESUME_HINT, Start, open_run
from .runconfig import CADENCE, RunSpec, TrainConfig, describe, dry_run, open_data, resolve_run_config, run_record

KINDS = K.NAMES
TRAIN_PRESETS = {k: v.train_presets for k, v in K.KINDS.items()}  # views of the registry (kinds.py)
DATA_PRESETS = {k: v.data_presets for k, v in K.KINDS.items()}

__all__ = ["CADENCE", "DATA_PRESETS", "KINDS", "Run", "RunSpec", "TRAIN_PRESETS", "TrainConfig", "dry_run",
           "lr_at", "param_checksum", "pick_device", "resolve_run_config", "train", "training_loop"]


# -- schedule, EMA, small helpers ---------------------------------------------------------------------
def lr_at(step: int, train: TrainConfig, base_lr: float, warmup: int) -> float:
    """Learning rate of optimiser step ``step`` (0-based): linear warm-up, then constant or half cosine.

    Warm-up: ``base_lr · step / warmup`` with ``train.warmup_from_zero`` (released: step 0 runs at 0), else
    ``base_lr · (step + 1) / warmup``.
    """
    if warmup > 0 and step < warmup:
        return base_lr * (step if train.warmup_from_zero else step + 1) / warmup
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
    return {**core_versions(), "torch": torch.__version__}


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


def ignore_sigint(worker_id: int = 0) -> None:
    """DataLoader ``worker_init_fn``: a terminal's Ctrl-C reaches the workers too; only the loop decides."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class StopFlag:
    """``with StopFlag() as stop:`` — the first SIGINT sets ``stop.set`` (the loop stops at the next step
    boundary), a second raises Interrupted at once. Installed only in the main thread."""

    def __init__(self):
        self.set = False
        self._previous = None

    def _handler(self, signum, frame):
        if self.set:
            raise Interrupted()
        self.set = True

    def __enter__(self) -> "StopFlag":
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


# -- batches ---------------------------------------------------------------------------------------
class EpochBatches:
    """The micro-batches of a run in step order: one DataLoader per epoch, from a step's position on.

    Items depend only on (seed, shape, epoch), so any number of loader workers gives the same batches; with
    fewer shapes per process than one step's batch, the epoch order repeats.
    """

    def __init__(self, dataset, sampler, tr: TrainConfig, pin_memory: bool):
        self.dataset, self.sampler, self.tr, self.pin = dataset, sampler, tr, pin_memory
        self.per_step = tr.batch_size * tr.grad_accum
        self.steps_per_epoch = max(1, len(sampler) // self.per_step)
        self.epoch, self._it = -1, None

    def __call__(self, step: int):
        """The iterator of micro-batches that holds ``step``'s ``grad_accum`` batches next."""
        epoch, pos = divmod(step, self.steps_per_epoch)
        if epoch != self.epoch:
            from torch.utils.data import DataLoader, default_collate

            self.close()
            self.sampler.set_epoch(epoch)
            self.dataset.set_epoch(epoch)
            order = list(self.sampler)
            while len(order) < self.per_step * self.steps_per_epoch:
                order += order
            b, ga = self.tr.batch_size, self.tr.grad_accum
            micro = [order[k * b:(k + 1) * b] for k in range(pos * ga, self.steps_per_epoch * ga)]
            self._it = iter(DataLoader(self.dataset, batch_sampler=micro, num_workers=self.tr.num_workers,
                                       collate_fn=default_collate, pin_memory=self.pin,
                                       worker_init_fn=ignore_sigint if self.tr.num_workers else None))
            self.epoch = epoch
        return self._it

    def close(self) -> None:
        self._it = None  # the iterator's workers shut down when it goes


# -- the resolved run ------------------------------------------------------------------------------
@dataclass
class Run:
    """Everything :func:`training_loop` needs, resolved: no config reading, no folder decisions in the loop."""

    spec: RunSpec
    task: object
    model: torch.nn.Module
    optimizers: dict
    batches: EpochBatches
    dist: D.DistInfo
    device: torch.device
    out: Path
    run_cfg: dict
    start: int
    end: int
    base_lr: float
    warmup: int
    ema: dict | None = None
    folder: object = None  # the open RunFolder on rank 0 (its lock is checked before each checkpoint)
    log: object = print
    progress: bool = True
    history: list = field(default_factory=list)
    last_checkpoint: int = -1

    @property
    def tr(self) -> TrainConfig:
        return self.spec.train

    def checkpoint(self, done: int, epoch: int) -> None:
        """Rank 0 writes the checkpoint of step ``done``; every rank waits for it."""
        if self.dist.main:
            if self.folder is not None:
                self.folder.verify()
            with machine_errors(f"writing the checkpoint of step {done} in {self.out}", resume=RESUME_HINT):
                ck.save_checkpoint(self.out, done, model=self.model, optimizers=self.optimizers, ema=self.ema,
                                   keep=self.tr.keep_checkpoints,
                                   state={"epoch": epoch, "config_hash": self.spec.hash(), "versions": _versions(),
                                          "seed": self.tr.seed, "config": self.run_cfg})
        D.barrier(self.dist)
        self.last_checkpoint = done


# -- the loop --------------------------------------------------------------------------------------
def _one_step(run: Run, step: int, batches, gen, autocast) -> tuple[float, dict, str]:
    """Forward and backward of one optimiser step's micro-batches: (loss, metrics, optimiser name)."""
    tr, model = run.tr, run.model
    total, agg, opt_name = 0.0, {}, "main"
    for micro in range(tr.grad_accum):
        batch = next(batches)
        sync = micro == tr.grad_accum - 1 or not run.dist.distributed
        with (model.no_sync() if not sync and hasattr(model, "no_sync") else contextlib.nullcontext()):
            with autocast if autocast is not None else contextlib.nullcontext():
                loss, mets, opt_name = run.task.loss(model, batch, step, gen)
            (loss / tr.grad_accum).backward()
        total += float(loss.detach()) / tr.grad_accum
        for k, v in mets.items():
            agg[k] = agg.get(k, 0.0) + v / tr.grad_accum
    return total, agg, opt_name


def _apply(run: Run, opt_name: str, lr: float) -> None:
    """The optimiser step of ``opt_name`` at the scheduled ``lr`` (the task picks each group's rate)."""
    opt = run.optimizers[opt_name]
    for g in opt.param_groups:
        g["lr"] = run.task.group_lr(opt_name, lr)
    if run.tr.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], run.tr.grad_clip)
    opt.step()
    for o in run.optimizers.values():
        o.zero_grad(set_to_none=True)
    if run.ema is not None:
        _ema_update(run.ema, ck.unwrap(run.model), run.tr.ema_decay)


class _Logs:
    """log.jsonl, TensorBoard and the progress line of rank 0 (records as before: every ``log_every``
    steps, the first and the last step of a call, with rate, ETA and elapsed seconds; and every step whose
    record carries a task's ``warning``, which is also printed through ``run.log``)."""

    def __init__(self, run: Run):
        self.run = run
        self.main = run.dist.main
        with machine_errors(f"opening {run.out / 'log.jsonl'}", resume=RESUME_HINT):
            self.f = open(run.out / "log.jsonl", "a") if self.main else None
        self.tb = _tensorboard(run.out) if self.main else None
        self.progress = Progress(run.tr.steps, already=run.start, label="steps", enabled=run.progress and self.main)
        self.t0 = self.last_t = time.monotonic()
        self.last_step = run.start

    def step(self, rec: dict, metrics: dict) -> None:
        done, run = rec["step"], self.run
        extra = " ".join([f"loss {rec['loss']:.5g}"] + [f"{k} {v:.4g}" for k, v in metrics.items()]
                         + [f"lr {rec['lr']:.3g}"])
        self.progress.update(True, extra=extra)
        if self.main and "warning" in rec:
            run.log(f"warning at step {done}: {rec['warning']}")
        if not self.main or not (done % run.tr.log_every == 0 or done == run.end or done == run.start + 1
                                 or "warning" in rec):
            return
        now = time.monotonic()
        rate = (done - self.last_step) / max(now - self.last_t, 1e-9)
        rec.update(steps_per_s=rate, seconds_eta=(run.tr.steps - done) / rate if rate > 0 else None,
                   seconds_elapsed=now - self.t0)
        with machine_errors(f"writing {run.out / 'log.jsonl'}", resume=RESUME_HINT):
            self.f.write(json.dumps(rec) + "\n")
            self.f.flush()
        if self.tb is not None:
            for k, v in rec.items():
                if isinstance(v, float):
                    self.tb.add_scalar(k, v, done)
        self.last_t, self.last_step = now, done

    def close(self) -> None:
        self.progress.close()
        for h in (self.f, self.tb):
            if h is not None:
                with contextlib.suppress(OSError):
                    h.close()


def training_loop(run: Run) -> None:
    """Train ``run`` from ``run.start`` to ``run.end`` (module docstring: stops, errors, checkpoints)."""
    tr, dist, dev = run.tr, run.dist, run.device
    autocast = torch.autocast(device_type="cuda", dtype=torch.bfloat16) if tr.precision == "bf16" else None
    logs = _Logs(run)
    run.model.train()
    try:
        with StopFlag() as stop:
            for step in range(run.start, run.end):
                epoch = step // run.batches.steps_per_epoch
                lr = lr_at(step, tr, run.base_lr, run.warmup)
                gen = torch.Generator(device=dev).manual_seed(derive_seed(tr.seed, f"rank{dist.rank}", f"step:{step}"))
                total, metrics, opt_name = _one_step(run, step, run.batches(step), gen, autocast)
                bad, stopping = D.any_rank(dist, [not math.isfinite(total), stop.set], dev)
                if bad:
                    raise _diverged(run, step + 1)
                _apply(run, opt_name, lr)
                done = step + 1
                rec = {"step": done, "loss": total, "lr": lr, "optimizer": opt_name, **metrics}
                warning = run.task.watch(done, metrics)
                if warning is not None:  # in the step's record, which is then logged whatever log_every says
                    rec["warning"] = warning
                run.history.append(rec)
                logs.step(rec, metrics)
                if done % tr.checkpoint_every == 0 or done == run.end:
                    run.checkpoint(done, epoch)
                if stopping:
                    _interrupted(run, done, epoch)
    finally:
        logs.close()
        run.batches.close()


def _diverged(run: Run, step: int) -> UserError:
    tr = run.tr
    scaled = f", {run.base_lr:g} after batch scaling" if tr.lr_batch_scaling else ""
    kept = f"; the checkpoint of step {run.last_checkpoint} is kept" if run.last_checkpoint > 0 else ""
    return UserError(f"loss became non-finite at step {step}: lower train.lr (now {tr.lr:g}{scaled}){kept}")


def _interrupted(run: Run, done: int, epoch: int) -> None:
    if run.last_checkpoint != done:
        run.checkpoint(done, epoch)
    if run.dist.main:
        run.log(f"stopped at step {done}/{run.tr.steps} (Ctrl-C); checkpoint step-{done:08d} kept: re-run the "
                "same command with --resume to continue")
    raise Interrupted()


# -- setting a run up ------------------------------------------------------------------------------
def _autoencoder(entry: K.Kind, spec: RunSpec, autoencoder, dev):
    """(module, config.json record, copy source) of a latent run's autoencoder, or None for other kinds."""
    if not entry.needs_autoencoder:
        return None
    if autoencoder is None:
        raise UserError(f"train {entry.name} needs --autoencoder RUN (a trained autoencoder run folder)")
    model, cfg, path, sha = ck.load_trained_source(autoencoder, "autoencoder", dev)
    try:
        entry.task.check_autoencoder(cfg["network"], spec.network)
    except UserError as e:
        raise UserError(f"--autoencoder {autoencoder}: {e}") from None
    info = {"path": str(Path(autoencoder).resolve()), "config_hash": cfg.get("config_hash"),
            "weights": str(path), "weights_sha256": sha}
    return model, info, (path, sha, Path(autoencoder) / "config.json")


def _build(spec: RunSpec, task, dataset, dist: D.DistInfo, dev, start: Start, **kw) -> Run:
    """Network (seeded), optimisers, the checkpoint of ``start``, EMA, DDP and batches of one run."""
    from .data import RowGroupSampler

    tr, entry = spec.train, K.get(spec.kind)
    torch.manual_seed(derive_seed(tr.seed, "", "init"))
    model = entry.build(spec.network, device="cpu").to(dev)
    base_lr = tr.lr * tr.batch_size * tr.grad_accum * dist.world_size / 256 if tr.lr_batch_scaling else tr.lr
    opts = {name: _make_optimizer(tr, params, task.group_lr(name, base_lr))
            for name, params in task.optimizer_groups(model).items() if params}
    ema = None
    if start.checkpoint is not None:
        _, ema = ck.load_checkpoint(Path(start.checkpoint), model=model, optimizers=opts, device=dev,
                                    max_step=tr.steps, config_hash=spec.hash())
    if tr.ema_decay > 0 and ema is None:
        ema = {k: v.detach().clone().float() for k, v in model.state_dict().items() if v.dtype.is_floating_point}
    if dist.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        model = DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None,
                    find_unused_parameters=task.unused_parameters)
    sampler = RowGroupSampler(dataset, shuffle=True, seed=tr.seed, rank=dist.rank, world_size=dist.world_size,
                              drop_last=len(dataset) >= dist.world_size)
    batches = EpochBatches(dataset, sampler, tr, pin_memory=dev.type == "cuda")
    if len(sampler) < batches.per_step and dist.main:
        kw["log"](f"note: {len(sampler)} shapes per process per epoch < batch {batches.per_step}: batches "
                  "repeat shapes")
    warmup = batches.steps_per_epoch if tr.warmup_steps == -1 else tr.warmup_steps
    return Run(spec=spec, task=task, model=model, optimizers=opts, batches=batches, dist=dist, device=dev,
               start=start.step, base_lr=base_lr, warmup=warmup, ema=ema, last_checkpoint=start.step, **kw)


def _finish(run: Run, t0: float) -> dict:
    """Final weights (rank 0, finished runs), ``ranks/rank-R.json`` and the summary of one call."""
    finished = run.end >= run.tr.steps
    final_path = None
    with machine_errors(f"writing the final weights of {run.out}", resume=RESUME_HINT):
        if run.dist.main and finished:
            weights = ck.model_state(run.model)
            if run.ema is not None:  # non-float buffers are not averaged: take them from the model
                weights = {**weights, **run.ema}
            final_path = ck.save_final(run.out, weights, run.run_cfg, step=run.end)
        checksum = param_checksum(run.model)
        ck.write_json_atomic(run.out / "ranks" / f"rank-{run.dist.rank}.json",
                             {"rank": run.dist.rank, "step": run.end, "param_sha256": checksum})
    h = run.history
    return {"kind": run.spec.kind, "run": str(run.out), "steps": run.end, "finished": finished,
            "start_step": run.start, "seconds_total": time.monotonic() - t0, "first": h[0] if h else None,
            "last": h[-1] if h else None, "model": str(final_path) if final_path else None,
            "num_parameters": sum(p.numel() for p in ck.unwrap(run.model).parameters()),
            "world_size": run.dist.world_size, "device": str(run.device), "param_sha256": checksum}


def train(kind: str, data, out, *, config="paper", overrides=(), autoencoder=None, resume: bool = False,
          overwrite: bool = False, device: str = "auto", progress: bool = True, stop_after: int | None = None,
          log=None) -> dict:
    """Train one network; returns a summary dict (final losses, steps, seconds, paths).

    data : a preprocessed dataset folder (or ``Dataset``); out : the run folder
    autoencoder : the trained autoencoder run (needed by ``latent``)
    stop_after : end after this many steps of this call without finishing (tests of resume)
    """
    t0 = time.monotonic()
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    spec = resolve_run_config(kind, config, overrides)
    entry, tr = K.get(kind), spec.train
    dist = D.init_distributed(pick_device(device).type)
    dev = pick_device(device, local_rank=dist.local_rank if dist.distributed else None)
    if tr.precision == "bf16" and dev.type != "cuda":
        raise UserError("precision bf16 needs a CUDA device (autocast); use fp32 on CPU")
    ae = _autoencoder(entry, spec, autoencoder, dev)
    ds, vocab, dataset = open_data(spec, data)
    task = entry.task(spec.data, device=dev, context={"sigma_data": getattr(spec.network, "sigma_data", 1.0),
                                                      "autoencoder": ae[0] if ae else None})
    run_cfg = run_record(spec, ds, num_shapes=len(dataset), vocabulary=vocab, autoencoder=ae[1] if ae else None,
                         world_size=dist.world_size, versions=_versions())
    out, held = Path(out), {}

    def open_folder() -> Start:
        held["folder"], start = open_run(out, run_cfg, resume=resume, overwrite=overwrite, max_step=tr.steps,
                                         inputs=[ds.path, autoencoder], log=log, autoencoder=ae[2] if ae else None)
        log(describe(run_cfg))
        return start

    start = D.main_decides(dist, open_folder, device=dev if dev.type == "cuda" else None)
    try:
        run = _build(spec, task, dataset, dist, dev, start, out=out, run_cfg=run_cfg, folder=held.get("folder"),
                     log=log, progress=progress,
                     end=tr.steps if stop_after is None else min(tr.steps, start.step + stop_after))
        training_loop(run)
        summary = _finish(run, t0)
        D.shutdown(dist)
        return summary
    finally:
        if held.get("folder") is not None:
            held["folder"].close()
