import os
import shutil
import subprocess
from pathlib import Path

import pytest

# Under pytest-xdist the workers share the cores, and each one's OpenMP threads (torch's, numba's) spin-wait by
# default for the threads the other worker's load holds off the cores: a small MLP training loop on 2 threads
# in each of 2 processes used 4.7x the CPU time of the same loop on one thread each. Passive waiting keeps every
# thread count as it is (what the tests exercise) and removes that spinning; subprocesses inherit it. Set before
# the first OpenMP runtime starts (no test module is imported yet); an explicit setting is kept.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

SHARED = Path(os.environ.get("GEM3D_SHARED", Path(__file__).resolve().parents[1].parent / "shared")) / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def model_dataset(tmp_path_factory) -> Path:
    """A preprocessed dataset (4 train + 2 test procedural shapes, raypairs included) for the model tests.

    Read-only for every test (tests/test_train_hardening.py checks that training leaves it as it was). Under
    pytest-xdist the first worker to need it builds it beside the workers' own temporary folders, holding a file
    lock; the others wait for the lock and reuse it (xdist's documented pattern), so it is built once per run.
    """
    from model_helpers import build_dataset

    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return build_dataset(tmp_path_factory.mktemp("model_data"))
    from filelock import FileLock

    shared = tmp_path_factory.getbasetemp().parent  # the run's folder, above each worker's popen-gwN
    root, done = shared / "model_data", shared / "model_data.complete"
    with FileLock(str(shared / "model_data.lock")):
        if not done.exists():
            shutil.rmtree(root, ignore_errors=True)  # a worker that died mid-build left it half made
            build_dataset(root)
            done.touch()
    return root / "dataset"


@pytest.fixture(scope="session")
def tiny_runs(model_dataset, tmp_path_factory) -> dict:
    """The three tiny networks trained (300 steps each, CPU) on ``model_dataset``: {kind: (run, summary)}."""
    import torch

    from gem3d_bench.model.training import train

    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("tiny_runs")
    runs = {}
    for kind in ("autoencoder", "skeleton", "latent"):
        ae = runs["autoencoder"][0] if kind == "latent" else None
        runs[kind] = (root / kind, train(kind, model_dataset, root / kind, config="tiny", device="cpu",
                                         progress=False, autoencoder=ae))
    return runs


@pytest.fixture
def one_torch_thread():
    """Run a test with one torch thread (CPU tests stay small and deterministic), restoring the count after."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def tmpfs(tmp_path):
    """A 1 MiB tmpfs for disk-full and read-only tests (needs mount rights: root in a container)."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


# ------------------------------------------------------------------------------ order and xdist work units
# `make test` runs the suite on 2 workers (pytest-xdist, `--dist loadgroup --no-loadscope-reorder`). Every test
# carries an ``xdist_group``: its module, or a shared name for modules that must share one worker. A group is
# one work unit, so each module's fixtures are built once, and the units go out in the order below: the heaviest
# first, so that no long module forms the tail while the other worker idles. Modules not listed follow in
# collection order. Serial runs (`TEST_WORKERS=0`) get the same order; the groups have no effect there. The
# session fixture ``model_dataset`` is shared across workers instead (built once, under a file lock).
GROUPS = {
    # the session fixture ``tiny_runs`` (three trainings, ~90 s) is built once per worker: keep its users on one
    "test_generate_hardening": "tiny_runs", "test_model_cli": "tiny_runs", "test_model_training": "tiny_runs",
    # one Ray cluster at a time on the machine (test_ray's in-process one lives for the module)
    "test_ray": "ray", "test_ray_cluster": "ray",
}
HEAVY = {  # group or module → seconds: the sum of its test times (setup included) in a 2-worker CI run, cold cache
    "test_readme": 1120, "tiny_runs": 1110, "ray": 480, "test_demo": 370, "test_failure_handling": 155,
    "test_report_html": 90, "test_score_report_hardening": 80, "test_pipeline": 75, "test_train_hardening": 70,
    "test_metrics_chamfer_keyed": 65, "test_decimate": 50, "test_metrics_chamfer_ordered": 50, "test_score_gen": 40,
    "test_dataset_drops": 40,
}


def unit_of(item) -> str:
    """The xdist work unit (group name) of a collected test: its module's stem or the module's shared group."""
    stem = Path(str(item.fspath)).stem
    return GROUPS.get(stem, stem)


def pytest_collection_modifyitems(config, items):
    units = {}
    for item in items:
        units.setdefault(unit_of(item), []).append(item)
        item.add_marker(pytest.mark.xdist_group(unit_of(item)))
    first = sorted((u for u in units if u in HEAVY), key=lambda u: -HEAVY[u])
    rest = [u for u in units if u not in HEAVY]
    items[:] = [item for u in first + rest for item in units[u]]
