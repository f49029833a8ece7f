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


# ---------------------------------------------------------------------------------------------------------
# noise levels


def _generator_device(generator: torch.Generator | None, default: torch.device | str | None) -> torch.device:
    if default is not None:
        return torch.device(default)
    return generator.device if generator is not None else torch.device("cpu")


def sample_sigma(n: int, settings: EDMSettings, generator: torch.Generator | None = None,
                 device: torch.device | str | None = None) -> torch.Tensor:
    """Training noise levels ln σ ~ N(P_mean, P_std²).

    n : number of levels. Returns sigma (n,) float32 on ``device`` (default: the generator's device, else CPU).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"n must be a non-negative int, got {n!r}")
    dev = _generator_device(generator, device)
    z = torch.randn(n, generator=generator, device=dev, dtype=torch.float32)
    return (z * settings.p_std + settings.p_mean).exp()


def loss_weight(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    """EDM's loss weight λ(σ) = (σ² + σ_d²) / (σ σ_d)², the inverse of c_out². sigma : (B,) → (B,)."""
    return (sigma * sigma + sigma_data * sigma_data) / (sigma * sigma_data) ** 2


def sigma_steps(settings: EDMSettings) -> torch.Tensor:
    """Karras et al.'s sampling schedule with a trailing zero.

    Returns (num_steps + 1,) float64: ``σ_i = (σ_max^(1/ρ) + i/(n-1) (σ_min^(1/ρ) − σ_max^(1/ρ)))^ρ`` for
    i = 0..n-1 (σ_max first, σ_min last), then 0. With ``num_steps = 1`` the schedule is ``[σ_max, 0]``.
    """
    n = settings.num_steps
    if n == 1:
        return torch.tensor([settings.sigma_max, 0.0], dtype=torch.float64)
    i = torch.arange(n, dtype=torch.float64)
    a = settings.sigma_max ** (1.0 / settings.rho)
    b = settings.sigma_min ** (1.0 / settings.rho)
    s = (a + i / (n - 1) * (b - a)) ** settings.rho
    # the formula rounds σ_0, σ_{n-1} a few ulps away from σ_max, σ_min; pin them exactly
    s[0], s[-1] = settings.sigma_max, settings.sigma_min
    return torch.cat([s, torch.zeros(1, dtype=torch.float64)])


# ---------------------------------------------------------------------------------------------------------
# training loss


def _per_sample(v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(B,) → (B, 1, ..., 1) broadcastable against x."""
    return v.reshape((-1,) + (1,) * (x.dim() - 1))


def edm_loss(denoiser, x: torch.Tensor, settings: EDMSettings, generator: torch.Generator | None = None,
             sigma: torch.Tensor | None = None, noise: torch.Tensor | None = None, **cond) -> torch.Tensor:
    """Per-sample EDM loss λ(σ) · mean over elements of (D(x + σ n; σ) − x)².

    denoiser : callable ``D(x, sigma, **cond) -> x̂`` (x̂ shaped like x; sigma (B,) float32)
    x : (B, ...) float32 clean data (e.g. (B, N, 3) skeletons or (B, N, C) latents)
    sigma : optional (B,) float32 noise levels; default drawn by :func:`sample_sigma` from ``generator``
    noise : optional standard normal noise shaped like x; default drawn from ``generator``
    cond : passed through to the denoiser (e.g. ``category=``, ``skeleton=``)

    Returns (B,) float32. The squared error is *averaged* (not summed) over the non-batch elements, so the
    loss scale does not depend on N or the channel count; λ(σ) = (σ² + σ_d²)/(σ σ_d)² makes the expected
    loss of a trivial denoiser ~1 at every σ. Passing both ``sigma`` and ``noise`` gives a deterministic
    ("fixed-noise") loss, e.g. to check that training lowers it.
    """
    if not torch.is_tensor(x) or x.dim() < 2 or not x.is_floating_point():
        raise ValueError(f"x must be a floating tensor of shape (B, ...), got "
                         f"{type(x).__name__} {tuple(getattr(x, 'shape', ()))} {getattr(x, 'dtype', '')}")
    b = x.shape[0]
    if sigma is None:
        sigma = sample_sigma(b, settings, generator, device=x.device)
    elif tuple(sigma.shape) != (b,):
        raise ValueError(f"sigma must have shape ({b},) to match x {tuple(x.shape)}, got {tuple(sigma.shape)}")
    elif not bool((sigma > 0).all()):
        raise ValueError(f"sigma must be positive, got min {float(sigma.min())}")
    sigma = sigma.to(device=x.device, dtype=torch.float32)
    if noise is None:
        noise = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    elif tuple(noise.shape) != tuple(x.shape):
        raise ValueError(f"noise must have the shape of x {tuple(x.shape)}, got {tuple(noise.shape)}")
    y = x + _per_sample(sigma, x) * noise
    d = denoiser(y, sigma, **cond)
    if tuple(d.shape) != tuple(x.shape):
        raise ValueError(f"denoiser returned shape {tuple(d.shape)}, expected the shape of x {tuple(x.shape)}")
    err = (d - x).square().reshape(b, -1).mean(dim=1)
    return (loss_weight(sigma, settings.sigma_data) * err).float()


# ---------------------------------------------------------------------------------------------------------
# sampling


@torch.no_grad()
def heun_sample(denoiser, shape, settings: EDMSettings, generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None, device: torch.device | str | None = None,
                **cond) -> torch.Tensor:
    """Deterministic Heun sampler of the probability-flow ODE dx/dσ = (x − D(x; σ))/σ (S_churn = 0).

    shape : (B, ...) of the samples; noise : optional standard normal (B, ...) start (default drawn from
    ``generator`` on ``device`` / the generator's device); cond : passed through to the denoiser.

    Returns (B, ...) float32. As in the released code the ODE state and the steps are float64; the
    denoiser receives float32 ``x`` and ``sigma`` (B,) and its output is promoted back to float64. Each of
    the ``num_steps`` steps σ_i → σ_{i+1} is a Heun (2nd-order) step except the last, σ_min → 0, which is
    Euler (the correction would divide by σ = 0). Cost: 2·num_steps − 1 denoiser calls.
    """
    shape = tuple(int(s) for s in shape)
    if len(shape) < 1 or any(s < 1 for s in shape):
        raise ValueError(f"shape must be a non-empty tuple of positive sizes, got {shape}")
    if noise is None:
        dev = _generator_device(generator, device)
        noise = torch.randn(shape, generator=generator, device=dev, dtype=torch.float32)
    elif tuple(noise.shape) != shape:
        raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}")
    steps = sigma_steps(settings).to(noise.device)
    b = shape[0]

    def d_of(x64: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        sig = torch.full((b,), float(s), dtype=torch.float32, device=x64.device)
        out = denoiser(x64.float(), sig, **cond)
        if tuple(out.shape) != shape:
            raise ValueError(f"denoiser returned shape {tuple(out.shape)}, expected {shape}")
        return out.double()

    x = noise.double() * steps[0]
    n = settings.num_steps
    for i in range(n):
        s_cur, s_next = steps[i], steps[i + 1]
        d_cur = (x - d_of(x, s_cur)) / s_cur
        x_next = x + (s_next - s_cur) * d_cur
        if i < n - 1:
            d_next = (x_next - d_of(x_next, s_next)) / s_next
            x_next = x + (s_next - s_cur) * (0.5 * d_cur + 0.5 * d_next)
        x = x_next
    return x.float()
