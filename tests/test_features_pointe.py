"""Point-E's PointNet++ SSG extractor (P-FID / P-IS): layout, kernels against naive loops, loading, P-IS."""
import math

import numpy as np
import pytest
import torch

from gem3d_bench.metrics.features import get_extractor
from gem3d_bench.metrics.features.pointe import (PointNet2SSG, ball_query, farthest_points, load_pointe_state,
                                                 normalize_unit_sphere)
from gem3d_bench.metrics.fid import inception_score
from gem3d_bench.geometry.sampling import farthest_point_sample

# the published layout (point_e/evals/pointnet2_cls_ssg.py with num_class=40, width_mult=2): a few names/shapes
LAYOUT = {"sa1.mlp_convs.0.weight": (128, 3, 1, 1), "sa1.mlp_convs.2.weight": (256, 128, 1, 1),
          "sa2.mlp_convs.0.weight": (256, 259, 1, 1), "sa2.mlp_bns.2.running_var": (512,),
          "sa3.mlp_convs.0.weight": (512, 515, 1, 1), "sa3.mlp_convs.2.weight": (2048, 1024, 1, 1),
          "fc1.weight": (1024, 2048), "bn1.running_mean": (1024,), "fc2.weight": (512, 1024),
          "bn2.weight": (512,), "fc3.weight": (40, 512), "fc3.bias": (40,)}


def test_state_dict_has_the_published_layout():
    sd = PointNet2SSG().state_dict()
    for k, shape in LAYOUT.items():
        assert tuple(sd[k].shape) == shape, k
    assert len([k for k in sd if k.startswith("sa")]) == 3 * 3 * 7  # conv w/b + bn w/b/mean/var/count


def test_fps_equals_the_geometry_kernel_and_ball_query_a_naive_loop():
    rng = np.random.default_rng(0)
    pts = rng.random((2, 300, 3)).astype(np.float32)
    t = torch.from_numpy(pts)
    idx = farthest_points(t, 20, torch.tensor([0, 5]))
    assert idx[0].tolist() == farthest_point_sample(pts[0].astype(np.float64), 20, start=0).tolist()
    assert idx[1].tolist() == farthest_point_sample(pts[1].astype(np.float64), 20, start=5).tolist()
    centres = t[:, :7]
    got = ball_query(0.25, 8, t, centres).numpy()
    for b in range(2):
        for s in range(7):
            d2 = ((pts[b] - pts[b, s]) ** 2).sum(-1)
            members = [i for i in range(300) if d2[i] <= 0.25 ** 2][:8]
            members += [members[0]] * (8 - len(members))
            assert got[b, s].tolist() == members


def _checkpoint(tmp_path, seed=0, wrap=True):
    torch.manual_seed(seed)
    m = PointNet2SSG()
    for mod in m.modules():  # non-trivial BN statistics, as a trained checkpoint has
        if isinstance(mod, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            mod.running_mean.uniform_(-0.1, 0.1)
            mod.running_var.uniform_(0.5, 1.5)
    p = tmp_path / "pointnet.pt"
    torch.save({"model_state_dict": m.state_dict()} if wrap else m.state_dict(), p)
    return p, m


@pytest.mark.slow  # six forward passes of the full-width network (about 20 GFLOP) on the CPU
def test_extractor_loads_the_checkpoint_layout_and_gives_features_and_probabilities(tmp_path):
    p, m = _checkpoint(tmp_path)
    ext = get_extractor("pointe", checkpoint=p, fps_start="zero")
    rng = np.random.default_rng(1)
    clouds = rng.normal(size=(2, 520, 3)) * [0.3, 0.1, 0.2] + 5.0  # off-centre, unnormalised
    # one pass over the clouds and a scaled, shifted copy: unit-sphere normalisation makes them equal
    f, probs = ext.extract_with_probabilities(np.concatenate([clouds, clouds * 3.0 - 1.0]))
    assert f.shape == (4, 512) and probs.shape == (4, 40) and ext.dim == 512
    np.testing.assert_allclose(probs.sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(f[2:], f[:2], atol=1e-4)
    # the same forward pass by hand: unit-sphere clouds in float32 through the network loaded from the file
    x = torch.from_numpy(normalize_unit_sphere(clouds).astype(np.float32))
    with torch.no_grad():
        logp, feats = m.eval()(x, torch.zeros(2, dtype=torch.long))
    np.testing.assert_allclose(f[:2], feats.double().numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(probs[:2], logp.exp().double().numpy(), rtol=1e-5, atol=1e-6)
    info = ext.info()
    assert info["name"] == "pointe" and info["reference_points"] == 4096 and len(info["hash"]) == 16
    other = get_extractor("pointe", checkpoint=_checkpoint(tmp_path, seed=1, wrap=False)[0], fps_start="zero")
    assert other.info()["hash"] != info["hash"]


def test_fps_starts_at_the_batch_row_as_point_e_in_eval_mode(tmp_path, monkeypatch):
    p, _ = _checkpoint(tmp_path)
    ext = get_extractor("pointe", checkpoint=p, batch_size=3)
    seen = []

    def record(x, start):
        seen.append(start.tolist())
        return torch.zeros(len(x), 40).log_softmax(-1), torch.zeros(len(x), 512)

    monkeypatch.setattr(ext.model, "forward", record)
    ext.extract_with_probabilities(np.random.default_rng(0).random((5, 512, 3)))
    assert seen == [[0, 1, 2], [0, 1]]  # row index within each batch (Point-E: deterministic=not training)


def test_checkpoint_refusals(tmp_path):
    with pytest.raises(ValueError, match="pointe checkpoint not found: .*never downloaded"):
        load_pointe_state(tmp_path / "none.pt", PointNet2SSG())
    torch.save({"model_state_dict": {"fc1.weight": torch.zeros(2, 2)}}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="does not have the PointNet\\+\\+ SSG layout: missing"):
        load_pointe_state(tmp_path / "bad.pt", PointNet2SSG())
    sd = PointNet2SSG(width=1).state_dict()
    torch.save({"model_state_dict": sd}, tmp_path / "w1.pt")
    with pytest.raises(ValueError, match=r"sa1.mlp_convs.0.weight has shape \(64, 3, 1, 1\), the network .*expects "
                                         r"\(128, 3, 1, 1\)"):
        load_pointe_state(tmp_path / "w1.pt", PointNet2SSG())
    with pytest.raises(ValueError, match="needs a local checkpoint path"):
        get_extractor("pointe")


def test_inception_score_hand_cases():
    assert inception_score(np.full((10, 4), 0.25)) == pytest.approx(1.0)  # uninformative classifier
    assert inception_score(np.eye(4)) == pytest.approx(4.0)  # confident and diverse: C
    p = np.array([[1.0, 0.0], [0.5, 0.5]])
    # marginal (0.75, 0.25): KL rows log(4/3) and 0.5 log(2/3) + 0.5 log 2 → exp(mean)
    want = math.exp(0.5 * (math.log(4 / 3) + 0.5 * math.log(0.5 / 0.75) + 0.5 * math.log(0.5 / 0.25)))
    assert inception_score(p) == pytest.approx(want)
    assert inception_score(np.eye(4), split_size=2) == pytest.approx(2.0)  # mean over splits
    with pytest.raises(ValueError, match=r"rows of probabilities .*shape \(1, 2\)"):
        inception_score(np.array([[0.7, 0.7]]))
