"""Stage raypairs: the visible rule (the rule before) against a naive reference, padding, refusals, determinism
across workers. The released pair rule and the clamps: tests/test_model_targets_released.py."""
import numpy as np
import pytest
import torch
import trimesh

import gem3d_bench
from gem3d_bench.datasets.procedural import make_demo_shapes
from gem3d_bench.geometry.raycast import make_raycaster
from gem3d_bench.pipelines import run_preprocess
from gem3d_bench.pipelines.config import ConfigError, resolve_config
from gem3d_bench.pipelines.stage import STAGE_ORDER, ShapeContext, ShapeSource, StageError
from gem3d_bench.pipelines.stages import raypairs as stage
from pipeline_helpers import read_all

torch.set_num_threads(1)

CENTRES = np.array([[-0.25, 0.0, 0.0], [0.25, 0.0, 0.0]])


@pytest.fixture(scope="module")
def two_spheres():
    """Two disjoint spheres (radius 0.2): a medial point sees a surface point only on its own sphere."""
    parts = [trimesh.creation.icosphere(4, radius=0.2).apply_translation(c) for c in CENTRES]
    return trimesh.util.concatenate(parts)


def context(mesh, medial, num_full):
    ctx = ShapeContext(source=ShapeSource("t/two", "procedural", "x"), seed=0, mesh=mesh)
    ctx.data["medial_points"] = medial
    ctx.row["medial_num_full"] = num_full
    return ctx


def medial_points(rng, per_sphere=4, pad=0):
    pts = np.concatenate([c + rng.uniform(-0.08, 0.08, (per_sphere, 3)) for c in CENTRES])
    if pad:  # the medial stage's padding: repeats of valid points
        pts = np.concatenate([pts, pts[rng.integers(len(pts), size=pad)]])
    return pts


def test_pairs_match_a_naive_visibility_reference(two_spheres):
    rng = np.random.default_rng(0)
    med = medial_points(rng)
    cfg = stage.RaypairsConfig(rule="visible", num_samples=300, k=8, num_pairs=4000)
    ctx = context(two_spheres, med, len(med))
    stage.run(ctx, cfg)
    for col in stage.columns(cfg):
        if col.shape is not None:
            col.check(ctx.row[col.name])
    count = ctx.row["ray_pair_count"]
    pairs, x = ctx.row["ray_pair_medial"], ctx.row["ray_pair_points"].astype(np.float64)
    assert pairs.dtype == np.int32 and ctx.row["ray_pair_points"].dtype == np.float32
    # k = 8 = all medial points; each sample sees exactly its own sphere's 4: C(4, 2) = 6 pairs per sample
    assert count == 300 * 6 and ctx.row["visibility_coverage"] == 1.0
    side = lambda p: (p[..., 0] > 0).astype(int)  # noqa: E731
    assert (side(med[pairs[:count, 0]]) == side(x[:count])).all() and (pairs[:count, 0] != pairs[:count, 1]).all()
    assert (side(med[pairs[:count, 1]]) == side(x[:count])).all()
    # x lies on the mesh; every stored pair is distinct; rows past the count repeat from the start
    on_mesh = np.abs(np.linalg.norm(x - CENTRES[side(x)], axis=1) - 0.2) < 2e-3
    assert on_mesh.all()
    key = np.concatenate([pairs[:count], x[:count]], 1)
    assert len(np.unique(key, axis=0)) == count
    np.testing.assert_array_equal(pairs[count:], pairs[:4000 - count])
    # rays from each pair's points reach x first (visible): cast them again, one by one
    rc = make_raycaster(two_spheres)
    for col in (0, 1):
        s = med[pairs[:count, col]]
        t, hit = rc.first_hit(s, x[:count] - s)
        assert hit.all() and np.abs(t - np.linalg.norm(x[:count] - s, axis=1)).max() < 1 / 256


def test_subset_padding_and_valid_points_only(two_spheres):
    rng = np.random.default_rng(1)
    med = medial_points(rng, per_sphere=3, pad=20)  # 6 distinct + 20 padded repeats
    ctx = context(two_spheres, med, 6)
    stage.run(ctx, stage.RaypairsConfig(rule="visible", num_samples=200, k=8, num_pairs=50))
    assert ctx.row["ray_pair_count"] == 50  # 200 · C(3, 2) pairs available, a random 50 kept
    assert ctx.row["ray_pair_medial"].max() < 6  # padded repeats are never a pair's member
    # same shape, same seed: the same pairs
    again = context(two_spheres, med, 6)
    stage.run(again, stage.RaypairsConfig(rule="visible", num_samples=200, k=8, num_pairs=50))
    np.testing.assert_array_equal(again.row["ray_pair_medial"], ctx.row["ray_pair_medial"])
    # few pairs: padded by repeats; one point per sphere gives no pair at all
    few = context(two_spheres, medial_points(rng, per_sphere=2), 4)
    stage.run(few, stage.RaypairsConfig(rule="visible", num_samples=3, k=4, num_pairs=10))
    n = few.row["ray_pair_count"]
    assert n == 3 and (few.row["ray_pair_medial"][3:6] == few.row["ray_pair_medial"][:3]).all()
    lone = context(two_spheres, medial_points(rng, per_sphere=1), 2)
    stage.run(lone, stage.RaypairsConfig(rule="visible", num_samples=50, k=4, num_pairs=10))
    assert lone.row["ray_pair_count"] == 0 and lone.row["visibility_coverage"] == 1.0
    assert not lone.row["ray_pair_medial"].any()


def test_refusals(two_spheres):
    with pytest.raises(StageError, match="raypairs needs the medial stage's points"):
        stage.run(ShapeContext(source=ShapeSource("a", "procedural", "x"), seed=0, mesh=two_spheres),
                  stage.RaypairsConfig())
    with pytest.raises(ValueError, match="k must be >= 2"):
        stage.RaypairsConfig(k=1)
    with pytest.raises(ValueError, match="tolerance must be > 0, got 0.0"):
        stage.RaypairsConfig(tolerance=0.0)
    with pytest.raises(ConfigError, match=r"stages.raypairs: unknown key\(s\) \['pairs'\]"):
        resolve_config({"dataset": {"kind": "folder", "root": "/x"}, "stages": {"raypairs": {"pairs": 3}}})
    assert STAGE_ORDER.index("raypairs") == STAGE_ORDER.index("raycast") + 1


SMALL = {"load": {}, "normalize": {}, "surface": {"num_points": 128, "dense_points": 3000},
         "medial": {"num_points": 128, "num_samples": 600, "iterations": 8},
         "raycast": {"num_points": 128, "num_directions": 48},
         "raypairs": {"num_samples": 256, "num_pairs": 600, "clamp_samples": 3000}}  # clamps: the dense sample


def test_preprocess_identical_for_1_and_2_workers_and_feeds_the_dataset(tmp_path):
    meshes = make_demo_shapes(tmp_path / "meshes")
    outs = []
    for w in (1, 2):
        out = tmp_path / f"w{w}"
        s = run_preprocess({"dataset": {"kind": "folder", "root": str(meshes)}, "stages": SMALL,
                            "shard_size": 4, "runner": {"progress": False, "workers": w}}, out)
        assert s.failed == 0
        outs.append(out)
    t1, t2 = read_all(outs[0]), read_all(outs[1])
    assert t1.num_rows == 13 and t1.equals(t2)
    ds = gem3d_bench.open_dataset(outs[0])
    df = ds.shapes(columns=["ray_pair_count", "visibility_coverage", "medial_num_full", "ray_clamp"])
    assert (df.ray_pair_count > 100).all() and (df.visibility_coverage > 0.9).all()
    assert all(np.isfinite(c[:min(n, 128)]).mean() > 0.5 for c, n in zip(df.ray_clamp, df.medial_num_full))
    from gem3d_bench.model.data import ShapeDataset

    # SMALL has no dense stage: the encoder reads the stored surface points
    data = ShapeDataset(outs[0], "autoencoder", num_medial=64, num_surface=128, num_rays=500, num_pairs=40,
                        encoder_input="stored")
    it = data[0]
    pr = it["pair_rays"]
    end = it["medial"][it["ray_index"]] + it["ray_target"][:, None] * it["ray_dirs"]
    assert it["pair_valid"].any()
    torch.testing.assert_close(end[pr[:, 0]], end[pr[:, 1]], atol=1e-5, rtol=0)


def test_visibility_coverage_column_is_the_issue_definition(two_spheres):
    """Dense surface samples, first hit within one voxel, seen from one of the 8 nearest medial points."""
    rng = np.random.default_rng(7)
    # 24 points in the left sphere, one off-centre in the right one: right samples facing the left sphere
    # have only left points among their 8 nearest, and those cannot see them
    med = np.concatenate([medial_points(rng, per_sphere=24)[:24], [[0.43, 0.0, 0.0]]])
    from gem3d_bench.geometry.sampling import sample_surface

    dense_pts = sample_surface(two_spheres, 600, rng)[0]
    ctx = context(two_spheres, med, len(med))
    ctx.data["dense_sample"] = (dense_pts, np.zeros_like(dense_pts))
    cfg = stage.RaypairsConfig(num_samples=100, k=8, num_pairs=100, coverage_samples=500)
    stage.run(ctx, cfg)
    rc = make_raycaster(two_spheres)
    extent = float(np.ptp(two_spheres.vertices, axis=0).max())
    seen = []
    for x in dense_pts[:500]:  # naive: the first 500 dense samples, brute-force 8 nearest, one ray each
        near = med[np.argsort(np.linalg.norm(med - x, axis=1), kind="stable")[:8]]
        t, hit = rc.first_hit(near, x - near)
        seen.append(bool((hit & (np.abs(t - np.linalg.norm(x - near, axis=1)) <= extent / 256)).any()))
    assert ctx.row["visibility_coverage"] == pytest.approx(np.mean(seen), abs=1e-15)
    assert 0.5 < ctx.row["visibility_coverage"] < 1.0  # both outcomes occur
    doc = {c.name: c.doc for c in stage.columns(cfg)}["visibility_coverage"]
    assert "dense surface samples" in doc and "8 nearest" in doc and "one voxel" in doc


@pytest.mark.parametrize("num_samples", [3000, 1000])  # 3000: the pairs share the cast too; 1000: they do not
def test_one_shared_cast_equals_the_three_separate_computations(two_spheres, monkeypatch, num_samples):
    """shared_released (one cast of the patch rays) against the separate pairs, coverage and clamps."""
    from gem3d_bench.geometry.sampling import sample_surface

    rng = np.random.default_rng(3)
    torus = trimesh.creation.torus(0.3, 0.08, major_sections=48, minor_sections=16)
    ring = np.stack([0.3 * np.cos(a := np.linspace(0, 2 * np.pi, 40, endpoint=False)), 0.3 * np.sin(a),
                     np.zeros(40)], axis=1) + rng.uniform(-0.03, 0.03, (40, 3))
    for mesh, med in [(two_spheres, medial_points(rng, per_sphere=24)), (torus, ring)]:
        dense_pts = sample_surface(mesh, 3000, rng)[0]
        cfg = stage.RaypairsConfig(num_samples=num_samples, num_pairs=5000, coverage_samples=3000,
                                   clamp_samples=3000)
        rows = {}
        for share in (True, False):
            monkeypatch.setattr(stage, "SHARE_RAYS", share)
            ctx = context(mesh, med, len(med))
            ctx.data["dense_sample"] = (dense_pts, np.zeros_like(dense_pts))
            assert stage._can_share(cfg, ctx.data["dense_sample"], len(med)) == share
            stage.run(ctx, cfg)
            rows[share] = ctx.row
        a, b = rows[True], rows[False]
        assert a["ray_pair_count"] == b["ray_pair_count"] > 0
        assert a["visibility_coverage"] == b["visibility_coverage"] and 0 < a["visibility_coverage"] <= 1
        for name in ("ray_pair_medial", "ray_pair_points", "ray_clamp"):
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)  # bit for bit
        assert np.isfinite(a["ray_clamp"]).sum() > len(med) // 2
