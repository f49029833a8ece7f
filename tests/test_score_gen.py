"""``score gen``: sample discovery, reference loading, result JSON, errors, and end to end on real data."""
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import trimesh

from gem3d_bench.metrics.registry import lookup
from gem3d_bench.errors import UserError
from gem3d_bench.scoring.gen import GenConfig, score_generation
from gem3d_bench.scoring.predictions import find_gen_samples as find_sample_files

N = 64
ALL = {"mmd_cd", "cov_cd", "1nna_cd", "mmd_emd", "cov_emd", "1nna_emd", "fid", "kid", "kid_std",
       "prd_precision", "prd_recall", "ipr_precision", "ipr_recall"}


class FakeDataset:
    """The slice of the reader's Dataset that score gen uses."""

    frame = "unit_cube"
    config = {"stages": {"surface": {"dense_points": 3000}}}

    def __init__(self, df, path="fake"):
        self.df, self.path = df, Path(path)
        self.columns = list(df.columns)

    def shapes(self, columns=None, categories=None, splits=None):
        d = self.df
        if categories is not None:
            d = d[d["category"].isin(list(categories))]
        if splits is not None:
            d = d[d["split"].isin(list(splits))]
        return (d[columns] if columns else d).reset_index(drop=True)


def cloud(rng, kind, n=N):
    p = rng.normal(size=(n, 3)) * (np.array([0.4, 0.1, 0.1]) if kind == "chair" else np.array([0.1, 0.4, 0.2]))
    return p + rng.normal(size=3) * 0.02


@pytest.fixture
def fake(tmp_path):
    rng = np.random.default_rng(0)
    rows = []
    for cat, syn in [("chair", "03001627"), ("table", "04379243")]:
        for i in range(4):
            rows.append({"shape_id": f"{syn}/m{i}", "category": cat, "synset": syn,
                         "split": "test" if i < 3 else "train", "surface_points": cloud(rng, cat).astype(np.float32)})
    ds = FakeDataset(pd.DataFrame(rows))
    samples = tmp_path / "gen"
    samples.mkdir()
    for i in range(4):
        np.save(samples / f"03001627-{i}-0.npy", cloud(rng, "chair"))
    for i in range(3):
        np.save(samples / f"04379243-{i}-0.npy", cloud(rng, "table"))
    np.save(samples / "03001627_gen_skel_seed_0.npy", rng.normal(size=(N, 3)))  # a skeleton, not a sample
    trimesh.creation.box(extents=(0.1, 0.8, 0.3)).export(samples / "04379243-9-0.ply")  # a mesh sample
    return ds, samples


def cfg(samples, cats, **kw):
    logs = []
    kw.setdefault("bootstrap", 50)  # intervals are exercised here at a small replicate count (test time)
    c = GenConfig(samples=samples, ref=None, categories=cats, log=logs.append, kid_subsets=5, **kw)
    return c, logs


def test_two_categories_by_prefix(fake):
    ds, samples = fake
    c, logs = cfg(samples, ["chair", "04379243"], emd="exact")
    res = score_generation(c, dataset=ds)
    assert res["kind"] == "gen_results" and res["schema_version"] == 2 and res["method"] == "gen"
    assert set(res["categories"]) == {"chair", "table"}
    chair, table = res["categories"]["chair"], res["categories"]["table"]
    assert chair["synset"] == "03001627" and table["synset"] == "04379243"
    assert chair["counts"] == {"samples": 4, "references": 3, "points": N}
    assert table["counts"]["samples"] == 4  # 3 clouds + the mesh, sampled to N points
    assert "04379243-9-0.ply" in table["sample_files"] and not any("skel" in f for f in chair["sample_files"])
    for c_ in (chair, table):
        assert set(c_["metrics"]) == ALL
        assert all(np.isfinite(v) for v in c_["metrics"].values())
        for k in c_["metrics"]:
            lookup(k)  # every key is a registered metric name
        assert 0 < c_["details"]["emd"]["fraction_solved"] <= 1
    assert res["features"]["name"] == "default" and len(res["features"]["hash"]) == 16
    assert res["conventions"]["chamfer"] == "pointflow" and res["conventions"]["emd"] == "exact"
    assert res["seeds"]["seed"] == 0 and res["timing"]["seconds_total"] > 0
    assert any("3x the references" in w for w in res["warnings"])
    json.dumps(res)  # serialisable


def test_subfolders_and_single_category(fake, tmp_path):
    ds, samples = fake
    root = tmp_path / "by_cat"
    (root / "chair").mkdir(parents=True)
    for p in samples.glob("03001627-*.npy"):
        (root / "chair" / p.name).write_bytes(p.read_bytes())
    files = find_sample_files(root, "03001627", "chair", several=True)
    assert len(files) == 4
    c, _ = cfg(root, ["chair"], emd="none")
    res = score_generation(c, dataset=ds)
    assert "mmd_emd" not in res["categories"]["chair"]["metrics"]
    assert res["categories"]["chair"]["metrics"]["cov_cd"] > 0


def test_deterministic(fake):
    ds, samples = fake
    a = score_generation(cfg(samples, ["table"], emd="none")[0], dataset=ds)
    b = score_generation(cfg(samples, ["table"], emd="none")[0], dataset=ds)
    assert a["categories"]["table"]["metrics"] == b["categories"]["table"]["metrics"]


def test_errors(fake):
    ds, samples = fake
    with pytest.raises(ValueError, match="no references for category 'airplane'"):
        score_generation(cfg(samples, ["airplane"])[0], dataset=ds)
    with pytest.raises(ValueError, match="no sample files for category 'chair'"):
        find_sample_files(_only(samples, "04379243"), "03001627", "chair", several=False)
    with pytest.raises(ValueError, match="--samples folder does not exist"):
        find_sample_files(samples / "nope", "03001627", "chair", several=False)
    np.save(samples / "03001627-7-0.npy", np.zeros((N // 2, 3)) + np.arange(N // 2)[:, None] * 0.01)
    with pytest.raises(ValueError, match="EMD needs every cloud to have the references' 64 points.*03001627-7-0.npy"):
        score_generation(cfg(samples, ["chair"], emd="exact")[0], dataset=ds)
    with pytest.raises(UserError, match="--normalize must be one of"):
        score_generation(cfg(samples, ["chair"], normalize="cube")[0], dataset=ds)


def _only(samples, prefix):
    d = samples.parent / f"only_{prefix}"
    d.mkdir(exist_ok=True)
    for p in samples.glob(f"{prefix}-*"):
        (d / p.name).write_bytes(p.read_bytes())
    return d


@pytest.mark.shared
def test_end_to_end_gem3d_outputs(shared_data, tmp_path, capsys):
    """The 9 real GEM3D meshes against the ShapeNet fixtures, through preprocess and the CLI."""
    from gem3d_bench.cli import main
    from gem3d_bench.pipelines import run_preprocess

    ds_dir = tmp_path / "sn"
    run_preprocess({"dataset": {"kind": "shapenet", "root": str(shared_data / "shapenet/ShapeNetCore.v2")},
                    "stages": {"load": {}, "normalize": {}, "surface": {"num_points": 512, "dense_points": 8000}},
                    "runner": {"progress": False, "workers": 2}}, ds_dir, log=lambda m: None)
    out = tmp_path / "res" / "gen.json"
    rc = main(["score", "gen", "--samples", str(shared_data / "gem3d_outputs/generation"), "--ref", str(ds_dir),
               "--category", "all", "--split", "all", "--emd", "exact", "--method", "GEM3D", "--out", str(out),
               "--bootstrap", "100"])
    assert rc == 0
    res = json.loads(out.read_text())
    cat = res["categories"]["all"]
    assert cat["counts"] == {"samples": 9, "references": 41, "points": 512}
    assert set(cat["metrics"]) == ALL
    assert all(np.isfinite(v) for v in cat["metrics"].values()), cat["metrics"]
    assert res["method"] == "GEM3D" and res["conventions"]["frame"] == "unit_cube"
    # one category with prefixed GEM3D file names: 3 chairs against the 11 fixture chairs
    capsys.readouterr()
    rc = main(["score", "gen", "--samples", str(shared_data / "gem3d_outputs/generation"), "--ref", str(ds_dir),
               "--category", "chair", "--split", "all", "--emd", "none", "--json", "--bootstrap", "100"])
    assert rc == 0
    chair = json.loads(capsys.readouterr().out)["categories"]["chair"]
    assert chair["counts"]["samples"] == 3 and chair["counts"]["references"] == 11
    # a category without references is a one-line user error
    assert main(["score", "gen", "--samples", str(shared_data / "gem3d_outputs/generation"), "--ref",
                 str(ds_dir), "--category", "lamp", "--split", "all", "--emd", "none"]) == 2


def test_cli_user_errors(tmp_path, capsys):
    from gem3d_bench.cli import main

    base = ["score", "gen", "--samples", str(tmp_path), "--ref", str(tmp_path / "nope"), "--category", "chair"]
    assert main(base + ["--features", "pointbert"]) == 2
    assert "--pointbert-ckpt" in capsys.readouterr().err
    assert main(base + ["--emd", "fast"]) == 2
    assert "--emd must be one of" in capsys.readouterr().err
    assert main(base) == 2
    assert "dataset folder does not exist" in capsys.readouterr().err


def test_numbers_equal_the_metrics_package_on_the_same_arrays(fake):
    """score gen's numbers are generative_point_metrics / FID / KID / PRD of the loaded, normalised arrays."""
    from gem3d_bench.metrics.features import get_extractor
    from gem3d_bench.metrics.fid import fid, kid
    from gem3d_bench.metrics.generative import generative_point_metrics
    from gem3d_bench.metrics.prd import improved_precision_recall, prd
    from gem3d_bench.scoring.gen import load_sample, normalize_clouds

    ds, samples = fake
    c, _ = cfg(samples, ["table"], emd="exact")
    got = score_generation(c, dataset=ds)["categories"]["table"]["metrics"]
    files = sorted(samples.glob("04379243-*"))
    S = normalize_clouds(np.stack([load_sample(p, N, 3000, 0) for p in files]), "unit_cube")
    R = ds.df[(ds.df["category"] == "table") & (ds.df["split"] == "test")]["surface_points"]
    R = normalize_clouds(np.stack([np.asarray(r, np.float64) for r in R]), "unit_cube")
    want = generative_point_metrics(S, R, chamfer="pointflow", emd="exact")
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k
    ext = get_extractor("default")
    fs, fr = ext.extract(S), ext.extract(R)
    with pytest.warns(RuntimeWarning, match="rank-deficient"):  # 4 and 3 clouds: reported, not hidden
        f = fid(fs, fr)
    assert got["fid"] == pytest.approx(f, rel=1e-9, abs=1e-12)
    with pytest.warns(RuntimeWarning, match="used subsets of 3"):  # 4 and 3 clouds
        k = kid(fs, fr, subsets=5, subset_size=1000, seed=0)
    assert got["kid"] == pytest.approx(k.mean, rel=1e-9, abs=1e-15) and got["kid_std"] == pytest.approx(k.std, abs=1e-15)
    with pytest.warns(RuntimeWarning, match="unequal size: 4 samples and 3 references"):
        p = prd(fs, fr, seed=0)
    assert (got["prd_precision"], got["prd_recall"]) == pytest.approx((p.precision, p.recall))
    ipr = improved_precision_recall(fs, fr, k=min(3, len(fs) - 1, len(fr) - 1))
    assert (got["ipr_precision"], got["ipr_recall"]) == pytest.approx((ipr.precision, ipr.recall))


def test_npz_xyz_and_unit_sphere_inputs(fake, tmp_path):
    from gem3d_bench.scoring.gen import normalize_clouds

    ds, _ = fake
    rng = np.random.default_rng(4)
    d = tmp_path / "mixed"
    d.mkdir()
    clouds = [cloud(rng, "chair") for _ in range(3)]
    np.savez(d / "a.npz", points=clouds[0])
    np.savetxt(d / "b.xyz", clouds[1])
    np.save(d / "c.npy", clouds[2])
    c, _ = cfg(d, ["chair"], emd="none", normalize="unit_sphere")
    res = score_generation(c, dataset=ds)
    assert res["conventions"]["normalize"] == "unit_sphere"
    assert res["categories"]["chair"]["sample_files"] == ["a.npz", "b.xyz", "c.npy"]
    from gem3d_bench.metrics.generative import generative_point_metrics

    R = np.stack([np.asarray(r, np.float64) for r in ds.df[(ds.df["category"] == "chair")
                                                           & (ds.df["split"] == "test")]["surface_points"]])
    want = generative_point_metrics(normalize_clouds(np.stack(clouds), "unit_sphere"),
                                    normalize_clouds(R, "unit_sphere"), emd=None)
    for k, v in want.items():
        assert res["categories"]["chair"]["metrics"][k] == pytest.approx(v, rel=1e-6), k
    # unit_sphere: centroid at 0, farthest point at radius 1
    u = normalize_clouds(np.stack(clouds), "unit_sphere")
    np.testing.assert_allclose(u.mean(axis=1), 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(u, axis=2).max(axis=1), 1.0)
    # the hyphenated spelling of earlier versions still works and is reported canonically
    c2, _ = cfg(d, ["chair"], emd="none", normalize="unit-sphere")
    assert score_generation(c2, dataset=ds)["conventions"]["normalize"] == "unit_sphere"


def test_device_option(fake):
    import torch

    ds, samples = fake
    c, _ = cfg(samples, ["table"], emd="none", device="cpu")
    res = score_generation(c, dataset=ds)
    base = score_generation(cfg(samples, ["table"], emd="none")[0], dataset=ds)
    assert res["device"] == "cpu"
    for k in ("mmd_cd", "cov_cd", "1nna_cd"):
        assert res["categories"]["table"]["metrics"][k] == pytest.approx(base["categories"]["table"]["metrics"][k],
                                                                          rel=1e-9)
    # the one device vocabulary of common.device (auto | cpu | cuda | cuda:I)
    with pytest.raises(UserError, match=r"--device must be auto \| cpu \| cuda \| cuda:I .*got 'gpu0'"):
        score_generation(cfg(samples, ["table"], device="gpu0")[0], dataset=ds)
    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="--device cuda: no CUDA device is available"):
            score_generation(cfg(samples, ["table"], device="cuda")[0], dataset=ds)
        pytest.skip("no CUDA device here: the cuda path of the pairwise Chamfer matrices was not run")
    c, _ = cfg(samples, ["table"], emd="none", device="cuda")
    res = score_generation(c, dataset=ds)
    for k in ("mmd_cd", "cov_cd", "1nna_cd"):
        assert res["categories"]["table"]["metrics"][k] == pytest.approx(base["categories"]["table"]["metrics"][k],
                                                                          rel=1e-9)


def test_feature_metric_details_record_sizes_clustering_and_warnings(fake):
    """4 chair samples against 3 references: KID shrinks its subsets and PRD sees unequal sets (issue #12)."""
    import sklearn

    ds, samples = fake
    res = score_generation(cfg(samples, ["chair"], emd="none")[0], dataset=ds)
    det = res["categories"]["chair"]["details"]
    assert det["kid_subset_size"] == 3 and det["kid_subset_size_requested"] == 1000
    assert det["kid_note"] == "KID subset size 1000 requested but the sets have 4 and 3 rows: used subsets of 3"
    assert det["prd_clustering"] == ("sklearn.cluster.MiniBatchKMeans(n_clusters=7, n_init=10, batch_size=1024), "
                                     f"scikit-learn {sklearn.__version__}")  # 20 clusters capped at 4 + 3 rows
    assert det["prd_note"].startswith("PRD on sets of unequal size: 4 samples and 3 references")
    assert f"chair: {det['kid_note']}" in res["warnings"] and f"chair: {det['prd_note']}" in res["warnings"]
    assert res["versions"]["scikit_learn"] == sklearn.__version__
    assert res["config"]["kid_subset_size"] == 1000 and res["config"]["samples"] == str(samples)
    with pytest.raises(UserError, match=r"--kid-strict: KID subset_size 1000 is larger than the sets \(a has 4 rows, "
                                        r"b has 3; at most 3 is possible\)"):
        score_generation(cfg(samples, ["chair"], emd="none", kid_strict=True)[0], dataset=ds)
    with pytest.raises(UserError, match="--prd-enforce-balance: PRD with enforce_balance=True needs sets of equal "
                                        "size, got 4 samples and 3 references"):
        score_generation(cfg(samples, ["chair"], emd="none", kid_subset_size=3, prd_enforce_balance=True)[0],
                         dataset=ds)


def test_emd_order_reaches_the_metrics_and_the_saved_config(fake):
    from gem3d_bench.metrics.generative import EMD_ORDERS, generative_point_metrics_detailed
    from gem3d_bench.scoring.config import EMD_ORDER_CHOICES
    from gem3d_bench.scoring.gen import load_sample, normalize_clouds

    assert EMD_ORDER_CHOICES == EMD_ORDERS  # the CLI offers exactly what the metrics accept
    ds, samples = fake
    files = sorted(samples.glob("04379243-*"))
    S = normalize_clouds(np.stack([load_sample(p, N, 3000, 0) for p in files]), "unit_cube")
    R = ds.df[(ds.df["category"] == "table") & (ds.df["split"] == "test")]["surface_points"]
    R = normalize_clouds(np.stack([np.asarray(r, np.float64) for r in R]), "unit_cube")
    got = {}
    for order in EMD_ORDERS:
        res = score_generation(cfg(samples, ["table"], emd="approx", emd_order=order)[0], dataset=ds)
        assert res["conventions"]["emd_order"] == order and res["config"]["emd_order"] == order
        table = res["categories"]["table"]
        assert table["details"]["emd"]["order"] == order
        want = generative_point_metrics_detailed(S, R, chamfer=None, emd="approx", emd_order=order).metrics
        for k, v in want.items():
            assert table["metrics"][k] == pytest.approx(v, rel=1e-12, abs=1e-15), (order, k)
        got[order] = table["metrics"]["mmd_emd"]
    assert got["pointflow"] != got["sample_ref_triangle"]  # the matcher is not symmetric: the order shows
    with pytest.raises(UserError, match="--emd-order must be one of pointflow, sample_ref_triangle, got 'ref_sample'"):
        score_generation(cfg(samples, ["table"], emd_order="ref_sample")[0], dataset=ds)


def test_cli_passes_emd_order_and_size_policies(tmp_path, monkeypatch, capsys):
    import gem3d_bench.scoring.gen as gen_module
    from gem3d_bench.cli import main

    seen = {}

    def fake_score(c, **kw):
        c.validate()
        seen["cfg"] = c
        return {"categories": {}, "config": c.as_dict()}

    base = ["score", "gen", "--samples", str(tmp_path), "--ref", str(tmp_path), "--category", "chair"]
    monkeypatch.setattr(gen_module, "score_generation", fake_score)
    assert main(base + ["--emd-order", "sample_ref_triangle", "--kid-subset-size", "50", "--kid-strict",
                        "--prd-enforce-balance", "--json"]) == 0
    c = seen["cfg"]
    assert (c.emd_order, c.kid_subset_size, c.kid_strict, c.prd_enforce_balance) == ("sample_ref_triangle", 50,
                                                                                       True, True)
    assert json.loads(capsys.readouterr().out)["config"]["emd_order"] == "sample_ref_triangle"
    assert main(base) == 0
    assert (seen["cfg"].emd_order, seen["cfg"].kid_strict, seen["cfg"].prd_enforce_balance) == ("pointflow", False,
                                                                                                 False)
    monkeypatch.undo()  # the real command validates before opening --ref
    assert main(base + ["--emd-order", "ref_sample"]) == 2
    assert "--emd-order must be one of pointflow, sample_ref_triangle, got 'ref_sample'" in capsys.readouterr().err
