"""Loading released GEM3D checkpoints: key lists of the released files, weight-norm folding, clear errors."""
import argparse
import os
import re
from pathlib import Path

import pytest
import torch

from gem3d_bench.model import build, load_released
from gem3d_bench.model.layers import fourier_basis
from gem3d_bench.model.released import KNOWN_UNUSED, check_mapped, map_released_state

REFERENCE = Path(os.environ.get("GEM3D_SHARED", Path(__file__).resolve().parents[1].parent / "shared")) \
    / "model_reference"
KEY_FILES = {"autoencoder": "released_autoencoder_keys.txt",
             "skeleton": "released_skeleton_diffusion_keys.txt",
             "latent": "released_latent_diffusion_keys.txt"}
RAY_LAYERS = ("l1", "l2", "l3", "l4", "l5", "l6", "l7", "l_out")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _released_keys(kind):
    path = REFERENCE / KEY_FILES[kind]
    if not path.is_file():
        pytest.skip(f"released key list not found at {path} (needs /work/shared/model_reference)")
    keys = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        m = re.fullmatch(r"(\S+) \(([\d, ]*)\)", line.strip())
        assert m, f"unparsed key-list line {line!r}"
        keys.append((m.group(1), tuple(int(s) for s in m.group(2).replace(" ", "").split(",") if s)))
    return keys


def _namespace_layout(state):
    return {"model": state, "optimizer": {"state": {}, "param_groups": [{"lr": 1e-4, "params": [0, 1]}]},
            "epoch": 7, "scaler": {"scale": 65536.0, "growth_tracker": 3},
            "args": argparse.Namespace(batch_size=16, lr=1e-4, point_cloud_size=2048)}


# ---------------------------------------------------------------- released key lists (paper networks, meta)

@pytest.mark.parametrize("kind", ["autoencoder", "skeleton", "latent"])
def test_released_key_lists_map_onto_paper_networks(kind):
    keys = _released_keys(kind)
    state = {name: torch.empty(shape, device="meta") for name, shape in keys}
    mapped, skipped, problems = map_released_state(state, kind)
    assert problems == []
    model = build(kind, "paper", device="meta")
    expected = {n: t.shape for n, t in model.state_dict().items()}
    check_mapped(expected, mapped, problems, KEY_FILES[kind])  # raises on any unmapped/missing/mis-shaped
    assert set(mapped) == set(expected)
    # every released tensor is consumed or a known-unused one
    consumed = set(skipped)
    for name in state:
        stem = re.sub(r"\.weight_[gv]$", ".weight", name)
        if stem in mapped:
            consumed.add(name)
    assert consumed == set(state)
    if kind == "autoencoder":
        assert "decoder.log_sigma" in skipped and any(n.startswith("encoder.layers.23.") for n in skipped)
        assert not any(n.startswith(("encoder.cross_attend_blocks", "decoder.fc")) for n in skipped)
        assert tuple(mapped["decoder.fc.l4.weight"].shape) == (205, 512)
    elif kind == "skeleton":
        assert sorted(skipped) == ["point_embed.basis", "point_embed.mlp.bias", "point_embed.mlp.weight"]
    else:
        assert skipped == []


def test_released_autoencoder_file_loads_and_matches_hand_folded_reference(tmp_path):
    keys = _released_keys("autoencoder")
    g = _gen(0)
    state = {}
    for name, shape in keys:
        if name.endswith("basis"):
            state[name] = fourier_basis(8)
        elif name.endswith("weight_g"):
            state[name] = 0.5 + torch.rand(shape, generator=g)
        else:
            state[name] = torch.randn(shape, generator=g) * 0.05
    path = tmp_path / "skelnet_skelrays_reg_abs_loss_min_sdf_1000_rays_8_heads.pth"
    torch.save(state, path)  # the released autoencoder file is a plain state dict
    model = load_released(path, "autoencoder")
    assert not model.training
    ours = model.state_dict()
    for name, value in state.items():
        if name in ours:
            assert torch.equal(ours[name], value), name

    # the per-ray MLP by hand, W = g * v / ||v|| per output row, in float64
    def lin(x, layer):
        v = state[f"decoder.fc.{layer}.weight_v"].double()
        w = state[f"decoder.fc.{layer}.weight_g"].double() * v / v.norm(dim=1, keepdim=True)
        return x @ w.T + state[f"decoder.fc.{layer}.bias"].double()

    feats = torch.randn(1, 5, 256, generator=g)
    ray_index = torch.tensor([[0, 4, 2, 2, 1, 3]])
    dirs = torch.nn.functional.normalize(torch.randn(1, 6, 3, generator=g), dim=-1)
    proj = dirs.double() @ state["decoder.fc.basis"].double()
    # released input order: raw direction, its sin and cos features, then the medial point's features
    inp = torch.cat([dirs[0].double(), proj.sin()[0], proj.cos()[0], feats[0, ray_index[0]].double()], dim=-1)
    x = inp
    for layer in RAY_LAYERS[:4]:
        x = lin(x, layer).relu()
    x = torch.cat([x, inp], dim=-1)
    for layer in RAY_LAYERS[4:7]:
        x = lin(x, layer).relu()
    want = torch.sigmoid(lin(x, "l_out"))[:, 0]
    with torch.no_grad():
        got = model.decoder.radius(feats, ray_index, dirs)[0]
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-6)

    # the whole autoencoder equals a network handed the same values directly
    direct = build("autoencoder").eval()  # eval: the decoder's stochastic depth is off, as in the loaded one
    values = {n: state[n] for n in direct.state_dict() if n in state}
    for layer in RAY_LAYERS:
        v = state[f"decoder.fc.{layer}.weight_v"].double()
        values[f"decoder.fc.{layer}.weight"] = (state[f"decoder.fc.{layer}.weight_g"].double() * v
                                                / v.norm(dim=1, keepdim=True)).float()
    direct.load_state_dict(values, strict=True)
    surface = torch.rand(1, 64, 3, generator=g) - 0.5
    medial = (torch.rand(1, 5, 3, generator=g) - 0.5) * 0.5
    with torch.no_grad():
        torch.testing.assert_close(model(surface, medial, ray_index, dirs),
                                   direct(surface, medial, ray_index, dirs), rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------- self-contained (tiny networks)

def _released_autoencoder_state(model, seed=1):
    """Our tiny autoencoder's weights in the released layout: weight norm, unused tensors, 'module.' prefix."""
    g = _gen(seed)
    state = {}
    for name, value in model.state_dict().items():
        m = re.fullmatch(r"decoder\.fc\.(l\d|l_out)\.weight", name)
        if m:
            scale = 0.5 + torch.rand(value.shape[0], 1, generator=g)  # v = W * s; g = ||W|| gives back W
            state[f"module.{name}_g"] = value.norm(dim=1, keepdim=True)
            state[f"module.{name}_v"] = value * scale
        else:
            state[f"module.{name}"] = value.clone()
    state["module.encoder.layers.0.0.fn.to_qkv.weight"] = torch.randn(12, 4, generator=g)
    state["module.encoder.proj.weight"] = torch.randn(64, 8, generator=g)
    state["module.encoder.mean_fc.bias"] = torch.randn(8, generator=g)
    state["module.encoder.logvar_fc.bias"] = torch.randn(8, generator=g)
    state["module.encoder.to_outputs.weight"] = torch.randn(1, 128, generator=g)
    state["module.decoder.log_sigma"] = torch.zeros(1)
    return state


def _ae_inputs(seed=2):
    g = _gen(seed)
    surface = torch.rand(2, 32, 3, generator=g) - 0.5
    medial = (torch.rand(2, 7, 3, generator=g) - 0.5) * 0.5
    ray_index = torch.randint(0, 7, (2, 20), generator=g)
    dirs = torch.nn.functional.normalize(torch.randn(2, 20, 3, generator=g), dim=-1)
    return surface, medial, ray_index, dirs


def test_tiny_autoencoder_round_trip_through_released_layout(tmp_path):
    torch.manual_seed(0)
    direct = build("autoencoder", "tiny").eval()  # eval: no stochastic depth, as in the loaded network
    path = tmp_path / "ae.pth"
    torch.save(_released_autoencoder_state(direct), path)
    loaded = load_released(path, "autoencoder", "tiny")
    ours = loaded.state_dict()
    assert set(ours) == set(direct.state_dict())
    for name, value in direct.state_dict().items():
        torch.testing.assert_close(ours[name], value, rtol=1e-6, atol=1e-7)
    with torch.no_grad():
        torch.testing.assert_close(loaded(*_ae_inputs()), direct(*_ae_inputs()), rtol=1e-5, atol=1e-6)
    assert all(p.requires_grad for p in loaded.parameters())


@pytest.mark.parametrize("kind", ["skeleton", "latent"])
def test_tiny_diffusion_round_trip_through_checkpoint_dict(tmp_path, kind):
    torch.manual_seed(0)
    direct = build(kind, "tiny")
    with torch.no_grad():
        direct.model.proj_out.weight.normal_(0, 0.1)  # zero at init; make F visible in the output
    state = {f"module.{n}": v.clone() for n, v in direct.state_dict().items()}
    if kind == "skeleton":  # released skeleton files carry an unused top-level point_embed
        state["point_embed.basis"] = fourier_basis(4)
        state["point_embed.mlp.weight"] = torch.randn(64, 27)
        state["point_embed.mlp.bias"] = torch.randn(64)
    path = tmp_path / f"checkpoint_{kind}.pth"
    torch.save(_namespace_layout(state), path)
    loaded = load_released(path, kind, "tiny")
    for name, value in direct.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name
    g = _gen(3)
    sigma, cat = torch.tensor([0.3, 5.0]), torch.tensor([2, 40])
    if kind == "skeleton":
        args = (torch.randn(2, 9, 3, generator=g), sigma, cat)
    else:
        args = (torch.randn(2, 9, 64, generator=g), sigma, cat, torch.rand(2, 9, 3, generator=g))
    with torch.no_grad():
        torch.testing.assert_close(loaded(*args), direct(*args))


# ---------------------------------------------------------------- errors

def test_misshaped_unknown_and_missing_tensors_are_listed(tmp_path):
    direct = build("autoencoder", "tiny")
    state = _released_autoencoder_state(direct)
    state["module.decoder.embed.0.weight"] = torch.zeros(64, 26)
    state["module.decoder.extra.weight"] = torch.zeros(3)
    del state["module.encoder.point_embed.mlp.bias"]
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(ValueError) as err:
        load_released(path, "autoencoder", "tiny")
    msg = str(err.value)
    assert str(path) in msg
    assert "1 mis-shaped tensors: decoder.embed.0.weight: expected (64, 27), got (64, 26)" in msg
    assert "1 unmapped (unknown) tensors: decoder.extra.weight (3,)" in msg
    assert "1 missing tensors: encoder.point_embed.mlp.bias (64,)" in msg


def test_released_paper_file_into_tiny_config_fails_readably(tmp_path):
    state = {f"module.{n}": v for n, v in build("skeleton", "tiny").state_dict().items()}
    path = tmp_path / "skel.pth"
    torch.save(_namespace_layout(state), path)
    with pytest.raises(ValueError, match=r"mis-shaped tensors: .*expected \(512, 512\), got \(64, 64\).*more"):
        load_released(path, "skeleton", "paper")


def test_weight_norm_half_without_partner(tmp_path):
    state = _released_autoencoder_state(build("autoencoder", "tiny"))
    del state["module.decoder.fc.l2.weight_v"]
    path = tmp_path / "half.pth"
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"cannot be mapped: decoder\.fc\.l2\.weight_g \(128, 1\): weight-norm g "
                                         r"without decoder\.fc\.l2\.weight_v.*missing tensors: decoder\.fc\.l2\.weight"):
        load_released(path, "autoencoder", "tiny")


def test_unreadable_and_wrong_files(tmp_path):
    with pytest.raises(ValueError, match=r"released checkpoint not found: .*nope\.pth"):
        load_released(tmp_path / "nope.pth", "skeleton")
    path = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], path)
    with pytest.raises(ValueError, match=r"holds a list, expected a state dict"):
        load_released(path, "skeleton")
    path = tmp_path / "odd_args.pth"
    ckpt = _namespace_layout({"x": torch.zeros(1)})
    ckpt["args"] = Path("/somewhere")  # only argparse.Namespace is allow-listed for weights_only
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match=r"cannot read released checkpoint .*odd_args\.pth: UnpicklingError"):
        load_released(path, "skeleton")
    path = tmp_path / "not_tensor.pth"
    torch.save({"model": {"a": torch.zeros(1), "b": 3}}, path)
    with pytest.raises(ValueError, match=r"entry 'b' is a int, not a tensor"):
        load_released(path, "latent")
    with pytest.raises(ValueError, match="unknown network kind 'vae'"):
        map_released_state({}, "vae")
    assert set(KNOWN_UNUSED) == {"autoencoder", "skeleton", "latent", "skeleton_predictor"}
