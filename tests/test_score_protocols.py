"""Protocol presets, intervals, reference floors, fingerprints, 1-NNA check and CPU torch parity in ``score``."""
import json

import numpy as np
import pandas as pd
import pytest
import trimesh

from gem3d_bench.errors import UserError
from gem3d_bench.scoring.config import GenConfig, ReconConfig
from gem3d_bench.scoring.gen import fingerprint, normalize_clouds, score_generation
from gem3d_bench.scoring.protocols import GEN_PROTOCOLS, RECON_PROTOCOLS, apply_protocol
from gem3d_bench.scoring.recon import score_recon, scope_from_reconstruct_json

from test_score_gen import FakeDataset as GenFake
from test_score_gen import cloud
from test_score_recon import FakeDataset as ReconFake
from test_score_recon import _ref_row


# --- presets ------------------------------------------------------------------------------------

def test_recon_presets_reproduce_gem3d_vs_3ds2vs_distinction():
    g, s = RECON_PROTOCOLS["gem3d"].settings, RECON_PROTOCOLS["3ds2vs"].settings
    # GEM3D.tex: 256^3 instead of 128^3, FPS instead of random sampling; everything else the same
    assert {k for k in g if g[k] != s[k]} == {"iou_resolution", "sampling"}
    assert (g["iou_resolution"], g["sampling"], s["iou_resolution"], s["sampling"]) == (256, "fps", 128, "uniform")
    assert RECON_PROTOCOLS["onet"].reported == "chamfer_onet_l1"
    for p in (*RECON_PROTOCOLS.values(), *GEN_PROTOCOLS.values()):
        assert p.sources, p.name  # every preset names where its settings come from


def test_apply_protocol_fills_and_records_overrides(tmp_path):
    cfg = ReconConfig(pred=str(tmp_path), ref="x", protocol="3ds2vs", points=5000)
    over = apply_protocol(cfg, {"points"})
    assert (cfg.iou_resolution, cfg.sampling, cfg.points, cfg.eval_frame) == (128, "uniform", 5000, "sym_unit_cube")
    assert over == ["points"]
    gc = GenConfig(samples=tmp_path, ref=None, categories=["chair"], protocol="lion")
    assert apply_protocol(gc, set()) == []
    assert (gc.normalize, gc.points, gc.sampling, gc.chamfer) == ("sym_unit_cube", 2048, "uniform", "pointflow")


def test_unknown_protocol_is_one_line(tmp_path):
    with pytest.raises(UserError, match="--protocol must be one of gem3d, 3ds2vs, onet for score recon, got 'pvd'"):
        ReconConfig(pred=str(tmp_path), ref="x", protocol="pvd").validate()
    with pytest.raises(UserError, match="--protocol must be one of pointflow, gem3d, lion for score gen"):
        GenConfig(samples=tmp_path, ref=None, categories=["chair"], protocol="3ds2vs").validate()


def test_sym_unit_cube_normalisation_is_twice_the_unit_cube():
    c = np.random.default_rng(0).normal(size=(2, 50, 3))
    a, b = normalize_clouds(c, "unit_cube"), normalize_clouds(c, "sym_unit_cube")
    np.testing.assert_allclose(b, 2 * a)
    assert np.ptp(b, axis=1).max(axis=1) == pytest.approx([2.0, 2.0])


def test_fingerprint_is_sha256_of_the_points():
    import hashlib

    a = np.arange(12, dtype=np.float64).reshape(1, 4, 3)
    h = hashlib.sha256(str([1, 4, 3]).encode())
    h.update(a.astype("<f8").tobytes())
    assert fingerprint(a)["sha256"] == h.hexdigest()
    assert fingerprint(a + 1e-9)["sha256"] != h.hexdigest()


# --- score recon ----------------------------------------------------------------------------------

@pytest.fixture
def recon_case(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    box = trimesh.creation.box((0.6, 0.8, 0.5))
    rows = [_ref_row("03001627/s", sphere), _ref_row("03001627/b", box), _ref_row("03001627/c", box),
            _ref_row("03001627/t", box, split="train")]
    pred = tmp_path / "pred"
    pred.mkdir()
    big = sphere.copy()
    big.apply_scale(1.05)
    big.export(pred / "03001627_s.ply")
    box.export(pred / "03001627_b.ply")
    b2 = box.copy()
    b2.apply_scale(0.97)
    b2.export(pred / "03001627_c.ply")
    return ReconFake(pd.DataFrame(rows)), pred


def test_recon_intervals_dcd_normal_fscore_and_protocol_metadata(recon_case):
    from gem3d_bench.scoring.results import metadata

    ds, pred = recon_case
    cfg = ReconConfig(pred=str(pred), ref="fake", points=800, iou_resolution=24, protocol="gem3d", bootstrap=100,
                      splits=["test"])
    cfg.protocol_overrides = apply_protocol(cfg, {"points", "iou_resolution"})
    df, summary = score_recon(cfg, ds)
    ok = df[df["status"] == "ok"]
    assert len(ok) == 3 and {"dcd", "normal_fscore"} <= set(df.columns)
    lo, hi = summary["intervals"]["chamfer_3ds2vs_ci95"]
    assert lo <= summary["means"]["chamfer_3ds2vs"] <= hi
    assert lo >= ok["chamfer_3ds2vs"].min() - 1e-12 and hi <= ok["chamfer_3ds2vs"].max() + 1e-12
    # a perfect reconstruction has the best DCD and normal-aware F-score
    best = ok.set_index("shape_id")
    assert best.loc["03001627/b", "dcd"] < best.loc["03001627/s", "dcd"]
    assert best.loc["03001627/b", "normal_fscore"] > best.loc["03001627/s", "normal_fscore"]
    meta = metadata(cfg, summary)
    assert meta["protocol"]["name"] == "gem3d"
    assert meta["protocol"]["overrides"] == ["iou_resolution", "points"]
    assert meta["protocol"]["settings"]["sampling"] == "fps"
    assert meta["conventions"]["dcd"]["alpha"] == 1000.0
    assert meta["intervals"]["fscore_ci95"] == summary["intervals"]["fscore_ci95"]


def test_recon_torch_path_equals_the_cpu_kernels(recon_case):
    ds, pred = recon_case
    base, _ = score_recon(ReconConfig(pred=str(pred), ref="f", points=1200, iou_resolution=16, bootstrap=0,
                                      splits=["test"]), ds)
    torch_df, _ = score_recon(ReconConfig(pred=str(pred), ref="f", points=1200, iou_resolution=16, bootstrap=0,
                                          splits=["test"], device="cpu"), ds)
    cols = ["chamfer_3ds2vs", "chamfer_pointflow", "fscore", "dcd", "normal_consistency", "normal_fscore"]
    np.testing.assert_allclose(torch_df[cols].to_numpy(float), base[cols].to_numpy(float), rtol=0, atol=1e-6)


def test_split_and_categories_come_from_reconstruct_json(recon_case):
    ds, pred = recon_case
    (pred / "reconstruct.json").write_text(json.dumps({"split": "test", "categories": ["chair"]}))
    cfg = ReconConfig(pred=str(pred), ref="f", points=500, iou_resolution=16, bootstrap=0)
    df, summary = score_recon(cfg, ds)
    assert cfg.splits == ["test"] and cfg.categories == ["chair"]
    assert set(df["split"]) == {"test"} and summary["coverage"] == 1.0  # the train shape is not a 'missing' row
    assert "split 'test'" in summary["scope_note"] and "reconstruct.json" in summary["scope_note"]
    given = ReconConfig(pred=str(pred), ref="f", splits=["train"])
    assert scope_from_reconstruct_json(given) and given.splits == ["train"]  # given ones win; categories taken
    (pred / "reconstruct.json").write_text("not json")
    assert scope_from_reconstruct_json(ReconConfig(pred=str(pred), ref="f")) is None


# --- score gen --------------------------------------------------------------------------------------

@pytest.fixture
def gen_case(tmp_path):
    rng = np.random.default_rng(0)
    rows = [{"shape_id": f"03001627/m{i}", "category": "chair", "synset": "03001627",
             "split": "test" if i < 6 else "train", "surface_points": cloud(rng, "chair").astype(np.float32)}
            for i in range(11)]
    samples = tmp_path / "gen"
    samples.mkdir()
    for i in range(6):
        np.save(samples / f"03001627-{i}-0.npy", cloud(rng, "chair"))
    return GenFake(pd.DataFrame(rows)), samples


def _gen(samples, **kw):
    return GenConfig(samples=samples, ref=None, categories=["chair"], kid_subsets=5, log=lambda m: None, **kw)


def test_gen_intervals_floor_fingerprint_and_protocol(gen_case):
    ds, samples = gen_case
    c = _gen(samples, emd="exact", emd_search="brute", bootstrap=40, reference_floor="train", protocol="gem3d",
             points=48)
    c.protocol_overrides = apply_protocol(c, {"points", "emd"})
    res = score_generation(c, dataset=ds)
    cat = res["categories"]["chair"]
    assert res["protocol"]["name"] == "gem3d" and res["protocol"]["settings"]["points"] == 48
    assert cat["counts"]["points"] == 48
    for k in ("mmd_cd", "cov_cd", "1nna_cd", "mmd_emd", "cov_emd", "1nna_emd", "fid", "kid", "ipr_precision"):
        lo, hi = cat["intervals"][f"{k}_ci95"]
        assert lo <= hi, k
    assert cat["intervals"]["prd_precision_ci95"] is None  # documented: PRD has no interval
    assert cat["details"]["1nna_cd_from_50"] == pytest.approx((cat["metrics"]["1nna_cd"] - 0.5) * 100)
    assert len(cat["reference_fingerprint"]["sha256"]) == 64 and cat["reference_fingerprint"]["shape"] == [6, 48, 3]
    floor = cat["reference_floor"]
    assert floor["split"] == "train" and floor["counts"] == {"samples": 5, "references": 6, "points": 48}
    assert floor["fingerprint"]["sha256"] != cat["reference_fingerprint"]["sha256"]
    assert set(floor["metrics"]) == set(cat["metrics"])
    # the same settings and seed: the same numbers
    again = score_generation(c, dataset=ds)["categories"]["chair"]
    assert again["intervals"] == cat["intervals"] and again["metrics"] == cat["metrics"]


def test_1nna_below_50_beyond_its_interval_warns(gen_case, tmp_path):
    ds, _ = gen_case
    # samples that are exact copies of the references: every point's 1-NN ties across the sets (1/2 each) …
    # … and pairs of near-copies of each reference push 1-NNA well below 50%
    ref = np.stack(ds.df[ds.df["split"] == "test"]["surface_points"].to_numpy()).astype(np.float64)
    samples = tmp_path / "copies"
    samples.mkdir()
    for i, r in enumerate(ref):
        np.save(samples / f"03001627-{i}-0.npy", r + 1e-4)
        np.save(samples / f"03001627-{i}-1.npy", r - 1e-4)
    logs = []
    c = GenConfig(samples=samples, ref=None, categories=["chair"], kid_subsets=5, log=logs.append, emd="none",
                  bootstrap=200)
    res = score_generation(c, dataset=ds)
    v = res["categories"]["chair"]["metrics"]["1nna_cd"]
    assert v < 0.5
    assert any("below 50% beyond its 95% interval" in w and "evaluation artefact" in w for w in res["warnings"])


def test_gen_torch_path_equals_numpy_path(gen_case):
    ds, samples = gen_case
    a = score_generation(_gen(samples, emd="none", bootstrap=0), dataset=ds)["categories"]["chair"]["metrics"]
    b = score_generation(_gen(samples, emd="none", bootstrap=0, device="cpu"), dataset=ds)["categories"]["chair"]
    for k in ("mmd_cd", "cov_cd", "1nna_cd"):
        assert abs(a[k] - b["metrics"][k]) <= 1e-6 * max(1.0, abs(a[k])), k


def test_gen_option_refusals(gen_case):
    ds, samples = gen_case
    with pytest.raises(UserError, match="--reference-floor must name another split than --split 'test'"):
        _gen(samples, reference_floor="test").validate()
    with pytest.raises(UserError, match="--points 5000: the references have only 64 points per cloud"):
        score_generation(_gen(samples, points=5000, emd="none", bootstrap=0), dataset=ds)
    with pytest.raises(UserError, match="--bootstrap must be an integer >= 0"):
        _gen(samples, bootstrap=-1).validate()
    with pytest.raises(UserError, match="--features pointe needs --pointe-ckpt PATH"):
        _gen(samples, features="pointe").validate()


def test_cli_gen_out_prints_the_same_summary(gen_case, tmp_path, monkeypatch, capsys):
    from gem3d_bench.cli import main

    ds, samples = gen_case
    monkeypatch.setattr("gem3d_bench.store.reader.open_dataset", lambda p: ds)
    (tmp_path / "ref").mkdir()
    args = ["score", "gen", "--samples", str(samples), "--ref", str(tmp_path / "ref"), "--category", "chair",
            "--emd", "none",
            "--bootstrap", "50", "--kid-subset-size", "5", "--protocol", "pointflow", "--points", "64"]
    assert main(args) == 0
    plain = capsys.readouterr().out
    out = tmp_path / "res" / "g.json"
    assert main(args + ["--out", str(out)]) == 0
    with_out = capsys.readouterr().out
    line = [ln for ln in plain.splitlines() if ln.startswith("chair (")]
    assert line and line[0] in with_out and "mmd_cd=" in line[0] and "[" in line[0]
    assert "protocol: pointflow" in with_out and f"results written to {out}" in with_out
    saved = json.loads(out.read_text())
    assert saved["protocol"]["name"] == "pointflow" and saved["protocol"]["overrides"] == ["emd", "points"]


def test_cli_recon_protocol_is_applied_and_recorded(recon_case, tmp_path, monkeypatch, capsys):
    import pyarrow.parquet as pq

    from gem3d_bench.cli import main

    ds, pred = recon_case
    monkeypatch.setattr("gem3d_bench.store.reader.open_dataset", lambda p: ds)
    (tmp_path / "ref").mkdir()
    out = tmp_path / "res" / "r.parquet"
    assert main(["score", "recon", "--pred", str(pred), "--ref", str(tmp_path / "ref"), "--protocol", "3ds2vs",
                 "--points", "300", "--iou-resolution", "16", "--bootstrap", "20", "--split", "test",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "95% bootstrap intervals of the means (20 replicates over shapes)" in text
    meta = json.loads(pq.read_schema(out).metadata[b"gem3d_bench.meta"])
    assert meta["protocol"]["name"] == "3ds2vs" and meta["protocol"]["overrides"] == ["iou_resolution", "points"]
    assert meta["protocol"]["settings"]["sampling"] == "uniform" and meta["sampling"] == "uniform"
    assert meta["thresholds"]["fscore"] == pytest.approx(0.02)
