"""EDM loss, Karras schedule and Heun sampler against analytic denoisers of known distributions.

For data x0 ~ N(μ, Σ) the optimal denoiser is the posterior mean D(x; σ) = μ + Σ(Σ + σ²I)⁻¹(x − μ) and its
per-element MSE is (1/d) tr(σ²Σ(Σ + σ²I)⁻¹); for a Gaussian mixture the posterior mean is the
responsibility-weighted mix of the components' posterior means. Tolerances come from standard errors.
"""
import math

import numpy as np
import pytest
import torch

from gem3d_bench.model.diffusion import (EDMSettings, edm_loss, heun_sample, loss_weight, precondition,
                                         sample_sigma, sigma_steps)

torch.set_num_threads(1)

MU = np.array([0.5, -0.3, 0.2])
A = np.array([[1.0, 0.0, 0.0], [0.6, 0.8, 0.0], [-0.3, 0.4, 0.5]])
SIGMA = A @ A.T  # eigenvalues ~0.1..1.7: an anisotropic, correlated Gaussian


def gaussian_denoiser(mu=MU, cov=SIGMA):
    mu_t = torch.as_tensor(mu, dtype=torch.float64)
    lam, vec = torch.linalg.eigh(torch.as_tensor(cov, dtype=torch.float64))

    def d(x, sigma):
        assert x.dtype == torch.float32 and sigma.dtype == torch.float32 and sigma.shape == (x.shape[0],)
        # Σ(Σ + σ²I)⁻¹ = V diag(λ/(λ + σ²)) Vᵀ, one gain per sample
        y = (x.double() - mu_t) @ vec
        gain = lam / (lam + sigma.double()[:, None] ** 2)
        return (mu_t + (y * gain) @ vec.T).float()
    return d


def mixture_denoiser(weights, means, covs):
    w = torch.as_tensor(weights, dtype=torch.float64)
    mus = torch.as_tensor(means, dtype=torch.float64)      # (K, d)
    cvs = torch.as_tensor(covs, dtype=torch.float64)       # (K, d, d)
    d_ = mus.shape[1]
    eye = torch.eye(d_, dtype=torch.float64)

    def d(x, sigma):
        x64 = x.double()
        s2 = sigma.double()[:, None, None, None] ** 2     # (B, 1, 1, 1)
        tot = cvs[None] + s2 * eye                          # (B, K, d, d)
        inv = torch.linalg.inv(tot)
        diff = x64[:, None, :] - mus[None]                  # (B, K, d)
        maha = torch.einsum("bki,bkij,bkj->bk", diff, inv, diff)
        logp = w.log()[None] - 0.5 * maha - 0.5 * torch.logdet(tot)
        resp = torch.softmax(logp, dim=1)                   # (B, K) responsibilities
        post = mus[None] + torch.einsum("kij,bkjl,bkl->bki", cvs, inv, diff)
        return (resp[..., None] * post).sum(1).float()
    return d


def test_schedule_endpoints_and_shape():
    s = EDMSettings(num_steps=18)
    t = sigma_steps(s)
    assert t.shape == (19,) and t.dtype == torch.float64
    assert t[0].item() == 80.0 and t[-2].item() == 0.002 and t[-1].item() == 0.0
    assert bool((t[1:] < t[:-1]).all())  # strictly decreasing
    # an interior value from the closed form: ρ-th power of the linear interpolation of σ^(1/ρ)
    a, b = 80.0 ** (1 / 7), 0.002 ** (1 / 7)
    assert t[5].item() == pytest.approx((a + 5 / 17 * (b - a)) ** 7, rel=1e-12)
    one = sigma_steps(EDMSettings(num_steps=1))
    assert one.tolist() == [80.0, 0.0]


def test_settings_validation_messages():
    with pytest.raises(ValueError, match="num_steps must be >= 1, got 0"):
        EDMSettings(num_steps=0)
    with pytest.raises(ValueError, match="invalid EDM settings"):
        EDMSettings(sigma_min=100.0)


def test_sample_sigma_lognormal():
    s = EDMSettings()
    sig = sample_sigma(20000, s, torch.Generator().manual_seed(0))
    assert sig.shape == (20000,) and sig.dtype == torch.float32 and bool((sig > 0).all())
    ln = sig.double().log()
    se = 1.2 / math.sqrt(20000)
    assert abs(ln.mean().item() - (-1.2)) < 4 * se
    assert abs(ln.std().item() - 1.2) < 4 * 1.2 / math.sqrt(2 * 20000)
    with pytest.raises(ValueError, match="n must be a non-negative int, got -1"):
        sample_sigma(-1, s)


def test_loss_weight_is_inverse_c_out_squared():
    sig = torch.tensor([0.01, 0.5, 1.0, 30.0])
    _, c_out, _, _ = precondition(sig, 1.0)
    assert torch.allclose(loss_weight(sig, 1.0), 1.0 / c_out ** 2, rtol=1e-5)


def _gauss_mse(sigma: np.ndarray) -> np.ndarray:
    """Per-element MSE of the optimal Gaussian denoiser: (1/d) Σ_j λ_j σ²/(λ_j + σ²)."""
    lam = np.linalg.eigvalsh(SIGMA)
    s2 = np.asarray(sigma, dtype=np.float64)[..., None] ** 2
    return (lam * s2 / (lam + s2)).mean(-1)


def test_edm_loss_of_exact_denoiser_matches_closed_form_fixed_sigma():
    s = EDMSettings()
    g = torch.Generator().manual_seed(1)
    n = 20000
    x0 = torch.as_tensor(np.random.default_rng(1).multivariate_normal(MU, SIGMA, n), dtype=torch.float32)
    den = gaussian_denoiser()
    for sig_val in (0.05, 0.7, 3.0):
        sigma = torch.full((n,), sig_val)
        loss = edm_loss(den, x0, s, g, sigma=sigma)
        assert loss.shape == (n,) and loss.dtype == torch.float32
        expect = float(loss_weight(torch.tensor(sig_val, dtype=torch.float64), 1.0)) * _gauss_mse(sig_val)
        l64 = loss.double()
        se = l64.std().item() / math.sqrt(n)
        assert abs(l64.mean().item() - expect) < 4 * se, (sig_val, l64.mean().item(), expect, se)


def test_edm_loss_expectation_over_lognormal_sigma_and_perturbed_denoiser():
    s = EDMSettings()
    n = 40000
    x0 = torch.as_tensor(np.random.default_rng(2).multivariate_normal(MU, SIGMA, n), dtype=torch.float32)
    den = gaussian_denoiser()
    g = torch.Generator().manual_seed(2)
    sigma = sample_sigma(n, s, g)
    noise = torch.randn(x0.shape, generator=g)
    loss = edm_loss(den, x0, s, sigma=sigma, noise=noise).double()
    # E over ln σ ~ N(P_mean, P_std²) by Gauss-Hermite quadrature (probabilists' weights)
    z, w = np.polynomial.hermite_e.hermegauss(80)
    sig_q = np.exp(s.p_mean + s.p_std * z)
    lam_q = (sig_q ** 2 + 1.0) / sig_q ** 2
    expect = float(np.sum(w * lam_q * _gauss_mse(sig_q)) / np.sqrt(2 * np.pi))
    se = loss.std().item() / math.sqrt(n)
    assert abs(loss.mean().item() - expect) < 4 * se, (loss.mean().item(), expect, se)
    # same σ and noise (fixed-noise loss): a perturbed denoiser is worse by w(σ)·|δ|²/d on average
    delta = torch.tensor([0.05, -0.05, 0.0])
    worse = edm_loss(lambda x, sg: den(x, sg) + delta, x0, s, sigma=sigma, noise=noise).double()
    assert worse.mean().item() > loss.mean().item() + 5 * se
    shrunk = edm_loss(lambda x, sg: 0.97 * den(x, sg), x0, s, sigma=sigma, noise=noise).double()
    assert shrunk.mean().item() > loss.mean().item()
    # fixed σ and noise are deterministic
    again = edm_loss(den, x0, s, sigma=sigma, noise=noise).double()
    assert torch.equal(again, loss)


def test_edm_loss_averages_over_elements_and_passes_cond():
    s = EDMSettings()
    x = torch.zeros(4, 10, 3)
    sigma = torch.full((4,), 1.0)
    noise = torch.ones(4, 10, 3)
    seen = {}

    def zero_den(y, sg, category):
        seen["category"] = category
        return torch.zeros_like(y)
    loss = edm_loss(zero_den, x, s, sigma=sigma, noise=noise, category=torch.arange(4))
    # D − x = 0 so the error is 0; a denoiser returning y has error σ² per element, mean (not sum) = 1
    assert torch.equal(loss, torch.zeros(4)) and torch.equal(seen["category"], torch.arange(4))
    ident = edm_loss(lambda y, sg: y, x, s, sigma=sigma, noise=noise)
    assert torch.allclose(ident, torch.full((4,), 2.0))  # λ(1) = 2, mean error 1


def test_edm_loss_errors():
    s = EDMSettings()
    x = torch.zeros(4, 5, 3)
    with pytest.raises(ValueError, match=r"sigma must have shape \(4,\) to match x \(4, 5, 3\), got \(3,\)"):
        edm_loss(lambda y, sg: y, x, s, sigma=torch.ones(3))
    with pytest.raises(ValueError, match=r"noise must have the shape of x \(4, 5, 3\), got \(4, 5\)"):
        edm_loss(lambda y, sg: y, x, s, noise=torch.ones(4, 5))
    with pytest.raises(ValueError, match="sigma must be positive"):
        edm_loss(lambda y, sg: y, x, s, sigma=torch.zeros(4))
    with pytest.raises(ValueError, match=r"denoiser returned shape \(4, 15\)"):
        edm_loss(lambda y, sg: y.reshape(4, 15), x, s)
    with pytest.raises(ValueError, match=r"x must be a floating tensor of shape \(B, \.\.\.\), got Tensor \(4,\)"):
        edm_loss(lambda y, sg: y, torch.zeros(4), s)


def _heun_scalar_gain(lam: float, steps: torch.Tensor) -> float:
    """Heun's discrete map of the linear 1-D ODE dy/dσ = σ/(λ + σ²)·y, written out in float64."""
    y = 1.0
    t = steps.tolist()
    for i in range(len(t) - 1):
        a, b = t[i], t[i + 1]
        d = a / (lam + a * a) * y
        yn = y + (b - a) * d
        if i < len(t) - 2:
            yn = y + (b - a) * 0.5 * (d + b / (lam + b * b) * yn)
        y = yn
    return y


@pytest.mark.parametrize("steps", [18, 50])
def test_heun_gaussian_matches_ode_map_and_moments(steps):
    s = EDMSettings(num_steps=steps)
    n = 4000
    noise = torch.randn(n, 3, generator=torch.Generator().manual_seed(3))
    x = heun_sample(gaussian_denoiser(), (n, 3), s, noise=noise)
    assert x.shape == (n, 3) and x.dtype == torch.float32
    # For a Gaussian the probability-flow ODE is linear: along eigenvector j, y = (x − μ)·v_j obeys
    # dy/dσ = σ/(λ_j + σ²)·y, whose exact solution scales y by sqrt(λ_j + σ²). Heun's discrete map of it is a
    # scalar recursion: the sampler must reproduce it sample by sample (float32 denoiser calls ⇒ ~1e-5).
    lam, vec = np.linalg.eigh(SIGMA)
    sched = sigma_steps(s)
    gain = np.array([_heun_scalar_gain(l, sched) for l in lam])
    x_start = noise.double().numpy() * s.sigma_max
    heun_map = MU + ((x_start - MU) @ vec) * gain @ vec.T
    err = np.abs(x.double().numpy() - heun_map).max()
    assert err < 2e-4, err
    # the discretisation error of the gain against the exact ODE shrinks as (1/steps)²: ~5 % at 18 steps,
    # ~0.6 % at 50 (measured); only 50 steps are accurate enough for the 4000-sample moment checks below
    exact = np.sqrt(lam / (lam + s.sigma_max ** 2))
    rel = np.abs(gain / exact - 1).max()
    assert rel < (0.07 if steps == 18 else 0.008), rel
    if steps < 50:
        return
    xs = x.double().numpy()
    m = xs.mean(0)
    se_m = np.sqrt(np.diag(SIGMA) / n)
    assert np.all(np.abs(m - MU) < 4 * se_m), (m, MU)
    c = np.cov(xs.T)
    var = np.diag(SIGMA)
    se_c = np.sqrt((np.outer(var, var) + SIGMA ** 2) / n)
    assert np.all(np.abs(c - SIGMA) < 4 * se_c), (c, SIGMA)


def test_heun_gaussian_mixture_2d_moments_and_weights():
    weights = np.array([0.3, 0.5, 0.2])
    means = np.array([[-1.5, 0.0], [1.0, 1.0], [0.5, -2.0]])
    covs = np.array([[[0.10, 0.03], [0.03, 0.05]], [[0.05, 0.0], [0.0, 0.20]], [[0.08, -0.02], [-0.02, 0.08]]])
    s = EDMSettings(num_steps=40)
    n = 4000
    x = heun_sample(mixture_denoiser(weights, means, covs), (n, 2), s, torch.Generator().manual_seed(4))
    xs = x.double().numpy()
    mean = weights @ means
    second = sum(w * (c + np.outer(m, m)) for w, m, c in zip(weights, means, covs))
    cov = second - np.outer(mean, mean)
    se_m = np.sqrt(np.diag(cov) / n)
    assert np.all(np.abs(xs.mean(0) - mean) < 4 * se_m), (xs.mean(0), mean)
    # standard error of sample covariances from the fourth central moments (data-estimated)
    cen = xs - xs.mean(0)
    c_hat = np.cov(xs.T)
    se_c = np.sqrt(np.var(cen[:, :, None] * cen[:, None, :], axis=0) / n)
    assert np.all(np.abs(c_hat - cov) < 4 * se_c), (c_hat, cov)
    # the components are well separated: each sample's nearest mean gives binomial component counts
    lab = np.argmin(((xs[:, None, :] - means[None]) ** 2).sum(-1), axis=1)
    frac = np.bincount(lab, minlength=3) / n
    assert np.all(np.abs(frac - weights) < 4 * np.sqrt(weights * (1 - weights) / n)), frac
    # and the within-component spread matches (the sampler does not blur the modes)
    for k in range(3):
        ck = np.cov(xs[lab == k].T)
        assert np.allclose(np.diag(ck), np.diag(covs[k]), rtol=0.2), (k, ck, covs[k])


def test_heun_1d_mixture_and_few_steps_fail():
    weights, means, covs = np.array([0.5, 0.5]), np.array([[-1.0], [1.0]]), np.array([[[0.01]], [[0.01]]])
    den = mixture_denoiser(weights, means, covs)
    g = torch.Generator().manual_seed(5)
    noise = torch.randn(4000, 1, generator=g)
    x = heun_sample(den, (4000, 1), EDMSettings(num_steps=32), noise=noise).double().numpy()[:, 0]
    assert abs(x.mean()) < 4 * math.sqrt(1.01 / 4000)
    assert abs(x.var() - 1.01) < 4 * 1.01 * math.sqrt(2 / 4000) + 0.02
    # mode spread: narrow modes (std 0.1) must stay narrow
    assert abs(np.abs(x).std() - 0.1) < 0.01
    # with 2 steps the same sampler is visibly wrong: the test above can fail
    y = heun_sample(den, (4000, 1), EDMSettings(num_steps=2), noise=noise).double().numpy()[:, 0]
    assert abs(np.abs(y).std() - 0.1) > 0.05


def test_heun_seeding_cond_and_errors():
    den = gaussian_denoiser()
    s = EDMSettings(num_steps=5)
    a = heun_sample(den, (16, 3), s, torch.Generator().manual_seed(7))
    b = heun_sample(den, (16, 3), s, torch.Generator().manual_seed(7))
    c = heun_sample(den, (16, 3), s, torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    calls = []

    def counting(x, sigma, category):
        calls.append(category)
        return torch.zeros_like(x)
    heun_sample(counting, (2, 4, 3), s, category=torch.tensor([1, 2]))
    assert len(calls) == 2 * 5 - 1  # Heun on all but the last (Euler) step
    with pytest.raises(ValueError, match=r"noise must have shape \(2, 3\), got \(3, 2\)"):
        heun_sample(den, (2, 3), s, noise=torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"shape must be a non-empty tuple of positive sizes, got \(0, 3\)"):
        heun_sample(den, (0, 3), s)
