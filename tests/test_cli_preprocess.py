"""The command line: user errors are one line with exit code 2; --json is machine-readable."""
import json
import subprocess

import pytest

from pipeline_helpers import cli, cli_in_process

FAST = ["--stages", "load,normalize,surface", "--set", "stages.surface.num_points=64",
        "--set", "stages.surface.dense_points=2000"]


def run(*args, timeout=600):
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=timeout)


def here(*args):
    """``run`` through ``cli.main`` in this process (pipeline_helpers.cli_in_process): the same line and code
    without a subprocess start; the first refusal below and the preprocess runs keep a real process."""
    return cli_in_process(*args)


@pytest.mark.parametrize("args,msg", [
    (["--dataset", "folder", "--root", "/does/not/exist"], "does not exist"),
    (["--dataset", "shapenet", "--root", "{shapenet}", "--categories", "chiar"], "unknown ShapeNet category 'chiar'"),
    (["--dataset", "shapenet", "--root", "{shapenet}", "--categories", "table"], "no shapes found"),
    (["--dataset", "folder", "--root", "{empty}"], "no shapes found"),
    (["--dataset", "folder", "--root", "{empty}", "--set", "stages.surface.bogus=1"], "unknown key"),
    (["--dataset", "thingi", "--root", "{empty}"], "expected shapenet, thingi10k, folder or objaverse"),
])
def test_user_errors_exit_2_one_line(shared_data, tmp_path, args, msg):
    (tmp_path / "empty").mkdir()
    subs = {"{shapenet}": str(shared_data / "shapenet/ShapeNetCore.v2"), "{empty}": str(tmp_path / "empty")}
    r = (run if msg == "does not exist" else here)("preprocess", *[subs.get(a, a) for a in args], "--out",
                                                   tmp_path / "o")
    assert r.returncode == 2, r.stderr
    assert msg in r.stderr
    assert "Traceback" not in r.stderr and r.stderr.strip().startswith("error:") or "error:" in r.stderr
    assert len([ln for ln in r.stderr.splitlines() if ln.startswith("error:")]) == 1


def test_preprocess_inspect_json(shared_data, tmp_path):
    out = tmp_path / "sn"
    r = run("preprocess", "--dataset", "shapenet", "--root", shared_data / "shapenet/ShapeNetCore.v2",
            "--splits", shared_data / "shapenet/splits", "--categories", "chair,bench", "--split", "train,test",
            "--out", out, "--workers", "2", "--json", *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["total"] == 19 and s["ok"] + s["failed"] == 19 and s["counts"]["shapes"] + s["counts"]["failures"] == 19
    assert "resolved config" in r.stderr  # the whole config is printed
    r = here("inspect", out, "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["shapes"] == s["counts"]["shapes"]
    assert rep["by_category_split"] == {"bench/train": 8, "chair/train": 11}
    assert rep["config"]["dataset"]["categories"] == ["chair", "bench"]
    r = here("inspect", out)
    assert r.returncode == 0 and "chair" in r.stdout
    r = here("inspect", tmp_path)
    assert r.returncode == 2 and "not a gem3d-bench dataset" in r.stderr


def test_module_entry_point():
    r = run("--help")
    assert r.returncode == 0 and "preprocess" in r.stdout and "inspect" in r.stdout


def test_set_of_a_stage_that_stages_leaves_out_is_refused(tmp_path):
    from gem3d_bench.cli.preprocess import build_raw_config
    from gem3d_bench.common.errors import UserError

    with pytest.raises(UserError, match=r"--set stages.medial.num_points=512: stage 'medial' is not enabled "
                                        r"\(stages: load, normalize, surface\); add it to --stages"):
        build_raw_config(dataset="folder", root=str(tmp_path), stages="load,normalize,surface",
                         sets=["stages.medial.num_points=512"])
    # a stage that is enabled takes the key; without --stages every stage is enabled
    raw = build_raw_config(dataset="folder", root=str(tmp_path), stages="load,normalize,surface",
                           sets=["stages.surface.num_points=64"])
    assert raw["stages"] == {"load": {}, "normalize": {}, "surface": {"num_points": 64}}
    raw = build_raw_config(dataset="folder", root=str(tmp_path), sets=["stages.medial.num_points=512"])
    assert raw["stages"]["medial"] == {"num_points": 512} and "raycast" in raw["stages"]
