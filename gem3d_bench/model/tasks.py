"""What each network trains on: data options and the loss of one batch.

One data dataclass and one task class per network kind (the registry of :mod:`.kinds` pairs them with the
network config and the presets), used by the one training loop in :mod:`.training`. A task answers what the
loop would otherwise branch on the kind for: whether it needs an autoencoder (``needs_autoencoder``), uses
the category vocabulary (``conditional``), leaves parameters without gradient in some steps
(``unused_parameters``, for DDP), which parameter groups it optimises and at which learning rate
(``optimizer_groups``, ``group_lr``).

* ``autoencoder`` — L1 on sampled rays and the pair rays + the ray-pair consistency term (released rule,
  ``train_skeleton_autoencoder.py``: ``mean|r̂ − r| + min(200 · mean‖p₁ − p₂‖², 0.005)``, the mean of the L1
  term over the sampled and the pair rays; ``l1_pairs=false``: over the sampled rays only, the rule before).
  A pair term at its cap gives no gradient: :meth:`AutoencoderTask.watch` says so when it stays there.
* ``skeleton`` — EDM loss on medial point sets (released: 1024 FPS points scaled ×2).
* ``latent`` — first a short fit of the small KL-VAE on frozen autoencoder latents (released:
  ``‖z − ẑ‖ + 0.01·KL``), then the EDM loss on VAE samples conditioned on the skeleton.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import ClassVar

import torch

from ..errors import UserError
from .data import CHOICES, DEFAULTS as DATASET_OPTIONS
from .autoencoder import ray_l1_loss, ray_pair_loss
from .checkpoints import unwrap
from .diffusion import EDMSettings, edm_loss
from .targets import TARGET_EPS


@dataclass(frozen=True)
class AutoencoderData:
    """Data and loss options of the autoencoder (released defaults)."""

    kind: ClassVar[str] = "autoencoder"
    split: str = "train"
    categories: tuple[str, ...] = ()
    min_coverage: float | None = None  # skip shapes whose visibility_coverage is below this (None: keep all)
    num_medial: int = 512
    num_surface: int = 2048
    num_rays: int = 10_000
    num_pairs: int = 1000  # ray pairs per shape for the consistency term (0 = off)
    # the encoder's input: fresh (released: num_surface draws with replacement from dense_points every step)
    # | stored (surface_source: surface = the stored FPS points, dense = a random subset of dense_points)
    encoder_input: str = "fresh"
    surface_source: str = "surface"
    ray_clamp: str = "patch"  # patch (released: the stored ray_clamp column) | own (ray_quantile of own hits)
    ray_quantile: float = 0.99  # the own rule's quantile
    ray_weights: str = "released"  # released (1 on-surface, 0.1 clamped hits and misses) | hits (1 every hit)
    pair_draw: str = "replacement"  # replacement (released) | distinct
    l1_pairs: bool = True  # the L1 term also over the pair rays (released)
    pair_scale: float = 200.0
    pair_cap: float = 0.005
    pair_weight: float = 1.0
    pair_cap_warn_steps: int = 200  # warn when the pair term sits at its cap this many steps in a row (0 = never)
    # warn when the median predicted radius stays below the smallest target (TARGET_EPS) this many steps in a
    # row (0 = never): the decoder's sigmoid is then saturated and, under Adam, does not come back
    collapse_warn_steps: int = 20

    def __post_init__(self):
        if min(self.num_medial, self.num_surface, self.num_rays) < 1 or self.num_pairs < 0:
            raise ValueError(f"point/ray counts must be >= 1 (num_pairs >= 0), got {self}")
        for name in ("encoder_input", "surface_source", "ray_clamp", "ray_weights", "pair_draw"):
            if getattr(self, name) not in CHOICES[name]:
                raise ValueError(f"{name} must be one of {list(CHOICES[name])}, got {getattr(self, name)!r}")
        if self.pair_cap_warn_steps < 0:
            raise ValueError(f"pair_cap_warn_steps must be >= 0, got {self.pair_cap_warn_steps}")
        if self.collapse_warn_steps < 0:
            raise ValueError(f"collapse_warn_steps must be >= 0, got {self.collapse_warn_steps}")


@dataclass(frozen=True)
class SkeletonData:
    """Data and loss options of the skeleton diffusion (released defaults)."""

    kind: ClassVar[str] = "skeleton"
    split: str = "train"
    categories: tuple[str, ...] = ()
    min_coverage: float | None = None  # skip shapes whose visibility_coverage is below this (None: keep all)
    num_medial: int = 1024  # released: trains on 1024 FPS points, samples 2048
    medial_sampling: str = "fps"  # fps (released) | random (a random subset of the converged set)
    scale: float = 2.0  # released: skeletons ×2 (3DILG scale) during training, ÷2 after sampling
    p_mean: float = -1.2
    p_std: float = 1.2

    def __post_init__(self):
        if self.num_medial < 1 or self.scale <= 0:
            raise ValueError(f"num_medial must be >= 1 and scale > 0, got {self.num_medial}, {self.scale}")
        if self.medial_sampling not in ("fps", "random"):
            raise ValueError(f"medial_sampling must be fps or random, got {self.medial_sampling!r}")


@dataclass(frozen=True)
class LatentData:
    """Data and loss options of the latent diffusion and its latent-VAE fit (released defaults)."""

    kind: ClassVar[str] = "latent"
    split: str = "train"
    categories: tuple[str, ...] = ()
    min_coverage: float | None = None  # skip shapes whose visibility_coverage is below this (None: keep all)
    num_medial: int = 512  # released train_ldm_latents.py: 512 FPS medial points (--num_skel_samples, --use_fps)
    num_surface: int = 4096  # released: --point_cloud_size 4096 (bash_scripts/train_ldm_latents.sh)
    surface_source: str = "dense"  # surface (stored FPS points) | dense (random subset of dense_points)
    p_mean: float = -1.2
    p_std: float = 1.2
    vae_steps: int = 2000  # steps of the latent-VAE fit before the diffusion steps
    vae_lr: float = 1e-4  # the KL weight is the network's (LatentConfig.vae_kl_weight)

    def __post_init__(self):
        if self.num_medial < 1 or self.num_surface < 1 or self.vae_steps < 0:
            raise ValueError(f"num_medial/num_surface must be >= 1 and vae_steps >= 0, got {self}")
        if self.surface_source not in ("surface", "dense"):
            raise ValueError(f"surface_source must be surface or dense, got {self.surface_source!r}")
        if not self.vae_lr > 0:
            raise ValueError(f"vae_lr must be > 0, got {self.vae_lr}")


def dataset_options(data) -> dict:
    """The :class:`~.data.ShapeDataset` options a data dataclass carries (every one it has a field for)."""
    return {k: getattr(data, k) for k in DATASET_OPTIONS[data.kind] if hasattr(data, k)}


def _move(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


class Task:
    """What the loop asks a network kind (see the module docstring); subclasses set the class attributes."""

    kind: ClassVar[str] = ""
    needs_autoencoder: ClassVar[bool] = False  # trains on a frozen autoencoder's latents (``--autoencoder``)
    conditional: ClassVar[bool] = False  # items carry ``category_index`` of the category vocabulary
    unused_parameters: ClassVar[bool] = False  # some steps leave parameters without gradient (DDP must know)

    def __init__(self, data, *, device, context: dict | None = None):
        self.data = data
        self.device = device

    def dataset_options(self) -> dict:
        """Keyword options of :class:`~.data.ShapeDataset` for this task (all from the data dataclass)."""
        return dataset_options(self.data)

    def optimizer_groups(self, model) -> dict[str, list]:
        """Parameters of each optimiser, by name; ``main`` follows the learning-rate schedule."""
        return {"main": [p for p in model.parameters() if p.requires_grad]}

    def group_lr(self, name: str, scheduled: float) -> float:
        """The learning rate of optimiser ``name`` in a step whose scheduled rate is ``scheduled``."""
        return scheduled

    def watch(self, step: int, metrics: dict) -> str | None:
        """A warning for the training log after optimiser step ``step`` (1-based), or None."""
        return None

    @staticmethod
    def check_autoencoder(ae_network: dict, network) -> None:
        """UserError when the autoencoder of ``ae_network`` (its run config's network table) does not fit."""


class AutoencoderTask(Task):
    kind = "autoencoder"

    def __init__(self, data, *, device, context: dict | None = None):
        super().__init__(data, device=device)
        self.capped_steps = 0  # consecutive steps with the pair term at its cap (this process, this call)
        self.collapsed_steps = 0  # consecutive steps with the median predicted radius below TARGET_EPS

    def loss(self, model, batch: dict, step: int, generator: torch.Generator) -> tuple[torch.Tensor, dict, str]:
        """Returns (loss, float metrics, optimiser name); ``generator`` drives the decoder's stochastic depth."""
        b = _move(batch, self.device)
        r = model(b["surface"], b["medial"], b["ray_index"], b["ray_dirs"], generator=generator)  # (B, R)
        return self.loss_from_radii(r, b) + ("main",)

    def watch(self, step: int, metrics: dict) -> str | None:
        """Warnings for the training log after step ``step``, joined by "; " (or None).

        * the pair term at its cap ``pair_cap_warn_steps`` steps in a row (every shape of the batch capped: the
          term then gives no gradient);
        * the median predicted radius below the smallest target (``TARGET_EPS``) ``collapse_warn_steps`` steps
          in a row: the decoder's output sigmoid is saturated, its gradient is far below Adam's epsilon and
          the radii do not come back (seen with a learning rate too large for the data: lower ``train.lr``).

        Each warns once per such run of steps.
        """
        out = []
        n = self.data.pair_cap_warn_steps
        at_cap = "ray_pair" in metrics and metrics["ray_pair"] >= self.data.pair_cap * (1 - 1e-6)
        self.capped_steps = self.capped_steps + 1 if at_cap else 0
        if n > 0 and self.capped_steps == n:
            out.append(f"the ray-pair term has been at its cap data.pair_cap={self.data.pair_cap:g} for {n} steps "
                       f"in a row (up to step {step}): it gives no gradient while there (check the ray pairs, or "
                       "raise data.pair_cap)")
        n = self.data.collapse_warn_steps
        low = "radius_median" in metrics and metrics["radius_median"] < TARGET_EPS
        self.collapsed_steps = self.collapsed_steps + 1 if low else 0
        if n > 0 and self.collapsed_steps == n:
            out.append(f"the predicted radii have collapsed: their median has been below {TARGET_EPS:g} (the "
                       f"smallest target) for {n} steps in a row (up to step {step}, median "
                       f"{metrics['radius_median']:.3g}); the decoder's sigmoid is saturated and will not recover "
                       "(lower train.lr and train again)")
        return "; ".join(out) if out else None

    def loss_from_radii(self, r: torch.Tensor, b: dict) -> tuple[torch.Tensor, dict]:
        r = r.float()
        l1 = ray_l1_loss(r, b["ray_target"], b["ray_l1"])
        # the median radius over the L1 rays: the collapse watch (see watch)
        on = r.detach()[b["ray_l1"]]
        metrics = {"ray_l1": float(l1.detach()), "radius_median": float((on if on.numel() else r.detach()).median())}
        loss = l1
        pairs = b.get("pair_rays")
        if self.data.num_pairs > 0 and pairs is not None and pairs.shape[1] > 0:
            pair = ray_pair_loss(b["medial"], b["ray_index"], b["ray_dirs"], r, pairs,
                                 weight=self.data.pair_scale, cap=self.data.pair_cap)
            loss = loss + self.data.pair_weight * pair
            metrics["ray_pair"] = float(pair.detach())
        return loss, metrics


class SkeletonTask(Task):
    kind = "skeleton"
    conditional = True

    def __init__(self, data: SkeletonData, *, device, context: dict | None = None):
        super().__init__(data, device=device)
        self.edm = EDMSettings(p_mean=data.p_mean, p_std=data.p_std,
                               sigma_data=float((context or {}).get("sigma_data", 1.0)))

    def targets(self, batch: dict) -> tuple[torch.Tensor, dict]:
        b = _move(batch, self.device)
        return b["medial"] * self.data.scale, {"category": b["category_index"]}

    def loss(self, model, batch, step, generator):
        x, cond = self.targets(batch)
        per = edm_loss(model, x, self.edm, generator=generator, **cond)
        loss = per.mean()
        return loss, {"edm": float(loss.detach())}, "main"


class LatentTask(Task):
    """Latent diffusion with a frozen autoencoder encoder (``context['autoencoder']``)."""

    kind = "latent"
    needs_autoencoder = True
    conditional = True
    unused_parameters = True  # VAE steps leave the denoiser without gradients, diffusion steps the VAE

    def __init__(self, data: LatentData, *, device, context: dict | None = None):
        super().__init__(data, device=device)
        ctx = context or {}
        self.autoencoder = ctx.get("autoencoder")
        if self.autoencoder is None:
            raise UserError("training the latent diffusion needs a trained autoencoder (--autoencoder RUN)")
        for p in self.autoencoder.parameters():
            p.requires_grad_(False)
        self.edm = EDMSettings(p_mean=data.p_mean, p_std=data.p_std, sigma_data=float(ctx.get("sigma_data", 1.0)))

    def optimizer_groups(self, model) -> dict[str, list]:
        vae = set(id(p) for p in model.latent_encoder.parameters())
        groups = {"main": [p for p in model.parameters() if id(p) not in vae]}
        if self.data.vae_steps > 0:
            groups["vae"] = list(model.latent_encoder.parameters())
        return groups

    def group_lr(self, name: str, scheduled: float) -> float:
        return self.data.vae_lr if name == "vae" else scheduled

    @staticmethod
    def check_autoencoder(ae_network: dict, network) -> None:
        have, want = ae_network.get("width"), getattr(network, "latent_dim", None)
        if have is not None and want is not None and int(have) != int(want):
            raise UserError(f"the autoencoder has latents of width {have}, the latent config expects {want} "
                            "(set network.latent_dim)")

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


def data_to_dict(d) -> dict:
    out = asdict(d)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def __getattr__(name: str):
    # DATA_CLASSES and TASKS (kind -> class) are views of the one registry in kinds.py
    if name in ("DATA_CLASSES", "TASKS"):
        from .kinds import KINDS

        return {k: (v.data if name == "DATA_CLASSES" else v.task) for k, v in KINDS.items()}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
