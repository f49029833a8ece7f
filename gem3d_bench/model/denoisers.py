"""The two EDM denoisers of GEM3D and the small latent VAE.

``SkeletonDiffusion``: D(x; sigma, category) over skeleton points (B, N, 3). ``LatentDiffusion``:
D(z; sigma, category, skeleton) over per-medial-point VAE samples (B, N, Cz), conditioned on the skeleton
through a Fourier embedding (top-level ``point_embed``) and ``model.skel_proj`` added to the tokens once
before the first block as released (before every block, as paper section 3.3 says, with
``skel_every_block``). Both wrap a ``DenoiserTrunk`` (``model.*``: ``proj_in``, 24
``transformer_blocks``, ``norm``, ``proj_out``, noise mapping ``map_layer0``/``map_layer1``) and apply the EDM
preconditioning inside ``forward``: D = c_skip * x + c_out * F(c_in * x, c_noise, ...).

``proj_out`` starts at zero as released (F = 0 at initialisation, so D starts as c_skip * x).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .configs import LatentConfig, SkeletonConfig
from .diffusion import precondition
from .layers import BasicTransformerBlock, FourierEmbed, PositionalEmbedding


class DenoiserTrunk(nn.Module):
    """x (B, N, in_dim), c_noise (B,), context (B, M, width)[, skel (B, N, width)] -> (B, N, out_dim).

    ``embed_points``: the input goes through ``point_embed`` (Fourier, for 3-D points) before ``proj_in``.
    ``skeleton_cond``: ``skel_proj(skel)`` is added to the tokens before the first block, or before every
    block with ``every_block``.
    """

    def __init__(self, cfg: SkeletonConfig, in_dim: int, out_dim: int, embed_points: bool, skeleton_cond: bool,
                 every_block: bool = False):
        super().__init__()
        self.every_block = every_block
        w = cfg.width
        if embed_points:
            self.point_embed = FourierEmbed(cfg.fourier_freqs, w)
            self.proj_in = nn.Linear(w, w, bias=False)
        else:
            self.point_embed = None
            self.proj_in = nn.Linear(in_dim, w, bias=False)
        self.skel_proj = nn.Linear(w, w) if skeleton_cond else None
        self.transformer_blocks = nn.ModuleList(
            [BasicTransformerBlock(w, cfg.heads, context_dim=w, ff_mult=cfg.ff_mult) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(w)
        self.proj_out = nn.Linear(w, out_dim, bias=False)
        nn.init.zeros_(self.proj_out.weight)
        self.map_noise = PositionalEmbedding(cfg.noise_channels)
        self.map_layer0 = nn.Linear(cfg.noise_channels, w)
        self.map_layer1 = nn.Linear(w, w)

    def noise_embedding(self, c_noise: torch.Tensor) -> torch.Tensor:
        """c_noise (B,) float32 -> emb (B, width): SiLU(map_layer1(SiLU(map_layer0(PosEmb(c_noise)))))."""
        return F.silu(self.map_layer1(F.silu(self.map_layer0(self.map_noise(c_noise)))))

    def forward(self, x: torch.Tensor, c_noise: torch.Tensor, context: torch.Tensor,
                skel: torch.Tensor | None = None) -> torch.Tensor:
        h = self.proj_in(self.point_embed(x) if self.point_embed is not None else x)
        emb = self.noise_embedding(c_noise)
        skel_tokens = None
        if self.skel_proj is not None:
            assert skel is not None, "a skeleton-conditioned trunk needs skel features"
            skel_tokens = self.skel_proj(skel)  # one projection, shared by every block that adds it
        for i, block in enumerate(self.transformer_blocks):
            if skel_tokens is not None and (i == 0 or self.every_block):
                h = h + skel_tokens
            h = block(h, emb, context)
        return self.proj_out(self.norm(h))


def _check_sigma_category(sigma: torch.Tensor, category: torch.Tensor, batch: int, num_categories: int):
    """Validates and returns sigma as (B,) float32 (a 0-d sigma is broadcast over the batch)."""
    if not isinstance(sigma, torch.Tensor) or not sigma.is_floating_point():
        raise ValueError(f"sigma must be a float tensor, got {getattr(sigma, 'dtype', type(sigma).__name__)}")
    if sigma.dim() == 0:
        sigma = sigma.expand(batch)
    if sigma.shape != (batch,):
        raise ValueError(f"sigma must have shape ({batch},), got {tuple(sigma.shape)}")
    if not isinstance(category, torch.Tensor) or category.shape != (batch,) or category.dtype != torch.int64:
        got = f"shape {tuple(category.shape)} dtype {category.dtype}" if isinstance(category, torch.Tensor) \
            else type(category).__name__
        raise ValueError(f"category must be a ({batch},) int64 tensor, got {got}")
    if bool(((category < 0) | (category >= num_categories)).any()):
        raise ValueError(f"category values must lie in [0, {num_categories}), got {category.tolist()}")
    return sigma.float()


def _check_tokens(name: str, x: torch.Tensor, dim: int) -> None:
    if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[-1] != dim or not x.is_floating_point():
        got = f"shape {tuple(x.shape)} dtype {x.dtype}" if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a (B, N, {dim}) float tensor, got {got}")


class SkeletonDiffusion(nn.Module):
    """Class-conditional EDM denoiser of skeleton points; ``build("skeleton")``.

    Attributes as released: ``model`` (DenoiserTrunk with ``point_embed``) and ``category_emb``
    (Embedding(num_categories, width), the one cross-attention context token). (The released checkpoint
    also holds an unused top-level ``point_embed``; it is not built.)
    """

    def __init__(self, cfg: SkeletonConfig):
        super().__init__()
        self.config = cfg
        self.sigma_data = cfg.sigma_data
        self.num_categories = cfg.num_categories
        self.model = DenoiserTrunk(cfg, 3, 3, embed_points=True, skeleton_cond=False)
        self.category_emb = nn.Embedding(cfg.num_categories, cfg.width)

    def forward(self, x: torch.Tensor, sigma: torch.Tensor, category: torch.Tensor) -> torch.Tensor:
        """x (B, N, 3) noisy points, sigma (B,) float32, category (B,) int64 -> D(x; sigma) (B, N, 3)."""
        _check_tokens("x", x, 3)
        sigma = _check_sigma_category(sigma, category, x.shape[0], self.num_categories)
        c_skip, c_out, c_in, c_noise = (c.view(-1, 1, 1) for c in precondition(sigma, self.sigma_data))
        context = self.category_emb(category).unsqueeze(1)
        f = self.model(c_in * x, c_noise.flatten(), context)
        return c_skip * x + c_out * f


class LatentVAE(nn.Module):
    """Small KL VAE over autoencoder latents (B, N, C): ``mean_fc``, ``logvar_fc`` and ``proj_back``.

    The latent diffusion runs on its samples; ``decode`` (= ``proj_back``) maps a sample back to an
    autoencoder latent.
    """

    def __init__(self, dim: int, kl_weight: float = 0.01):
        super().__init__()
        self.kl_weight = kl_weight
        self.mean_fc = nn.Linear(dim, dim)
        self.logvar_fc = nn.Linear(dim, dim)
        self.proj_back = nn.Linear(dim, dim)

    def encode(self, latents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """latents (B, N, C) float32 -> (mean, logvar), each (B, N, C) float32; logvar clamped to [-30, 20]
        as released (keeps exp(logvar) finite)."""
        return self.mean_fc(latents), self.logvar_fc(latents).clamp(-30.0, 20.0)

    @staticmethod
    def sample(mean: torch.Tensor, logvar: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """mean, logvar (B, N, C) -> z = mean + exp(logvar / 2) * eps, eps ~ N(0, I) drawn from ``generator``."""
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + torch.exp(0.5 * logvar) * eps

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, N, C) -> autoencoder latents (B, N, C) through ``proj_back``."""
        return self.proj_back(z)

    @staticmethod
    def kl(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
        """Scalar KL(N(mean, exp(logvar)) || N(0, I)), averaged over every element (batch, points, channels)."""
        return 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).mean()

    def loss(self, latents: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """latents (B, N, C) -> scalar mean ||latent - decode(sample)||_2 + kl_weight * KL (released rule)."""
        mean, logvar = self.encode(latents)
        recon = self.decode(self.sample(mean, logvar, generator))
        return (latents - recon).norm(dim=-1).mean() + self.kl_weight * self.kl(mean, logvar)


class LatentDiffusion(nn.Module):
    """Skeleton-conditioned EDM denoiser of per-medial-point latents; ``build("latent")``.

    Attributes as released: ``point_embed`` (Fourier embedding of the skeleton), ``model``
    (DenoiserTrunk with ``skel_proj``), ``category_emb`` and ``latent_encoder`` (LatentVAE).
    """

    def __init__(self, cfg: LatentConfig):
        super().__init__()
        self.config = cfg
        self.sigma_data = cfg.sigma_data
        self.num_categories = cfg.num_categories
        self.latent_dim = cfg.latent_dim
        self.point_embed = FourierEmbed(cfg.fourier_freqs, cfg.width)
        self.model = DenoiserTrunk(cfg, cfg.latent_dim, cfg.latent_dim, embed_points=False, skeleton_cond=True,
                                   every_block=cfg.skel_every_block)
        self.category_emb = nn.Embedding(cfg.num_categories, cfg.width)
        self.latent_encoder = LatentVAE(cfg.latent_dim, cfg.vae_kl_weight)

    def forward(self, z: torch.Tensor, sigma: torch.Tensor, category: torch.Tensor,
                skeleton: torch.Tensor) -> torch.Tensor:
        """z (B, N, Cz), sigma (B,) float32, category (B,) int64, skeleton (B, N, 3) -> D(z; sigma) (B, N, Cz)."""
        _check_tokens("z", z, self.latent_dim)
        _check_tokens("skeleton", skeleton, 3)
        if skeleton.shape[:2] != z.shape[:2]:
            raise ValueError(f"skeleton {tuple(skeleton.shape)} must have the (B, N) of z {tuple(z.shape)}")
        sigma = _check_sigma_category(sigma, category, z.shape[0], self.num_categories)
        c_skip, c_out, c_in, c_noise = (c.view(-1, 1, 1) for c in precondition(sigma, self.sigma_data))
        context = self.category_emb(category).unsqueeze(1)
        f = self.model(c_in * z, c_noise.flatten(), context, skel=self.point_embed(skeleton))
        return c_skip * z + c_out * f
