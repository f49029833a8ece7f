"""Point-E's P-FID / P-IS feature extractor: a PointNet++ (SSG) classifier, written here in plain torch.

The network of Point-E's evaluation (Nichol et al. 2022; ``point_e/evals/pointnet2_cls_ssg.py`` and
``feature_extractor.py`` of openai/point-e, checked with the search tool, not copied): PointNet++ single-scale
grouping (Qi et al. 2017) for 40 ModelNet classes, xyz only, every width ×2:

* ``sa1``: 512 FPS centres, ball radius 0.2, 32 neighbours, shared MLP 3 → 128 → 128 → 256;
* ``sa2``: 128 centres, radius 0.4, 64 neighbours, MLP (3 + 256) → 256 → 256 → 512;
* ``sa3``: all points in one group, MLP (3 + 512) → 512 → 1024 → 2048, max-pool;
* head: ``fc1`` 2048 → 1024, ``bn1``, ReLU, (dropout); ``fc2`` 1024 → 512, ``bn2`` → **features**; ReLU,
  (dropout), ``fc3`` 512 → 40, log-softmax → class probabilities (P-IS).

Each MLP layer is a 1×1 ``Conv2d`` + ``BatchNorm2d`` + ReLU (state-dict names ``sa{1,2,3}.mlp_convs.{i}`` /
``sa{1,2,3}.mlp_bns.{i}``); the checkpoint is a dict whose ``model_state_dict`` holds these names (Point-E's
``pointnet`` checkpoint); a bare state dict is accepted too. Loaded from a local path only, never downloaded.

Feature size: the features are ``bn2(fc2(·))``, 256 × width = **512** values with width 2 as the network is
built; Point-E's ``PointNetClassifier.feature_dim`` property says 256 (the width-1 size), but the array it
returns has the network's 512 columns. ``dim`` here is the array's.

Input: each cloud is centred at its centroid and scaled to max radius 1 (``normalize_point_clouds``), in
float32; Point-E evaluates 4096 points per cloud (:data:`POINTE_POINTS`; use ``score gen --points 4096`` for
numbers comparable with Point-E's). In eval mode the reference's farthest point sampling starts at the cloud's
*position in its batch* (``deterministic=not self.training`` gives start index b for batch row b, batches of
64 per device): ``fps_start="batch_position"`` (default, with ``batch_size=64``) reproduces that; ``"zero"``
starts every cloud at index 0 (results then do not depend on batching).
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
POINTE_POINTS = 4096
NUM_CLASSES = 40
WIDTH = 2
FPS_STARTS = ("batch_position", "zero")


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a (B, N, 3), b (B, M, 3) → (B, N, M) squared distances as |a|² + |b|² − 2 a·b (the reference's form,
    so ball-query boundary cases round the same way)."""
    d = -2.0 * torch.matmul(a, b.transpose(1, 2))
    d = d + (a * a).sum(-1)[:, :, None]
    return d + (b * b).sum(-1)[:, None, :]


def farthest_points(xyz: torch.Tensor, k: int, start: torch.Tensor) -> torch.Tensor:
    """xyz (B, N, 3), start (B,) int64 → (B, k) int64 FPS indices (first = start)."""
    b, n, _ = xyz.shape
    out = torch.zeros(b, k, dtype=torch.long)
    dist = torch.full((b, n), 1e10, dtype=xyz.dtype)
    cur = start.clone()
    rows = torch.arange(b)
    for i in range(k):
        out[:, i] = cur
        d = ((xyz - xyz[rows, cur][:, None, :]) ** 2).sum(-1)
        dist = torch.where(d < dist, d, dist)
        cur = dist.max(dim=-1).indices
    return out


def ball_query(radius: float, k: int, xyz: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Indices (B, S, k) int64 of the first k points (by index) within ``radius`` of each centre; short
    groups are padded with their first member."""
    b, n, _ = xyz.shape
    d = square_distance(centres, xyz)
    idx = torch.arange(n).expand(b, centres.shape[1], n).clone()
    idx[d > radius * radius] = n
    idx = idx.sort(dim=-1).values[:, :, :k]
    first = idx[:, :, :1].expand_as(idx)
    return torch.where(idx == n, first, idx)


def gather(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), idx (B, ...) int64 → (B, ..., C)."""
    b = points.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(points, 1, flat[..., None].expand(-1, -1, points.shape[-1]))
    return out.reshape(*idx.shape, points.shape[-1])


class SetAbstraction(nn.Module):
    """One PointNet++ set-abstraction level (single-scale grouping); ``npoint=None`` groups everything."""

    def __init__(self, npoint: int | None, radius: float | None, nsample: int | None, in_channel: int,
                 mlp: list[int]) -> None:
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp_convs = nn.ModuleList()
        self.mlp_bns = nn.ModuleList()
        last = in_channel
        for c in mlp:
            self.mlp_convs.append(nn.Conv2d(last, c, 1))
            self.mlp_bns.append(nn.BatchNorm2d(c))
            last = c

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None, start: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3), feats (B, N, D) or None → centres (B, S, 3), features (B, S, C)."""
        b = xyz.shape[0]
        if self.npoint is None:
            centres = torch.zeros(b, 1, 3, dtype=xyz.dtype)
            grouped = xyz[:, None]  # raw coordinates, as the reference's group-all
            if feats is not None:
                grouped = torch.cat([grouped, feats[:, None]], dim=-1)
        else:
            centres = gather(xyz, farthest_points(xyz, self.npoint, start))
            idx = ball_query(self.radius, self.nsample, xyz, centres)
            grouped = gather(xyz, idx) - centres[:, :, None, :]
            if feats is not None:
                grouped = torch.cat([grouped, gather(feats, idx)], dim=-1)
        x = grouped.permute(0, 3, 2, 1)  # (B, C, K, S)
        for conv, bn in zip(self.mlp_convs, self.mlp_bns):
            x = torch.relu(bn(conv(x)))
        return centres, x.max(dim=2).values.transpose(1, 2)


class PointNet2SSG(nn.Module):
    """PointNet++ SSG classifier of Point-E's evaluation (module docstring); state-dict names as released."""

    def __init__(self, num_classes: int = NUM_CLASSES, width: int = WIDTH) -> None:
        super().__init__()
        w = width
        self.width = w
        self.sa1 = SetAbstraction(512, 0.2, 32, 3, [64 * w, 64 * w, 128 * w])
        self.sa2 = SetAbstraction(128, 0.4, 64, 128 * w + 3, [128 * w, 128 * w, 256 * w])
        self.sa3 = SetAbstraction(None, None, None, 256 * w + 3, [256 * w, 512 * w, 1024 * w])
        self.fc1 = nn.Linear(1024 * w, 512 * w)
        self.bn1 = nn.BatchNorm1d(512 * w)
        self.drop1 = nn.Dropout(0.4)
        self.fc2 = nn.Linear(512 * w, 256 * w)
        self.bn2 = nn.BatchNorm1d(256 * w)
        self.drop2 = nn.Dropout(0.4)
        self.fc3 = nn.Linear(256 * w, num_classes)

    def forward(self, xyz: torch.Tensor, start: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3) float32 → (log-probabilities (B, classes), features (B, 256·width))."""
        if start is None:
            start = torch.zeros(xyz.shape[0], dtype=torch.long)
        l1, f1 = self.sa1(xyz, None, start)
        l2, f2 = self.sa2(l1, f1, start)
        _, f3 = self.sa3(l2, f2, start)
        x = self.drop1(torch.relu(self.bn1(self.fc1(f3[:, 0]))))
        feats = self.bn2(self.fc2(x))
        logits = self.fc3(self.drop2(torch.relu(feats)))
        return torch.log_softmax(logits, dim=-1), feats


def normalize_unit_sphere(clouds: np.ndarray) -> np.ndarray:
    """(n, N, 3) → centred at each cloud's centroid, max radius 1 (Point-E's ``normalize_point_clouds``)."""
    c = clouds - clouds.mean(axis=1, keepdims=True)
    r = np.sqrt((c * c).sum(axis=-1, keepdims=True)).max(axis=1, keepdims=True)
    return c / np.where(r > 0, r, 1.0)


def load_pointe_state(path: str | os.PathLike, model: PointNet2SSG) -> dict:
    """Load Point-E's pointnet checkpoint (``{"model_state_dict": ...}`` or a bare state dict) strictly.

    Returns {"loaded": n}. ValueError naming the path for a missing / unreadable file, another layout, missing
    or unexpected names and shape mismatches.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"pointe checkpoint not found: {p} (weights are never downloaded; give a local path)")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a bad file
        raise ValueError(f"could not read pointe checkpoint {p}: {type(e).__name__}: {e}") from None
    state = ckpt.get("model_state_dict", ckpt) if isinstance(ckpt, dict) else ckpt
    if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
        raise ValueError(f"pointe checkpoint {p} holds no state dict (expected {{'model_state_dict': ...}})")
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    if missing or extra:
        raise ValueError(f"pointe checkpoint {p} does not have the PointNet++ SSG layout: missing "
                         f"{missing[:3]}{' …' if len(missing) > 3 else ''}, unexpected {extra[:3]}"
                         f"{' …' if len(extra) > 3 else ''}")
    bad = [k for k in own if tuple(state[k].shape) != tuple(own[k].shape)]
    if bad:
        k = bad[0]
        raise ValueError(f"pointe checkpoint {p}: {k} has shape {tuple(state[k].shape)}, the network "
                         f"(40 classes, width x2) expects {tuple(own[k].shape)}")
    model.load_state_dict(state, strict=True)
    return {"loaded": len(own)}


class PointEExtractor(FeatureExtractor):
    name = "pointe"
    version = VERSION
    input_points = None  # any N >= 512; Point-E evaluates POINTE_POINTS
    input_normalization = "unit_sphere (centroid at 0, max radius 1), float32, applied per cloud"

    def __init__(self, checkpoint: str | os.PathLike | None = None, *, batch_size: int = 64,
                 fps_start: str = "batch_position") -> None:
        if checkpoint is None:
            raise ValueError("the pointe extractor needs a local checkpoint path (--pointe-ckpt PATH); weights are "
                             "never downloaded")
        if fps_start not in FPS_STARTS:
            raise ValueError(f"fps_start must be one of {', '.join(FPS_STARTS)}, got {fps_start!r}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
        self.model = PointNet2SSG().eval()
        self.load_info = load_pointe_state(checkpoint, self.model)
        self.checkpoint = str(checkpoint)
        self.batch_size, self.fps_start = batch_size, fps_start
        self.dim = self.model.fc2.out_features
        h = hashlib.sha256()
        for k, v in sorted(self.model.state_dict().items()):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().astype("<f4" if v.is_floating_point() else "<i8")
                     .tobytes())
        self._weights_hash = h.hexdigest()

    def params(self) -> dict:
        return {"classes": NUM_CLASSES, "width": WIDTH, "batch_size": self.batch_size, "fps_start": self.fps_start,
                "weights_sha256": self._weights_hash}

    def info(self) -> dict:
        return {**super().info(), "reference_points": POINTE_POINTS, "classes": NUM_CLASSES}

    def extract_with_probabilities(self, clouds) -> tuple[np.ndarray, np.ndarray]:
        """clouds (n, N, 3) → (features (n, 512) float64, class probabilities (n, 40) float64)."""
        from . import validate_clouds

        arr = validate_clouds(clouds, None)
        if arr.shape[1] < 512:
            raise ValueError(f"pointe needs at least 512 points per cloud (sa1 has 512 centres), got {arr.shape[1]}")
        x = normalize_unit_sphere(arr).astype(np.float32)
        feats, probs = [], []
        with torch.no_grad():
            for s in range(0, len(x), self.batch_size):
                part = torch.from_numpy(x[s:s + self.batch_size])
                start = (torch.arange(len(part)) if self.fps_start == "batch_position"
                         else torch.zeros(len(part), dtype=torch.long))
                logp, f = self.model(part, start)
                feats.append(f.double().numpy())
                probs.append(logp.exp().double().numpy())
        return np.concatenate(feats), np.concatenate(probs)

    def _extract(self, clouds: np.ndarray) -> np.ndarray:
        return self.extract_with_probabilities(clouds)[0]
