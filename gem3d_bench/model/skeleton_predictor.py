"""The skeleton predictor: surface points -> skeleton points, for reconstruction from point clouds.

GEM3D reconstructs a surface from a point cloud by first predicting its skeleton (paper Tables 2-3). The
released predictor (``P2PNetVecSetEncoder`` of the released code, 9.48M parameters) embeds each of the
K = 2048 FPS surface points with the Fourier point embedding, runs ``depth`` PreNorm self-attention +
GEGLU feed-forward pairs over them (stochastic depth 0.1 while training) and maps every token to
``num_disps`` displacements in (-1, 1) (``2·sigmoid − 1``). Each surface point plus each of its
displacements is a candidate skeleton point. Training (released ``train_skeleton_prediction.py``) scores
all K·num_disps candidates against the stored skeleton with :func:`chamfer_density_loss`; the released
reconstruction (``reconstruct_dataset.py --disp_aggregation=median``) takes, per surface point, the
(lower) median of its candidates, giving K skeleton points.

Module names follow the released checkpoint (``skel_model.`` prefix stripped by ``released.py``):
``point_embed`` (basis, mlp), ``layers.i.0`` (PreNorm attention: norm, fn.to_q, fn.to_kv, fn.to_out),
``layers.i.1`` (PreNorm feed-forward: norm, fn.net.0, fn.net.2), ``to_outputs``.
"""
from __future__ import annotations

import torch
from torch import nn

from .configs import SkeletonPredictorConfig
from .layers import FeedForward, FourierEmbed, PackedAttention, PreNorm


def _check_surface(surface) -> None:
    if not isinstance(surface, torch.Tensor) or surface.dim() != 3 or surface.shape[-1] != 3 \
            or not surface.is_floating_point():
        got = (f"shape {tuple(surface.shape)} dtype {surface.dtype}" if isinstance(surface, torch.Tensor)
               else type(surface).__name__)
        raise ValueError(f"surface must be a (B, K, 3) float tensor, got {got}")


def drop_path(x: torch.Tensor, rate: float, training: bool, generator: torch.Generator | None = None):
    """x (B, ...) -> x with whole samples zeroed with probability ``rate`` and the rest scaled by 1/(1−rate)
    (stochastic depth of one residual branch); the identity at inference or with rate 0."""
    if not training or rate <= 0.0:
        return x
    keep = 1.0 - rate
    mask = torch.rand((x.shape[0],) + (1,) * (x.dim() - 1), device=x.device, generator=generator) < keep
    return x * mask.to(x.dtype) / keep


class SkeletonPredictor(nn.Module):
    """surface (B, K, 3) float32 -> displacements (B, K, num_disps, 3) float32 in (-1, 1)."""

    def __init__(self, cfg: SkeletonPredictorConfig):
        super().__init__()
        self.config = cfg
        w = cfg.width
        self.num_disps = cfg.num_disps
        self.point_embed = FourierEmbed(cfg.fourier_freqs, w)
        self.layers = nn.ModuleList([
            nn.ModuleList([PreNorm(w, PackedAttention(w, None, cfg.heads, cfg.dim_head)),
                           PreNorm(w, FeedForward(w, cfg.ff_mult))])
            for _ in range(cfg.depth)])
        self.to_outputs = nn.Linear(w, 3 * cfg.num_disps)

    def forward(self, surface: torch.Tensor) -> torch.Tensor:
        _check_surface(surface)
        x = self.point_embed(surface)
        rate = self.config.drop_path
        for attn, ff in self.layers:
            x = drop_path(attn(x), rate, self.training) + x
            x = drop_path(ff(x), rate, self.training) + x
        out = torch.sigmoid(self.to_outputs(x)) * 2.0 - 1.0
        b, k, _ = surface.shape
        return out.view(b, k, self.num_disps, 3)

    def candidates(self, surface: torch.Tensor) -> torch.Tensor:
        """surface (B, K, 3) -> every candidate skeleton point (B, K·num_disps, 3): surface + displacement."""
        disp = self(surface)
        return (surface[:, :, None, :] + disp).reshape(surface.shape[0], -1, 3)

    @torch.no_grad()
    def predict(self, surface: torch.Tensor, aggregation: str | None = None) -> torch.Tensor:
        """surface (B, K, 3) -> skeleton (B, K, 3) (``median`` / ``mean`` over a point's candidates) or
        (B, K·num_disps, 3) (``none``); ``aggregation`` defaults to the config's (released: median)."""
        agg = self.config.aggregation if aggregation is None else aggregation
        if agg not in ("median", "mean", "none"):
            raise ValueError(f"aggregation must be median, mean or none, got {agg!r}")
        pts = surface[:, :, None, :] + self(surface)                 # (B, K, D, 3)
        if agg == "median":
            return torch.median(pts, dim=2).values                    # lower median, as torch.median
        if agg == "mean":
            return pts.mean(dim=2)
        return pts.reshape(surface.shape[0], -1, 3)


def chamfer_density_loss(pred: torch.Tensor, target: torch.Tensor, k: int = 16,
                         density_weight: float = 0.2) -> tuple[torch.Tensor, torch.Tensor]:
    """The released predictor loss, per shape: (chamfer (B,), weighted density (B,)) float32.

    pred : (B, P, 3) candidate skeleton points; target : (B, M, 3) stored skeleton points.
    chamfer = mean_p min_m ‖p − m‖ + mean_m min_p ‖p − m‖ (unsquared distances, sum of both means);
    density = density_weight · mean_p mean_{j<k} |d_j(p, pred) − d_j(p, target)|, with d_j(p, S) the
    distance from p to its j-th nearest point of S (j = 0 is p itself in pred, distance 0): the released
    ``compute_chamfer_and_density(cloud2skel, gt_skel)`` with the prediction as its first argument.
    k is capped at min(P, M).
    """
    for name, x in (("pred", pred), ("target", target)):
        if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[-1] != 3 or not x.is_floating_point():
            got = f"shape {tuple(x.shape)} dtype {x.dtype}" if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{name} must be a (B, N, 3) float tensor, got {got}")
    if pred.shape[0] != target.shape[0]:
        raise ValueError(f"pred has batch size {pred.shape[0]}, target {target.shape[0]}")
    between = torch.cdist(pred, target)                             # (B, P, M)
    cd = between.min(dim=2).values.mean(dim=1) + between.min(dim=1).values.mean(dim=1)
    kk = max(1, min(int(k), pred.shape[1], target.shape[1]))
    inside = torch.cdist(pred, pred)
    knn_between = torch.topk(between, kk, dim=2, largest=False).values
    knn_inside = torch.topk(inside, kk, dim=2, largest=False).values
    density = (knn_inside - knn_between).abs().mean(dim=2).mean(dim=1)
    return cd, float(density_weight) * density


def chamfer_density_loss_naive(pred, target, k: int = 16, density_weight: float = 0.2):
    """Reference of :func:`chamfer_density_loss` for one shape: pred (P, 3), target (M, 3) numpy-like,
    float64 loops over points (slow; tests only). Returns (chamfer, weighted density) floats."""
    import numpy as np

    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    kk = max(1, min(int(k), len(p), len(t)))
    to_t = [np.sort([np.linalg.norm(a - b) for b in t]) for a in p]
    to_p = [np.sort([np.linalg.norm(a - b) for b in p]) for a in p]
    from_t = [min(np.linalg.norm(a - b) for b in p) for a in t]
    cd = float(np.mean([d[0] for d in to_t]) + np.mean(from_t))
    dens = float(np.mean([np.mean(np.abs(to_p[i][:kk] - to_t[i][:kk])) for i in range(len(p))]))
    return cd, density_weight * dens
