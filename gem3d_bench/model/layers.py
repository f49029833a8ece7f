"""Building blocks of the GEM3D networks, named as in the released code so that checkpoints map 1:1.

* ``fourier_basis`` / ``fourier_features`` / ``FourierEmbed``: 3DShape2VecSet-style point embedding.
* ``PackedAttention`` (``to_q``, ``to_kv``, ``to_out``), ``FeedForward`` (GEGLU, ``net.0``/``net.2``),
  ``PreNorm`` (``norm``, ``norm_context``, ``fn``): the autoencoder's encoder.
* ``ViTBlock`` (timm/BEiT layout: ``qkv`` without bias plus ``q_bias``/``v_bias``): the decoder transformer.
* ``Attention`` (``to_q``/``to_k``/``to_v``/``to_out.0``), ``GEGLUFeedForward`` (``net.0.proj``, ``net.2``),
  ``AdaLayerNorm``, ``BasicTransformerBlock``, ``PositionalEmbedding``: the diffusion denoisers.

All modules take float32 tensors; ``B`` batch, ``N`` query tokens, ``M`` context tokens.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def fourier_basis(freqs: int) -> torch.Tensor:
    """(3, 3*freqs) float32 block-diagonal basis: row a holds 2^k * pi (k < freqs) in columns a*freqs + k."""
    assert freqs >= 1
    scales = (2.0 ** torch.arange(freqs, dtype=torch.float64)) * math.pi
    basis = torch.zeros(3, 3 * freqs, dtype=torch.float64)
    for axis in range(3):
        basis[axis, axis * freqs:(axis + 1) * freqs] = scales
    return basis.float()


def fourier_features(x: torch.Tensor, basis: torch.Tensor, raw_first: bool = False) -> torch.Tensor:
    """x : (..., 3) float32, basis : (3, E) -> (..., 2E + 3) float32 ``cat(sin(xB), cos(xB), x)``.

    ``raw_first`` gives ``cat(x, sin(xB), cos(xB))``, the order of the released envelope decoder (its
    position embedding and its ray MLP), unlike the 3DShape2VecSet point embedding.
    """
    proj = x @ basis
    if raw_first:
        return torch.cat([x, proj.sin(), proj.cos()], dim=-1)
    return torch.cat([proj.sin(), proj.cos(), x], dim=-1)


class FourierEmbed(nn.Module):
    """points : (..., 3) float32 -> (..., out_dim): Fourier features (persistent buffer ``basis``) then ``mlp``."""

    def __init__(self, freqs: int, out_dim: int):
        super().__init__()
        self.register_buffer("basis", fourier_basis(freqs))
        self.mlp = nn.Linear(6 * freqs + 3, out_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if points.shape[-1] != 3:
            raise ValueError(f"FourierEmbed expects points (..., 3), got shape {tuple(points.shape)}")
        return self.mlp(fourier_features(points, self.basis))


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """(B, N, H*d) -> (B, H, N, d)."""
    b, n, hd = x.shape
    return x.view(b, n, heads, hd // heads).transpose(1, 2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, H, N, d) -> (B, N, H*d)."""
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int) -> torch.Tensor:
    """q : (B, N, H*d), k/v : (B, M, H*d) -> (B, N, H*d): softmax(q k^T / sqrt(d)) v per head."""
    out = F.scaled_dot_product_attention(_split_heads(q, heads), _split_heads(k, heads), _split_heads(v, heads))
    return _merge_heads(out)


class PackedAttention(nn.Module):
    """3DShape2VecSet attention: x (B, N, query_dim), context (B, M, context_dim) or None -> (B, N, query_dim).

    Keys and values come from one ``to_kv`` projection (chunked), no bias on q/kv; ``to_out`` has a bias.
    """

    def __init__(self, query_dim: int, context_dim: int | None = None, heads: int = 8, dim_head: int = 64):
        super().__init__()
        inner = heads * dim_head
        context_dim = query_dim if context_dim is None else context_dim
        self.heads = heads
        self.to_q = nn.Linear(query_dim, inner, bias=False)
        self.to_kv = nn.Linear(context_dim, 2 * inner, bias=False)
        self.to_out = nn.Linear(inner, query_dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        context = x if context is None else context
        k, v = self.to_kv(context).chunk(2, dim=-1)
        return self.to_out(_attend(self.to_q(x), k, v, self.heads))


class GEGLU(nn.Module):
    """(..., 2h) -> (..., h): first half times GELU(second half)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        value, gate = x.chunk(2, dim=-1)
        return value * F.gelu(gate)


class FeedForward(nn.Module):
    """(..., dim) -> (..., dim): ``net.0`` Linear(dim, 2*mult*dim), GEGLU, ``net.2`` Linear(mult*dim, dim)."""

    def __init__(self, dim: int, mult: int = 4):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, 2 * mult * dim), GEGLU(), nn.Linear(mult * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class PreNorm(nn.Module):
    """LayerNorm (``norm``) of x, and of the context (``norm_context``) when context_dim is given, then ``fn``."""

    def __init__(self, dim: int, fn: nn.Module, context_dim: int | None = None):
        super().__init__()
        self.fn = fn
        self.norm = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(context_dim) if context_dim is not None else None

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        x = self.norm(x)
        if self.norm_context is None:
            return self.fn(x)
        assert context is not None, "PreNorm with norm_context needs a context"
        return self.fn(x, self.norm_context(context))


class ViTAttention(nn.Module):
    """timm/BEiT self-attention: x (B, N, dim) -> (B, N, dim).

    ``qkv`` has no bias; learned ``q_bias`` and ``v_bias`` (k's bias is fixed at zero). Head width is
    dim // heads (21 for 256/12 as released), so the attention runs on heads * (dim // heads) channels.
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        inner = heads * (dim // heads)
        self.qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.q_bias = nn.Parameter(torch.zeros(inner))
        self.v_bias = nn.Parameter(torch.zeros(inner))
        self.proj = nn.Linear(inner, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        bias = torch.cat([self.q_bias, torch.zeros_like(self.v_bias), self.v_bias])
        q, k, v = F.linear(x, self.qkv.weight, bias).chunk(3, dim=-1)
        return self.proj(_attend(q, k, v, self.heads))


class ViTMlp(nn.Module):
    """(..., dim) -> (..., dim): ``fc1``, GELU, ``fc2``."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class ViTBlock(nn.Module):
    """Pre-norm transformer block: x (B, N, dim) -> (B, N, dim); x += attn(norm1 x); x += mlp(norm2 x).

    ``eps`` of the LayerNorms: the released decoder uses 1e-6.
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: int = 4, eps: float = 1e-6):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = ViTAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = ViTMlp(dim, mlp_ratio * dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class Attention(nn.Module):
    """diffusers-style attention: x (B, N, dim), context (B, M, context_dim) or None -> (B, N, dim).

    ``to_q``/``to_k``/``to_v`` without bias, ``to_out.0`` with bias (``to_out`` is a Sequential as released).
    """

    def __init__(self, dim: int, heads: int, context_dim: int | None = None):
        super().__init__()
        assert dim % heads == 0
        context_dim = dim if context_dim is None else context_dim
        self.heads = heads
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_k = nn.Linear(context_dim, dim, bias=False)
        self.to_v = nn.Linear(context_dim, dim, bias=False)
        self.to_out = nn.Sequential(nn.Linear(dim, dim))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        context = x if context is None else context
        return self.to_out(_attend(self.to_q(x), self.to_k(context), self.to_v(context), self.heads))


class GEGLUProj(nn.Module):
    """(..., dim) -> (..., hidden): ``proj`` Linear(dim, 2*hidden) then value * GELU(gate)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.proj = nn.Linear(dim, 2 * hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        value, gate = self.proj(x).chunk(2, dim=-1)
        return value * F.gelu(gate)


class GEGLUFeedForward(nn.Module):
    """(..., dim) -> (..., dim): ``net.0`` GEGLUProj, ``net.1`` (dropout slot, identity), ``net.2`` Linear."""

    def __init__(self, dim: int, mult: int = 4):
        super().__init__()
        self.net = nn.Sequential(GEGLUProj(dim, mult * dim), nn.Identity(), nn.Linear(mult * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class AdaLayerNorm(nn.Module):
    """x (B, N, dim), emb (B, dim) -> (B, N, dim): LayerNorm(x) * (1 + scale) + shift.

    ``scale, shift = linear(emb).chunk(2)``; the LayerNorm has no affine parameters. As released, no
    further SiLU here: ``emb`` already ends in the SiLU of the noise mapping.
    """

    def __init__(self, dim: int):
        super().__init__()
        self.linear = nn.Linear(dim, 2 * dim)
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        scale, shift = self.linear(emb).unsqueeze(1).chunk(2, dim=-1)
        return self.norm(x) * (1 + scale) + shift


class BasicTransformerBlock(nn.Module):
    """x (B, N, dim), emb (B, dim), context (B, M, context_dim) -> (B, N, dim).

    AdaLN self-attention (``attn1``), AdaLN cross-attention to the context (``attn2``), AdaLN GEGLU
    feed-forward (``ff``), each with a residual.
    """

    def __init__(self, dim: int, heads: int, context_dim: int, ff_mult: int = 4):
        super().__init__()
        self.attn1 = Attention(dim, heads)
        self.ff = GEGLUFeedForward(dim, ff_mult)
        self.attn2 = Attention(dim, heads, context_dim)
        self.norm1 = AdaLayerNorm(dim)
        self.norm2 = AdaLayerNorm(dim)
        self.norm3 = AdaLayerNorm(dim)

    def forward(self, x: torch.Tensor, emb: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        x = x + self.attn1(self.norm1(x, emb))
        x = x + self.attn2(self.norm2(x, emb), context)
        return x + self.ff(self.norm3(x, emb))


class PositionalEmbedding(nn.Module):
    """EDM's sinusoidal embedding of the noise label: c_noise (B,) float32 -> (B, num_channels) float32.

    freqs_j = (1 / max_positions) ** (j / (num_channels/2 - (1 if endpoint else 0))), output
    ``cat(cos(c·freqs), sin(c·freqs))`` (EDM's order: cosines first). No buffers, so a ``meta`` build
    followed by a state-dict load leaves nothing uninitialised.
    """

    def __init__(self, num_channels: int, max_positions: int = 10000, endpoint: bool = False):
        super().__init__()
        assert num_channels % 2 == 0
        self.num_channels = num_channels
        self.max_positions = max_positions
        self.endpoint = endpoint

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        half = self.num_channels // 2
        freqs = torch.arange(half, dtype=torch.float32, device=x.device)
        freqs = freqs / (half - (1 if self.endpoint else 0))
        freqs = (1.0 / self.max_positions) ** freqs
        angles = x.float()[:, None] * freqs[None, :]
        return torch.cat([angles.cos(), angles.sin()], dim=1)
