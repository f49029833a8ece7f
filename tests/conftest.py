import os
import subprocess
from pathlib import Path

import pytest

SHARED = Path(os.environ.get("GEM3D_SHARED", Path(__file__).resolve().parents[1].parent / "shared")) / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def model_dataset(tmp_path_factory) -> Path:
    """A preprocessed dataset (4 train + 2 test procedural shapes, raypairs included) for the model tests."""
    from model_helpers import build_dataset

    return build_dataset(tmp_path_factory.mktemp("model_data"))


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
