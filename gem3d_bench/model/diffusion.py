"""EDM (Karras et al. 2022) as GEM3D's released code uses it: preconditioning, loss, Heun sampler.

Released settings (the ``paper`` default): sigma_data = 1.0 (not EDM's 0.5), P_mean = -1.2,
P_std = 1.2; deterministic Heun sampler with sigma_min = 0.002, sigma_max = 80, rho = 7, S_churn = 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class EDMSettings:
    sigma_data: float = 1.0
    p_mean: float = -1.2
    p_std: float = 1.2
    sigma_min: float = 0.002
    sigma_max: float = 80.0
    rho: float = 7.0
    num_steps: int = 50

    def __post_init__(self):
        if not (self.sigma_data > 0 and 0 < self.sigma_min < self.sigma_max and self.rho > 0):
            raise ValueError(f"invalid EDM settings {self}")
        if self.num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")


def precondition(sigma: torch.Tensor, sigma_data: float):
    """EDM's preconditioning coefficients.

    sigma : (B,) float32 noise levels. Returns ``c_skip, c_out, c_in, c_noise``, each (B,) float32:
    ``D(x; σ) = c_skip·x + c_out·F(c_in·x, c_noise)`` with ``c_noise = ln(σ)/4``.
    """
    s2, d2 = sigma * sigma, sigma_data * sigma_data
    c_skip = d2 / (s2 + d2)
    c_out = sigma * sigma_data / (s2 + d2).sqrt()
    c_in = 1.0 / (d2 + s2).sqrt()
    c_noise = sigma.log() / 4.0
    return c_skip, c_out, c_in, c_noise
