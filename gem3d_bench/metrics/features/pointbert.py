"""Point-BERT encoder (Yu et al., CVPR 2022) in plain torch, as a feature extractor.

Architecture (the standard Point-BERT transformer encoder): the cloud is centred
and scaled into the unit sphere, split into 64 groups of 32 points (centres by
farthest point sampling, members by kNN, coordinates relative to the centre),
each group is embedded by a mini-PointNet (3→128→256, max-pool, concat, 512→512→256)
and projected to width 384; a CLS token and learned positional embeddings of the
centres (3→128→384) enter 12 pre-norm transformer blocks (6 heads, MLP ratio 4);
the feature is [CLS ‖ max-pool over tokens] after the final LayerNorm, 768-D.

Weights are read from a local checkpoint the user provides (``map_location="cpu"``,
never downloaded). Parameter names follow the original release, so its
checkpoints load after stripping the ``module.`` / ``base_model.`` /
``transformer_q.`` prefixes; heads for classification or pre-training are ignored.
Numbers are comparable to GEM3D's "PointBert-FID/KID" only with the original
checkpoint GEM3D used; with any other weights they are just another extractor.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import FeatureExtractor

VERSION = "1"
_PREFIXES = ("module.", "base_model.", "transformer_q.", "model.")


def fps_indices(xyz: torch.Tensor, k: int) -> torch.Tensor:
    """xyz (B, N, 3) float → (B, k) int64 farthest point sampling, starting at index 0."""
    b, n, _ = xyz.shape
    idx = torch.zeros(b, k, dtype=torch.long)
    dist = torch.full((b, n), float("inf"), dtype=xyz.dtype)
    cur = torch.zeros(b, dtype=torch.long)
    ar = torch.arange(b)
    for i in range(k):
        idx[:, i] = cur
        c = xyz[ar, cur][:, None, :]
        dist = torch.minimum(dist, ((xyz - c) ** 2).sum(-1))
        cur = dist.argmax(dim=1)
    return idx


def group_points(xyz: torch.Tensor, num_group: int, group_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """xyz (B, N, 3) → neighbourhoods (B, G, M, 3) relative to their centres, centres (B, G, 3)."""
    b = xyz.shape[0]
    ar = torch.arange(b)[:, None]
    center = xyz[ar, fps_indices(xyz, num_group)]  # (B, G, 3)
    d = torch.cdist(center, xyz)  # (B, G, N)
    knn = d.topk(group_size, dim=-1, largest=False).indices  # (B, G, M)
    nb = xyz[torch.arange(b)[:, None, None], knn]
    return nb - center[:, :, None, :], center


class Encoder(nn.Module):
    """Mini-PointNet token embedding: groups (B, G, M, 3) → (B, G, C)."""

    def __init__(self, encoder_channel: int = 256) -> None:
        super().__init__()
        self.first_conv = nn.Sequential(nn.Conv1d(3, 128, 1), nn.BatchNorm1d(128), nn.ReLU(inplace=True),
                                        nn.Conv1d(128, 256, 1))
        self.second_conv = nn.Sequential(nn.Conv1d(512, 512, 1), nn.BatchNorm1d(512), nn.ReLU(inplace=True),
                                         nn.Conv1d(512, encoder_channel, 1))
        self.encoder_channel = encoder_channel

    def forward(self, groups: torch.Tensor) -> torch.Tensor:
        b, g, m, _ = groups.shape
        x = groups.reshape(b * g, m, 3).transpose(2, 1)
        f = self.first_conv(x)  # (BG, 256, M)
        fg = f.max(dim=2, keepdim=True).values
        f = self.second_conv(torch.cat([fg.expand(-1, -1, m), f], dim=1))
        return f.max(dim=2).values.reshape(b, g, self.encoder_channel)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3, bias=False)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        attn = ((q @ k.transpose(-2, -1)) * self.scale).softmax(dim=-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class TransformerEncoder(nn.Module):
    def __init__(self, dim: int, depth: int, num_heads: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([Block(dim, num_heads) for _ in range(depth)])

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x + pos)  # Point-BERT re-adds the positional embedding before every block
        return x


class PointBertEncoder(nn.Module):
    """points (B, N, 3), already in the unit sphere → features (B, 2·trans_dim)."""

    def __init__(self, *, trans_dim: int = 384, depth: int = 12, num_heads: int = 6, num_group: int = 64,
                 group_size: int = 32, encoder_dims: int = 256) -> None:
        super().__init__()
        self.num_group, self.group_size = num_group, group_size
        self.encoder = Encoder(encoder_dims)
        self.reduce_dim = nn.Linear(encoder_dims, trans_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, trans_dim))
        self.cls_pos = nn.Parameter(torch.randn(1, 1, trans_dim))
        self.pos_embed = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, trans_dim))
        self.blocks = TransformerEncoder(trans_dim, depth, num_heads)
        self.norm = nn.LayerNorm(trans_dim)

    def forward(self, pts: torch.Tensor) -> torch.Tensor:
        groups, center = group_points(pts, self.num_group, self.group_size)
        tokens = self.reduce_dim(self.encoder(groups))
        b = pts.shape[0]
        x = torch.cat([self.cls_token.expand(b, -1, -1), tokens], dim=1)
        pos = torch.cat([self.cls_pos.expand(b, -1, -1), self.pos_embed(center)], dim=1)
        x = self.norm(self.blocks(x, pos))
        return torch.cat([x[:, 0], x[:, 1:].max(dim=1).values], dim=-1)


def to_unit_sphere(points: np.ndarray) -> np.ndarray:
    """(..., N, 3) → centred at the centroid, max radius 1 (Point-BERT's ``pc_normalize``)."""
    c = points - points.mean(axis=-2, keepdims=True)
    r = np.sqrt((c * c).sum(axis=-1)).max(axis=-1)[..., None, None]
    return c / np.where(r > 0, r, 1.0)


def load_pointbert_state(path: str | os.PathLike, model: PointBertEncoder) -> dict:
    """Load a local checkpoint into ``model`` (strict on the encoder's parameters).

    Returns {"loaded": n, "ignored": [names not used]}. Raises ValueError naming the
    path for missing/unreadable files and for missing encoder parameters.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"pointbert checkpoint not found: {p} (weights are never downloaded; give a local path)")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"could not read pointbert checkpoint {p}: {type(e).__name__}: {e}") from None
    state = ckpt
    for key in ("base_model", "model", "state_dict"):
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
            break
    if not isinstance(state, dict):
        raise ValueError(f"pointbert checkpoint {p} holds a {type(state).__name__}, not a state dict")
    own = model.state_dict()
    clean, ignored = {}, []
    for k, v in state.items():
        name = k
        changed = True
        while changed:
            changed = False
            for pre in _PREFIXES:
                if name.startswith(pre):
                    name, changed = name[len(pre):], True
        if name in own and torch.is_tensor(v) and v.shape == own[name].shape:
            clean[name] = v
        else:
            ignored.append(k)
    missing = [k for k in own if k not in clean and not k.endswith("num_batches_tracked")]
    if missing:
        raise ValueError(f"pointbert checkpoint {p} lacks {len(missing)} encoder parameters, e.g. "
                         f"{', '.join(missing[:3])}")
    model.load_state_dict(clean, strict=False)
    return {"loaded": len(clean), "ignored": ignored}


class PointBertExtractor(FeatureExtractor):
    name = "pointbert"
    version = VERSION
    input_points = None  # Point-BERT groups any N >= 64 points; use the references' count
    input_normalization = "unit_sphere (centroid at 0, max radius 1), applied per cloud"

    def __init__(self, checkpoint: str | os.PathLike | None = None, *, batch_size: int = 16, **arch) -> None:
        if checkpoint is None:
            raise ValueError("the pointbert extractor needs a local checkpoint path (--pointbert-ckpt PATH); "
                             "weights are never downloaded")
        self.model = PointBertEncoder(**arch).eval()
        self.load_info = load_pointbert_state(checkpoint, self.model)
        self.checkpoint = str(checkpoint)
        self.batch_size = int(batch_size)
        self.arch = arch
        self.dim = 2 * self.model.norm.normalized_shape[0]
        h = hashlib.sha256()
        for k, v in sorted(self.model.state_dict().items()):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().astype("<f4").tobytes())
        self._weights_hash = h.hexdigest()

    def params(self) -> dict:
        return {"arch": dict(sorted(self.arch.items())), "weights_sha256": self._weights_hash}

    def _extract(self, clouds: np.ndarray) -> np.ndarray:
        if clouds.shape[1] < self.model.num_group:
            raise ValueError(f"pointbert needs at least {self.model.num_group} points per cloud, "
                             f"got {clouds.shape[1]}")
        x = to_unit_sphere(clouds).astype(np.float32)
        out = []
        with torch.no_grad():
            for s in range(0, len(x), self.batch_size):
                out.append(self.model(torch.from_numpy(x[s:s + self.batch_size])).double().numpy())
        return np.concatenate(out)
