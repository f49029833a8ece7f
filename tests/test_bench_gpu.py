"""bench/gpu.py runs in one call on CPU (its --quick mode) and reports every figure it promises."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

pytest.importorskip("torch")

BENCH = Path(__file__).resolve().parents[1] / "bench" / "gpu.py"


def _load():
    spec = importlib.util.spec_from_file_location("bench_gpu", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_quick_run_on_cpu_reports_every_figure(capsys):
    _load().main(["--quick", "--json", "--device", "cpu", "--threads", "1"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    by = {r["figure"]: r for r in rows}
    assert by["device"]["device"] == "cpu"
    cd = by["chamfer matrix 4x4, 256 pts"]
    assert cd["torch_pairs_per_s"] > 0 and cd["numba_cpu_pairs_per_s"] > 0
    assert cd["max_rel_diff"] < 1e-12  # both exact in float64
    emd = by["approx EMD, 2 pairs of 256 pts"]
    assert emd["torch_float64_max_rel_diff"] < 1e-7 and emd["torch_float32_max_rel_diff"] < 1e-3
    for kind in ("autoencoder", "skeleton", "latent"):
        r = by[f"tiny {kind} training step"]
        assert r["steps_per_s"] > 0 and r["batch"] == 2 and r["params"] > 0
    s = by["tiny sample, 1 shape of 256 points"]
    assert s["seconds_per_shape"] >= s["meshing_seconds"] > 0 and s["skeleton_steps"] == 2
    assert s["meshing"] == "mesh" or s["meshing"].startswith("no surface")


def test_refuses_a_missing_cuda_device():
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is here")
    with pytest.raises(SystemExit, match="no CUDA device"):
        _load().main(["--device", "cuda", "--quick"])
