"""The run config of ``train``: resolve it (presets, a JSON/TOML file, ``--set``), fingerprint it, print it,
record it (``config.json``) and ``--dry-run``.

A run config has sections ``preset`` (str), ``network``, ``train``, ``data``; each section overrides the
preset's values (the presets live in the registry of :mod:`.kinds`). Unknown sections or keys, wrong types,
a section that is not a table (``--set train=5``) are ConfigErrors naming them.

Resume fingerprint (``config.json`` ``fingerprint``): the config hash — every ``network``/``train``/``data``
value except the cadence fields :data:`CADENCE`, which a resumed run may change — the dataset's identity
(its manifest's ``config_hash`` and ``listing_hash``: moving the folder keeps it, another dataset does not),
and for ``latent`` the SHA-256 of the autoencoder's weights file. ``--resume`` refuses another one naming
what changed. Runs written before the fingerprint (no ``fingerprint`` in their config.json) cannot be
resumed: their config hash covered other fields and they recorded no dataset or autoencoder identity.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from ..common.config import coerce, read_config_file, require_table, set_by_path
from ..common.errors import ConfigError
from ..errors import UserError
from . import kinds as K
from .tasks import data_to_dict

CADENCE = ("log_every", "checkpoint_every", "keep_checkpoints", "num_workers")  # not in the fingerprint
FINGERPRINT_VERSION = 2
SECTIONS = ("data", "kind", "network", "preset", "train")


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
    # warm-up from 0 (released, 3DShape2VecSet's per-iteration rule: lr · step / warmup, step 0 at lr 0) or
    # from lr / warmup (false: lr · (step + 1) / warmup, the rule before)
    warmup_from_zero: bool = True
    min_lr: float = 1e-6
    ema_decay: float = 0.0  # 0 = no EMA
    grad_clip: float = 0.0  # 0 = none
    precision: str = "fp32"  # fp32 | bf16 (autocast, CUDA only)
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 5000
    keep_checkpoints: int = 2  # newest checkpoints kept (0 = all)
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
        if self.keep_checkpoints < 0:
            raise ValueError(f"keep_checkpoints must be >= 0, got {self.keep_checkpoints}")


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
        """The config part of the resume fingerprint: everything but :data:`CADENCE`."""
        d = self.to_dict()
        d["train"] = {k: v for k, v in d["train"].items() if k not in CADENCE}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def resolve_run_config(kind: str, config: str | dict | os.PathLike = "paper", overrides=()) -> RunSpec:
    """Validate a run config: a preset name (``paper``/``tiny``), a JSON/TOML file, or a dict.

    ``overrides`` are ``section.key=value`` strings (``--set``). Unknown keys, wrong types and sections that
    are not tables → ConfigError (a UserError).
    """
    from .configs import network_config

    entry = K.get(kind)
    raw = read_config(config)
    for ov in overrides:
        if not isinstance(ov, str) or "=" not in ov:
            raise ConfigError(f"--set expects section.key=value, got {ov!r}")
        key, value = ov.split("=", 1)
        set_by_path(raw, key.strip(), value.strip())
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"run config: unknown section(s) {unknown}; allowed: data, network, preset, train")
    if raw.get("kind", kind) != kind:
        raise ConfigError(f"run config is for {raw['kind']!r}, not {kind!r}")
    preset = raw.get("preset", "paper")
    if preset not in entry.train_presets:
        raise ConfigError(f"unknown preset {preset!r}; expected one of {list(entry.presets)}")
    sections = {name: require_table(raw.get(name), name) for name in ("network", "train", "data")}
    try:
        net = network_config(kind, {"preset": preset, **sections["network"]})
    except UserError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(f"network: {e}") from None
    train = coerce(TrainConfig, {**entry.train_presets[preset], **sections["train"]}, "train")
    data = coerce(entry.data, {**entry.data_presets[preset], **sections["data"]}, "data")
    return RunSpec(kind, preset, net, train, data)


def read_config(config) -> dict:
    """The raw run config of a preset name, a dict (copied) or a JSON/TOML file."""
    if isinstance(config, dict):
        return json.loads(json.dumps(config))
    s = str(config)
    if s in ("paper", "tiny"):
        return {"preset": s}
    if not Path(s).is_file():
        raise ConfigError(f"--config: {s!r} is neither a preset (paper, tiny) nor a file")
    return read_config_file(s)


# -- what a run records ------------------------------------------------------------------------------
def dataset_identity(ds) -> dict:
    """Where a dataset is and what it is: its manifest's config and listing hashes."""
    return {"path": str(Path(ds.path).resolve()), "config_hash": ds.manifest.get("config_hash"),
            "listing_hash": ds.manifest.get("listing_hash")}


def run_record(spec: RunSpec, ds, *, num_shapes: int, vocabulary, autoencoder: dict | None, world_size: int,
               versions: dict) -> dict:
    """The content of ``config.json``: the resolved config, its hash, the inputs and the fingerprint."""
    data = {**dataset_identity(ds), "frame": ds.frame, "frame_half_extent": ds.frame_half_extent,
            "num_shapes": num_shapes}
    fp = {"version": FINGERPRINT_VERSION, "config_hash": spec.hash(),
          "dataset": f"{data['config_hash']}:{data['listing_hash']}",
          "autoencoder": autoencoder.get("weights_sha256") if autoencoder else None}
    return {**spec.to_dict(), "config_hash": spec.hash(), "dataset": data, "vocabulary": vocabulary,
            "autoencoder": autoencoder, "world_size": world_size, "versions": versions, "fingerprint": fp}


def config_diff(old: dict, new: dict) -> list[str]:
    """``section.key old → new`` for every value of network/train/data that differs (cadence ignored)."""
    out = []
    for sec in ("network", "train", "data"):
        a, b = old.get(sec) or {}, new.get(sec) or {}
        for k in sorted(set(a) | set(b)):
            if sec == "train" and k in CADENCE:
                continue
            if a.get(k, "(unset)") != b.get(k, "(unset)"):
                out.append(f"{sec}.{k} {a.get(k, '(unset)')!r} → {b.get(k, '(unset)')!r}")
    return out


def check_resume(old: dict, new: dict, out) -> None:
    """UserError naming what differs between the recorded run ``old`` and this command's ``new`` record."""
    if old.get("kind") != new["kind"]:
        raise UserError(f"--resume: {out} is a {old.get('kind')!r} run, not {new['kind']!r}; use another --out")
    fp = old.get("fingerprint")
    if not isinstance(fp, dict) or fp.get("version") != FINGERPRINT_VERSION:
        raise UserError(f"--resume: {out} was written by an older gem3d-bench (no resume fingerprint in "
                        "config.json), so its inputs cannot be checked; resume it with that version or start "
                        "again with --overwrite")
    now = new["fingerprint"]
    if fp.get("config_hash") != now["config_hash"]:
        diff = config_diff(old, new)
        raise UserError(f"--resume: {out} was trained with another config (hash {fp.get('config_hash')}, now "
                        f"{now['config_hash']}{': ' + '; '.join(diff[:4]) if diff else ''}); use the same "
                        "--config/--set or --overwrite")
    if fp.get("dataset") != now["dataset"]:
        was, is_ = old.get("dataset") or {}, new["dataset"]
        raise UserError(f"--resume: {out} was trained on another dataset ({was.get('path')}, config hash "
                        f"{was.get('config_hash')}, listing hash {was.get('listing_hash')}; --data "
                        f"{is_['path']} has {is_['config_hash']}, {is_['listing_hash']}); pass the same --data "
                        "or --overwrite")
    if fp.get("autoencoder") != now["autoencoder"]:
        was, is_ = old.get("autoencoder") or {}, new.get("autoencoder") or {}
        raise UserError(f"--resume: {out} was trained on another autoencoder ({was.get('path')}, weights "
                        f"SHA-256 {str(fp.get('autoencoder'))[:12]}…; --autoencoder {is_.get('path')} has "
                        f"{str(now['autoencoder'])[:12]}…); pass the same --autoencoder or --overwrite")


def describe(run_cfg: dict) -> str:
    """The resolved run config as the loop prints it (stderr) before training."""
    return json.dumps({"run_config": run_cfg}, indent=1, default=str)


# -- the data of a run -----------------------------------------------------------------------------
def open_data(spec: RunSpec, data):
    """The dataset, the category vocabulary (None for unconditional kinds) and the ``ShapeDataset`` of a
    run: ``(Dataset, vocabulary, ShapeDataset)``. Every problem with the dataset is a UserError."""
    from ..store.reader import open_dataset
    from .data import ShapeDataset, category_vocabulary, require_columns

    try:
        ds = data if hasattr(data, "manifest") else open_dataset(data)
    except ValueError as e:
        raise UserError(str(e)) from None
    task = K.get(spec.kind).task
    # the columns first: a dataset without a stage the kind needs says so before anything else
    opts = {k: getattr(spec.data, k) for k in ("num_pairs", "surface_source", "ray_clamp", "encoder_input")
            if hasattr(spec.data, k)}
    require_columns(ds, spec.kind, **opts)
    vocab = category_vocabulary(ds, spec.network.num_categories) if task.conditional else None
    return ds, vocab, ShapeDataset(ds, spec.data, seed=spec.train.seed, vocabulary=vocab)


def dry_run(kind: str, data, *, config="paper", overrides=(), autoencoder=None, log=None) -> dict:
    """Resolve everything ``train`` would (config, dataset, shapes, the autoencoder's config) and write
    nothing. Returns ``{"config", "config_hash", "shapes", "dataset"}``; prints the config with ``log``."""
    from . import checkpoints as ck

    spec = resolve_run_config(kind, config, overrides)
    entry = K.get(kind)
    ds, vocab, dataset = open_data(spec, data)
    if entry.needs_autoencoder:
        if autoencoder is None:
            raise UserError(f"train {kind} needs --autoencoder RUN (a trained autoencoder run folder)")
        ae_cfg = ck.read_run_config(autoencoder)
        if ae_cfg.get("kind") != "autoencoder":
            raise UserError(f"{autoencoder} is a {ae_cfg.get('kind')!r} run, expected an 'autoencoder' run")
        entry.task.check_autoencoder(ae_cfg["network"], spec.network)
    result = {"config": spec.to_dict(), "config_hash": spec.hash(), "shapes": len(dataset),
              "dataset": {**dataset_identity(ds), "vocabulary": vocab}}
    if log is not None:
        log(json.dumps({"run_config": result}, indent=1, default=str))
    return result
