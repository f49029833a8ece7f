"""``--candidates 3|exact`` of ``sample`` and ``reconstruct`` (issue 21): settings validation (one line naming the
option and the value), the CLI's help and errors, and the wiring: ``exact`` runs the exact candidate pass, is
saved in the summary, and a resume with another rule is refused."""
from __future__ import annotations

import json
import subprocess

import pytest
import torch

from gem3d_bench.errors import UserError
from gem3d_bench.model.generate_settings import CANDIDATES, ReconstructSettings, SampleSettings
from pipeline_helpers import cli

torch.set_num_threads(2)


def test_settings_default_is_the_released_rule_and_exact_is_accepted():
    assert CANDIDATES == ("3", "exact")
    assert SampleSettings().candidates == ReconstructSettings().candidates == "3"
    assert ReconstructSettings(candidates=3).candidates == "3"  # the Python API may pass the number
    assert SampleSettings(candidates="exact").candidates == ReconstructSettings(candidates="exact").candidates == "exact"


@pytest.mark.parametrize("cls", [SampleSettings, ReconstructSettings])
@pytest.mark.parametrize("kw,message", [
    ({"candidates": "5"}, r"^--candidates must be one of 3, exact, got '5'$"),
    ({"candidates": 4}, r"^--candidates must be one of 3, exact, got '4'$"),
    ({"candidates": None}, r"^--candidates must be one of 3, exact, got None$"),
    ({"candidates": "exact", "meshing": "cpu"},
     r"^--candidates exact works with --meshing default only, got --meshing cpu$"),
    ({"candidates": "exact", "meshing": "released"},
     r"^--candidates exact works with --meshing default only, got --meshing released$"),
])
def test_bad_candidates_are_one_line_naming_the_value(cls, kw, message):
    with pytest.raises(UserError, match=message):
        cls(**kw)


def _run(*args):
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=300)


def test_cli_help_and_one_line_errors(tmp_path):
    h = _run("reconstruct", "--help")
    assert h.returncode == 0 and "--candidates" in h.stdout and "exact" in h.stdout
    out = tmp_path / "o"
    r = _run("reconstruct", "--autoencoder", tmp_path / "nope", "--data", tmp_path / "nope", "--out", out,
             "--candidates", "all")
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert err[-1] == "error: --candidates must be one of 3, exact, got 'all'"
    r = _run("sample", "--skeleton", tmp_path / "nope", "--latent", tmp_path / "nope", "--category", "torus",
             "--out", out, "--candidates", "exact", "--meshing", "cpu")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
        "error: --candidates exact works with --meshing default only, got --meshing cpu")
    assert not out.exists()


def test_reconstruct_exact_runs_the_exact_pass_and_records_it(model_dataset, tmp_path, monkeypatch):
    from gem3d_bench.model import build, meshing_exact
    from gem3d_bench.model import checkpoints as ck
    from gem3d_bench.model.generate import reconstruct

    torch.manual_seed(0)
    model = build("autoencoder", "tiny").eval()
    run = tmp_path / "ae"
    run.mkdir()
    cfg = {"kind": "autoencoder", "network": {"preset": "tiny"}, "train": {"seed": 0}}
    (run / "config.json").write_text(json.dumps(cfg))
    ck.save_final(run, ck.model_state(model), cfg)
    calls = []
    real = meshing_exact.exact_pass

    def counting(*a, **k):
        calls.append(int(a[4].numel()))
        return real(*a, **k)

    monkeypatch.setattr(meshing_exact, "exact_pass", counting)
    kw = dict(resolution=12, bound_dirs=10, limit=1, device="cpu", progress=False)
    s3 = reconstruct(run, model_dataset, tmp_path / "three", **kw)
    assert s3["candidates"] == "3" and not calls
    sx = reconstruct(run, model_dataset, tmp_path / "exact", candidates="exact", **kw)
    assert sx["candidates"] == "exact" and len(calls) == 1 and calls[0] > 0
    assert json.loads((tmp_path / "exact" / "reconstruct.json").read_text())["candidates"] == "exact"
    with pytest.raises(UserError, match=r"made with --candidates exact; this run uses --candidates 3"):
        reconstruct(run, model_dataset, tmp_path / "exact", **kw)
