"""RayExecutor on a real local Ray cluster (``ray.init(num_cpus=2)``): identical output to the local
executor, out-of-order completion, state built once per worker, timeout / memory cap / dead worker as
failure rows exactly as locally, shipped inputs, and the refusals (no ray, bad settings)."""
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

import gem3d_bench
from gem3d_bench.datasets.procedural import make_demo_shapes
from gem3d_bench.pipelines import ray_backend, run_preprocess
from gem3d_bench.pipelines import runner as runner_mod
from gem3d_bench.pipelines.config import ConfigError, resolve_config
from gem3d_bench.pipelines.executors import RayExecutor, available_executors
from gem3d_bench.pipelines.process import worker_process
from pipeline_helpers import CHEAP_STAGES, cli, read_all

pytestmark = pytest.mark.timeout(300)

if "ray" not in available_executors():  # ray is in the [test] extra: a missing install must be visible
    pytest.skip("ray is not installed (pip install -e '.[test]')", allow_module_level=True)

import ray  # noqa: E402
from ray import cloudpickle  # noqa: E402

# Ray workers cannot import this test module by name: ship its functions by value.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

# all stages, tiny settings (raypairs included: the default preprocess has it)
SMALL = {"load": {}, "normalize": {}, "watertight": {"resolution": 32, "quality_points": 500},
         "surface": {"num_points": 128, "dense_points": 3000}, "dense": {"num_points": 2000},
         "medial": {"num_points": 128, "num_samples": 600, "iterations": 8},
         "raycast": {"num_points": 128, "num_directions": 48},
         "raypairs": {"num_samples": 256, "num_pairs": 600}}

# shapes of the demo set that misbehave in the fault test
EXIT_ID, HANG_ID, HOG_ID, SLOW_ID = "chair/chair_solid_back", "torus/torus_a", "capsule/capsule_b", "capsule/capsule_a"
HOG_MB = 1500
REAL_PROCESS = ray_backend.process_task


def cfg_for(root, stages=CHEAP_STAGES, **runner):
    return {"dataset": {"kind": "folder", "root": str(root)}, "stages": stages, "shard_size": 4,
            "runner": {"progress": False, **runner}}


@pytest.fixture(scope="module")
def cluster():
    """A local 2-CPU Ray cluster owned by this module (its own temp dir), shut down afterwards."""
    tmp = tempfile.mkdtemp(prefix="g3r", dir="/tmp")  # short: Ray's socket paths have a length limit
    ray.init(num_cpus=2, _temp_dir=tmp, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def demo_meshes(tmp_path_factory):
    return make_demo_shapes(tmp_path_factory.mktemp("demo") / "meshes")


def _misbehave(task):
    sid = task["source"]["shape_id"]
    if sid == EXIT_ID:
        os._exit(3)  # a native crash: the process vanishes without a word
    if sid == HANG_ID:
        time.sleep(300)
    if sid == HOG_ID:
        hog = np.ones(HOG_MB * 2**20 // 8)  # touched pages: resident
        time.sleep(60)
        del hog
    if sid == SLOW_ID:
        time.sleep(2.0)  # the first shard finishes after later ones


def local_faulty(state, task):
    _misbehave(task)
    return worker_process(state, task)


def ray_faulty(state, task):
    _misbehave(task)
    return REAL_PROCESS(state, task)


def _array_columns_bytes_equal(a, b):
    """Array columns compared as raw Arrow buffers (byte for byte), not only as values."""
    for name in a.column_names:
        ca, cb = a.column(name).combine_chunks(), b.column(name).combine_chunks()
        if not str(ca.type).startswith(("binary", "large_binary", "fixed_size", "list", "large_list")):
            continue
        fa = [buf.to_pybytes() for buf in ca.buffers() if buf is not None]
        fb = [buf.to_pybytes() for buf in cb.buffers() if buf is not None]
        assert fa == fb, name


@pytest.mark.slow  # about 30 s on 2 cores (every stage on the cluster): CI runs it (CI=true)
def test_identical_to_local_all_stages_and_shipped_inputs(cluster, demo_meshes, tmp_path):
    local = run_preprocess(cfg_for(demo_meshes, SMALL, workers=2), tmp_path / "local")
    on_ray = run_preprocess(cfg_for(demo_meshes, SMALL, executor="ray"), tmp_path / "ray")
    shipped = run_preprocess(cfg_for(demo_meshes, SMALL, executor="ray", ship_inputs=True), tmp_path / "ship")
    a, b, c = (read_all(tmp_path / n) for n in ("local", "ray", "ship"))
    assert a.num_rows == local.ok == on_ray.ok == shipped.ok > 0
    assert {"ray_pair_medial", "ray_pair_points", "medial_points", "surface_points"} <= set(a.column_names)
    assert a.equals(b) and a.equals(c)
    _array_columns_bytes_equal(a, b)
    _array_columns_bytes_equal(a, c)
    assert read_all(tmp_path / "local", "failures").equals(read_all(tmp_path / "ray", "failures"))
    # same shard files, and the manifests agree on everything that is not a runner setting
    names = sorted(p.name for p in (tmp_path / "local/shapes").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "ray/shapes").iterdir())
    ml, mr = (gem3d_bench.open_dataset(tmp_path / n).manifest for n in ("local", "ray"))
    assert ml["config_hash"] == mr["config_hash"] and ml["counts"] == mr["counts"] and mr["status"] == "complete"
    assert mr["runner"]["executor"] == "ray" and sum(on_ray.nodes.values()) == on_ray.ok + on_ray.failed
    # source paths in the rows are the originals, not the workers' temporary copies
    assert set(pq.read_table(tmp_path / "ship/shapes" / names[0]).column("source_path").to_pylist()) <= \
        {str(p) for p in demo_meshes.rglob("*") if p.is_file()}


@pytest.mark.slow  # about 2 min on 2 cores (waits out a 40 s timeout locally and on Ray): CI runs it (CI=true)
def test_faults_become_failure_rows_as_locally(cluster, demo_meshes, tmp_path, monkeypatch):
    # 40 s: on a VM whose first-touch page faults are slow (1.5 GB took 15 s on one) the hog must pass its cap
    # before the timeout, or it is reported as a hang; 20 s was not enough on Ray with the suite's other
    # pytest-xdist worker busy beside it (the hog was reported as a timeout)
    base = dict(workers=2, timeout=40.0, max_memory_mb=HOG_MB - 300)
    monkeypatch.setattr(runner_mod, "worker_process", local_faulty)
    s_local = run_preprocess(cfg_for(demo_meshes, **base), tmp_path / "local")
    monkeypatch.setattr(ray_backend, "process_task", ray_faulty)
    t0 = time.monotonic()
    s_ray = run_preprocess(cfg_for(demo_meshes, executor="ray", **base), tmp_path / "ray")
    assert time.monotonic() - t0 < 240  # the hang (300 s) was killed at its timeout, not waited out
    want = {EXIT_ID: ("worker", "WorkerCrash"), HANG_ID: ("timeout", "Timeout"), HOG_ID: ("memory", "MemoryLimit")}
    for s, name in ((s_local, "local"), (s_ray, "ray")):
        f = gem3d_bench.open_dataset(tmp_path / name).failures()
        got = {r.shape_id: (r.stage, r.error_type) for r in f.itertuples()}
        assert got == want, (name, got)
        msgs = dict(zip(f.shape_id, f.message))
        assert msgs[HANG_ID] == "exceeded the per-shape timeout of 40 s (worker killed)"
        assert msgs[HOG_ID] == f"worker memory over {HOG_MB - 300} MB (worker killed)"
        assert msgs[EXIT_ID].startswith("worker process died (")
        assert s.ok == 10 and s.failed == 3 and s.failed_by_stage == {"worker": 1, "timeout": 1, "memory": 1}
    # queued shapes did not time out: the timeout counts from a task's start, not from its queueing
    assert read_all(tmp_path / "local").equals(read_all(tmp_path / "ray"))


def _init_counter(arg):
    return {"pid": os.getpid(), "made": time.monotonic_ns(), "arg": arg}


def _echo(state, task):
    time.sleep(task["sleep"])
    return {"key": task["key"], "pid": state["pid"], "made": state["made"], "arg": state["arg"]}


def test_out_of_order_and_state_built_once(cluster):
    lost = []
    ex = RayExecutor(_init_counter, "hello", _echo, lambda *a: lost.append(a) or {"key": a[0]["key"]},
                     timeout=30, workers=2)
    tasks = [{"key": [0, i], "sleep": 1.5 if i == 0 else 0.05} for i in range(8)]
    got = list(ex.run(tasks))
    assert not lost and sorted(r["key"][1] for r in got) == list(range(8))
    order = [r["key"][1] for r in got]
    assert order != sorted(order) and order[-1] == 0  # the slow first task finishes last
    per_pid = {}
    for r in got:
        per_pid.setdefault(r["pid"], set()).add(r["made"])
    assert len(per_pid) == 2 and all(len(v) == 1 for v in per_pid.values())  # one init per worker
    assert {r["arg"] for r in got} == {"hello"} and ex.slots == []


def test_refusals(cluster, demo_meshes, tmp_path):
    with pytest.raises(ConfigError, match="runner.address is a setting of the ray executor.*'local'"):
        resolve_config(cfg_for(demo_meshes, address="127.0.0.1:6379"))
    with pytest.raises(ConfigError, match="runner.ship_inputs is a setting of the ray executor.*'inline'"):
        resolve_config(cfg_for(demo_meshes, executor="inline", ship_inputs=True))
    with pytest.raises(ConfigError, match="runner.executor: expected local, inline or ray, got 'dask'"):
        resolve_config(cfg_for(demo_meshes, executor="dask"))


def test_without_ray_one_line_exit_2_and_no_manifest(demo_meshes, tmp_path):
    out = tmp_path / "o"
    code = ("import sys; sys.modules['ray'] = None; from gem3d_bench.cli import run; "
            f"sys.argv = ['gem3d-bench', 'preprocess', '--dataset', 'folder', '--root', {str(demo_meshes)!r}, "
            f"'--out', {str(out)!r}, '--executor', 'ray']; run()")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "'ray' is not available in this environment (available: local, inline)" in r.stderr
    assert "pip install 'gem3d-bench[ray]'" in r.stderr and "Traceback" not in r.stderr
    assert not (out / "manifest.json").exists()


def test_cli_ray_address_implies_executor_and_unreachable_address(demo_meshes, tmp_path):
    from gem3d_bench.cli.preprocess import build_raw_config

    raw = build_raw_config(dataset="folder", root=str(demo_meshes), ray_address="10.0.0.1:6379", ship_inputs=True)
    cfg = resolve_config(raw)
    assert (cfg.runner.executor, cfg.runner.address, cfg.runner.ship_inputs) == ("ray", "10.0.0.1:6379", True)
    r = subprocess.run(cli("preprocess", "--dataset", "folder", "--root", demo_meshes, "--out", tmp_path / "o",
                           "--ray-address", "127.0.0.1:1"), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "cannot connect to a Ray cluster at '127.0.0.1:1'" in r.stderr
    assert not (tmp_path / "o/manifest.json").exists()


def test_score_gen_tiles_on_ray_equal_the_local_run(cluster, monkeypatch):
    from gem3d_bench.metrics.generative import generative_point_metrics_detailed
    from gem3d_bench.scoring import ray_pairwise
    from gem3d_bench.scoring.ray_pairwise import SELF_BLOCK, ray_generative_point_metrics

    rng = np.random.default_rng(7)
    # Chamfer: more clouds than one self block (SELF_BLOCK = 128), so the block-triangle assembly is exercised
    s = rng.normal(size=(SELF_BLOCK + 12, 48, 3)) * [0.4, 0.2, 0.1]
    r = rng.normal(size=(SELF_BLOCK + 4, 48, 3)) * [0.3, 0.3, 0.1]
    local = generative_point_metrics_detailed(s, r, chamfer="pointflow", emd=None)
    on_ray = ray_generative_point_metrics(s, r, chamfer="pointflow", emd=None, with_1nna=True, tile=50)
    assert set(on_ray.metrics) == {"mmd_cd", "cov_cd", "1nna_cd"}
    assert on_ray.metrics == local.metrics  # exactly, not approximately
    assert on_ray.details["chamfer"]["ray_tasks"] == 3 * 3 + 2 * 3  # S x R tiles of 50 + two 2-block triangles
    assert on_ray.details["1nna_cd_sides"] == local.details["1nna_cd_sides"]
    # EMD (43 ms a pair): few clouds, and small self blocks (EMD entries do not depend on the blocking)
    monkeypatch.setattr(ray_pairwise, "SELF_BLOCK", 4)
    s, r = s[:9, :32], r[:7, :32]
    local = generative_point_metrics_detailed(s, r, chamfer=None, emd="approx")
    on_ray = ray_generative_point_metrics(s, r, chamfer=None, emd="approx", with_1nna=True, tile=4)
    assert set(on_ray.metrics) == {"mmd_emd", "cov_emd", "1nna_emd"} and on_ray.metrics == local.metrics
    # PointFlow order (default): both orders of every self pair, in the same upper-triangle tasks
    assert on_ray.details["emd"]["ray_tasks"] == 3 * 2 + 6 + 3 and on_ray.details["emd"]["pairs_total"] == 63 + 72 + 42
    legacy = generative_point_metrics_detailed(s, r, chamfer=None, emd="approx", emd_order="sample_ref_triangle")
    on_ray = ray_generative_point_metrics(s, r, chamfer=None, emd="approx", with_1nna=True, tile=4,
                                          emd_order="sample_ref_triangle")
    assert on_ray.metrics == legacy.metrics and on_ray.details["emd"]["pairs_total"] == 63 + 36 + 21


def test_score_gen_executor_ray_through_score_generation(cluster, tmp_path):
    import pandas as pd

    from gem3d_bench.errors import UserError
    from gem3d_bench.scoring.gen import GenConfig, score_generation
    from test_score_gen import FakeDataset, cloud

    rng = np.random.default_rng(1)
    ds = FakeDataset(pd.DataFrame([{"shape_id": f"03001627/m{i}", "category": "chair", "synset": "03001627",
                                    "split": "test", "surface_points": cloud(rng, "chair").astype(np.float32)}
                                   for i in range(5)]))
    (tmp_path / "gen").mkdir()
    for i in range(6):
        np.save(tmp_path / "gen" / f"03001627-{i}-0.npy", cloud(rng, "chair"))

    def run(**kw):
        c = GenConfig(samples=tmp_path / "gen", ref=None, categories=["chair"], log=lambda m: None,
                      kid_subsets=5, emd="exact")
        return score_generation(c, dataset=ds, **kw)["categories"]["chair"]

    a, b = run(), run(executor="ray")
    assert a["metrics"] == b["metrics"] and b["details"]["emd"]["search"] == "full matrices (ray tiles)"
    with pytest.raises(UserError, match="--executor must be one of local, ray, got 'dask'"):
        run(executor="dask")
    with pytest.raises(UserError, match="--ray-address needs --executor ray"):
        run(ray_address="127.0.0.1:1")
