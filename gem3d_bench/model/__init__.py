"""The GEM3D networks: ``build(kind, config)``, ``load_released(path, kind)`` and their config classes.

Kinds: "autoencoder" (``SkeletalRayAutoencoder``), "skeleton" (``SkeletonDiffusion``), "latent"
(``LatentDiffusion``), "skeleton_predictor" (``SkeletonPredictor``: surface points -> skeleton points).
Importing this package does not import torch; the network modules load on first use.
See docs/MODEL.md for the interfaces.
"""
from __future__ import annotations

from .configs import KINDS, PRESETS, AutoencoderConfig, LatentConfig, SkeletonConfig, network_config

__all__ = ["KINDS", "PRESETS", "AutoencoderConfig", "LatentConfig", "SkeletonConfig", "build",
           "load_released", "network_config"]


def build(kind: str, config="paper", device=None):
    """The ``torch.nn.Module`` of network ``kind`` with ``config`` (preset name, dict of overrides or config).

    ``device="meta"`` builds without allocating memory (parameter counts, shape checks); ``None`` builds on
    torch's default device.
    """
    from .kinds import get  # the one per-kind registry (imports torch: not at package import)

    return get(kind).build(network_config(kind, config), device)


def load_released(path, kind: str, config="paper"):
    """The network ``kind`` with the weights of a released GEM3D ``.pth`` checkpoint (see ``released.py``)."""
    from .released import load_released as _load

    return _load(path, kind, config)
