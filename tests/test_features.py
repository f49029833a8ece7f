"""Feature extractors (default numpy one, Point-BERT architecture) and the feature cache."""
import glob
import warnings

import numpy as np
import pytest
import torch

from gem3d_bench.metrics import fid
from gem3d_bench.metrics.features import available_extractors, get_extractor
from gem3d_bench.metrics.features.cache import FeatureCache, cache_key
from gem3d_bench.metrics.features.default import splitmix64_uniform
from gem3d_bench.metrics.features.pointbert import (PointBertEncoder, PointBertExtractor, group_points,
                                                    to_unit_sphere)


def blobs(rng, b, n=512):
    return rng.normal(size=(b, n, 3)) * rng.uniform(0.2, 1.0, size=(b, 1, 3))


# --- default extractor -------------------------------------------------------------------------

def test_splitmix64_known_vector():
    # SplitMix64 seeded with 0 starts 0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4
    u = splitmix64_uniform(0, 2)
    assert u[0] == (0xE220A8397B1DCDAF >> 11) / 2**53
    assert u[1] == (0x6E789E6AA1B965F4 >> 11) / 2**53


def test_default_deterministic_and_invariant():
    rng = np.random.default_rng(0)
    x = blobs(rng, 3)
    a, b = get_extractor("default"), get_extractor("default")
    assert a.params_hash == b.params_hash
    fa = a.extract(x)
    assert fa.shape == (3, a.dim) and fa.dtype == np.float64
    np.testing.assert_array_equal(fa, b.extract(x))
    # translation and uniform scale do not change the features (the cloud is put in the unit cube)
    np.testing.assert_allclose(a.extract(x * 3.0 + 5.0), fa, atol=1e-9)
    assert np.linalg.norm(fa[0] - fa[1]) > 1e-3
    info = a.info()
    assert info["name"] == "default" and info["hash"] == a.params_hash and info["version"]


def test_default_bad_input():
    e = get_extractor("default")
    with pytest.raises(ValueError, match=r"clouds must have shape \(n, N, 3\), got \(4, 3\)"):
        e.extract(np.zeros((4, 3)))
    x = np.zeros((2, 10, 3))
    x[1, 3, 2] = np.nan
    with pytest.raises(ValueError, match="contain NaN"):
        e.extract(x)
    with pytest.raises(ValueError, match="unknown feature extractor 'inception'"):
        get_extractor("inception")
    assert available_extractors()["default"] is None


def _fixture_clouds(root, per_synset=None):
    import trimesh

    from gem3d_bench.geometry.sampling import fps_surface

    out, cats = [], []
    for f in sorted(glob.glob(str(root / "shapenet/ShapeNetCore.v2/*/*/models/model_normalized.obj"))):
        m = trimesh.load(f, force="mesh", process=False, skip_materials=True)
        v = np.asarray(m.vertices)
        lo, hi = v.min(0), v.max(0)
        m = trimesh.Trimesh((v - (lo + hi) / 2) / (hi - lo).max(), m.faces, process=False)
        p, _, _, _ = fps_surface(m, 2048, 20_000, np.random.default_rng(0))
        out.append(p)
        cats.append(f.split("/")[-4])
    return np.stack(out), np.array(cats)


@pytest.mark.shared
def test_default_separates_shapenet_categories(shared_data):
    x, cats = _fixture_clouds(shared_data)
    f = get_extractor("default").extract(x)
    d = np.linalg.norm(f[:, None] - f[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    acc = (cats[d.argmin(1)] == cats).mean()
    print(f"leave-one-out 1-NN category accuracy of default features: {acc:.3f} ({len(x)} shapes)")
    assert acc >= 0.75
    chairs, benches = f[cats == "03001627"], f[cats == "02828884"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        within = fid(chairs[::2], chairs[1::2])
        across = fid(chairs[::2], benches[::2])
    assert within < across


# --- Point-BERT ----------------------------------------------------------------------------------

def test_grouping_matches_naive():
    rng = np.random.default_rng(1)
    x = rng.random((2, 200, 3))
    nb, center = group_points(torch.from_numpy(x), 8, 5)
    for b in range(2):
        chosen = [0]
        d = np.full(200, np.inf)
        for _ in range(7):
            d = np.minimum(d, ((x[b] - x[b, chosen[-1]]) ** 2).sum(1))
            chosen.append(int(d.argmax()))
        np.testing.assert_allclose(center[b].numpy(), x[b, chosen])
        for g, c in enumerate(chosen):
            knn = np.argsort(((x[b] - x[b, c]) ** 2).sum(1))[:5]
            got = nb[b, g].numpy() + x[b, c]
            assert sorted(map(tuple, got.round(12))) == sorted(map(tuple, x[b, knn].round(12)))


@pytest.fixture(scope="module")
def pointbert_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    model = PointBertEncoder()
    state = {f"module.base_model.{k}": v for k, v in model.state_dict().items()}
    state["module.base_model.cls_head_finetune.0.weight"] = torch.zeros(3, 3)  # a head the encoder ignores
    path = tmp_path_factory.mktemp("pb") / "pointbert.pth"
    torch.save({"base_model": state, "epoch": 1}, path)
    return path, model.eval()


def test_pointbert_loads_and_matches_model(pointbert_ckpt):
    path, model = pointbert_ckpt
    e = get_extractor("pointbert", checkpoint=path)
    assert isinstance(e, PointBertExtractor) and e.dim == 768
    assert e.load_info["ignored"] == ["module.base_model.cls_head_finetune.0.weight"]
    n_blocks = len(model.blocks.blocks)
    assert n_blocks == 12 and model.cls_token.shape[-1] == 384 and model.blocks.blocks[0].attn.num_heads == 6
    rng = np.random.default_rng(2)
    x = blobs(rng, 3, 256) * 4 + 1
    f = e.extract(x)
    assert f.shape == (3, 768) and np.isfinite(f).all()
    with torch.no_grad():
        ref = model(torch.from_numpy(to_unit_sphere(x).astype(np.float32))).double().numpy()
    np.testing.assert_allclose(f, ref, rtol=1e-5, atol=1e-6)
    assert e.params_hash == get_extractor("pointbert", checkpoint=path).params_hash


def test_pointbert_bad_checkpoints(tmp_path, pointbert_ckpt):
    with pytest.raises(ValueError, match="needs a local checkpoint path"):
        get_extractor("pointbert")
    with pytest.raises(ValueError, match="pointbert checkpoint not found: .*missing.pth"):
        get_extractor("pointbert", checkpoint=tmp_path / "missing.pth")
    path, model = pointbert_ckpt
    partial = {k: v for k, v in model.state_dict().items() if not k.startswith("norm.")}
    p = tmp_path / "partial.pth"
    torch.save(partial, p)
    with pytest.raises(ValueError, match="lacks 2 encoder parameters, e.g. norm.weight"):
        get_extractor("pointbert", checkpoint=p)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="could not read pointbert checkpoint"):
        get_extractor("pointbert", checkpoint=junk)


# --- cache -----------------------------------------------------------------------------------------

def test_feature_cache(tmp_path):
    rng = np.random.default_rng(3)
    x = blobs(rng, 2, 128)
    e = get_extractor("default")
    cache = FeatureCache(tmp_path / "c")
    a = cache.extract(e, x)
    b = cache.extract(e, x)
    assert (cache.hits, cache.misses) == (1, 1)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, e.extract(x))
    files = list((tmp_path / "c").iterdir())
    assert [f.suffix for f in files] == [".npy"]  # no temporary files left behind
    y = x.copy()
    y[0, 0, 0] += 1e-3
    assert cache_key(e, y) != cache_key(e, x)
    cache.extract(e, y)
    assert cache.misses == 2
    files[0].write_bytes(b"corrupt")  # a damaged entry is recomputed, not trusted
    c2 = FeatureCache(tmp_path / "c")
    np.testing.assert_array_equal(c2.extract(e, x if cache_key(e, x) in files[0].name else y),
                                  e.extract(x if cache_key(e, x) in files[0].name else y))
    assert c2.misses == 1
