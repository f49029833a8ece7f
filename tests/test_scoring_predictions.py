"""The one prediction loader and the naming rules: every format, every failure status, seeds."""
import re

import numpy as np
import pytest
import trimesh

from gem3d_bench.errors import UserError
from gem3d_bench.scoring.predictions import (PREDICTION_SUFFIXES, PredictionError, find_gen_samples,
                                             list_prediction_files, load_prediction, prediction_rng)


@pytest.fixture
def cloud():
    rng = np.random.default_rng(1)
    return rng.normal(size=(50, 3)), rng.normal(size=(50, 3))


def test_point_cloud_formats_load_the_same_points(tmp_path, cloud):
    pts, nrm = cloud
    np.save(tmp_path / "a.npy", pts)
    np.save(tmp_path / "b.npy", np.hstack([pts, nrm]))  # (N, 6): points then normals
    np.savez(tmp_path / "c.npz", points=pts, normals=nrm)
    np.savez(tmp_path / "d.npz", whatever=np.hstack([pts, nrm]))  # no known key: the first (N, 6) array
    np.savetxt(tmp_path / "e.xyz", pts)
    trimesh.PointCloud(pts).export(tmp_path / "f.ply")  # a ply without faces is a cloud
    for name, with_normals in [("a.npy", False), ("b.npy", True), ("c.npz", True), ("d.npz", True),
                               ("e.xyz", False), ("f.ply", False)]:
        p = load_prediction(tmp_path / name)
        assert not p.is_mesh and p.points.dtype == np.float64, name
        np.testing.assert_allclose(p.points, pts, rtol=1e-6, err_msg=name)
        if with_normals:
            np.testing.assert_allclose(p.normals, nrm, err_msg=name)
        else:
            assert p.normals is None, name


def test_mesh_loads_as_mesh(tmp_path):
    box = trimesh.creation.box((1, 2, 3))
    box.export(tmp_path / "m.obj")
    p = load_prediction(tmp_path / "m.obj")
    assert p.is_mesh and p.faces.dtype == np.int64 and p.faces.shape == (12, 3)
    assert p.coordinates is p.vertices
    moved = p.transformed(lambda x: x * 2)
    np.testing.assert_allclose(moved.vertices, p.vertices * 2)
    assert moved.faces is p.faces


@pytest.mark.parametrize("name,write,status,msg", [
    ("e.ply", lambda p: p.write_bytes(b""), "empty", "empty file"),
    ("g.off", lambda p: p.write_bytes(b"OFF\nnot a mesh\n"), "unreadable", "could not parse"),
    ("n.npy", lambda p: np.save(p, np.full((4, 3), np.nan)), "unreadable", "NaN or inf"),
    ("z.npy", lambda p: np.save(p, np.zeros((0, 3))), "empty", "no points"),
    ("w.npy", lambda p: np.save(p, np.zeros((4, 4))), "unreadable", "shape (4, 4)"),
    ("k.npz", lambda p: np.savez(p, labels=np.arange(3)), "unreadable", "keys: labels"),
    ("t.xyz", lambda p: p.write_text("1 2 x\n"), "unreadable", "could not read .xyz"),
    ("u.txt", lambda p: p.write_text("1 2 3\n"), "unreadable", "unsupported suffix '.txt'"),
])
def test_failures_have_a_status_and_a_reason(tmp_path, name, write, status, msg):
    p = tmp_path / name
    write(p)
    with pytest.raises(PredictionError, match=re.escape(msg)) as e:
        load_prediction(p)
    assert e.value.status == status and msg in e.value.reason
    assert not isinstance(e.value, UserError)  # a per-file outcome, not a user mistake


def test_listing_and_gen_rules(tmp_path):
    for n in ["03001627-0-0.ply", "03001627-1-0.npy", "04379243-0-0.xyz", "03001627_gen_skel_seed_0.npy",
              ".hidden.ply", "notes.txt"]:
        (tmp_path / n).write_bytes(b"x")
    assert [p.name for p in list_prediction_files(tmp_path)] == [
        "03001627-0-0.ply", "03001627-1-0.npy", "03001627_gen_skel_seed_0.npy", "04379243-0-0.xyz"]
    got = find_gen_samples(tmp_path, "03001627", "chair", several=True)
    assert [p.name for p in got] == ["03001627-0-0.ply", "03001627-1-0.npy"]  # skeletons ignored
    assert {".ply", ".npy", ".npz", ".xyz", ".obj"} <= set(PREDICTION_SUFFIXES)
    with pytest.raises(UserError, match=r"--pred must be a folder of predictions, got '.*nope' \(not a folder\)"):
        list_prediction_files(tmp_path / "nope")
    with pytest.raises(UserError, match="no sample files for category 'lamp'"):
        find_gen_samples(tmp_path, "03636649", "lamp", several=True)


def test_prediction_rng_depends_on_seed_and_key_only():
    a = prediction_rng(0, "x.ply", "score_gen").random(3)
    np.testing.assert_array_equal(a, prediction_rng(0, "x.ply", "score_gen").random(3))
    assert not np.array_equal(a, prediction_rng(1, "x.ply", "score_gen").random(3))
    assert not np.array_equal(a, prediction_rng(0, "y.ply", "score_gen").random(3))
    assert not np.array_equal(a, prediction_rng(0, "x.ply", "score_recon").random(3))
