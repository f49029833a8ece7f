"""The three GEM3D networks: parameter counts, shapes, layers against naive references, invariants."""
import math
import subprocess
import sys

import pytest
import torch

from gem3d_bench.model import AutoencoderConfig, LatentConfig, SkeletonConfig, build, network_config
from gem3d_bench.model.autoencoder import ray_end_points, ray_l1_loss, ray_pair_loss
from gem3d_bench.model.denoisers import LatentVAE
from gem3d_bench.model.layers import (AdaLayerNorm, Attention, FourierEmbed, PackedAttention,
                                      PositionalEmbedding, ViTAttention, fourier_basis)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _count(module):
    return sum(p.numel() for p in module.parameters())


def _randomize_proj_out(net, seed=0):
    # proj_out is zero at init as released (F = 0); tests that need F to depend on its inputs perturb it
    with torch.no_grad():
        w = net.model.proj_out.weight
        w.copy_(torch.randn(w.shape, generator=_gen(seed)) * 0.1)


def _ae_inputs(cfg_b=2, k=40, n=12, q=30, seed=0):
    g = _gen(seed)
    surface = torch.rand(cfg_b, k, 3, generator=g) - 0.5
    medial = (torch.rand(cfg_b, n, 3, generator=g) - 0.5) * 0.5
    ray_index = torch.randint(0, n, (cfg_b, q), generator=g)
    dirs = torch.randn(cfg_b, q, 3, generator=g)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    return surface, medial, ray_index, dirs


# ---------------------------------------------------------------- parameter counts (README numbers)

def test_paper_parameter_counts_on_meta():
    ae = build("autoencoder", device="meta")
    assert next(ae.parameters()).device.type == "meta"
    assert _count(ae.decoder) == pytest.approx(6.306e6, rel=0.01)
    assert _count(ae.encoder) == pytest.approx(2.90e6, rel=0.01)
    assert _count(build("skeleton", device="meta")) == pytest.approx(164.5e6, rel=0.01)
    assert _count(build("latent", device="meta")) == pytest.approx(164.96e6, rel=0.01)


def test_paper_structure_matches_released_widths():
    ae = build("autoencoder", device="meta")
    block = ae.decoder.transformer.blocks[0]
    assert len(ae.decoder.transformer.blocks) == 6
    assert tuple(block.attn.qkv.weight.shape) == (756, 256) and tuple(block.attn.q_bias.shape) == (252,)
    assert tuple(ae.decoder.fc.l4.weight.shape) == (205, 512)
    assert block.attn.heads == 6 and block.norm1.eps == 1e-6  # released decoder: 6 heads of 42 channels
    assert len(ae.encoder.cross_attend_blocks) == 2
    sk = build("skeleton", device="meta")
    assert len(sk.model.transformer_blocks) == 24
    assert tuple(sk.model.proj_out.weight.shape) == (3, 512)
    lat = build("latent", device="meta")
    assert tuple(lat.model.proj_in.weight.shape) == (512, 256)
    # the paper's 256-d diffusion features are an option
    assert tuple(build("skeleton", {"width": 256}, device="meta").model.proj_in.weight.shape) == (256, 256)


@pytest.mark.parametrize("kind", ["autoencoder", "skeleton", "latent"])
def test_tiny_presets_are_small(kind):
    n = _count(build(kind, "tiny"))
    assert 1e5 < n < 6e5


# ---------------------------------------------------------------- configs

def test_config_dict_overrides_and_round_trip():
    cfg = network_config("latent", {"preset": "tiny", "depth": 3})
    assert isinstance(cfg, LatentConfig) and cfg.depth == 3 and cfg.width == 64
    assert network_config("latent", cfg.to_dict()) == cfg
    assert network_config("skeleton", {"width": 256}).width == 256
    assert network_config("skeleton", "paper").sigma_data == 1.0
    assert network_config("skeleton", "paper").num_categories == 55
    ae = network_config("autoencoder", "tiny")
    assert network_config("autoencoder", ae) is ae
    assert network_config("autoencoder", ae.to_dict()) == ae
    assert isinstance(network_config("autoencoder", {}), AutoencoderConfig)
    assert isinstance(network_config("skeleton", {}), SkeletonConfig)


def test_config_errors_name_the_problem():
    with pytest.raises(ValueError, match=r"unknown skeleton config keys \['wdith'\]; allowed keys: .*'width'"):
        network_config("skeleton", {"wdith": 3})
    with pytest.raises(ValueError, match="unknown network kind 'vae'"):
        network_config("vae")
    with pytest.raises(ValueError, match="unknown latent preset 'huge'"):
        network_config("latent", "huge")
    with pytest.raises(ValueError, match="unknown latent preset 'big'"):
        network_config("latent", {"preset": "big"})
    with pytest.raises(ValueError, match=r"width \(100\) must be divisible by heads \(8\)"):
        SkeletonConfig(width=100)
    with pytest.raises(ValueError, match="depth must be an int >= 1, got 0"):
        SkeletonConfig(depth=0)
    with pytest.raises(ValueError, match="sigma_data must be a positive number, got -1"):
        SkeletonConfig(sigma_data=-1)
    with pytest.raises(ValueError, match=r"ray_width \(300\) must exceed .* 307"):
        AutoencoderConfig(ray_width=300)
    with pytest.raises(ValueError, match="must be a preset name, a dict or a AutoencoderConfig, got SkeletonConfig"):
        network_config("autoencoder", SkeletonConfig())
    with pytest.raises(dataclasses_frozen_error()):
        network_config("skeleton").width = 3


def dataclasses_frozen_error():
    import dataclasses
    return dataclasses.FrozenInstanceError


def test_importing_the_package_does_not_import_torch():
    code = "import sys, gem3d_bench.model; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------- layers against naive references

def test_fourier_embed_matches_hand_computation():
    freqs = 3
    emb = FourierEmbed(freqs, 5)
    basis = emb.basis
    assert tuple(basis.shape) == (3, 9) and "basis" in emb.state_dict()
    want_basis = torch.zeros(3, 9)
    for axis in range(3):
        for k in range(freqs):
            want_basis[axis, axis * freqs + k] = (2.0 ** k) * math.pi
    torch.testing.assert_close(basis, want_basis)
    assert torch.equal(fourier_basis(freqs), basis)
    p = torch.tensor([[0.1, -0.3, 0.7]])
    feats = []
    for trig in (math.sin, math.cos):
        for axis in range(3):
            for k in range(freqs):
                feats.append(trig(p[0, axis].item() * (2.0 ** k) * math.pi))
    feats += p[0].tolist()
    feats = torch.tensor(feats, dtype=torch.float32)
    want = emb.mlp.weight @ feats + emb.mlp.bias
    torch.testing.assert_close(emb(p)[0], want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"expects points \(\.\.\., 3\), got shape \(4, 2\)"):
        emb(torch.zeros(4, 2))


def _naive_attention(q, k, v, heads):
    b, n, hd = q.shape
    d = hd // heads
    q = q.view(b, n, heads, d)
    k = k.view(b, k.shape[1], heads, d)
    v = v.view(b, v.shape[1], heads, d)
    logits = torch.einsum("bnhd,bmhd->bhnm", q.double(), k.double()) / math.sqrt(d)
    out = torch.einsum("bhnm,bmhd->bnhd", logits.softmax(-1), v.double())
    return out.reshape(b, n, hd).float()


def test_packed_attention_matches_naive_reference():
    torch.manual_seed(0)
    att = PackedAttention(12, 10, heads=3, dim_head=5)
    x, ctx = torch.randn(2, 7, 12), torch.randn(2, 4, 10)
    k, v = (ctx @ att.to_kv.weight.T).chunk(2, dim=-1)
    want = _naive_attention(x @ att.to_q.weight.T, k, v, 3) @ att.to_out.weight.T + att.to_out.bias
    torch.testing.assert_close(att(x, ctx), want, rtol=1e-4, atol=1e-5)


def test_diffusers_attention_matches_naive_reference():
    torch.manual_seed(1)
    att = Attention(16, heads=4, context_dim=6)
    x, ctx = torch.randn(2, 5, 16), torch.randn(2, 3, 6)
    w = lambda lin: lin.weight.T  # noqa: E731
    want = _naive_attention(x @ w(att.to_q), ctx @ w(att.to_k), ctx @ w(att.to_v), 4)
    want = want @ att.to_out[0].weight.T + att.to_out[0].bias
    torch.testing.assert_close(att(x, ctx), want, rtol=1e-4, atol=1e-5)
    # self-attention when no context is given
    att_self = Attention(16, heads=4)
    want_self = _naive_attention(x @ w(att_self.to_q), x @ w(att_self.to_k), x @ w(att_self.to_v), 4)
    want_self = want_self @ att_self.to_out[0].weight.T + att_self.to_out[0].bias
    torch.testing.assert_close(att_self(x), want_self, rtol=1e-4, atol=1e-5)


def test_vit_attention_with_q_and_v_bias_matches_naive_reference():
    torch.manual_seed(2)
    att = ViTAttention(20, heads=3)  # head width 20 // 3 = 6, so 18 attention channels as released (256/12)
    assert tuple(att.qkv.weight.shape) == (54, 20) and tuple(att.proj.weight.shape) == (20, 18)
    with torch.no_grad():
        att.q_bias.normal_()
        att.v_bias.normal_()
    x = torch.randn(2, 6, 20)
    wq, wk, wv = att.qkv.weight.chunk(3, dim=0)
    q = x @ wq.T + att.q_bias
    k = x @ wk.T  # k has no bias
    v = x @ wv.T + att.v_bias
    want = _naive_attention(q, k, v, 3) @ att.proj.weight.T + att.proj.bias
    torch.testing.assert_close(att(x), want, rtol=1e-4, atol=1e-5)


def test_positional_embedding_matches_edm_formula():
    pe = PositionalEmbedding(8)
    c = torch.tensor([0.3, -1.2])
    out = pe(c)
    for b in range(2):
        for j in range(4):
            f = (1.0 / 10000) ** (j / 4)  # endpoint=False divides by num_channels/2
            assert out[b, j].item() == pytest.approx(math.cos(c[b].item() * f), abs=1e-6)
            assert out[b, 4 + j].item() == pytest.approx(math.sin(c[b].item() * f), abs=1e-6)


def test_ada_layer_norm_matches_hand_computation():
    torch.manual_seed(3)
    norm = AdaLayerNorm(6)
    x, emb = torch.randn(2, 4, 6), torch.randn(2, 6)
    scale_shift = emb @ norm.linear.weight.T + norm.linear.bias  # released: no SiLU inside AdaLN
    scale, shift = scale_shift[:, None, :6], scale_shift[:, None, 6:]
    xn = (x - x.mean(-1, keepdim=True)) / torch.sqrt(x.var(-1, unbiased=False, keepdim=True) + 1e-5)
    torch.testing.assert_close(norm(x, emb), xn * (1 + scale) + shift, rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------- autoencoder

def test_autoencoder_shapes_and_decoder_range():
    torch.manual_seed(0)
    ae = build("autoencoder", "tiny")
    surface, medial, ray_index, dirs = _ae_inputs()
    lat = ae.encode(surface, medial)
    assert lat.shape == (2, 12, 64) and lat.dtype == torch.float32
    feats = ae.decoder.contextualize(medial, lat)
    assert feats.shape == (2, 12, 64)
    r = ae(surface, medial, ray_index, dirs)
    assert r.shape == (2, 30)
    assert bool(((r > 0) & (r < 1)).all())
    torch.testing.assert_close(ae.decoder.radius(feats, ray_index, dirs), r)
    # the ray of query q uses the features of medial point ray_index[q] only
    r0 = ae.decoder.radius(feats[:, :1], torch.zeros_like(ray_index), dirs)
    picked = ray_index == 0
    torch.testing.assert_close(r[picked], r0[picked])


def test_encoder_latent_depends_only_on_its_own_medial_point():
    torch.manual_seed(0)
    ae = build("autoencoder", "tiny")
    surface, medial, _, _ = _ae_inputs()
    full = ae.encode(surface, medial)
    other = medial.clone()
    other[:, 1:] = torch.rand(other[:, 1:].shape, generator=_gen(5))
    changed = ae.encode(surface, other)
    torch.testing.assert_close(changed[:, 0], full[:, 0], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(changed[:, 1], full[:, 1])
    torch.testing.assert_close(ae.encode(surface, medial[:, 3:4])[:, 0], full[:, 3], rtol=1e-5, atol=1e-6)
    # but the surface matters
    assert not torch.allclose(ae.encode(surface.flip(1) * 0.5, medial), full)


def test_autoencoder_input_errors():
    ae = build("autoencoder", "tiny")
    surface, medial, ray_index, dirs = _ae_inputs()
    with pytest.raises(ValueError, match=r"surface must be a \(B, N, 3\) float tensor, got shape \(2, 40\)"):
        ae.encode(surface[..., 0], medial)
    with pytest.raises(ValueError, match="medial has batch size 1, expected 2"):
        ae.encode(surface, medial[:1])
    with pytest.raises(ValueError, match=r"ray_index must be a \(B, Q\) int64 tensor, got shape \(2, 30\) "
                                         r"dtype torch.int32"):
        ae(surface, medial, ray_index.int(), dirs)
    with pytest.raises(ValueError, match=r"ray_index values must lie in \[0, 12\), got range \[0, 12\]"):
        ae(surface, medial, ray_index.clamp(max=11).index_fill(1, torch.tensor([0]), 12), dirs)
    with pytest.raises(ValueError, match=r"ray_dirs must be \(B, Q, 3\)"):
        ae(surface, medial, ray_index, dirs[:, :5])
    with pytest.raises(ValueError, match=r"latents must be \(B, N, 64\)"):
        ae.decoder.contextualize(medial, torch.zeros(2, 12, 32))


def test_ray_losses_match_hand_computation():
    g = _gen(4)
    pred, target = torch.rand(2, 6, generator=g), torch.rand(2, 6, generator=g)
    mask = torch.rand(2, 6, generator=g) > 0.4
    want = sum(abs(pred[i, j] - target[i, j]) for i in range(2) for j in range(6) if mask[i, j]) / mask.sum()
    assert ray_l1_loss(pred, target, mask).item() == pytest.approx(want.item(), rel=1e-6)
    assert ray_l1_loss(pred, target).item() == pytest.approx((pred - target).abs().mean().item())
    assert ray_l1_loss(pred, target, torch.zeros_like(mask)).item() == 0.0
    with pytest.raises(ValueError, match=r"mask must be a bool tensor of shape \(2, 6\), got shape \(2, 6\) "
                                         r"dtype torch.float32"):
        ray_l1_loss(pred, target, mask.float())

    medial = torch.rand(2, 4, 3, generator=g)
    ray_index = torch.randint(0, 4, (2, 6), generator=g)
    dirs = torch.randn(2, 6, 3, generator=g)
    r = torch.rand(2, 6, generator=g) * 0.01
    pairs = torch.tensor([[[0, 1], [2, 5]], [[3, 4], [1, 1]]])
    ends = ray_end_points(medial, ray_index, dirs, r)
    torch.testing.assert_close(ends[1, 2], medial[1, ray_index[1, 2]] + r[1, 2] * dirs[1, 2])
    per_shape = [sum(((ends[b, i] - ends[b, j]) ** 2).sum().item() for i, j in pairs[b].tolist()) / 2
                 for b in range(2)]
    mid = 200.0 * sum(per_shape) / 2  # caps one shape and not the other
    assert min(per_shape) * 200 < mid < max(per_shape) * 200
    for weight, cap in ((200.0, 0.005), (1e-3, 10.0), (200.0, mid)):
        want = sum(min(weight * s, cap) for s in per_shape) / 2  # capped per shape, as released
        got = ray_pair_loss(medial, ray_index, dirs, r, pairs, weight=weight, cap=cap).item()
        assert got == pytest.approx(want, rel=1e-5)
    assert ray_pair_loss(medial, ray_index, dirs, r, torch.zeros(2, 0, 2, dtype=torch.int64)).item() == 0.0


# ---------------------------------------------------------------- denoisers

def _edm_by_hand(sigma, sigma_data):
    s = sigma.double()
    c_skip = sigma_data ** 2 / (s ** 2 + sigma_data ** 2)
    c_out = s * sigma_data / torch.sqrt(s ** 2 + sigma_data ** 2)
    c_in = 1 / torch.sqrt(s ** 2 + sigma_data ** 2)
    return [c.float().view(-1, 1, 1) for c in (c_skip, c_out, c_in)] + [(s.log() / 4).float()]


@pytest.mark.parametrize("sigma_data", [1.0, 0.5])
def test_skeleton_denoiser_preconditioning(sigma_data):
    torch.manual_seed(0)
    net = build("skeleton", {"preset": "tiny", "sigma_data": sigma_data})
    _randomize_proj_out(net)
    g = _gen(1)
    x = torch.randn(3, 10, 3, generator=g)
    sigma = torch.tensor([0.01, 1.0, 40.0])
    cat = torch.tensor([0, 7, 54])
    out = net(x, sigma, cat)
    assert out.shape == (3, 10, 3)
    c_skip, c_out, c_in, c_noise = _edm_by_hand(sigma, sigma_data)
    f = net.model(c_in * x, c_noise, net.category_emb.weight[cat][:, None, :])
    torch.testing.assert_close(out, c_skip * x + c_out * f, rtol=1e-5, atol=1e-5)
    # the category is a real condition
    assert not torch.allclose(net(x, sigma, torch.tensor([1, 7, 54]))[0], out[0])


def test_latent_denoiser_preconditioning_and_skeleton_condition():
    torch.manual_seed(0)
    net = build("latent", "tiny")
    _randomize_proj_out(net)
    g = _gen(2)
    z = torch.randn(2, 9, 64, generator=g)
    skel = torch.rand(2, 9, 3, generator=g) - 0.5
    sigma = torch.tensor([0.2, 3.0])
    cat = torch.tensor([4, 5])
    out = net(z, sigma, cat, skel)
    assert out.shape == (2, 9, 64)
    c_skip, c_out, c_in, c_noise = _edm_by_hand(sigma, 1.0)
    f = net.model(c_in * z, c_noise, net.category_emb(cat)[:, None], skel=net.point_embed(skel))
    torch.testing.assert_close(out, c_skip * z + c_out * f, rtol=1e-5, atol=1e-5)
    moved = skel.clone()
    moved[:, 0] += 0.3
    assert not torch.allclose(net(z, sigma, cat, moved), out)


def test_latent_trunk_adds_the_skeleton_once_or_every_block():
    torch.manual_seed(0)
    released = build("latent", "tiny")
    _randomize_proj_out(released)
    paper = build("latent", {"preset": "tiny", "skel_every_block": True})
    paper.load_state_dict(released.state_dict())
    g = _gen(12)
    z, skel = torch.randn(2, 6, 64, generator=g), torch.rand(2, 6, 3, generator=g)
    c_noise, ctx = torch.tensor([0.1, -0.4]), released.category_emb(torch.tensor([0, 1]))[:, None]
    trunk = released.model
    tokens = trunk.skel_proj(released.point_embed(skel))
    emb = trunk.noise_embedding(c_noise)
    h_once = trunk.proj_in(z) + tokens
    h_every = trunk.proj_in(z)
    for block in trunk.transformer_blocks:
        h_once = block(h_once, emb, ctx)
        h_every = block(h_every + tokens, emb, ctx)
    want_once = trunk.proj_out(trunk.norm(h_once))
    want_every = trunk.proj_out(trunk.norm(h_every))
    torch.testing.assert_close(trunk(z, c_noise, ctx, skel=released.point_embed(skel)), want_once)
    torch.testing.assert_close(paper.model(z, c_noise, ctx, skel=paper.point_embed(skel)), want_every)
    assert not torch.allclose(want_once, want_every)
    with pytest.raises(ValueError, match="skel_every_block must be a bool, got 1"):
        LatentConfig(skel_every_block=1)


def test_zero_init_output_gives_c_skip_x():
    net = build("skeleton", "tiny")
    x = torch.randn(1, 5, 3, generator=_gen(3))
    sigma = torch.tensor([2.0])
    torch.testing.assert_close(net(x, sigma, torch.tensor([0])), x / 5.0)  # c_skip = 1 / (4 + 1)


@pytest.mark.parametrize("kind", ["skeleton", "latent"])
def test_adaln_blocks_use_the_noise_embedding(kind):
    torch.manual_seed(0)
    net = build(kind, "tiny")
    _randomize_proj_out(net)
    dim = 3 if kind == "skeleton" else 64
    x = torch.randn(2, 6, dim, generator=_gen(4))
    ctx = net.category_emb(torch.tensor([1, 2]))[:, None]
    extra = {} if kind == "skeleton" else {"skel": net.point_embed(torch.rand(2, 6, 3, generator=_gen(5)))}
    a = net.model(x, torch.tensor([0.1, 0.1]), ctx, **extra)
    b = net.model(x, torch.tensor([0.1, -0.9]), ctx, **extra)
    torch.testing.assert_close(a[0], b[0])
    assert (a[1] - b[1]).abs().max() > 1e-4
    # the noise reaches the tokens through the AdaLN scale/shift of the blocks
    with torch.no_grad():
        for block in net.model.transformer_blocks:
            for norm in (block.norm1, block.norm2, block.norm3):
                norm.linear.weight.zero_()
    torch.testing.assert_close(net.model(x, torch.tensor([0.1, 0.1]), ctx, **extra),
                               net.model(x, torch.tensor([0.1, -0.9]), ctx, **extra))


def test_denoiser_input_errors():
    sk = build("skeleton", "tiny")
    x = torch.zeros(2, 5, 3)
    with pytest.raises(ValueError, match=r"x must be a \(B, N, 3\) float tensor, got shape \(2, 5, 4\)"):
        sk(torch.zeros(2, 5, 4), torch.ones(2), torch.zeros(2, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"sigma must have shape \(2,\), got \(3,\)"):
        sk(x, torch.ones(3), torch.zeros(2, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"category must be a \(2,\) int64 tensor, got shape \(2,\) dtype torch.float32"):
        sk(x, torch.ones(2), torch.zeros(2))
    with pytest.raises(ValueError, match=r"category values must lie in \[0, 55\), got \[0, 55\]"):
        sk(x, torch.ones(2), torch.tensor([0, 55]))
    lat = build("latent", "tiny")
    with pytest.raises(ValueError, match=r"skeleton \(2, 4, 3\) must have the \(B, N\) of z \(2, 5, 64\)"):
        lat(torch.zeros(2, 5, 64), torch.ones(2), torch.zeros(2, dtype=torch.int64), torch.zeros(2, 4, 3))
    # a scalar sigma is broadcast over the batch
    torch.testing.assert_close(sk(x + 1, torch.tensor(1.0), torch.zeros(2, dtype=torch.int64)),
                               sk(x + 1, torch.ones(2), torch.zeros(2, dtype=torch.int64)))


def test_latent_vae_sample_kl_and_loss():
    vae = LatentVAE(8)
    lat = torch.randn(2, 3, 8, generator=_gen(6))
    mean, logvar = vae.encode(lat)
    torch.testing.assert_close(logvar, vae.logvar_fc(lat))
    with torch.no_grad():
        vae.logvar_fc.bias.fill_(100.0)
    assert vae.encode(lat)[1].max().item() == 20.0
    with torch.no_grad():
        vae.logvar_fc.bias.zero_()
    mean, logvar = vae.encode(lat)
    z1 = vae.sample(mean, logvar, _gen(7))
    torch.testing.assert_close(z1, vae.sample(mean, logvar, _gen(7)))
    eps = torch.randn(mean.shape, generator=_gen(7))
    torch.testing.assert_close(z1, mean + torch.exp(0.5 * logvar) * eps)
    m, lv = torch.tensor([[0.5, -1.0]]), torch.tensor([[0.0, math.log(2.0)]])
    want = 0.5 * ((0.25 + 1 - 1 - 0) + (1.0 + 2.0 - 1 - math.log(2.0))) / 2
    assert LatentVAE.kl(m, lv).item() == pytest.approx(want, rel=1e-6)
    recon = vae.decode(vae.sample(mean, logvar, _gen(8)))
    want_loss = (lat - recon).norm(dim=-1).mean() + 0.01 * LatentVAE.kl(mean, logvar)
    torch.testing.assert_close(vae.loss(lat, _gen(8)), want_loss)


# ---------------------------------------------------------------- gradients

@pytest.mark.parametrize("kind", ["autoencoder", "skeleton", "latent"])
def test_gradient_reaches_every_parameter(kind):
    torch.manual_seed(0)
    net = build(kind, "tiny")
    g = _gen(9)
    if kind == "autoencoder":
        surface, medial, ray_index, dirs = _ae_inputs()
        loss = net(surface, medial, ray_index, dirs).sum()
    else:
        _randomize_proj_out(net)
        sigma, cat = torch.tensor([0.5, 2.0]), torch.tensor([3, 9])
        if kind == "skeleton":
            loss = net(torch.randn(2, 8, 3, generator=g), sigma, cat).square().sum()
        else:
            lat = torch.randn(2, 8, 64, generator=g)
            mean, logvar = net.latent_encoder.encode(lat)
            z = net.latent_encoder.sample(mean, logvar, g)
            den = net(z, sigma, cat, torch.rand(2, 8, 3, generator=g))
            loss = net.latent_encoder.decode(den).square().sum() + LatentVAE.kl(mean, logvar)
    loss.backward()
    dead = [n for n, p in net.named_parameters() if p.grad is None or not bool((p.grad != 0).any())]
    assert dead == []
