"""What each network trains on: data options, presets and the loss of one batch.

One class per network kind, used by the one training loop in :mod:`training`:

* ``autoencoder`` — L1 on sampled rays + the ray-pair consistency term (released rule:
  ``mean|r̂ − r| + min(200 · mean‖p₁ − p₂‖², 0.005)``).
* ``skeleton`` — EDM loss on medial point sets (released: 1024 FPS points scaled ×2).
* ``latent`` — first a short fit of the small KL-VAE on frozen autoencoder latents (released:
  ``‖z − ẑ‖ + 0.01·KL``), then the EDM loss on VAE samples conditioned on the skeleton.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from ..errors import UserError
from .autoencoder import ray_l1_loss, ray_pair_loss
from .checkpoints import unwrap
from .diffusion import EDMSettings, edm_loss


@dataclass(frozen=True)
class AutoencoderData:
    """Data and loss options of the autoencoder (released defaults)."""

    split: str = "train"
    categories: tuple[str, ...] = ()
    num_medial: int = 512
    num_surface: int = 2048
    num_rays: int = 10_000
    num_pairs: int = 1000  # ray pairs per shape for the consistency term (0 = off)
    surface_source: str = "surface"  # surface (stored FPS points) | dense (random subset of dense_points)
    ray_quantile: float = 0.99
    pair_scale: float = 200.0
    pair_cap: float = 0.005
    pair_weight: float = 1.0

    def __post_init__(self):
        if min(self.num_medial, self.num_surface, self.num_rays) < 1 or self.num_pairs < 0:
            raise ValueError(f"point/ray counts must be >= 1 (num_pairs >= 0), got {self}")
        if self.surface_source not in ("surface", "dense"):
            raise ValueError(f"surface_source must be surface or dense, got {self.surface_source!r}")


@dataclass(frozen=True)
class SkeletonData:
    split: str = "train"
    categories: tuple[str, ...] = ()
    num_medial: int = 1024  # released: trains on 1024 FPS points, samples 2048
    scale: float = 2.0  # released: skeletons ×2 (3DILG scale) during training, ÷2 after sampling
    p_mean: float = -1.2
    p_std: float = 1.2

    def __post_init__(self):
        if self.num_medial < 1 or self.scale <= 0:
            raise ValueError(f"num_medial must be >= 1 and scale > 0, got {self.num_medial}, {self.scale}")


@dataclass(frozen=True)
class LatentData:
    split: str = "train"
    categories: tuple[str, ...] = ()
    num_medial: int = 2048
    num_surface: int = 2048
    p_mean: float = -1.2
    p_std: float = 1.2
    vae_steps: int = 2000  # steps of the latent-VAE fit before the diffusion steps
    vae_lr: float = 1e-4  # the KL weight is the network's (LatentConfig.vae_kl_weight)

    def __post_init__(self):
        if self.num_medial < 1 or self.num_surface < 1 or self.vae_steps < 0:
            raise ValueError(f"num_medial/num_surface must be >= 1 and vae_steps >= 0, got {self}")


DATA_CLASSES = {"autoencoder": AutoencoderData, "skeleton": SkeletonData, "latent": LatentData}


def _move(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


class AutoencoderTask:
    kind = "autoencoder"

    def __init__(self, data: AutoencoderData, *, device, context: dict | None = None):
        self.data = data
        self.device = device

    def dataset_options(self) -> dict:
        d = self.data
        return {"num_medial": d.num_medial, "num_surface": d.num_surface, "num_rays": d.num_rays,
                "num_pairs": d.num_pairs, "surface_source": d.surface_source, "ray_quantile": d.ray_quantile}

    def optimizer_groups(self, model) -> dict[str, list]:
        return {"main": [p for p in model.parameters() if p.requires_grad]}

    def loss(self, model, batch: dict, step: int, generator: torch.Generator) -> tuple[torch.Tensor, dict, str]:
        """Returns (loss, float metrics, optimiser name)."""
        b = _move(batch, self.device)
        r = model(b["surface"], b["medial"], b["ray_index"], b["ray_dirs"])  # (B, R)
        return self.loss_from_radii(r, b) + ("main",)

    def loss_from_radii(self, r: torch.Tensor, b: dict) -> tuple[torch.Tensor, dict]:
        r = r.float()
        l1 = ray_l1_loss(r, b["ray_target"], b["ray_l1"])
        metrics = {"ray_l1": float(l1.detach())}
        loss = l1
        pairs = b.get("pair_rays")
        if self.data.num_pairs > 0 and pairs is not None and pairs.shape[1] > 0:
            pair = ray_pair_loss(b["medial"], b["ray_index"], b["ray_dirs"], r, pairs,
                                 weight=self.data.pair_scale, cap=self.data.pair_cap)
            loss = loss + self.data.pair_weight * pair
            metrics["ray_pair"] = float(pair.detach())
        return loss, metrics


class SkeletonTask:
    kind = "skeleton"

    def __init__(self, data: SkeletonData, *, device, context: dict | None = None):
        self.data = data
        self.device = device
        self.edm = EDMSettings(p_mean=data.p_mean, p_std=data.p_std,
                               sigma_data=float((context or {}).get("sigma_data", 1.0)))

    def dataset_options(self) -> dict:
        return {"num_medial": self.data.num_medial}

    def optimizer_groups(self, model) -> dict[str, list]:
        return {"main": [p for p in model.parameters() if p.requires_grad]}

    def targets(self, batch: dict) -> tuple[torch.Tensor, dict]:
        b = _move(batch, self.device)
        return b["medial"] * self.data.scale, {"category": b["category_index"]}

    def loss(self, model, batch, step, generator):
        x, cond = self.targets(batch)
        per = edm_loss(model, x, self.edm, generator=generator, **cond)
        loss = per.mean()
        return loss, {"edm": float(loss.detach())}, "main"


class LatentTask:
    """Latent diffusion with a frozen autoencoder encoder (``context['autoencoder']``)."""

    kind = "latent"

    def __init__(self, data: LatentData, *, device, context: dict | None = None):
        self.data = data
        self.device = device
        ctx = context or {}
        self.autoencoder = ctx.get("autoencoder")
        if self.autoencoder is None:
            raise UserError("training the latent diffusion needs a trained autoencoder (--autoencoder RUN)")
        for p in self.autoencoder.parameters():
            p.requires_grad_(False)
        self.edm = EDMSettings(p_mean=data.p_mean, p_std=data.p_std, sigma_data=float(ctx.get("sigma_data", 1.0)))

    def dataset_options(self) -> dict:
        return {"num_medial": self.data.num_medial, "num_surface": self.data.num_surface}

    def optimizer_groups(self, model) -> dict[str, list]:
        vae = set(id(p) for p in model.latent_encoder.parameters())
        groups = {"main": [p for p in model.parameters() if id(p) not in vae]}
        if self.data.vae_steps > 0:
            groups["vae"] = list(model.latent_encoder.parameters())
        return groups

    @torch.no_grad()
    def encode(self, batch: dict) -> tuple[torch.Tensor, dict]:
        b = _move(batch, self.device)
        z = self.autoencoder.encode(b["surface"], b["medial"]).float()
        return z, b

    def loss(self, model, batch, step, generator):
        z, b = self.encode(batch)
        vae = unwrap(model).latent_encoder
        if step < self.data.vae_steps:
            loss = vae.loss(z, generator)
            return loss, {"vae": float(loss.detach())}, "vae"
        with torch.no_grad():
            mean, logvar = vae.encode(z)
            x0 = vae.sample(mean, logvar, generator)
        per = edm_loss(model, x0, self.edm, generator=generator, category=b["category_index"], skeleton=b["medial"])
        loss = per.mean()
        return loss, {"edm": float(loss.detach())}, "main"


TASKS = {"autoencoder": AutoencoderTask, "skeleton": SkeletonTask, "latent": LatentTask}


def data_to_dict(d) -> dict:
    out = asdict(d)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}
