"""The one registry of the network kinds: ``KINDS[kind]`` is everything the training code knows of it.

Each :class:`Kind` names its network config class and network presets (:mod:`.configs`), its data dataclass
and task class (:mod:`.tasks`), its ``train``/``data`` presets and the module class it builds. Nothing else
in the training code keeps a per-kind table; the old names (``training.TRAIN_PRESETS``, ``DATA_PRESETS``,
``tasks.TASKS``, ``tasks.DATA_CLASSES``) are views of this registry.

Released settings (``paper``): autoencoder Adam, lr 7e-5, batch 20; diffusions AdamW with
lr = base_lr · batch / 256 (base 2e-4 skeleton, 1e-4 latent), one warm-up epoch, half-cycle cosine to 1e-6,
fp32, no EMA, no gradient clipping. ``tiny``: a few hundred steps of small networks on a CPU.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

from ..errors import UserError
from .configs import CONFIG_CLASSES, PRESETS as NETWORK_PRESETS
from .predictor_task import SkeletonPredictorData, SkeletonPredictorTask
from .tasks import (AutoencoderData, AutoencoderTask, LatentData, LatentTask, SkeletonData, SkeletonTask,
                    Task)

_DIFFUSION_PAPER = dict(optimizer="adamw", lr_batch_scaling=True, weight_decay=0.01, schedule="cosine",
                        warmup_steps=-1, min_lr=1e-6, batch_size=32, steps=400_000)
_TINY_TRAIN = dict(steps=300, batch_size=4, log_every=25, checkpoint_every=100)


@dataclass(frozen=True)
class Kind:
    """One network kind: its classes and presets (see the module docstring)."""

    name: str
    data: type  # the data dataclass (AutoencoderData ...)
    task: type  # the Task subclass
    module: str  # "package.module:Class" of the torch module, imported on first build
    train_presets: Mapping[str, Mapping]  # preset -> TrainConfig overrides
    data_presets: Mapping[str, Mapping]  # preset -> data dataclass overrides

    @property
    def network(self) -> type:
        """The network config dataclass (AutoencoderConfig ...)."""
        return CONFIG_CLASSES[self.name]

    @property
    def network_presets(self) -> Mapping:
        return NETWORK_PRESETS[self.name]

    @property
    def presets(self) -> tuple[str, ...]:
        return tuple(sorted(self.train_presets))

    @property
    def needs_autoencoder(self) -> bool:
        return bool(self.task.needs_autoencoder)

    def network_class(self) -> type:
        mod, _, cls = self.module.partition(":")
        return getattr(importlib.import_module(mod), cls)

    def build(self, network, device=None):
        """The torch module of this kind for a network config instance; ``device`` as in ``model.build``."""
        import torch

        cls = self.network_class()
        if device is None:
            return cls(network)
        with torch.device(device):
            return cls(network)


def _frozen(d: dict) -> Mapping:
    return MappingProxyType({k: MappingProxyType(dict(v)) for k, v in d.items()})


KINDS: Mapping[str, Kind] = MappingProxyType({
    "autoencoder": Kind(
        "autoencoder", AutoencoderData, AutoencoderTask, "gem3d_bench.model.autoencoder:SkeletalRayAutoencoder",
        train_presets=_frozen({"paper": {}, "tiny": dict(_TINY_TRAIN, lr=5e-4)}),
        data_presets=_frozen({"paper": {}, "tiny": dict(num_medial=128, num_surface=512, num_rays=1024,
                                                       num_pairs=128)})),
    "skeleton": Kind(
        "skeleton", SkeletonData, SkeletonTask, "gem3d_bench.model.denoisers:SkeletonDiffusion",
        train_presets=_frozen({"paper": dict(_DIFFUSION_PAPER, lr=2e-4),
                               "tiny": dict(_TINY_TRAIN, optimizer="adamw", lr=1e-3)}),
        data_presets=_frozen({"paper": {}, "tiny": dict(num_medial=256)})),
    "latent": Kind(
        "latent", LatentData, LatentTask, "gem3d_bench.model.denoisers:LatentDiffusion",
        train_presets=_frozen({"paper": dict(_DIFFUSION_PAPER, lr=1e-4),
                               "tiny": dict(_TINY_TRAIN, optimizer="adamw", lr=1e-3)}),
        data_presets=_frozen({"paper": {}, "tiny": dict(num_medial=256, num_surface=512, vae_steps=50,
                                                       vae_lr=1e-3)})),
    # released train_skeleton_prediction.sh: Adam, lr 1e-4, batch 14
    "skeleton_predictor": Kind(
        "skeleton_predictor", SkeletonPredictorData, SkeletonPredictorTask,
        "gem3d_bench.model.skeleton_predictor:SkeletonPredictor",
        train_presets=_frozen({"paper": dict(lr=1e-4, batch_size=14), "tiny": dict(_TINY_TRAIN, lr=1e-3)}),
        data_presets=_frozen({"paper": {}, "tiny": dict(num_medial=256, num_surface=256)})),
})
NAMES: tuple[str, ...] = tuple(KINDS)


def get(kind: str) -> Kind:
    """The registry entry of ``kind`` (UserError naming the kinds otherwise)."""
    if kind not in KINDS:
        raise UserError(f"unknown network kind {kind!r}; expected one of {list(KINDS)}")
    return KINDS[kind]


__all__ = ["KINDS", "NAMES", "Kind", "Task", "get"]
