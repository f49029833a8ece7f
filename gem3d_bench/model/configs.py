"""Hyper-parameters of the three GEM3D networks: frozen dataclasses, the ``paper`` and ``tiny`` presets.

Where the paper and the released training code disagree, the **released** value is the default (so that the
released checkpoints load into ``paper``) and the paper's value is reachable through an override:

* diffusion feature width: released 512 (8 heads x 64); the paper says 256-d features
  (``{"width": 256}``).
* autoencoder encoder: the paper describes cross-attention blocks; the released class also builds 24
  self-attention layers that its forward pass never calls: they are not built here at all.
* latent diffusion skeleton conditioning: the paper (section 3.3) adds the projected positional embedding
  of the medial points at the input of every block; the released code adds it once, before the first block
  (``{"skel_every_block": True}`` gives the paper's variant, same parameters).

This module imports no torch, so ``gem3d_bench.model`` stays cheap to import.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

from gem3d_bench.errors import UserError

KINDS = ("autoencoder", "skeleton", "latent", "skeleton_predictor")


def _check_int(cfg, name: str, low: int = 1) -> None:
    value = getattr(cfg, name)
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise UserError(f"{type(cfg).__name__}.{name} must be an int >= {low}, got {value!r}")


def _check_positive_float(cfg, name: str) -> None:
    value = getattr(cfg, name)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise UserError(f"{type(cfg).__name__}.{name} must be a positive number, got {value!r}")
    # frozen dataclass: normalise ints to float through object.__setattr__
    object.__setattr__(cfg, name, float(value))


class _ConfigMixin:
    def to_dict(self) -> dict[str, Any]:
        """Plain ``{field: value}``; ``network_config(kind, cfg.to_dict()) == cfg``."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class AutoencoderConfig(_ConfigMixin):
    """Skeletal-ray autoencoder (encoder of surface samples onto medial points + envelope decoder).

    width : latent width C per medial point (256), also the width of every attention layer.
    fourier_freqs : F frequencies 2^0..2^(F-1) per axis (Fourier basis (3, 3F), features 6F + 3).
    enc_depth : cross-attention + feed-forward pairs of the encoder (paper and released: 1).
    enc_heads, enc_dim_head : encoder cross-attention heads and per-head width (8 x 256 as released).
    enc_ff_mult : GEGLU hidden width = enc_ff_mult * width.
    dec_depth, dec_heads, dec_mlp_ratio : ViT blocks of the decoder (6 blocks, MLP 4x). Heads: the
        released decoder class builds 6 heads of width // 6 = 42 channels (252 in all; 12 heads of 21 give
        the same tensor shapes, so the checkpoint cannot tell them apart: the released code decides).
    ray_width : hidden width of the per-ray MLP (512; its 4th layer outputs ray_width - (width + 6F + 3)).
    drop_path : stochastic depth of the decoder's transformer blocks while training, rising linearly from 0
        (first block) to this rate (last block) as in the released training (timm ``drop_path_rate=0.1``);
        no parameters, a no-op in eval mode; 0 turns it off (the rule before).
    """

    width: int = 256
    fourier_freqs: int = 8
    enc_depth: int = 1
    enc_heads: int = 8
    enc_dim_head: int = 256
    enc_ff_mult: int = 4
    dec_depth: int = 6
    dec_heads: int = 6
    dec_mlp_ratio: int = 4
    ray_width: int = 512
    drop_path: float = 0.1

    def __post_init__(self):
        for name in ("width", "fourier_freqs", "enc_depth", "enc_heads", "enc_dim_head", "enc_ff_mult",
                     "dec_depth", "dec_heads", "dec_mlp_ratio", "ray_width"):
            _check_int(self, name)
        if isinstance(self.drop_path, bool) or not isinstance(self.drop_path, (int, float)) \
                or not 0.0 <= self.drop_path < 1.0:
            raise UserError(f"AutoencoderConfig.drop_path must be a number in [0, 1), got {self.drop_path!r}")
        object.__setattr__(self, "drop_path", float(self.drop_path))
        if self.dec_heads > self.width:
            raise UserError(f"AutoencoderConfig.dec_heads ({self.dec_heads}) must be <= width ({self.width})")
        ray_in = self.width + 6 * self.fourier_freqs + 3
        if self.ray_width <= ray_in:
            raise UserError(f"AutoencoderConfig.ray_width ({self.ray_width}) must exceed the ray-MLP input "
                            f"width + 6*fourier_freqs + 3 = {ray_in} (skip connection)")

    @property
    def ray_in(self) -> int:
        """Width of the per-ray MLP input: latent + direction Fourier features (+ raw direction)."""
        return self.width + 6 * self.fourier_freqs + 3


@dataclass(frozen=True)
class SkeletonConfig(_ConfigMixin):
    """Class-conditional EDM denoiser over skeleton points (B, N, 3).

    width : token width of the transformer blocks (released 512; the paper says 256).
    depth : number of BasicTransformerBlocks (24).
    heads : attention heads (8; per-head width = width // heads, must divide).
    ff_mult : GEGLU hidden width = ff_mult * width.
    noise_channels : channels of the EDM positional embedding of c_noise (256).
    fourier_freqs : frequencies of the point Fourier embedding (8).
    num_categories : rows of the category embedding (55 ShapeNet categories).
    sigma_data : EDM sigma_data of the preconditioning (released 1.0, not EDM's 0.5).
    """

    width: int = 512
    depth: int = 24
    heads: int = 8
    ff_mult: int = 4
    noise_channels: int = 256
    fourier_freqs: int = 8
    num_categories: int = 55
    sigma_data: float = 1.0

    def __post_init__(self):
        for name in ("width", "depth", "heads", "ff_mult", "fourier_freqs", "num_categories"):
            _check_int(self, name)
        _check_int(self, "noise_channels", low=2)
        if self.noise_channels % 2:
            raise UserError(f"{type(self).__name__}.noise_channels must be even, got {self.noise_channels}")
        if self.width % self.heads:
            raise UserError(f"{type(self).__name__}.width ({self.width}) must be divisible by heads "
                            f"({self.heads})")
        _check_positive_float(self, "sigma_data")


@dataclass(frozen=True)
class LatentConfig(SkeletonConfig):
    """Skeleton-conditioned EDM denoiser over per-medial-point latents (B, N, latent_dim).

    Same trunk fields as ``SkeletonConfig``, plus
    latent_dim : width Cz of the diffused latents = the autoencoder's latent width (256); the latent VAE
        (mean_fc, logvar_fc, proj_back) is latent_dim -> latent_dim.
    vae_kl_weight : weight of the KL term of the latent VAE's loss (released 0.01).
    skel_every_block : add ``skel_proj(point_embed(skeleton))`` before every block (paper) instead of once
        before the first (released, default).
    """

    latent_dim: int = 256
    vae_kl_weight: float = 0.01
    skel_every_block: bool = False

    def __post_init__(self):
        super().__post_init__()
        _check_int(self, "latent_dim")
        if not isinstance(self.skel_every_block, bool):
            raise UserError(f"LatentConfig.skel_every_block must be a bool, got {self.skel_every_block!r}")
        _check_positive_float(self, "vae_kl_weight")


@dataclass(frozen=True)
class SkeletonPredictorConfig(_ConfigMixin):
    """Surface points -> skeleton points (the released P2P-style predictor used for point-cloud reconstruction).

    width : token width (256); depth : PreNorm self-attention + GEGLU feed-forward pairs (6).
    heads, dim_head : self-attention heads and per-head width (12 x 64 as released).
    ff_mult : GEGLU hidden width = ff_mult * width (4). fourier_freqs : point Fourier frequencies (8).
    num_disps : displacements predicted per surface point (released 4; each in (-1, 1)).
    drop_path : stochastic-depth rate of every block while training (released 0.1; 0 at inference).
    aggregation : how the num_disps candidate skeleton points of a surface point become one at inference
        (released reconstruction: ``median``, torch's lower median; ``mean``; ``none`` keeps all of them).
    """

    width: int = 256
    depth: int = 6
    heads: int = 12
    dim_head: int = 64
    ff_mult: int = 4
    fourier_freqs: int = 8
    num_disps: int = 4
    drop_path: float = 0.1
    aggregation: str = "median"

    def __post_init__(self):
        for name in ("width", "depth", "heads", "dim_head", "ff_mult", "fourier_freqs", "num_disps"):
            _check_int(self, name)
        dp = self.drop_path
        if isinstance(dp, bool) or not isinstance(dp, (int, float)) or not 0.0 <= dp < 1.0:
            raise UserError(f"SkeletonPredictorConfig.drop_path must be a number in [0, 1), got {dp!r}")
        object.__setattr__(self, "drop_path", float(dp))
        if self.aggregation not in ("median", "mean", "none"):
            raise UserError(f"SkeletonPredictorConfig.aggregation must be median, mean or none, got "
                            f"{self.aggregation!r}")


CONFIG_CLASSES = {"autoencoder": AutoencoderConfig, "skeleton": SkeletonConfig, "latent": LatentConfig,
                  "skeleton_predictor": SkeletonPredictorConfig}

PRESETS: dict[str, dict[str, Any]] = {
    "autoencoder": {
        "paper": AutoencoderConfig(),
        # a few hundred thousand parameters: trains on 2 CPU cores in seconds
        "tiny": AutoencoderConfig(width=64, fourier_freqs=4, enc_heads=4, enc_dim_head=16, enc_ff_mult=2,
                                  dec_depth=2, dec_heads=4, dec_mlp_ratio=2, ray_width=128),
    },
    "skeleton": {
        "paper": SkeletonConfig(),
        "tiny": SkeletonConfig(width=64, depth=2, heads=4, ff_mult=2, noise_channels=32, fourier_freqs=4),
    },
    "latent": {
        "paper": LatentConfig(),
        "tiny": LatentConfig(width=64, depth=2, heads=4, ff_mult=2, noise_channels=32, fourier_freqs=4,
                             latent_dim=64),
    },
    "skeleton_predictor": {
        "paper": SkeletonPredictorConfig(),
        "tiny": SkeletonPredictorConfig(width=64, depth=2, heads=4, dim_head=16, ff_mult=2, fourier_freqs=4),
    },
}


def network_config(kind: str, config: "str | Mapping[str, Any] | AutoencoderConfig | SkeletonConfig"
                   = "paper"):
    """The config of network ``kind`` ("autoencoder" | "skeleton" | "latent").

    ``config`` is a preset name ("paper" | "tiny"), a config instance of the right class, or a dict of
    overrides of ``paper`` (of ``tiny`` if it holds ``"preset": "tiny"``). Unknown keys raise
    ``UserError`` (a ``ValueError``) naming them and the allowed keys.
    """
    if kind not in CONFIG_CLASSES:
        raise UserError(f"unknown network kind {kind!r}; expected one of {list(KINDS)}")
    cls = CONFIG_CLASSES[kind]
    presets = PRESETS[kind]
    if isinstance(config, str):
        if config not in presets:
            raise UserError(f"unknown {kind} preset {config!r}; expected one of {sorted(presets)}")
        return presets[config]
    if type(config) is cls:
        return config
    if not isinstance(config, Mapping):
        raise UserError(f"{kind} config must be a preset name, a dict or a {cls.__name__}, "
                        f"got {type(config).__name__}")
    overrides = dict(config)
    preset = overrides.pop("preset", "paper")
    if preset not in presets:
        raise UserError(f"unknown {kind} preset {preset!r}; expected one of {sorted(presets)}")
    allowed = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(overrides) - set(allowed))
    if unknown:
        raise UserError(f"unknown {kind} config keys {unknown}; allowed keys: {allowed + ['preset']}")
    return dataclasses.replace(presets[preset], **overrides)
