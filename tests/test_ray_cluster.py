"""A real two-node Ray cluster on this machine (a head and a second raylet, 1 CPU each, started with
``ray start``): ``preprocess --ray-address`` runs tasks on both nodes, survives a SIGKILL of the driver
(resume), and ends with the local executor's tables. Only the processes this test started are stopped."""
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from gem3d_bench.pipelines.executors import available_executors
from pipeline_helpers import cli, read_all

pytestmark = [pytest.mark.timeout(420), pytest.mark.slow]  # a two-node cluster, about a minute: CI runs it (CI=true)

if "ray" not in available_executors():  # ray is in the [test] extra: a missing install must be visible
    pytest.skip("ray is not installed (pip install -e '.[test]')", allow_module_level=True)

RAY = str(Path(sys.executable).with_name("ray"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def _processes_of(tmp: str, address: str) -> list:
    """Processes of the cluster started under ``tmp`` (by command line), with all their descendants."""
    import psutil

    roots = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        cmd = " ".join(p.info["cmdline"] or [])
        if (tmp in cmd or address in cmd) and p.pid != os.getpid():
            roots.append(p)
    found = {}
    for p in roots:
        found[p.pid] = p
        try:
            for c in p.children(recursive=True):
                found[c.pid] = c
        except psutil.NoSuchProcess:
            pass
    alive = []
    for p in found.values():  # exited processes that nobody reaped (a container's PID 1) are not running
        try:
            if p.status() != psutil.STATUS_ZOMBIE:
                alive.append(p)
        except psutil.NoSuchProcess:
            pass
    return alive


def _stop(tmp: str, address: str) -> None:
    """What ``ray stop`` does, limited to this cluster's processes (ray stop would hit every cluster here)."""
    import psutil

    procs = _processes_of(tmp, address)
    for p in procs:
        try:
            p.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(procs, timeout=10)
    for p in alive:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass


@pytest.fixture(scope="module")
def two_nodes():
    tmp = tempfile.mkdtemp(prefix="g3c", dir="/tmp")  # short: Ray's socket paths have a length limit
    port = _free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    head = subprocess.run([RAY, "start", "--head", "--num-cpus", "1", "--port", str(port), "--temp-dir", tmp,
                           "--include-dashboard=false", "--disable-usage-stats",
                           "--ray-client-server-port", str(_free_port()), "--dashboard-port", str(_free_port())],
                          capture_output=True, text=True, timeout=180, env=env)
    m = re.search(r"--address='([^']+)'", head.stdout + head.stderr)
    address = m.group(1) if m else f"127.0.0.1:{port}"
    try:
        assert head.returncode == 0 and m, head.stderr[-2000:]
        node = subprocess.run([RAY, "start", "--address", address, "--num-cpus", "1", "--disable-usage-stats"],
                              capture_output=True, text=True, timeout=180, env=env)
        assert node.returncode == 0, node.stderr[-2000:]
        yield address
    finally:
        _stop(tmp, address)
    assert not _processes_of(tmp, address), "cluster processes left running"


def test_two_nodes_kill_resume_identical_to_local(two_nodes, shared_data, tmp_path):
    root = shared_data / "shapenet"
    common = ["preprocess", "--dataset", "shapenet", "--root", root / "ShapeNetCore.v2", "--splits", root / "splits",
              "--stages", "load,normalize,surface", "--set", "stages.surface.num_points=128",
              "--set", "stages.surface.dense_points=4000", "--shard-size", "4"]
    out = tmp_path / "k"
    args = [*common, "--out", out, "--ray-address", two_nodes]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    p = subprocess.Popen(cli(*args), start_new_session=True, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, env=env)
    t0 = time.time()
    while time.time() - t0 < 180:
        if list((out / "shapes").glob("part-*.parquet")) and list((out / ".work").glob("*/*.arrow")):
            break
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)  # the driver only: the cluster stays up
    p.wait()
    done_before = len(list((out / "shapes").glob("part-*.parquet")))
    assert done_before > 0 and json.loads((out / "manifest.json").read_text())["status"] == "running"
    r = subprocess.run(cli(*args, "--json"), capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)
    total = summary["total"]
    assert total > done_before * 4 and summary["skipped"] >= done_before * 4
    assert summary["ok"] + summary["failed"] + summary["skipped"] == total
    # the second run's shapes ran on both nodes (one 1-CPU worker each)
    assert len(summary["nodes"]) == 2 and all(v > 0 for v in summary["nodes"].values()), summary["nodes"]
    assert summary["workers"] == 2
    ref = tmp_path / "local"
    r = subprocess.run(cli(*common, "--out", ref, "--workers", "2"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = read_all(out), read_all(ref)
    assert a.num_rows + read_all(out, "failures").num_rows == total
    assert a.equals(b) and read_all(out, "failures").equals(read_all(ref, "failures"))
    ids = a.column("shape_id").to_pylist()
    assert len(ids) == len(set(ids))
    assert not list(out.rglob(".work/*/*.arrow"))
