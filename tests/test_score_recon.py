import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import trimesh

from gem3d_bench.errors import UserError
from gem3d_bench.scoring.predictions import match_recon_predictions as match_predictions
from gem3d_bench.scoring.recon import ReconConfig, score_recon


class FakeDataset:
    """The subset of gem3d_bench.store.reader.Dataset that scoring uses."""

    def __init__(self, df, frame="unit_cube"):
        self._df = df
        self.frame = frame
        self.frame_half_extent = {"unit_cube": 0.5, "sym_unit_cube": 1.0}[frame]
        self.columns = list(df.columns)
        self.manifest = {}

    def __len__(self):
        return len(self._df)

    def shapes(self, columns=None, categories=None, splits=None):
        df = self._df
        if categories:
            df = df[df["category"].isin(categories)]
        if splits:
            df = df[df["split"].isin(splits)]
        return df[columns].reset_index(drop=True) if columns else df.reset_index(drop=True)


def _ref_row(sid, mesh, category="chair", split="test"):
    return {"shape_id": sid, "dataset": "shapenet", "category": category, "synset": sid.split("/")[0],
            "split": split, "source_genus": 0, "genus": 0, "source_path": f"/nonexistent/{sid}.obj",
            "center": np.zeros(3), "scale": 1.0,
            "mesh_vertices": np.asarray(mesh.vertices, np.float32), "mesh_faces": np.asarray(mesh.faces, np.int32)}


def test_matching_rules(tmp_path):
    refs = pd.DataFrame([
        {"shape_id": "03001627/aaa", "dataset": "shapenet", "split": "test"},
        {"shape_id": "03001627/bbb", "dataset": "shapenet", "split": "test"},
        {"shape_id": "02691156/ccc", "dataset": "shapenet", "split": "train"},
        {"shape_id": "02691156/ddd", "dataset": "shapenet", "split": "val"},
        {"shape_id": "04379243/ddd", "dataset": "shapenet", "split": "val"},  # model id not unique
        {"shape_id": "chairs/sub/eee", "dataset": "folder", "split": None},
    ])
    names = ["03001627/aaa.ply",  # rule 1: relative path
             "03001627_bbb.obj",  # rule 2: <synset>_<model_id>
             "shapenet_train_ccc.npz",  # rule 3: <dataset>_<split>_<id>
             "ddd.ply",  # rule 4 would be ambiguous: unmatched
             "chairs/sub/eee.off",
             "eee.ply",  # rule 4 for a folder id: duplicate of the above
             "03001627-0-0.ply"]  # GEM3D generation naming: nothing
    files = []
    for n in names:
        p = tmp_path / n
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
        files.append(p)
    matched, unmatched, dups = match_predictions(sorted(files), tmp_path, refs)
    got = {k: v.relative_to(tmp_path).as_posix() for k, v in matched.items()}
    assert got == {"03001627/aaa": "03001627/aaa.ply", "03001627/bbb": "03001627_bbb.obj",
                   "02691156/ccc": "shapenet_train_ccc.npz", "chairs/sub/eee": "chairs/sub/eee.off"}
    assert sorted(unmatched) == ["03001627-0-0.ply", "ddd.ply"]
    assert dups == ["eee.ply"]


@pytest.fixture
def fake_case(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    box = trimesh.creation.box((0.6, 0.8, 0.5))
    rows = [_ref_row("03001627/sphere", sphere), _ref_row("03001627/box", box),
            _ref_row("02691156/cloud", sphere, "airplane"), _ref_row("02691156/missing", box, "airplane"),
            _ref_row("02691156/empty", box, "airplane"), _ref_row("02691156/garbage", box, "airplane"),
            _ref_row("02691156/holed", box, "airplane")]
    ds = FakeDataset(pd.DataFrame(rows))
    pred = tmp_path / "pred"
    pred.mkdir()
    s2 = sphere.copy()
    s2.apply_scale(1.05)  # a slightly too large reconstruction
    s2.export(pred / "03001627_sphere.ply")
    box.export(pred / "shapenet_test_box.obj")  # perfect reconstruction
    np.save(pred / "02691156_cloud.npy", sphere.sample(3000))
    (pred / "02691156_empty.ply").write_bytes(b"")
    (pred / "02691156_garbage.off").write_bytes(b"OFF\nthis is not a mesh\n")
    trimesh.Trimesh(box.vertices, box.faces[2:], process=False).export(pred / "02691156_holed.stl")
    (pred / "unrelated_file.ply").write_bytes(sphere.export(file_type="ply"))
    return ds, pred, sphere


def test_score_fake_dataset(fake_case):
    ds, pred, sphere = fake_case
    cfg = ReconConfig(pred=str(pred), ref="fake", points=4000, iou_resolution=64)
    df, summary = score_recon(cfg, ds)
    df = df.set_index("shape_id")
    st = df["status"].to_dict()
    assert st == {"03001627/sphere": "ok", "03001627/box": "ok", "02691156/cloud": "ok",
                  "02691156/missing": "missing", "02691156/empty": "empty", "02691156/garbage": "unreadable",
                  "02691156/holed": "ok"}
    assert summary["counts"] == {"ok": 4, "missing": 1, "empty": 1, "unreadable": 1}
    assert summary["coverage"] == pytest.approx(4 / 7)
    assert summary["unmatched_predictions"] == ["unrelated_file.ply"]
    # the eval frame is [-1, 1]^3: the unit-cube sphere of radius 0.4 has radius 0.8 there
    iou_sphere = df.loc["03001627/sphere", "iou@64"]
    assert iou_sphere == pytest.approx(1 / 1.05 ** 3, abs=0.03)
    assert df.loc["03001627/box", "iou@64"] == pytest.approx(1.0)
    # (the exact value of a perfect reconstruction: test_perfect_reconstruction_equals_a_brute_force_run...)
    # the 5% larger sphere (offset 0.04 in the eval frame) scores clearly worse
    assert df.loc["03001627/sphere", "chamfer_3ds2vs"] > df.loc["03001627/box", "chamfer_3ds2vs"] + 0.02
    assert df.loc["03001627/sphere", "fscore"] < df.loc["03001627/box", "fscore"]
    assert df.loc["03001627/sphere", "chamfer_onet_l1"] == pytest.approx(
        0.5 * df.loc["03001627/sphere", "chamfer_3ds2vs"])
    assert np.isnan(df.loc["02691156/cloud", "iou@64"]) and "point cloud" in df.loc["02691156/cloud", "reason"]
    assert np.isfinite(df.loc["02691156/cloud", "chamfer_3ds2vs"])
    assert np.isnan(df.loc["02691156/holed", "iou@64"]) and "not watertight" in df.loc["02691156/holed", "reason"]
    for sid in ("02691156/missing", "02691156/empty", "02691156/garbage"):
        assert np.isnan(df.loc[sid, "chamfer_3ds2vs"]) and df.loc[sid, "reason"]
    # means exclude non-ok rows
    ok = df[df["status"] == "ok"]
    assert summary["means"]["chamfer_3ds2vs"] == pytest.approx(ok["chamfer_3ds2vs"].mean())
    assert set(summary["categories"]) == {"chair", "airplane"}
    # deterministic: the same seed gives the same numbers
    df2, _ = score_recon(cfg, ds)
    np.testing.assert_array_equal(df2["chamfer_3ds2vs"].to_numpy(), df.reset_index()["chamfer_3ds2vs"].to_numpy())


def test_pred_frames(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    ds = FakeDataset(pd.DataFrame([_ref_row("03001627/s", sphere)]))
    runs = {}
    for frame, factor in (("unit_cube", 1.0), ("sym_unit_cube", 2.0)):
        d = tmp_path / frame
        d.mkdir()
        m = sphere.copy()
        m.apply_scale(1.03 * factor)
        m.export(d / "03001627_s.ply")
        df, _ = score_recon(ReconConfig(pred=str(d), ref="x", points=3000, pred_frame=frame, iou_resolution=32), ds)
        runs[frame] = df.iloc[0]
    assert runs["unit_cube"]["chamfer_3ds2vs"] == pytest.approx(runs["sym_unit_cube"]["chamfer_3ds2vs"], rel=1e-9)
    assert runs["unit_cube"]["iou@32"] == pytest.approx(runs["sym_unit_cube"]["iou@32"])
    with pytest.raises(UserError, match="--pred-frame must be one of"):
        score_recon(ReconConfig(pred=str(tmp_path), ref="x", pred_frame="cm"), ds)


@pytest.fixture(scope="module")
def mug_dataset(shared_data, tmp_path_factory):
    from gem3d_bench.pipelines import run_preprocess

    sh = shared_data / "shapenet"
    out = tmp_path_factory.mktemp("recon") / "ds"
    raw = {"dataset": {"kind": "shapenet", "root": str(sh / "ShapeNetCore.v2"), "splits": str(sh / "splits"),
                       "categories": ["mug"]},
           "stages": ["load", "normalize"], "runner": {"workers": 1, "executor": "inline", "progress": False}}
    run_preprocess(raw, out)
    return out


def test_cli_end_to_end_on_shapenet_fixtures(mug_dataset, tmp_path, capsys):
    from gem3d_bench import open_dataset
    from gem3d_bench.cli import main
    from gem3d_bench.reports.load import load_results

    ds = open_dataset(mug_dataset)
    refs = ds.shapes(columns=["shape_id", "source_path", "center", "scale"])
    pred = tmp_path / "pred"
    pred.mkdir()
    for r in refs.itertuples():  # "reconstructions": the normalised inputs, jittered
        m = trimesh.load(r.source_path, force="mesh")
        m.vertices = (np.asarray(m.vertices) - r.center) * r.scale * 1.01
        m.export(pred / (r.shape_id.replace("/", "_") + ".ply"))
    out = tmp_path / "recon.parquet"
    rc = main(["score", "recon", "--pred", str(pred), "--ref", str(mug_dataset), "--points", "5000",
               "--out", str(out), "--json", "--emd", "approx"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["counts"] == {"ok": len(refs)} and summary["unmatched_predictions"] == []
    t = pq.read_table(out)
    md = t.schema.metadata
    assert md[b"gem3d_bench.kind"] == b"recon_results"
    meta = json.loads(md[b"gem3d_bench.meta"])
    assert meta["eval_frame"] == "sym_unit_cube" and meta["thresholds"]["fscore"] == 0.02
    df = t.to_pandas()
    for col in ("chamfer_3ds2vs", "chamfer_pointflow", "fscore", "emd_approx", "normal_consistency"):
        assert np.isfinite(df[col]).all(), col
    assert df["iou"].isna().all()  # ShapeNet sources are not watertight
    assert list(df.columns[:9]) == ["shape_id", "dataset", "category", "synset", "split", "genus",
                                    "source_genus", "status", "reason"]
    res = load_results(out)
    assert "chamfer_3ds2vs" in res.metrics and len(res.frame) == len(refs)


def test_gem3d_reconstruction_names_and_user_patterns(tmp_path):
    refs = pd.DataFrame([
        {"shape_id": "1207667", "dataset": "thingi10k", "split": "test"},
        {"shape_id": "1207668", "dataset": "thingi10k", "split": "test"},
        {"shape_id": "03001627/aaa", "dataset": "shapenet", "split": "test"},
        {"shape_id": "02691156/ddd", "dataset": "shapenet", "split": "val"},
        {"shape_id": "04379243/ddd", "dataset": "shapenet", "split": "val"},
    ])
    names = ["00000000_1207667.ply",  # rule 5: GEM3D's reconstruct_dataset.py <folder>_<id>
             "recon/00000000_1207668.obj",
             "99999999_aaa.ply",  # rule 5 with the model id: matches 03001627/aaa
             "00000000_ddd.ply",  # model id not unique: unmatched
             "00000000_nothing.ply"]
    files = []
    for n in names:
        p = tmp_path / n
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
        files.append(p)
    got = match_predictions(sorted(files), tmp_path, refs)
    assert {k: v.name for k, v in got.matched.items()} == {
        "1207667": "00000000_1207667.ply", "1207668": "00000000_1207668.obj", "03001627/aaa": "99999999_aaa.ply"}
    assert sorted(got.unmatched) == ["00000000_ddd.ply", "00000000_nothing.ply"]
    # a user pattern replaces the rules: only files it fits, its id looked up as shape_id / flat / model id
    got = match_predictions(sorted(files), tmp_path, refs, r"^recon/\d+_(?P<id>\d+)$")
    assert {k: v.name for k, v in got.matched.items()} == {"1207668": "00000000_1207668.obj"}
    assert len(got.unmatched) == 4
    got = match_predictions(sorted(files), tmp_path, refs, r"_(?P<id>[a-z]+)$")
    assert set(got.matched) == {"03001627/aaa"}
    for bad, msg in [("(?P<id>", "--match is not a valid regular expression: '(?P<id>'"),
                     (r"\d+", "--match needs a named group 'id'")]:
        with pytest.raises(UserError, match=msg.replace("(", r"\(").replace("?", r"\?").replace("\\d", "")):
            ReconConfig(pred=str(tmp_path), ref="x", match=bad).validate()


def test_gem3d_named_reconstructions_are_scored(tmp_path):
    box = trimesh.creation.box((0.6, 0.8, 0.5))
    rows = [_ref_row("1207667", box), _ref_row("1207668", box, split="train"), _ref_row("1207669", box)]
    for r in rows:
        r.update(dataset="thingi10k", category="thingi10k", synset=None)
    ds = FakeDataset(pd.DataFrame(rows))
    pred = tmp_path / "pred"
    pred.mkdir()
    box.export(pred / "00000000_1207667.ply")
    df, summary = score_recon(ReconConfig(pred=str(pred), ref="x", points=500, iou_resolution=16,
                                          min_coverage=0.0), ds)
    assert df.set_index("shape_id")["status"].to_dict() == {"1207667": "ok", "1207668": "missing",
                                                             "1207669": "missing"}
    assert summary["coverage"] == pytest.approx(1 / 3) and summary["unmatched_predictions"] == []
    # 1 of 3 is below the default 0.5; coverage counts the selected references only: 1 of 2 test shapes
    with pytest.raises(UserError, match=r"^only 1 of 3 reference shapes \(33.3%\)"):
        score_recon(ReconConfig(pred=str(pred), ref="x", points=500), ds)
    df, summary = score_recon(ReconConfig(pred=str(pred), ref="x", points=500, iou_resolution=16,
                                          splits=["test"]), ds)
    assert summary["references"] == 2 and summary["counts"] == {"ok": 1, "missing": 1}
    with pytest.raises(UserError) as e:
        score_recon(ReconConfig(pred=str(pred), ref="x", points=500, min_coverage=0.6, splits=["test"]), ds)
    assert str(e.value).startswith("only 1 of 2 reference shapes (50.0%) have a prediction file")
    assert "below --min-coverage 0.6" in str(e.value) and "references without a file: 1207669" in str(e.value)
    assert "\n" not in str(e.value)
    with pytest.raises(UserError, match=r"--min-coverage must be a number in \[0, 1\], got 1.5"):
        ReconConfig(pred=str(pred), ref="x", min_coverage=1.5).validate()


def test_cli_generation_outputs_are_unmatched(mug_dataset, shared_data, tmp_path, capsys):
    from gem3d_bench.cli import main

    gen = shared_data / "gem3d_outputs" / "generation"
    out = tmp_path / "r.csv"
    # generation samples are no reconstructions: nothing matches, a user mistake (one line, exit 2)
    rc = main(["score", "recon", "--pred", str(gen), "--ref", str(mug_dataset), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("error: only 0 of ") and len(err.splitlines()) == 1
    assert "unmatched files: 02691156-187-0.ply" in err and "below --min-coverage 0.5" in err
    assert not out.exists()
    rc = main(["score", "recon", "--pred", str(gen), "--ref", str(mug_dataset), "--out", str(out), "--json",
               "--min-coverage", "0"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    n_files = len([p for p in gen.iterdir() if p.suffix in (".ply", ".npy")])
    assert len(summary["unmatched_predictions"]) == n_files == summary["prediction_files"]
    assert summary["counts"] == {"missing": summary["references"]}
    assert summary["means"]["chamfer_3ds2vs"] is None
    assert pd.read_csv(out)["status"].eq("missing").all()
    assert Path(str(out) + ".meta.json").exists()


def test_cli_user_errors(tmp_path, capsys):
    from gem3d_bench.cli import main

    assert main(["score", "recon", "--pred", str(tmp_path / "nope"), "--ref", str(tmp_path)]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["score", "recon", "--pred", str(tmp_path), "--ref", str(tmp_path), "--emd", "x"]) == 2
    assert "--emd must be one of none, approx, exact, approx_f32, got 'x'" in capsys.readouterr().err


@pytest.fixture(scope="module")
def mug_watertight_dataset(shared_data, tmp_path_factory):
    from gem3d_bench.pipelines import run_preprocess
    from gem3d_bench.pipelines.stage import STAGES
    from gem3d_bench.pipelines.config import load_stage_modules

    load_stage_modules()
    if "watertight" not in STAGES:
        pytest.skip("no watertight stage")
    sh = shared_data / "shapenet"
    out = tmp_path_factory.mktemp("recon_wt") / "ds"
    raw = {"dataset": {"kind": "shapenet", "root": str(sh / "ShapeNetCore.v2"), "splits": str(sh / "splits"),
                       "categories": ["mug"]},
           "stages": {"load": {}, "normalize": {}, "watertight": {"resolution": 64, "quality_points": 1000}},
           "runner": {"workers": 1, "executor": "inline", "progress": False}}
    run_preprocess(raw, out)
    return out


def test_watertight_reconstructions_score_finite(mug_watertight_dataset, mug_dataset, tmp_path):
    """The watertight meshes of the pipeline as 'reconstructions': vs themselves (IoU at 256^3) and vs raw inputs."""
    from gem3d_bench import open_dataset

    ds = open_dataset(mug_watertight_dataset)
    refs = ds.shapes(columns=["shape_id", "mesh_vertices", "mesh_faces"])
    assert len(refs) == 7
    pred = tmp_path / "pred"
    pred.mkdir()
    for r in refs.itertuples():
        m = trimesh.Trimesh(np.asarray(r.mesh_vertices, np.float64) * 1.01, r.mesh_faces, process=False)
        m.export(pred / (r.shape_id.replace("/", "_") + ".ply"))
    df, summary = score_recon(ReconConfig(pred=str(pred), ref=str(mug_watertight_dataset), points=5000), ds)
    assert summary["counts"] == {"ok": 7}
    for col in ("chamfer_3ds2vs", "chamfer_pointflow", "fscore", "iou", "normal_consistency"):
        assert np.isfinite(df[col]).all(), (col, df[["shape_id", "reason"]])
    # 1% larger: IoU below 1, much lower for thin-walled mugs (walls shift by up to half their thickness)
    assert (df["iou"] > 0.5).all() and (df["iou"] < 1.0).all()
    same = tmp_path / "same"
    same.mkdir()
    for r in refs.itertuples():
        mesh = trimesh.Trimesh(r.mesh_vertices, r.mesh_faces, process=False)
        mesh.export(same / f"{r.shape_id.split('/')[1]}.ply")
    df_same, _ = score_recon(ReconConfig(pred=str(same), ref=str(mug_watertight_dataset), points=2000), ds)
    assert (df_same["iou"] == 1.0).all()  # matched by model id (rule 4), identical meshes
    # the same meshes against the raw (normalised, non-watertight) inputs: finite CD/F1, IoU not applicable
    df2, summary2 = score_recon(ReconConfig(pred=str(pred), ref=str(mug_dataset), points=5000),
                                open_dataset(mug_dataset))
    assert summary2["counts"] == {"ok": 7}
    assert np.isfinite(df2["chamfer_3ds2vs"]).all() and np.isfinite(df2["fscore"]).all()
    assert df2["iou"].isna().all() and df2["reason"].str.contains("iou n/a").all()


def _brute_sqdist(a, b):
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return d.min(axis=1)


def test_perfect_reconstruction_equals_a_brute_force_run_on_the_same_samples(tmp_path):
    """CD of a mesh against itself: the pipeline's number equals brute-force NN on its own samples."""
    from gem3d_bench.scoring.predictions import prediction_rng
    from gem3d_bench.scoring.surfaces import sample_points
    from gem3d_bench.scoring.predictions import Prediction, load_prediction

    box = trimesh.creation.box((0.6, 0.8, 0.5))
    ds = FakeDataset(pd.DataFrame([_ref_row("03001627/box", box)]))
    pred = tmp_path / "pred"
    pred.mkdir()
    box.export(pred / "03001627_box.obj")
    df, _ = score_recon(ReconConfig(pred=str(pred), ref="x", points=1500, iou_resolution=32), ds)
    got = df.iloc[0]
    # the same draws as score_recon: reference first, then prediction, in the [-1, 1]^3 eval frame (x2)
    rng = prediction_rng(0, "03001627/box", "score_recon")
    ref = Prediction(vertices=np.asarray(box.vertices, np.float32).astype(np.float64) * 2.0,
                     faces=np.asarray(box.faces))  # the dataset stores float32 vertices
    rp, _ = sample_points(ref, 1500, rng)
    pp, _ = sample_points(load_prediction(pred / "03001627_box.obj").transformed(lambda x: x * 2.0), 1500, rng)
    d_pr, d_rp = _brute_sqdist(pp, rp), _brute_sqdist(rp, pp)
    assert got["chamfer_3ds2vs"] == pytest.approx(np.sqrt(d_pr).mean() + np.sqrt(d_rp).mean(), rel=1e-9)
    assert got["chamfer_pointflow"] == pytest.approx(d_pr.mean() + d_rp.mean(), rel=1e-9)
    assert got["fscore"] == pytest.approx(2 * np.mean(d_pr < 0.02 ** 2) * np.mean(d_rp < 0.02 ** 2)
                                          / (np.mean(d_pr < 0.02 ** 2) + np.mean(d_rp < 0.02 ** 2)))
    assert got["iou@32"] == 1.0


def test_point_cloud_predictions_npz_with_non_unit_normals_and_ply(tmp_path):
    """Regression: normals scaled by 3 scored NC = 2.89; NC must equal metrics.normal_consistency."""
    from gem3d_bench.metrics.normals import normal_consistency
    from gem3d_bench.scoring.predictions import Prediction, prediction_rng
    from gem3d_bench.scoring.surfaces import sample_points

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    ds = FakeDataset(pd.DataFrame([_ref_row("03001627/a", sphere), _ref_row("03001627/b", sphere)]))
    pred = tmp_path / "pred"
    pred.mkdir()
    rng = np.random.default_rng(5)
    pts, fi = trimesh.sample.sample_surface(sphere, 800, seed=3)
    nrm = 3.0 * np.asarray(sphere.face_normals)[fi] + 0.3 * rng.normal(size=(800, 3))  # not unit length
    np.savez(pred / "03001627_a.npz", points=pts, normals=nrm)
    trimesh.PointCloud(pts).export(pred / "03001627_b.ply")  # a cloud without normals
    df, summary = score_recon(ReconConfig(pred=str(pred), ref="x", points=1000, iou_resolution=16), ds)
    assert summary["counts"] == {"ok": 2}
    a, b = df.iloc[0], df.iloc[1]
    r_rng = prediction_rng(0, "03001627/a", "score_recon")
    ref = Prediction(vertices=np.asarray(sphere.vertices, np.float32).astype(np.float64) * 2,
                     faces=np.asarray(sphere.faces))
    rp, rn = sample_points(ref, 1000, r_rng)
    want = float(normal_consistency(pts * 2, nrm, rp, rn))
    assert 0.5 < want <= 1.0
    assert a["normal_consistency"] == pytest.approx(want, rel=1e-12)
    assert np.isfinite(a["chamfer_3ds2vs"]) and np.isnan(a["iou@16"]) and "point cloud" in a["reason"]
    assert np.isnan(b["normal_consistency"]) and "no normals" in b["reason"]
    assert b["chamfer_3ds2vs"] == pytest.approx(a["chamfer_3ds2vs"], rel=0.1)  # same points, other ref draws


def test_unusable_reference_is_not_blamed_on_the_prediction(tmp_path):
    box = trimesh.creation.box((0.6, 0.8, 0.5))
    row = _ref_row("03001627/box", box)
    row["mesh_vertices"] = row["mesh_faces"] = None  # no watertight mesh, and the source file is missing
    ds = FakeDataset(pd.DataFrame([row]))
    pred = tmp_path / "pred"
    pred.mkdir()
    box.export(pred / "03001627_box.obj")
    df, summary = score_recon(ReconConfig(pred=str(pred), ref="x", points=500), ds)
    assert df.iloc[0]["status"] == "ref_unreadable" and "/nonexistent/03001627/box.obj" in df.iloc[0]["reason"]
    assert summary["counts"] == {"ref_unreadable": 1} and summary["means"]["chamfer_3ds2vs"] is None


def test_a_bug_inside_scoring_raises_instead_of_becoming_a_status(tmp_path, monkeypatch):
    import gem3d_bench.scoring.recon as recon

    box = trimesh.creation.box((0.6, 0.8, 0.5))
    ds = FakeDataset(pd.DataFrame([_ref_row("03001627/box", box)]))
    pred = tmp_path / "pred"
    pred.mkdir()
    box.export(pred / "03001627_box.obj")

    def broken(*a, **k):
        raise ValueError("an internal bug")

    monkeypatch.setattr(recon, "score_pair", broken)
    with pytest.raises(ValueError, match="an internal bug") as e:
        score_recon(ReconConfig(pred=str(pred), ref="x", points=500), ds)
    assert not isinstance(e.value, UserError)


def test_config_checks_name_the_option(tmp_path):
    for kw, msg in [({"points": 0}, "--points must be a positive integer, got 0"),
                    ({"emd": "fast"}, "--emd must be one of none, approx, exact, approx_f32, got 'fast'"),
                    ({"eval_frame": "cube"}, "--eval-frame must be one of unit_cube, sym_unit_cube, got 'cube'"),
                    ({"fscore_threshold": -1.0}, "--fscore-threshold must be positive, got -1.0"),
                    ({"iou_resolution": 0}, "--iou-resolution must be in [1, 1024], got 0")]:
        with pytest.raises(UserError) as e:
            ReconConfig(pred=str(tmp_path), ref="x", **kw).validate()
        assert str(e.value) == msg
    cfg = ReconConfig(pred=str(tmp_path), ref="x", eval_frame="unit_cube")
    assert cfg.threshold == pytest.approx(0.01)  # the paper's 0.02 in [-1, 1]^3 is 0.01 in [-0.5, 0.5]^3


def test_metadata_says_precision_and_recall_are_swapped_in_3ds2vs(tmp_path):
    """A half-covering prediction: precision (predicted points near the reference) is ~1, recall ~0.5; the
    metadata states which is which, under the column names actually written (issue #12 item 12)."""
    from gem3d_bench.metrics.fscore import NAMING_NOTE
    from gem3d_bench.scoring.predictions import Prediction
    from gem3d_bench.scoring.recon_metrics import score_pair
    from gem3d_bench.scoring.results import metadata, write_results

    from gem3d_bench.geometry.sampling import sample_surface

    ref_mesh = trimesh.creation.box((1.0, 1.0, 1.0))
    pts, _, _ = sample_surface(ref_mesh, 100_000, np.random.default_rng(1))
    # 50k reference samples on area 6: a predicted point's nearest one is farther than 0.02 with p ~ 3e-5
    cfg = ReconConfig(pred=str(tmp_path), ref="x", points=50_000, iou_resolution=32)
    ref = Prediction(vertices=np.asarray(ref_mesh.vertices, float), faces=np.asarray(ref_mesh.faces))
    pred = Prediction(points=pts[pts[:, 0] >= 0])  # points on the x >= 0 half of the box surface only
    m, _ = score_pair(ref, pred, cfg, np.random.default_rng(0))
    # recall: the covered half (area 3 of 6) plus the 0.02-wide strips of the 4 side faces just past x = 0
    assert m["precision"] > 0.999 and m["recall"] == pytest.approx(0.5 + 4 * 0.02 / 6, abs=0.01)
    for c, t in [(cfg, None), (ReconConfig(pred=str(tmp_path), ref="x", fscore_threshold=0.05), 0.05)]:
        meta = metadata(c, {"method": "m", "counts": {"ok": 1}})
        assert meta["naming_note"] == NAMING_NOTE
        assert "3DShape2VecSet" in NAMING_NOTE and "other way round" in NAMING_NOTE
        sfx = "" if t is None else f"@{t:g}"
        assert set(meta["columns"]) == {"precision" + sfx, "recall" + sfx, "fscore" + sfx}
        assert "predicted points" in meta["columns"]["precision" + sfx]
        assert "calls this 'recall'" in meta["columns"]["precision" + sfx]
        assert "calls this 'precision'" in meta["columns"]["recall" + sfx]
    out = write_results(pd.DataFrame({"shape_id": ["a"], "precision": [1.0]}), tmp_path / "r.parquet", meta)
    written = json.loads(pq.read_table(out).schema.metadata[b"gem3d_bench.meta"])
    assert written["naming_note"] == NAMING_NOTE and "precision@0.05" in written["columns"]
