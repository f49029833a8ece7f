"""`gem3d-bench train / sample / reconstruct` through the console script: outputs `score` reads, one-line errors."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import trimesh

from model_helpers import write_shapes
from pipeline_helpers import cli, cli_in_process


def run(*args, timeout=900):
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=timeout)


def here(*args):
    """``run`` through ``cli.main`` in this process (pipeline_helpers.cli_in_process): the same line and code."""
    return cli_in_process(*args)


def one_line_error(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    err = r.stderr.strip().splitlines()
    assert err and err[-1].startswith("error: "), r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    for n in needles:
        assert n in err[-1], (n, err[-1])


@pytest.fixture(scope="module")
def no_medial_dataset(tmp_path_factory):
    from gem3d_bench.pipelines import run_preprocess

    root = tmp_path_factory.mktemp("nomedial")
    meshes = write_shapes(root / "meshes")
    raw = {"dataset": {"kind": "folder", "root": str(meshes)}, "runner": {"workers": 0, "executor": "inline"},
           "stages": {"load": {}, "normalize": {}, "watertight": {"resolution": 48}, "surface": {"num_points": 256}}}
    run_preprocess(raw, root / "ds", progress=False)
    return root / "ds"


@pytest.mark.slow  # uses the tiny_runs fixture (three tiny trainings, about 40 s): CI runs it (CI=true)
def test_sample_writes_gem3d_names_that_score_gen_reads(tiny_runs, model_dataset, tmp_path):
    out = tmp_path / "gen"
    r = run("sample", "--skeleton", tiny_runs["skeleton"][0], "--latent", tiny_runs["latent"][0],
            "--category", "torus", "--num", "2", "--seed", "7", "--out", out, "--num-points", "256",
            "--skeleton-steps", "8", "--latent-steps", "6", "--resolution", "48", "--device", "cpu", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["seeds"] == [7, 8] and s["meshes"] + len(s["failures"]) == 2
    folder = out / "torus"
    for seed in (7, 8):
        skel = np.load(folder / f"torus_gen_skel_seed_{seed}.npy")
        assert skel.shape == (256, 3) and np.isfinite(skel).all()
    meshes = sorted(p.name for p in folder.glob("*.ply"))
    assert meshes and set(meshes) <= {"torus-7-0.ply", "torus-8-0.ply"}
    for m in meshes:
        mesh = trimesh.load(folder / m, process=False)
        assert len(mesh.faces) > 0 and np.isfinite(mesh.vertices).all()
    assert json.loads((folder / "samples.json").read_text())["seeds"] == [7, 8]
    # the recorded seeds regenerate the samples: bit for bit with the same command, up to float rounding
    # for one seed alone (another batch composition)
    common = ["--skeleton", tiny_runs["skeleton"][0], "--latent", tiny_runs["latent"][0], "--category", "torus",
              "--num-points", "256", "--skeleton-steps", "8", "--latent-steps", "6", "--resolution", "48",
              "--device", "cpu"]
    # (in this process: another process than the first run's, without a second interpreter and torch start)
    assert here("sample", *common, "--seeds", "7,8", "--out", tmp_path / "same").returncode == 0
    assert here("sample", *common, "--seeds", "8", "--out", tmp_path / "one").returncode == 0
    ref = np.load(folder / "torus_gen_skel_seed_8.npy")
    np.testing.assert_array_equal(np.load(tmp_path / "same" / "torus" / "torus_gen_skel_seed_8.npy"), ref)
    np.testing.assert_allclose(np.load(tmp_path / "one" / "torus" / "torus_gen_skel_seed_8.npy"), ref, atol=1e-5)
    if (folder / "torus-8-0.ply").is_file():
        assert (tmp_path / "same" / "torus" / "torus-8-0.ply").read_bytes() == (folder / "torus-8-0.ply").read_bytes()
    g = here("score", "gen", "--samples", folder, "--ref", model_dataset, "--category", "torus", "--split", "all",
             "--emd", "none", "--json")
    assert g.returncode == 0, g.stderr[-3000:]
    res = json.loads(g.stdout)
    assert res["categories"]["torus"]["counts"]["samples"] == len(meshes)


@pytest.mark.slow  # uses the tiny_runs fixture (three tiny trainings, about 40 s): CI runs it (CI=true)
def test_reconstruct_is_matched_by_score_recon(tiny_runs, model_dataset, tmp_path):
    out = tmp_path / "recon"
    r = run("reconstruct", "--autoencoder", tiny_runs["autoencoder"][0], "--data", model_dataset, "--split", "test",
            "--out", out, "--resolution", "48", "--device", "cpu", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["shapes"] == 2 and s["written"] == 2 and not s["failures"]
    assert (out / "torus" / "torus_b.ply").is_file() and (out / "capsule" / "capsule_b.ply").is_file()
    again = json.loads(here("reconstruct", "--autoencoder", tiny_runs["autoencoder"][0], "--data", model_dataset,
                            "--out", out, "--resolution", "48", "--device", "cpu", "--json").stdout)
    assert again["kept_existing"] == 2 and again["written"] == 0  # a re-run resumes
    sc = here("score", "recon", "--pred", out, "--ref", model_dataset, "--split", "test", "--points", "5000",
              "--json")
    assert sc.returncode == 0, sc.stderr[-3000:]
    summary = json.loads(sc.stdout)
    assert summary["references"] == 2 and summary["counts"] == {"ok": 2} and summary["coverage"] == 1.0
    assert not summary["unmatched_predictions"]
    assert 0 < summary["means"]["chamfer_onet_l1"] < 0.2


@pytest.mark.slow  # uses the tiny_runs fixture (three tiny trainings, about 40 s): CI runs it (CI=true)
def test_one_line_errors(tiny_runs, model_dataset, no_medial_dataset, tmp_path):
    # a real process for the exit status; the others through cli.main in this process (the same lines and
    # codes, without a 4 s interpreter and torch start each)
    one_line_error(run("train", "autoencoder", "--data", no_medial_dataset, "--out", tmp_path / "a",
                       "--config", "tiny", "--device", "cpu"), "medial")
    one_line_error(here("train", "skeleton", "--data", model_dataset, "--out", tmp_path / "b", "--config", "tiny",
                        "--set", "data.categories=nosuchthing", "--device", "cpu"), "nosuchthing")
    one_line_error(here("train", "skeleton", "--data", model_dataset, "--out", tmp_path / "c", "--config", "tiny",
                        "--set", "data.split=val", "--device", "cpu"), "val")
    one_line_error(here("train", "skeleton", "--data", model_dataset, "--out", tmp_path / "d", "--config", "tiny",
                        "--set", "train.stepz=3"), "stepz")
    one_line_error(here("train", "latent", "--data", model_dataset, "--out", tmp_path / "e", "--config", "tiny"),
                   "--autoencoder")
    one_line_error(here("sample", "--skeleton", tmp_path / "nope", "--latent", tiny_runs["latent"][0],
                        "--category", "torus", "--out", tmp_path / "f"), "nope")
    one_line_error(here("sample", "--skeleton", tiny_runs["autoencoder"][0], "--latent", tiny_runs["latent"][0],
                        "--category", "torus", "--out", tmp_path / "g"), "autoencoder")
    one_line_error(here("sample", "--skeleton", tiny_runs["skeleton"][0], "--latent", tiny_runs["latent"][0],
                        "--category", "airplane", "--out", tmp_path / "h"), "airplane")
    one_line_error(here("reconstruct", "--autoencoder", tiny_runs["autoencoder"][0], "--data", model_dataset,
                        "--split", "val", "--out", tmp_path / "i"), "val")
    one_line_error(here("train", "autoencoder", "--data", model_dataset, "--out", tiny_runs["autoencoder"][0],
                        "--config", "tiny", "--set", "train.lr=0.5", "--resume", "--device", "cpu"),
                   "another config")
