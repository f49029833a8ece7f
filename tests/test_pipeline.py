"""The runner: bad inputs become failure rows, determinism across workers, resume, config refusal, caps."""
import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import gem3d_bench
from gem3d_bench.datasets.procedural import make_demo_shapes
from gem3d_bench.pipelines import run_preprocess
from gem3d_bench.pipelines.config import ConfigError, resolve_config
from gem3d_bench.store.schema import SCHEMA_VERSION
from pipeline_helpers import CHEAP_STAGES, cli, read_all


def cfg_for(root, stages=CHEAP_STAGES, kind="folder", **runner):
    return {"dataset": {"kind": kind, "root": str(root)}, "stages": stages, "shard_size": 4,
            "runner": {"progress": False, **runner}}


@pytest.fixture(scope="module")
def demo_meshes(tmp_path_factory):
    return make_demo_shapes(tmp_path_factory.mktemp("demo") / "meshes")


# five of the demo's 13 meshes (1152, 72, 60, 208 and 3072 faces; two shards of 4): the cap test restarts the
# worker for every shape it fails (a process start, about 2 s each)
FEW = ("capsule/capsule_a", "chair/chair_solid_back", "plate/plate_0holes", "plate/plate_5holes", "torus/torus_a")


@pytest.fixture(scope="module")
def few_meshes(demo_meshes, tmp_path_factory):
    root = tmp_path_factory.mktemp("few") / "meshes"
    lines = (demo_meshes / "metadata.csv").read_text().splitlines()
    for sid in FEW:
        (root / sid).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(demo_meshes / f"{sid}.ply", root / f"{sid}.ply")
    (root / "metadata.csv").write_text("\n".join([lines[0]] + [ln for ln in lines if ln.split(",")[0] in FEW]) + "\n")
    return root


def test_config_validation():
    base = {"dataset": {"kind": "folder", "root": "/x"}}
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['bogus'\]"):
        resolve_config({**base, "bogus": 1})
    with pytest.raises(ConfigError, match=r"stages.surface: unknown key\(s\) \['nmu_points'\]"):
        resolve_config({**base, "stages": {"surface": {"nmu_points": 3}}})
    with pytest.raises(ConfigError, match="unknown stage"):
        resolve_config({**base, "stages": {"polish": {}}})
    with pytest.raises(ConfigError, match="expected an integer"):
        resolve_config({**base, "seed": "abc"})
    with pytest.raises(ConfigError, match="frame must be one of"):
        resolve_config({**base, "stages": {"normalize": {"frame": "cube"}}})
    a = resolve_config({**base, "runner": {"workers": 1}})
    b = resolve_config({**base, "runner": {"workers": 2}})
    assert a.hash() == b.hash()  # runner settings do not change results
    assert "load" in a.stages and "normalize" in a.stages
    assert a.hash() != resolve_config({**base, "seed": 1}).hash()


def test_malformed_files_all_accounted(shared_data, tmp_path):
    src = shared_data / "misc/malformed"
    out = tmp_path / "out"
    s = run_preprocess(cfg_for(src, workers=2), out)
    ds = gem3d_bench.open_dataset(out)
    ok = set(ds.shapes(columns=["shape_id"]).shape_id)
    fails = ds.failures()
    stems = [p.stem for p in src.iterdir()]
    names = {p.stem if stems.count(p.stem) == 1 else p.name for p in src.iterdir()}
    assert ok | set(fails.shape_id) == names and not ok & set(fails.shape_id)
    assert s.ok + s.failed == len(names) == 15
    assert (fails.stage == "load").all() and fails.message.str.len().gt(5).all()
    msgs = dict(zip(fails.shape_id, fails.message))
    assert "no faces" in msgs["points_ascii"] and "no vertices" in msgs["empty.obj"]


def test_workers_1_and_2_identical(demo_meshes, tmp_path):
    run_preprocess(cfg_for(demo_meshes, workers=1), tmp_path / "w1")
    run_preprocess(cfg_for(demo_meshes, workers=2), tmp_path / "w2")
    t1, t2 = read_all(tmp_path / "w1"), read_all(tmp_path / "w2")
    assert t1.num_rows == 13 and t1.equals(t2)
    # shard file names and row order are fixed by the sorted shape ids
    names = sorted(p.name for p in (tmp_path / "w1/shapes").iterdir())
    assert names == [f"part-{i:05d}-of-00004.parquet" for i in range(4)]
    ids = t1.column("shape_id").to_pylist()
    assert ids == sorted(ids)


def test_reader_api(demo_meshes, tmp_path):
    out = tmp_path / "o"
    run_preprocess(cfg_for(demo_meshes, executor="inline"), out)
    ds = gem3d_bench.open_dataset(out)
    assert len(ds) == 13 and ds.frame == "unit_cube" and ds.complete
    df = ds.shapes(columns=["shape_id", "category", "surface_points", "center"], categories=["torus"])
    assert set(df.category) == {"torus"} and len(df) == 3
    assert df.surface_points.iloc[0].shape == (128, 3) and df.surface_points.iloc[0].dtype == np.float32
    block = ds.array("surface_points", splits=["test"])
    assert block.shape == (int((ds.shapes(columns=["split"]).split == "test").sum()), 128, 3)
    assert np.abs(block).max() <= 0.5 + 1e-6  # the unit-cube frame
    rows = list(ds.iter_shapes(columns=["shape_id", "surface_points"], batch_size=2))
    assert [r["shape_id"] for r in rows] == sorted(r["shape_id"] for r in rows) and len(rows) == 13
    rows = list(ds.iter_shapes(columns=["shape_id"], categories=["torus"], splits="test"))
    assert rows == [{"shape_id": "torus/torus_b"}]
    assert ds.provenance()["config_hash"] == ds.manifest["config_hash"]
    with pytest.raises(ValueError, match="unknown column"):
        ds.shapes(columns=["nope"])
    with pytest.raises(ValueError, match="not a gem3d-bench dataset"):
        gem3d_bench.open_dataset(tmp_path)
    # plain Parquet: DuckDB reads it directly
    import duckdb  # a declared test dependency (pyproject [test]): missing is a failure, not a skip
    n = duckdb.connect().execute(f"select count(*) from read_parquet('{out}/shapes/*.parquet')").fetchall()[0][0]
    assert n == 13
    # the manifest carries versions, config and hash
    m = json.loads((out / "manifest.json").read_text())
    assert m["schema_version"] == SCHEMA_VERSION and m["dependencies"]["trimesh"] and m["status"] == "complete"


def test_changed_config_refused_unless_overwrite(demo_meshes, tmp_path):
    out = tmp_path / "o"
    run_preprocess(cfg_for(demo_meshes, executor="inline"), out)
    changed = cfg_for(demo_meshes, executor="inline")
    changed["seed"] = 7
    with pytest.raises(ConfigError, match=r"different config \(seed: 0 -> 7\).*--overwrite"):
        run_preprocess(changed, out)
    s = run_preprocess(changed, out, overwrite=True)
    assert s.ok == 13 and gem3d_bench.open_dataset(out).manifest["config"]["seed"] == 7
    # same config again: nothing to do
    s = run_preprocess(changed, out)
    assert s.skipped == 13 and s.ok == 0


@pytest.mark.slow  # about 30 s on 2 cores (waits out real timeouts): CI runs it (CI=true)
def test_timeout_memory_and_size_caps(few_meshes, tmp_path):
    # a million surface samples per shape take well over 20 ms on any machine
    slow = {**CHEAP_STAGES, "surface": {"num_points": 16, "dense_points": 1_000_000}}
    s = run_preprocess(cfg_for(few_meshes, stages=slow, workers=1, timeout=0.02), tmp_path / "t")
    assert s.failed == 5 and s.failed_by_stage == {"timeout": 5}
    f = gem3d_bench.open_dataset(tmp_path / "t").failures()
    assert f.message.str.contains("timeout").all() and (f.error_type == "Timeout").all()
    assert sorted(f.shape_id) == sorted(FEW)
    s = run_preprocess(cfg_for(few_meshes, workers=1, max_memory_mb=1), tmp_path / "m")
    assert s.failed_by_stage == {"memory": 5}
    stages = {**CHEAP_STAGES, "load": {"max_faces": 100}}
    s = run_preprocess(cfg_for(few_meshes, stages=stages, executor="inline"), tmp_path / "f")
    f = gem3d_bench.open_dataset(tmp_path / "f").failures()
    assert s.failed == len(f) > 0 and f.message.str.contains("over the limit of 100").all()
    assert s.ok > 0  # the small plates pass


def test_resume_after_sigkill(shared_data, tmp_path):
    root = shared_data / "thingi10k"
    args = ["preprocess", "--dataset", "thingi10k", "--root", root, "--out", tmp_path / "k",
            "--stages", "load,normalize,surface", "--set", "stages.surface.num_points=128",
            "--set", "stages.surface.dense_points=4000", "--shard-size", "8", "--workers", "2"]
    p = subprocess.Popen(cli(*args), start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while time.time() - t0 < 120:
        if list((tmp_path / "k/shapes").glob("part-*.parquet")) and list((tmp_path / "k/.work").glob("*/*.arrow")):
            break
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    done_before = len(list((tmp_path / "k/shapes").glob("part-*.parquet")))
    assert 0 < done_before < 16, "the kill should land mid-run"
    r = subprocess.run(cli(*args, "--json"), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout)
    assert summary["skipped"] >= done_before * 8 and summary["ok"] + summary["failed"] + summary["skipped"] == 128
    ref = tmp_path / "ref"
    r = subprocess.run(cli(*[a if a != tmp_path / "k" else ref for a in args]), capture_output=True, timeout=600)
    assert r.returncode == 0
    a, b = read_all(tmp_path / "k"), read_all(ref)
    assert a.num_rows + read_all(tmp_path / "k", "failures").num_rows == 128
    assert a.equals(b)
    ids = a.column("shape_id").to_pylist()
    assert len(ids) == len(set(ids))
    assert not (tmp_path / "k/.work").exists() or not list((tmp_path / "k/.work").rglob("*.arrow"))
