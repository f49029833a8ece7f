"""Issue 11, the inputs: unreadable folders counted, unique folder ids, metadata.csv errors, NaN vertices,
rich markup in names, score gen's bad samples, negative distance matrices."""
from __future__ import annotations

import subprocess

import numpy as np
import pytest
import trimesh

from pipeline_helpers import cli

from gem3d_bench.datasets import list_dataset
from gem3d_bench.errors import UserError


def box(path, k=0):
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=(1 + 0.1 * k, 1, 0.5)).export(path)


def run(*args):
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=300)


# -- 3 ---------------------------------------------------------------------------------------------
def test_unreadable_folder_is_listed_not_dropped(tmp_path, monkeypatch):
    for rel in ("a/x.obj", "a/y.obj", "b/z.obj", "locked/w.obj"):
        box(tmp_path / rel)
    import os

    real = os.scandir

    def scandir(path="."):  # as root, chmod 000 does not stop reading: fail the one folder by hand
        if str(path).endswith("locked"):
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)
    listing = list_dataset("folder", str(tmp_path))
    assert [s.shape_id for s in listing.sources] == ["a/x", "a/y", "b/z"]
    assert listing.unreadable == [(str(tmp_path / "locked"), "Permission denied")]
    assert "1 folder(s) could not be read" in listing.notes[0]


# -- 6 ---------------------------------------------------------------------------------------------
def test_shared_stems_keep_their_suffix_until_ids_are_unique(tmp_path):
    for name in ("a.obj", "a.ply", "a.obj.ply", "b.obj", "c/a.obj"):
        box(tmp_path / name)
    ids = sorted(s.shape_id for s in list_dataset("folder", str(tmp_path)).sources)
    assert ids == ["a.obj", "a.obj.ply", "a.ply", "b", "c/a"]


# -- 7 ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text,msg", [
    ("id,genus\nx,1\n", r"metadata.csv: metadata needs a 'shape_id' column; found columns \['id', 'genus'\]"),
    ("shape_id,genus\nx,1\ny,one\n", r"metadata.csv:3: genus must be an integer, got 'one'"),
])
def test_bad_metadata_csv_names_file_and_line(tmp_path, text, msg):
    box(tmp_path / "x.obj")
    (tmp_path / "metadata.csv").write_text(text)
    with pytest.raises(UserError, match=msg):
        list_dataset("folder", str(tmp_path))
    r = run("preprocess", "--dataset", "folder", "--root", tmp_path, "--out", tmp_path / "o", "--dry-run")
    assert r.returncode == 2 and "Traceback" not in r.stderr and str(tmp_path / "metadata.csv") in r.stderr


# -- 11 --------------------------------------------------------------------------------------------
def test_nan_vertex_drops_its_faces_and_the_shape_is_processed(tmp_path):
    from gem3d_bench.geometry.io import load_mesh
    from gem3d_bench.pipelines.config import resolve_config
    from gem3d_bench.pipelines.process import ShapePipeline
    from gem3d_bench.pipelines.stage import ShapeSource

    m = trimesh.creation.icosphere(2)
    v = np.array(m.vertices)
    v[5] = np.nan
    path = tmp_path / "nan.obj"
    trimesh.Trimesh(v, m.faces, process=False).export(path)
    touching = int((m.faces == 5).any(axis=1).sum())
    mesh = load_mesh(path)
    assert np.isfinite(mesh.vertices).all() and len(mesh.vertices) == len(v) - 1
    assert len(mesh.faces) == len(m.faces) - touching and mesh.metadata["num_dropped_faces"] == touching
    kept = np.delete(v, 5, axis=0)
    # the same triangles, renumbered (OBJ keeps 8 decimals)
    np.testing.assert_allclose(mesh.vertices[mesh.faces], np.array(
        [[kept[i - (i > 5)] for i in f] for f in m.faces if 5 not in f]), atol=1e-7)
    cfg = resolve_config({"dataset": {"kind": "folder", "root": str(tmp_path)},
                          "stages": {"load": {}, "normalize": {}}})
    row, failure, _ = ShapePipeline(cfg, {}).process(ShapeSource("nan", "folder", str(path)))
    assert failure is None, failure
    assert row["input_dropped_faces"] == touching and row["input_num_faces"] == len(m.faces)
    assert np.isfinite(row["center"]).all() and row["input_num_vertices"] == len(v)


# -- 5 ---------------------------------------------------------------------------------------------
def test_rich_markup_in_names_is_printed_as_text(tmp_path):
    root = tmp_path / "in[/x]"
    box(root / "[bold]" / "m[/x].obj")
    box(root / "[bold]" / "n.obj", 1)
    out = tmp_path / "out[/red]"
    r = run("preprocess", "--dataset", "folder", "--root", root, "--out", out, "--executor", "inline",
            "--stages", "load,normalize,surface", "--set", "stages.surface.num_points=64",
            "--set", "stages.surface.dense_points=2000")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "out[/red]" in r.stderr.replace("\n", "")
    r = run("inspect", out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "[bold]" in r.stdout and "out[/red]" in r.stdout.replace("\n", "")
    pred = tmp_path / "pred[/x]"
    pred.mkdir(parents=True)
    trimesh.creation.box(extents=(1.1, 1, 0.5)).export(pred / "[bold]__n.ply")  # matches no shape
    args = ["score", "recon", "--pred", pred, "--ref", out, "--out", tmp_path / "r.csv", "--json",
            "--points", "256", "--iou-resolution", "16", "--emd", "none"]
    r = run(*args)  # nothing matches: below --min-coverage, one error line naming the file as text
    assert r.returncode == 2 and "unmatched files: [bold]__n.ply" in r.stderr, r.stderr[-2000:]
    r = run(*args, "--min-coverage", "0")
    assert "MarkupError" not in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    import json

    summary = json.loads(r.stdout)
    assert summary["references"] == 2


# -- 8 ---------------------------------------------------------------------------------------------
def test_score_gen_bad_samples_name_the_file(tmp_path):
    from gem3d_bench.scoring.gen import load_sample
    from gem3d_bench.scoring.predictions import find_gen_samples

    (tmp_path / "z.npy").write_bytes(b"")
    (tmp_path / "g.npz").write_bytes(b"garbage, not a zip archive")
    with pytest.raises(UserError, match=r"sample .*z\.npy: empty file \(0 bytes\)"):
        load_sample(tmp_path / "z.npy", 64, 1000, 0)
    with pytest.raises(UserError, match=r"sample .*g\.npz: not a \.npz file"):
        load_sample(tmp_path / "g.npz", 64, 1000, 0)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="--category all: no sample files"):
        find_gen_samples(tmp_path / "empty", None, "all", several=False)


# -- 14 --------------------------------------------------------------------------------------------
def test_negative_or_non_finite_distances_are_rejected():
    from gem3d_bench.metrics.sets import coverage, mmd, one_nna

    d = np.array([[0.1, 0.2], [0.3, -0.01]])
    for fn in (mmd, coverage):
        with pytest.raises(ValueError, match=r"d_sr has 1 negative entries \(min -0.01\)"):
            fn(d)
    with pytest.raises(ValueError, match="d_sr contains NaN or inf"):
        mmd(np.array([[0.1, np.inf]]))
    ok = np.abs(d)
    with pytest.raises(ValueError, match="d_rr has 1 negative"):
        one_nna(ok, np.array([[0.0, -1.0], [1.0, 0.0]]), np.zeros((2, 2)))
    assert mmd(ok) == pytest.approx((0.1 + 0.01) / 2)
