"""Training the skeleton predictor: its data options and the loss of one batch (released rule).

Released ``train_skeleton_prediction.py`` (with ``bash_scripts/train_skeleton_prediction.sh``): Adam, lr 1e-4,
batch 14, 2048 surface points per shape, every one of the K·num_disps candidate skeleton points scored
against the stored skeleton by chamfer + 0.2 · density (k = 16); see
:func:`.skeleton_predictor.chamfer_density_loss`. The released script samples its 8192 target points from
the skeleton graph; here the target is the stored medial set (``num_medial`` points, FPS order).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from .skeleton_predictor import chamfer_density_loss
from .tasks import Task, _move


@dataclass(frozen=True)
class SkeletonPredictorData:
    """Data and loss options of the skeleton predictor (released defaults)."""

    kind: ClassVar[str] = "skeleton_predictor"
    split: str = "train"
    categories: tuple[str, ...] = ()
    num_medial: int = 2048  # target skeleton points (stored medial set)
    num_surface: int = 2048  # input surface points
    surface_source: str = "surface"  # surface (stored FPS points) | dense (random subset of dense_points)
    density_weight: float = 0.2
    density_k: int = 16

    def __post_init__(self):
        if self.num_medial < 1 or self.num_surface < 1 or self.density_k < 1:
            raise ValueError(f"num_medial, num_surface and density_k must be >= 1, got {self}")
        if self.surface_source not in ("surface", "dense"):
            raise ValueError(f"surface_source must be surface or dense, got {self.surface_source!r}")
        if not self.density_weight >= 0:
            raise ValueError(f"density_weight must be >= 0, got {self.density_weight}")


class SkeletonPredictorTask(Task):
    kind = "skeleton_predictor"

    def loss(self, model, batch, step, generator):
        b = _move(batch, self.device)
        surface = b["surface"]
        disp = model(surface)                                        # (B, K, D, 3)
        cand = (surface[:, :, None, :] + disp).reshape(surface.shape[0], -1, 3)
        cd, dens = chamfer_density_loss(cand.float(), b["medial"].float(), self.data.density_k,
                                        self.data.density_weight)
        loss = cd.mean() + dens.mean()
        return loss, {"chamfer": float(cd.detach().mean()), "density": float(dens.detach().mean())}, "main"
