"""The skeletal-ray autoencoder: surface samples -> per-medial-point latents -> ray distances.

``SkeletalRayAutoencoder`` = ``MedialEncoder`` (Fourier point embedding + cross-attention from the medial
points to the surface samples) + ``EnvelopeDecoder`` (Fourier position embedding added to the latents, ViT
transformer over the medial set, per-ray MLP with a sigmoid). Module names follow the released checkpoint
(see ``released.py``); the released encoder's 24 never-called self-attention layers are not built.

Losses as released: ``ray_l1_loss`` (mean |r_hat - r| over the selected rays) and ``ray_pair_loss``
(capped squared distance between the end points of ray pairs that reach the same surface point).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .configs import AutoencoderConfig
from .layers import FeedForward, FourierEmbed, PackedAttention, PreNorm, ViTBlock, fourier_basis, fourier_features


def _check_points(name: str, x: torch.Tensor, batch: int | None = None) -> None:
    if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[-1] != 3 or not x.is_floating_point():
        got = f"shape {tuple(x.shape)} dtype {x.dtype}" if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a (B, N, 3) float tensor, got {got}")
    if batch is not None and x.shape[0] != batch:
        raise ValueError(f"{name} has batch size {x.shape[0]}, expected {batch}")


def _check_rays(ray_index: torch.Tensor, ray_dirs: torch.Tensor, batch: int, num_points: int) -> None:
    if ray_index.dim() != 2 or ray_index.dtype != torch.int64:
        raise ValueError(f"ray_index must be a (B, Q) int64 tensor, got shape {tuple(ray_index.shape)} "
                         f"dtype {ray_index.dtype}")
    if ray_dirs.shape != (*ray_index.shape, 3) or not ray_dirs.is_floating_point():
        raise ValueError(f"ray_dirs must be (B, Q, 3) float matching ray_index {tuple(ray_index.shape)}, "
                         f"got shape {tuple(ray_dirs.shape)} dtype {ray_dirs.dtype}")
    if ray_index.shape[0] != batch:
        raise ValueError(f"ray_index has batch size {ray_index.shape[0]}, expected {batch}")
    # one host sync: an out-of-range gather would be a device-side assert on CUDA
    if ray_index.numel() and bool(((ray_index < 0) | (ray_index >= num_points)).any()):
        raise ValueError(f"ray_index values must lie in [0, {num_points}), got range "
                         f"[{int(ray_index.min())}, {int(ray_index.max())}]")


class MedialEncoder(nn.Module):
    """surface (B, K, 3), medial (B, N, 3) float32 -> latents (B, N, width) float32.

    Queries are the embedded medial points, context the embedded surface points; enc_depth pairs of
    PreNorm cross-attention and PreNorm GEGLU feed-forward with residuals. No self-attention among the
    medial points, so each latent depends only on its own medial point and the surface.
    """

    def __init__(self, cfg: AutoencoderConfig):
        super().__init__()
        w = cfg.width
        self.point_embed = FourierEmbed(cfg.fourier_freqs, w)
        blocks = []
        for _ in range(cfg.enc_depth):
            blocks.append(PreNorm(w, PackedAttention(w, w, cfg.enc_heads, cfg.enc_dim_head), context_dim=w))
            blocks.append(PreNorm(w, FeedForward(w, cfg.enc_ff_mult)))
        self.cross_attend_blocks = nn.ModuleList(blocks)

    def forward(self, surface: torch.Tensor, medial: torch.Tensor) -> torch.Tensor:
        _check_points("surface", surface)
        _check_points("medial", medial, surface.shape[0])
        context = self.point_embed(surface)
        x = self.point_embed(medial)
        for i in range(0, len(self.cross_attend_blocks), 2):
            x = self.cross_attend_blocks[i](x, context) + x
            x = self.cross_attend_blocks[i + 1](x) + x
        return x


def drop_path(x: torch.Tensor, rate: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Stochastic depth of one residual branch: x (B, ...) float -> (B, ...), each sample's branch dropped
    with probability ``rate`` and the kept ones scaled by 1 / (1 − rate) (timm's ``drop_path``).

    generator : the randomness (None: torch's global generator); must live on x's device
    """
    if rate <= 0.0:
        return x
    keep = 1.0 - rate
    u = torch.rand((x.shape[0],) + (1,) * (x.dim() - 1), generator=generator, device=x.device, dtype=x.dtype)
    return x * (u < keep).to(x.dtype) / keep


class DecoderTransformer(nn.Module):
    """x (B, N, width) -> (B, N, width): ``blocks`` (ViT) then the final LayerNorm ``norm`` (eps 1e-6 as
    released). In training mode block i drops its two residual branches per sample with probability
    ``rates[i]`` (stochastic depth: ``linspace(0, drop_path, depth)``, as the released training's timm blocks);
    in eval mode (and with ``drop_path=0``) it is the plain block."""

    def __init__(self, width: int, depth: int, heads: int, mlp_ratio: int, drop_path: float = 0.0):
        super().__init__()
        self.blocks = nn.ModuleList([ViTBlock(width, heads, mlp_ratio, eps=1e-6) for _ in range(depth)])
        self.norm = nn.LayerNorm(width, eps=1e-6)
        self.rates = [drop_path * i / (depth - 1) for i in range(depth)] if depth > 1 else [0.0] * depth

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        for block, rate in zip(self.blocks, self.rates):
            if not self.training or rate <= 0.0:
                x = block(x)
                continue
            x = x + drop_path(block.attn(block.norm1(x)), rate, generator)
            x = x + drop_path(block.mlp(block.norm2(x)), rate, generator)
        return self.norm(x)


class RayMLP(nn.Module):
    """feats (..., width), dirs (..., 3) -> logits (...,): DeepSDF-style MLP.

    Input (released order) ``cat(dir, sin(dir B), cos(dir B), feat)`` of width ray_in; l1..l3 (ray_width), l4 (ray_width - ray_in), skip concat of the ray_in-wide input, l5..l7, l_out (1);
    ReLU between layers. The released layers use weight norm; here they are plain Linear (folded at load).
    """

    def __init__(self, cfg: AutoencoderConfig):
        super().__init__()
        h, d_in = cfg.ray_width, cfg.ray_in
        self.register_buffer("basis", fourier_basis(cfg.fourier_freqs))
        self.l1 = nn.Linear(d_in, h)
        self.l2 = nn.Linear(h, h)
        self.l3 = nn.Linear(h, h)
        self.l4 = nn.Linear(h, h - d_in)
        self.l5 = nn.Linear(h, h)
        self.l6 = nn.Linear(h, h)
        self.l7 = nn.Linear(h, h)
        self.l_out = nn.Linear(h, 1)

    def forward(self, feats: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        inp = torch.cat([fourier_features(dirs, self.basis, raw_first=True), feats], dim=-1)
        x = inp
        for layer in (self.l1, self.l2, self.l3, self.l4):
            x = F.relu(layer(x))
        x = torch.cat([x, inp], dim=-1)
        for layer in (self.l5, self.l6, self.l7):
            x = F.relu(layer(x))
        return self.l_out(x).squeeze(-1)


class EnvelopeDecoder(nn.Module):
    """Medial points + latents -> ray distances r in (0, 1) from each medial point along given directions."""

    def __init__(self, cfg: AutoencoderConfig):
        super().__init__()
        self.width = cfg.width
        self.register_buffer("basis", fourier_basis(cfg.fourier_freqs))
        self.embed = nn.Sequential(nn.Linear(6 * cfg.fourier_freqs + 3, cfg.width))
        self.transformer = DecoderTransformer(cfg.width, cfg.dec_depth, cfg.dec_heads, cfg.dec_mlp_ratio,
                                              cfg.drop_path)
        self.fc = RayMLP(cfg)

    def contextualize(self, medial: torch.Tensor, latents: torch.Tensor,
                      generator: torch.Generator | None = None) -> torch.Tensor:
        """medial (B, N, 3), latents (B, N, C) float32 -> feats (B, N, C): + Fourier pos-emb, transformer
        (``generator``: its stochastic depth in training mode)."""
        _check_points("medial", medial)
        if latents.dim() != 3 or latents.shape[:2] != medial.shape[:2] or latents.shape[2] != self.width:
            raise ValueError(f"latents must be (B, N, {self.width}) matching medial {tuple(medial.shape)}, "
                             f"got {tuple(latents.shape)}")
        x = latents + self.embed(fourier_features(medial, self.basis, raw_first=True))
        return self.transformer(x, generator)

    def radius(self, feats: torch.Tensor, ray_index: torch.Tensor, ray_dirs: torch.Tensor) -> torch.Tensor:
        """feats (B, N, C), ray_index (B, Q) int64 in [0, N), ray_dirs (B, Q, 3) unit -> r (B, Q) in (0, 1)."""
        if feats.dim() != 3 or feats.shape[2] != self.width:
            raise ValueError(f"feats must be (B, N, {self.width}), got {tuple(feats.shape)}")
        _check_rays(ray_index, ray_dirs, feats.shape[0], feats.shape[1])
        picked = torch.gather(feats, 1, ray_index.unsqueeze(-1).expand(-1, -1, feats.shape[2]))
        return torch.sigmoid(self.fc(picked, ray_dirs))

    def forward(self, medial: torch.Tensor, latents: torch.Tensor, ray_index: torch.Tensor,
                ray_dirs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """medial (B, N, 3), latents (B, N, C), ray_index (B, Q) int64, ray_dirs (B, Q, 3) -> r (B, Q)."""
        return self.radius(self.contextualize(medial, latents, generator), ray_index, ray_dirs)


class SkeletalRayAutoencoder(nn.Module):
    """``encoder`` (MedialEncoder) + ``decoder`` (EnvelopeDecoder); ``build("autoencoder")``."""

    def __init__(self, cfg: AutoencoderConfig):
        super().__init__()
        self.config = cfg
        self.encoder = MedialEncoder(cfg)
        self.decoder = EnvelopeDecoder(cfg)

    def encode(self, surface: torch.Tensor, medial: torch.Tensor) -> torch.Tensor:
        """surface (B, K, 3), medial (B, N, 3) float32 -> latents (B, N, C) float32."""
        return self.encoder(surface, medial)

    def forward(self, surface: torch.Tensor, medial: torch.Tensor, ray_index: torch.Tensor,
                ray_dirs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """surface (B, K, 3), medial (B, N, 3), ray_index (B, Q) int64, ray_dirs (B, Q, 3) -> r (B, Q) in (0, 1).

        generator : randomness of the decoder's stochastic depth in training mode (None: torch's global one)
        """
        return self.decoder(medial, self.encode(surface, medial), ray_index, ray_dirs, generator)


def ray_l1_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """pred, target (B, R) float32, mask (B, R) bool or None -> scalar mean |pred - target| over the mask.

    An empty mask gives 0 (connected to ``pred`` so that backward still works).
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} must have the same shape")
    err = (pred - target).abs()
    if mask is None:
        return err.mean()
    if mask.shape != pred.shape or mask.dtype != torch.bool:
        raise ValueError(f"mask must be a bool tensor of shape {tuple(pred.shape)}, got shape "
                         f"{tuple(mask.shape)} dtype {mask.dtype}")
    count = mask.sum()
    return (err * mask).sum() / count.clamp(min=1)


def ray_end_points(medial: torch.Tensor, ray_index: torch.Tensor, ray_dirs: torch.Tensor,
                   r: torch.Tensor) -> torch.Tensor:
    """medial (B, M, 3), ray_index (B, R) int64, ray_dirs (B, R, 3), r (B, R) -> points (B, R, 3)."""
    origins = torch.gather(medial, 1, ray_index.unsqueeze(-1).expand(-1, -1, 3))
    return origins + r.unsqueeze(-1) * ray_dirs


def ray_pair_loss(medial: torch.Tensor, ray_index: torch.Tensor, ray_dirs: torch.Tensor, r: torch.Tensor,
                  pair_rays: torch.Tensor, weight: float = 200.0, cap: float = 0.005) -> torch.Tensor:
    """Released pair term: per shape min(weight * mean_pairs ||p1 - p2||^2, cap), averaged over the batch.

    medial (B, M, 3), ray_index (B, R) int64, ray_dirs (B, R, 3), r (B, R) predicted distances,
    pair_rays (B, P, 2) int64 positions in the ray list, pairs of rays that reach one surface point from two
    medial points. P == 0 gives 0.
    """
    if pair_rays.dim() != 3 or pair_rays.shape[-1] != 2 or pair_rays.dtype != torch.int64:
        raise ValueError(f"pair_rays must be a (B, P, 2) int64 tensor, got shape {tuple(pair_rays.shape)} "
                         f"dtype {pair_rays.dtype}")
    if pair_rays.shape[0] != r.shape[0]:
        raise ValueError(f"pair_rays batch {pair_rays.shape[0]} != r batch {r.shape[0]}")
    if pair_rays.shape[1] == 0:
        return r.sum() * 0.0
    ends = ray_end_points(medial, ray_index, ray_dirs, r)
    p1 = torch.gather(ends, 1, pair_rays[..., 0:1].expand(-1, -1, 3))
    p2 = torch.gather(ends, 1, pair_rays[..., 1:2].expand(-1, -1, 3))
    per_shape = weight * ((p1 - p2) ** 2).sum(-1).mean(dim=1)
    return torch.clamp(per_shape, max=cap).mean()
