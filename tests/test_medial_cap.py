"""The medial stage's cap (``stages.medial.max_points``, issue 21): more stored points only where samples need them.

``extend_for_coverage`` / ``extend_for_envelope`` append points after a selection (kept as it is, first); the
stage stores ``max_points`` rows with ``medial_num_full`` = the real ones (the rest repeat them), and the model's
loaders read only the real rows.
"""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from gem3d_bench.datasets.base import ShapeSource
from gem3d_bench.geometry import medial_coverage as C
from gem3d_bench.geometry.medial_envelope import envelope_gap, extend_for_envelope, true_bound_radii
from gem3d_bench.geometry.raycast import make_raycaster
from gem3d_bench.geometry.sampling import sample_surface


def _two_balls():
    """Two disjoint spheres (radius 0.2 at x = ∓0.25): a point sees only its own sphere's surface."""
    return trimesh.util.concatenate([trimesh.creation.icosphere(3, radius=0.2).apply_translation([c, 0, 0])
                                     for c in (-0.25, 0.25)])


def _slabs():
    """Two 0.6 x 0.6 x 0.06 slabs 0.3 apart."""
    a = trimesh.creation.box((0.6, 0.6, 0.06), transform=trimesh.transformations.translation_matrix((0, 0, -0.2)))
    b = trimesh.creation.box((0.6, 0.6, 0.06), transform=trimesh.transformations.translation_matrix((0, 0, 0.2)))
    return trimesh.util.concatenate([a, b])


def test_extend_for_coverage_adds_points_only_where_samples_are_unseen():
    mesh = _two_balls()
    rc = make_raycaster(mesh)
    rng = np.random.default_rng(4)
    pts = np.concatenate([[-0.25, 0, 0] + rng.uniform(-0.1, 0.1, (200, 3)),
                          [0.25, 0, 0] + rng.uniform(-0.1, 0.1, (200, 3))])
    xs, xn, _ = sample_surface(mesh, 4000, rng)
    fresh = sample_surface(mesh, 4000, np.random.default_rng(5))[0]
    left = pts[:3]  # the right ball's samples are unseen from these
    out, counts = C.extend_for_coverage(pts, left, xs, xn, rc, extra=20, tol=1 / 256)
    np.testing.assert_array_equal(out[:3], left)  # the selection stays first, as it was
    assert 3 < len(out) <= 23 and len(np.unique(out, axis=0)) == len(out)
    assert (out[3:, 0] > 0).all()  # every added point is in the right ball: the left one was seen already
    assert counts["added_set"] + counts["added_chord"] + counts["added_shallow"] == len(out) - 3
    assert C.visibility_coverage(fresh, left, rc, 1 / 256) < 0.6
    assert C.visibility_coverage(fresh, out, rc, 1 / 256) >= 0.99
    # everything seen already: nothing to add, whatever the room
    again, c2 = C.extend_for_coverage(pts, out, xs, xn, rc, extra=50, tol=1 / 256)
    assert len(again) - len(out) <= 2 and c2["rounds"] <= 1  # at most a stray sample or two
    same, _ = C.extend_for_coverage(pts, left, xs, xn, rc, extra=0, tol=1 / 256)
    np.testing.assert_array_equal(same, left)
    with pytest.raises(ValueError, match=r"extra must be >= 0, got -1"):
        C.extend_for_coverage(pts, left, xs, xn, rc, extra=-1, tol=1 / 256)
    with pytest.raises(ValueError, match=r"chosen must have shape \(M, 3\) with M > 0, got \(0, 3\)"):
        C.extend_for_coverage(pts, np.zeros((0, 3)), xs, xn, rc, extra=5, tol=1 / 256)
    with pytest.raises(ValueError, match=r"samples and normals must both have shape \(S, 3\), got \(4000, 3\) and"):
        C.extend_for_coverage(pts, left, xs, xn[:10], rc, extra=5, tol=1 / 256)


def test_extend_for_envelope_appends_points_for_the_lost_surface():
    mesh = _slabs()
    rc = make_raycaster(mesh)
    g = np.linspace(-0.25, 0.25, 6)
    lower = np.stack(np.meshgrid(g, g, [-0.2], indexing="ij"), -1).reshape(-1, 3)
    pool = np.concatenate([lower + [0.02, 0.0, 0.0], lower + [0.0, 0.0, 0.4]])  # the upper slab's mid-plane too
    x, n, _ = sample_surface(mesh, 2000, np.random.default_rng(5))
    voxel = 1 / 64
    before = np.mean(envelope_gap(x, lower, true_bound_radii(lower, rc), rc) > voxel)
    assert 0.4 < before < 0.6  # the upper slab
    out, counts = extend_for_envelope(lower, pool, x, n, rc, voxel=voxel, extra=40)
    np.testing.assert_array_equal(out[:len(lower)], lower)
    assert counts["envelope_lost"] == int(round(before * len(x)))
    assert counts["envelope_added"] == len(out) - len(lower) and 1 <= counts["envelope_added"] <= 40
    assert np.mean(envelope_gap(x, out, true_bound_radii(out, rc), rc) > voxel) < 0.05
    with pytest.raises(ValueError, match=r"extra must be >= 0, got -2"):
        extend_for_envelope(lower, pool, x, n, rc, voxel=voxel, extra=-2)


def _stage(mesh, **cfg):
    from gem3d_bench.pipelines.stage import STAGES, ShapeContext
    from gem3d_bench.pipelines.stages.medial import MedialConfig

    ctx = ShapeContext(source=ShapeSource(shape_id="cap/one", dataset="t", source_path=""), seed=3,
                       dataset_arrays={})
    ctx.mesh = mesh
    STAGES["medial"].run(ctx, MedialConfig(num_samples=1500, quality_samples=2000, **cfg))
    return ctx.row


def _thin_plates():
    """Three thin parallel plates (0.012 thick, 0.05 apart): a 64-point selection leaves surface unseen."""
    return trimesh.util.concatenate([trimesh.creation.box((0.8, 0.6, 0.012)).apply_translation([0, 0, z])
                                     for z in (-0.05, 0.0, 0.05)])


def test_medial_stage_cap_keeps_the_selection_first_and_counts_the_real_rows():
    from gem3d_bench.pipelines.stages.medial import MedialConfig, columns

    mesh = _thin_plates()
    plain = _stage(mesh, num_points=64, min_points=16)
    capped = _stage(mesh, num_points=64, min_points=16, max_points=256)
    assert plain["medial_points"].shape == (64, 3) and capped["medial_points"].shape == (256, 3)
    # the first num_points rows are the uncapped selection, bit for bit
    np.testing.assert_array_equal(capped["medial_points"][:64], plain["medial_points"])
    real = capped["medial_num_full"]
    assert 64 < real <= 256  # points were added (64 cannot see three plates' faces from their 8 nearest)
    assert plain["medial_num_full"] > 64  # uncapped: the size of the converged set, as before
    rows = capped["medial_points"]
    assert len(np.unique(rows[:real], axis=0)) == real
    assert real < 256  # the padding: copies of the last real row (consecutive equal rows compress well)
    assert (rows[real:] == rows[real - 1]).all()
    assert (capped["medial_radii"][real:] == capped["medial_radii"][real - 1]).all()
    assert capped["medial_envelope_miss"] <= plain["medial_envelope_miss"]
    cols = {c.name: c for c in columns(MedialConfig(max_points=4096))}
    assert cols["medial_points"].shape == (4096, 3) and cols["medial_radii"].shape == (4096,)
    assert "real rows" in cols["medial_num_full"].doc
    with pytest.raises(ValueError, match=r"max_points must be 0 or >= num_points = 2048 \(coverage selection only\), "
                                         r"got 1000 with selection 'coverage'"):
        MedialConfig(max_points=1000)
    with pytest.raises(ValueError, match=r"got 4096 with selection 'fps'"):
        MedialConfig(max_points=4096, selection="fps")


def test_a_capped_dataset_feeds_the_model_loaders_the_real_rows_only(tmp_path):
    import torch

    from gem3d_bench.model.data import ShapeDataset
    from gem3d_bench.pipelines import run_preprocess
    from model_helpers import write_shapes

    meshes = write_shapes(tmp_path / "meshes")
    raw = {"dataset": {"kind": "folder", "root": str(meshes)}, "shard_size": 8,
           "runner": {"workers": 0, "executor": "inline"},
           "stages": {"load": {}, "normalize": {}, "watertight": {"resolution": 48}, "surface": {"num_points": 256},
                      "dense": {"num_points": 5000},
                      "medial": {"num_points": 64, "max_points": 160, "num_samples": 1000, "quality_samples": 0},
                      "raycast": {"num_points": 160, "num_directions": 50}}}
    run_preprocess(raw, tmp_path / "ds", progress=False)
    import pyarrow.parquet as pq

    t = pq.read_table(sorted((tmp_path / "ds" / "shapes").glob("*.parquet"))[0], columns=["shape_id", "medial_num_full"])
    real = dict(zip(*t.to_pydict().values()))
    assert real and all(64 <= r <= 160 for r in real.values()), real
    sk = ShapeDataset(tmp_path / "ds", "skeleton", split="train", num_medial=160)
    for i in range(len(sk)):
        item = sk[i]
        assert item["medial"].shape == (160, 3)
        assert int(item["medial_valid"].sum()) == min(real[item["shape_id"]], 160)  # the repeats are not valid
    fps = ShapeDataset(tmp_path / "ds", "skeleton", split="train", num_medial=32)
    assert all(bool(fps[i]["medial_valid"].all()) for i in range(len(fps)))
    ae = ShapeDataset(tmp_path / "ds", "autoencoder", split="train", num_medial=160, num_surface=128, num_rays=256,
                      num_pairs=0, ray_clamp="own")
    item = ae[0]
    n_valid = int(item["medial_valid"].sum())
    assert n_valid == min(real[item["shape_id"]], 160)
    assert torch.all(item["ray_index"] < 160) and torch.all(item["medial_valid"][item["ray_index"]])


def test_extract_medial_checks_the_cap():
    from gem3d_bench.geometry.medial import extract_medial

    box = trimesh.creation.box()
    with pytest.raises(ValueError, match=r"max_points needs num_points <= max_points and selection='coverage', got "
                                         r"max_points=10, num_points=20, selection='coverage'"):
        extract_medial(box, num_points=20, max_points=10, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"got max_points=40, num_points=20, selection='fps'"):
        extract_medial(box, num_points=20, max_points=40, selection="fps", rng=np.random.default_rng(0))
