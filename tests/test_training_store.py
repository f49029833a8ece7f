"""A training store (issue #24): ``stages.watertight.store_mesh=false`` and ``stages.dense.store_normals=false``
(``preprocess --store training``) leave out ``mesh_vertices`` / ``mesh_faces`` / ``dense_normals``, the columns the
model never reads.

On a 3-shape procedural dataset: every other column equals the full store's, byte for byte, and ShapeDataset gives
the same items; the options stay out of the stage fingerprints and, at their default, out of the config hash;
an update of a later stage replays the watertight stage (no stored mesh to restore from) and equals a fresh run;
turning the options off copies (or restores from the mesh stored before when a later stage changes too), turning
them on recomputes only the stages that store the columns; a resume with
the other setting is refused; ``--retry-failed`` gives the fresh run's values; ``score recon`` refuses such a
dataset in one line naming the option; ``inspect`` and the HTML report say what is not stored.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gem3d_bench.common.errors import ConfigError, UserError
from gem3d_bench.pipelines import run_preprocess
from gem3d_bench.pipelines.config import resolve_config
from gem3d_bench.pipelines.fingerprint import stage_fingerprints
from gem3d_bench.pipelines.runner import plan_preprocess
from gem3d_bench.pipelines.stage import STAGES
from gem3d_bench.store.reader import open_dataset

from pipeline_helpers import CHEAP_STAGES, cli, counting, one_error_line, read_all, write_procedural_meshes
from pipeline_helpers import folder_cfg as cfg

SMALL = {"load": {}, "normalize": {}, "watertight": {"resolution": 32, "quality_points": 500},
         "surface": {"num_points": 128, "dense_points": 3000}, "dense": {"num_points": 2000},
         "medial": {"num_points": 128, "num_samples": 600, "iterations": 8},
         "raycast": {"num_points": 128, "num_directions": 48},
         "raypairs": {"num_samples": 256, "num_pairs": 600}}
TRAIN = {**SMALL, "watertight": {**SMALL["watertight"], "store_mesh": False},
         "dense": {**SMALL["dense"], "store_normals": False}}
CHANGED = {**TRAIN, "medial": {**SMALL["medial"], "iterations": 4}}
LEFT_OUT = ["mesh_vertices", "mesh_faces", "dense_normals"]


def quiet(*a, **k):
    return run_preprocess(*a, log=lambda msg: None, **k)


def same(a: pa.ChunkedArray, b: pa.ChunkedArray) -> bool:
    """Equal types and values, NaN equal to NaN (``ray_clamp`` pads with NaN; repr round-trips floats)."""
    return a.type == b.type and (a.equals(b) or repr(a.to_pylist()) == repr(b.to_pylist()))


def differing(a: pa.Table, b: pa.Table, columns=None) -> list[str]:
    return [c for c in (columns or a.column_names) if not same(a.column(c), b.column(c))]


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("ts") / "meshes"
    d.mkdir()
    write_procedural_meshes(d)
    return d


@pytest.fixture(scope="module")
def full(meshes, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "ds"
    quiet(cfg(meshes, SMALL), out)
    return out


@pytest.fixture(scope="module")
def train(meshes, tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "ds"
    quiet(cfg(meshes, TRAIN), out)
    return out


@pytest.fixture(scope="module")
def changed(meshes, tmp_path_factory):
    """A fresh training-store run with a changed medial setting (what updates must equal)."""
    out = tmp_path_factory.mktemp("changed") / "ds"
    quiet(cfg(meshes, CHANGED), out)
    return out


def test_options_are_config_but_not_fingerprint(meshes):
    a, b = resolve_config(cfg(meshes, SMALL)), resolve_config(cfg(meshes, TRAIN))
    # at their default the options are left out of the saved (hashed) config: older datasets keep their hash
    assert "store_mesh" not in a.to_dict(runner=False)["stages"]["watertight"]
    assert "store_normals" not in a.to_dict(runner=False)["stages"]["dense"]
    assert a.to_dict()["stages"]["watertight"]["store_mesh"] is True  # the printed config spells them out
    assert b.to_dict(runner=False)["stages"]["watertight"]["store_mesh"] is False
    assert b.to_dict(runner=False)["stages"]["dense"]["store_normals"] is False
    assert a.hash() != b.hash()  # another config: a resume with the other setting is refused (below)
    assert stage_fingerprints(a.stages, 0) == stage_fingerprints(b.stages, 0)  # the same values are computed
    assert resolve_config(b.to_dict()).hash() == b.hash()  # the saved config reads back to the same hash
    with pytest.raises(ConfigError, match=r"stages\.watertight\.store_mesh: expected true/false, got 'maybe'"):
        resolve_config(cfg(meshes, {**SMALL, "watertight": {"store_mesh": "maybe"}}))


def test_training_store_columns_equal_the_full_store(full, train):
    a, b = read_all(full), read_all(train)
    assert [c for c in a.column_names if c not in b.column_names] == LEFT_OUT
    assert not [c for c in b.column_names if c not in a.column_names]
    assert differing(b, a) == []  # every stored column byte for byte (the mesh is still handed on in memory)
    m = json.loads((train / "manifest.json").read_text())
    assert not {c["name"] for c in m["columns"]} & set(LEFT_OUT)
    assert m["stage_fingerprints"] == json.loads((full / "manifest.json").read_text())["stage_fingerprints"]
    full_b, train_b = (sum(f.stat().st_size for f in (p / "shapes").glob("*.parquet")) for p in (full, train))
    assert train_b < 0.8 * full_b, (train_b, full_b)


@pytest.mark.parametrize("task, options", [
    ("autoencoder", dict(num_medial=64, num_surface=100, num_rays=500, num_pairs=50)),
    ("latent", dict(num_medial=64, num_surface=100)), ("skeleton", dict(num_medial=64))])
def test_shape_dataset_items_are_identical(full, train, task, options):
    import torch

    from gem3d_bench.model.data import ShapeDataset

    a, b = ShapeDataset(full, task, seed=3, **options), ShapeDataset(train, task, seed=3, **options)
    assert len(a) == len(b) == 3
    for epoch in (0, 1):
        a.set_epoch(epoch)
        b.set_epoch(epoch)
        for i in range(len(a)):
            ia, ib = a[i], b[i]
            assert sorted(ia) == sorted(ib)
            for k, v in ia.items():
                if isinstance(v, torch.Tensor):
                    assert v.dtype == ib[k].dtype and torch.equal(v, ib[k]), (task, i, k)
                else:
                    assert v == ib[k], (task, i, k)


def test_update_of_a_later_stage_replays_watertight(meshes, train, changed, tmp_path, monkeypatch):
    ref = changed
    out = tmp_path / "ds"
    shutil.copytree(train, out)
    plan = plan_preprocess(cfg(meshes, CHANGED), out)
    assert {s: d["action"] for s, d in plan["stages"].items()} == {
        "load": "replay", "normalize": "replay", "watertight": "replay", "surface": "restore", "dense": "copy",
        "medial": "run", "raycast": "run", "raypairs": "run"}
    wt = counting(monkeypatch, "watertight")
    s = quiet(cfg(meshes, CHANGED), out)
    assert sorted(wt) == ["capsule", "plate", "torus"]  # no stored mesh: the stage is re-run, not restored
    assert s.ok == 3 and s.failed == 0
    after, before = read_all(out), read_all(train)
    assert after.column_names == read_all(ref).column_names
    assert differing(after, read_all(ref)) == []  # the update equals the fresh run, every column
    kept = [c for c in before.column_names if not c.startswith(("medial", "ray_", "visibility", "stage_f"))]
    assert differing(after, before, kept) == []  # the kept stages' columns are the stored ones
    assert not same(after.column("medial_points"), before.column("medial_points"))


def test_turning_the_options_off_with_a_later_change_restores_from_the_old_mesh(meshes, full, changed, tmp_path,
                                                                                   monkeypatch):
    out = tmp_path / "ds"
    shutil.copytree(full, out)
    plan = plan_preprocess(cfg(meshes, CHANGED), out)
    assert plan["stages"]["watertight"]["action"] == "restore"  # from the mesh the full store holds
    wt = counting(monkeypatch, "watertight")
    quiet(cfg(meshes, CHANGED), out)
    assert wt == []
    assert read_all(out).column_names == read_all(changed).column_names and differing(read_all(out), read_all(changed)) == []


def test_toggling_the_options(meshes, full, train, tmp_path, monkeypatch):
    # off on a full store: nothing is recomputed, the columns are dropped, the rest copied
    out = tmp_path / "off"
    shutil.copytree(full, out)
    plan = plan_preprocess(cfg(meshes, TRAIN), out)
    assert {d["action"] for d in plan["stages"].values()} == {"copy"}
    s = quiet(cfg(meshes, TRAIN), out)
    assert s.stage_runs == {}
    assert read_all(out).column_names == read_all(train).column_names and differing(read_all(out), read_all(train)) == []
    # on again: the watertight and dense stages run (their stored columns are not what they write now); what
    # reads the mesh is kept, and the re-run mesh is the one stored before, bit for bit (deterministic)
    on = tmp_path / "on"
    shutil.copytree(train, on)
    plan = plan_preprocess(cfg(meshes, SMALL), on)
    assert {s: d["action"] for s, d in plan["stages"].items()} == {
        "load": "replay", "normalize": "replay", "watertight": "run", "surface": "restore", "dense": "run",
        "medial": "copy", "raycast": "copy", "raypairs": "copy"}
    medial = counting(monkeypatch, "medial")
    quiet(cfg(meshes, SMALL), on)
    assert medial == []
    assert read_all(on).column_names == read_all(full).column_names and differing(read_all(on), read_all(full)) == []


def test_resume_with_the_other_setting_is_refused(meshes, train, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    spec = STAGES["raycast"]
    seen = []

    def dies(ctx, c):  # the third shape's raycast (the second shard): a Ctrl-C after the first shard is written
        seen.append(1)
        if len(seen) == 3:
            raise KeyboardInterrupt
        return spec.run(ctx, c)
    monkeypatch.setitem(STAGES, "raycast", dataclasses.replace(spec, run=dies))
    with pytest.raises(KeyboardInterrupt):
        quiet(cfg(meshes, TRAIN), out)
    monkeypatch.setitem(STAGES, "raycast", spec)
    assert len(list((out / "shapes").glob("*.parquet"))) == 1
    with pytest.raises(ConfigError, match=r"stages\.watertight\.store_mesh.*re-run its own command"):
        quiet(cfg(meshes, SMALL), out)  # would mix shards with and without the mesh
    quiet(cfg(meshes, TRAIN), out)
    shards = [pq.read_schema(f).names for f in sorted((out / "shapes").glob("*.parquet"))]
    assert len(shards) == 2 and all(not set(LEFT_OUT) & set(n) for n in shards)
    assert differing(read_all(out), read_all(train)) == []


def test_retry_failed_gives_the_fresh_values(meshes, train, tmp_path, monkeypatch):
    from gem3d_bench.pipelines.process import MemoryLimitError

    out = tmp_path / "ds"
    spec = STAGES["watertight"]

    def hog(ctx, c):  # a retryable failure of one shape (as the memory cap records it)
        if ctx.source.shape_id == "plate":
            raise MemoryLimitError("worker memory over the cap")
        return spec.run(ctx, c)
    monkeypatch.setitem(STAGES, "watertight", dataclasses.replace(spec, run=hog))
    s = quiet(cfg(meshes, TRAIN), out)
    assert s.ok == 2 and s.failed == 1
    monkeypatch.setitem(STAGES, "watertight", spec)
    s = quiet(cfg(meshes, TRAIN), out, retry_failed=True)
    assert s.retried == 1 and s.ok == 1
    assert open_dataset(out).failures().empty
    assert differing(read_all(out), read_all(train)) == []


def test_score_recon_refuses_a_training_store(full, train, tmp_path):
    from gem3d_bench.scoring.config import ReconConfig
    from gem3d_bench.scoring.recon import score_recon

    pred = tmp_path / "pred"
    pred.mkdir()
    ds = open_dataset(full)
    for r in ds.iter_shapes(columns=["shape_id", "surface_points"]):
        np.save(pred / f"{r['shape_id']}.npy", np.asarray(r["surface_points"], np.float32))
    with pytest.raises(UserError, match=r"has no mesh_vertices / mesh_faces \(stages\.watertight\.store_mesh=false"):
        score_recon(ReconConfig(pred=str(pred), ref=str(train), points=500, bootstrap=0))
    df, _ = score_recon(ReconConfig(pred=str(pred), ref=str(full), points=500, bootstrap=0, iou_resolution=16))
    assert (df["status"] == "ok").all()
    r = subprocess.run(cli("score", "recon", "--pred", pred, "--ref", train, "--out", tmp_path / "r.parquet"),
                       capture_output=True, text=True)
    line = one_error_line(r)
    assert "stages.watertight.store_mesh=true" in line and not (tmp_path / "r.parquet").exists()


def test_no_watertight_stage_keeps_the_source_mesh_fallback(meshes, tmp_path):
    from gem3d_bench.scoring.recon import check_reference_mesh

    out = tmp_path / "cheap"
    quiet(cfg(meshes, CHEAP_STAGES), out)
    ds = open_dataset(out)
    assert "mesh_vertices" not in ds.columns
    check_reference_mesh(ds)  # no watertight stage: the normalised source mesh is the reference, as before


def test_inspect_and_report_on_a_training_store(full, train, tmp_path):
    from gem3d_bench.cli.inspect_cmd import dataset_report
    from gem3d_bench.reports.build import make_report

    assert dataset_report(str(train))["not_stored"] == LEFT_OUT
    assert dataset_report(str(full))["not_stored"] == []
    from typer.testing import CliRunner

    from gem3d_bench.cli import register_all

    r = CliRunner().invoke(register_all(), ["inspect", str(train)], terminal_width=200)
    assert r.exit_code == 0, r.output[-2000:]
    assert "not stored" in r.output and "mesh_vertices, mesh_faces, dense_normals" in r.output
    ids = ["capsule", "plate", "torus"]
    df = pa.table({"shape_id": ids, "dataset": ["folder"] * 3, "category": ["meshes"] * 3, "split": ["test"] * 3,
                   "genus": [0, 2, 1], "source_genus": [0, 2, 1], "status": ["ok"] * 3, "reason": [None] * 3,
                   "chamfer_3ds2vs": [0.01, 0.02, 0.03], "fscore": [0.9, 0.8, 0.7]})
    meta = {b"gem3d_bench.kind": b"recon_results",
            b"gem3d_bench.meta": json.dumps({"method": "m", "frame": "unit_cube"}).encode()}
    pq.write_table(df.replace_schema_metadata(meta), tmp_path / "m.parquet")
    _, written = make_report([tmp_path / "m.parquet"], tmp_path / "rep", by=["category"], dataset=str(train),
                             gallery=3, formats_=["html"])
    text = written["html"].read_text()
    assert text.count('<figure class="shape" data-shape=') == 3  # drawn from the surface and medial points
    assert "does not store the watertight mesh (stages.watertight.store_mesh=false)" in text
    assert "interactive 3D view of its surface points and medial points." in text and "(decimated) mesh" not in text


def test_store_flag_sets_both_options(tmp_path):
    from gem3d_bench.cli.preprocess import build_raw_config

    raw = build_raw_config(dataset="folder", root=str(tmp_path), store="training")
    c = resolve_config(raw)
    assert c.stages["watertight"].store_mesh is False and c.stages["dense"].store_normals is False
    raw = build_raw_config(dataset="folder", root=str(tmp_path), store="training", stages="load,normalize,dense",
                           sets=["stages.dense.store_normals=true"])  # --set wins; a stage not enabled stays off
    assert raw["stages"] == {"load": {}, "normalize": {}, "dense": {"store_normals": True}}
    assert resolve_config(build_raw_config(dataset="folder", root=str(tmp_path), store="full")).hash() == \
        resolve_config(build_raw_config(dataset="folder", root=str(tmp_path))).hash()
    with pytest.raises(UserError, match="--store must be one of full, training, got 'small'"):
        build_raw_config(dataset="folder", root=str(tmp_path), store="small")
