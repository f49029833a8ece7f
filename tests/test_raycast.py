"""Ray casting backends vs analytic values, a naive Möller–Trumbore reference and each other; the stage."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from gem3d_bench.geometry import raycast as R
from gem3d_bench.geometry.medial import random_directions

BACKENDS = R.available_backends()


def test_some_backend_is_installed():
    assert BACKENDS and set(BACKENDS) <= {"embree", "open3d"}


def naive_first_hit(vertices, faces, origins, directions):
    """Möller–Trumbore, one ray and one triangle at a time (float64)."""
    out_t = np.full(len(origins), np.inf)
    out_f = np.full(len(origins), -1)
    for r, (o, d) in enumerate(zip(origins, directions)):
        d = d / np.linalg.norm(d)
        for fi, (a, b, c) in enumerate(vertices[faces]):
            e1, e2 = b - a, c - a
            pv = np.cross(d, e2)
            det = e1 @ pv
            if abs(det) < 1e-14:
                continue
            tv = o - a
            u = (tv @ pv) / det
            if u < 0 or u > 1:
                continue
            qv = np.cross(tv, e1)
            v = (d @ qv) / det
            if v < 0 or u + v > 1:
                continue
            t = (e2 @ qv) / det
            if 0 < t < out_t[r]:
                out_t[r], out_f[r] = t, fi
    return out_t, out_f


@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_naive_reference_on_a_tiny_mesh(backend):
    mesh = trimesh.creation.icosphere(1, radius=0.3)  # 80 faces
    rng = np.random.default_rng(0)
    o = rng.uniform(-0.5, 0.5, (150, 3))
    d = rng.normal(size=(150, 3)) * rng.uniform(0.5, 2.0, (150, 1))  # non-unit: normalised inside
    d[:75] = -o[:75] + 0.1 * rng.normal(size=(75, 3))  # aimed at the sphere: mostly hits
    t_ref, f_ref = naive_first_hit(mesh.vertices, mesh.faces, o, d)
    t, hit, face = R.make_raycaster(mesh, backend).first_hit(o, d, return_index=True)
    assert hit.sum() > 50 and (~hit).sum() > 10  # both cases exercised
    np.testing.assert_array_equal(hit, np.isfinite(t_ref))
    np.testing.assert_allclose(t[hit], t_ref[hit], atol=1e-6)
    np.testing.assert_array_equal(face, f_ref)
    assert t.dtype == np.float64 and face.dtype == np.int64


@pytest.mark.parametrize("backend", BACKENDS)
def test_sphere_distances_match_analytic(backend):
    r = 0.3
    mesh = trimesh.creation.icosphere(5, radius=r)
    rng = np.random.default_rng(1)
    o = rng.uniform(-0.15, 0.15, (5000, 3))
    d = random_directions(5000, rng)
    t, hit = R.make_raycaster(mesh, backend).first_hit(o, d)
    od = np.einsum("ij,ij->i", o, d)
    t_true = -od + np.sqrt(od**2 - np.einsum("ij,ij->i", o, o) + r * r)
    assert hit.all()
    np.testing.assert_allclose(t, t_true, atol=2.5e-4)  # the polyhedron is within ~1e-4 of the sphere


@pytest.mark.parametrize("backend", BACKENDS)
def test_box_hits_and_misses(backend):
    mesh = trimesh.creation.box(extents=(0.4, 0.6, 0.8))
    o = np.array([[-1.0, 0, 0], [0, 1.0, 0], [0, 0, 0], [0, 0, 0], [-1.0, 0, 0], [0.5, 0.5, 0.5]])
    d = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0], [-1, 0, 0], [-1.0, 0, 0], [1, 1, 1]])
    t, hit = R.make_raycaster(mesh, backend).first_hit(o, d)
    np.testing.assert_array_equal(hit, [True, True, True, True, False, False])
    np.testing.assert_allclose(t[:4], [0.8, 0.7, 0.4, 0.2], atol=1e-6)
    assert np.isinf(t[4:]).all()


@pytest.mark.skipif(len(BACKENDS) < 2, reason="needs both backends")
def test_backends_agree_on_a_torus():
    mesh = trimesh.creation.torus(major_radius=0.3, minor_radius=0.08, major_sections=96, minor_sections=32)
    rng = np.random.default_rng(2)
    o = rng.uniform(-0.5, 0.5, (40000, 3))
    d = random_directions(40000, rng)
    res = {b: R.make_raycaster(mesh, b).first_hit(o, d, return_index=True) for b in BACKENDS}
    (ta, ha, fa), (tb, hb, fb) = res["embree"], res["open3d"]
    assert (ha != hb).mean() < 1e-3  # only grazing rays may differ
    both = ha & hb
    assert both.sum() > 1000
    np.testing.assert_allclose(ta[both], tb[both], atol=1e-5)
    assert (fa[both] == fb[both]).mean() > 0.999


@pytest.mark.parametrize("backend", BACKENDS)
def test_threads_and_chunks_do_not_change_results(backend, monkeypatch):
    mesh = trimesh.creation.icosphere(3, radius=0.3)
    rng = np.random.default_rng(3)
    o = rng.uniform(-0.1, 0.1, (40000, 3))
    d = random_directions(40000, rng)
    t1, _ = R.make_raycaster(mesh, backend, nthreads=1).first_hit(o, d)
    monkeypatch.setattr(R, "_CHUNK", 7000)  # several chunks, uneven last one
    t2, _ = R.make_raycaster(mesh, backend, nthreads=2).first_hit(o, d)
    np.testing.assert_array_equal(t1, t2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bounded_rays_and_segments_equal_the_full_cast_masked(backend):
    """first_hit(max_distance=) and any_hit: the unbounded first hit, with hits not nearer than the end dropped."""
    mesh = trimesh.creation.torus(major_radius=0.3, minor_radius=0.08, major_sections=64, minor_sections=24)
    rc = R.make_raycaster(mesh, backend)
    rng = np.random.default_rng(5)
    o = rng.uniform(-0.5, 0.5, (30000, 3))
    d = random_directions(30000, rng) * rng.uniform(0.5, 3.0, (30000, 1))  # non-unit: ends are in distance units
    t_full, hit_full, f_full = rc.first_hit(o, d, return_index=True)
    end = rng.uniform(0.01, 0.5, 30000)
    end[:500] = np.where(hit_full[:500], t_full[:500] * (1 + 1e-3), end[:500])  # ends just past a hit: kept
    end[500:1000] = np.where(hit_full[500:1000], t_full[500:1000] * (1 - 1e-3), end[500:1000])  # just short: dropped
    near = hit_full & (t_full < end)
    assert near.sum() > 1500 and (hit_full & ~near).sum() > 1500  # both cases exercised
    t, hit = rc.first_hit(o, d, max_distance=end)
    np.testing.assert_array_equal(hit, near)
    np.testing.assert_array_equal(t[hit], t_full[near])  # the same hit, bit for bit
    assert np.isinf(t[~hit]).all()
    t2, hit2, f2 = rc.first_hit(o, d, max_distance=end, return_index=True)
    np.testing.assert_array_equal(hit2, near)
    np.testing.assert_array_equal(f2, np.where(near, f_full, -1))
    np.testing.assert_array_equal(rc.any_hit(o, d, end), near)
    with pytest.raises(ValueError, match=r"max_distance must have shape \(30000,\), one end per ray, got \(3,\)"):
        rc.first_hit(o, d, max_distance=np.ones(3))
    with pytest.raises(ValueError, match="max_distance must be > 0"):
        rc.any_hit(o[:2], d[:2], np.array([1.0, 0.0]))


def test_default_threads_follow_omp_num_threads(monkeypatch):
    """A preprocessing worker sets OMP_NUM_THREADS=1: its ray casters then run on one thread."""
    import os

    mesh = trimesh.creation.icosphere(1)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert R.make_raycaster(mesh).nthreads == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert R.make_raycaster(mesh).nthreads == 3
    assert R.make_raycaster(mesh, nthreads=2).nthreads == 2  # an explicit count wins
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert R.make_raycaster(mesh).nthreads == len(os.sched_getaffinity(0))


def test_validation_messages():
    mesh = trimesh.creation.icosphere(1)
    rc = R.make_raycaster(mesh)
    with pytest.raises(ValueError, match=r"origins must have shape \(N, 3\), got \(4,\)"):
        rc.first_hit(np.zeros(4), np.zeros(4))
    with pytest.raises(ValueError, match=r"directions must have the shape of origins \(2, 3\), got \(3, 3\)"):
        rc.first_hit(np.zeros((2, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="directions must be finite and non-zero"):
        rc.first_hit(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="backend must be 'auto' or one of"):
        R.make_raycaster(mesh, "optix")
    with pytest.raises(ValueError, match=r"mesh faces must have shape \(F, 3\) with F > 0, got \(0, 3\)"):
        R.make_raycaster((np.zeros((3, 3)), np.zeros((0, 3), int)))
    with pytest.raises(ValueError, match="nthreads must be >= 1"):
        R.make_raycaster(mesh, nthreads=0)
    t, hit = rc.first_hit(np.zeros((0, 3)), np.zeros((0, 3)))
    assert t.shape == (0,) and hit.shape == (0,)


# -- stage ----------------------------------------------------------------------------------
def test_ray_directions_are_dataset_level_and_deterministic():
    from gem3d_bench.pipelines.stage import STAGES
    from gem3d_bench.pipelines.stages import raycast as stage

    cfg = stage.RaycastConfig()
    a = STAGES["raycast"].dataset_arrays(cfg, 0)["ray_directions"]
    b = stage.ray_directions(cfg, 0)
    c = stage.ray_directions(cfg, 1)
    assert a.shape == (1000, 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6)
    fib = stage.ray_directions(stage.RaycastConfig(directions="fibonacci", num_directions=10), 0)
    assert fib.shape == (10, 3)


def test_raycast_stage_on_a_sphere():
    from gem3d_bench.pipelines.stage import ShapeContext, ShapeSource, StageError
    from gem3d_bench.pipelines.stages import raycast as stage

    r = 0.3
    mesh = trimesh.creation.icosphere(5, radius=r)
    rng = np.random.default_rng(4)
    pts = rng.uniform(-0.1, 0.1, (64, 3))
    cfg = stage.RaycastConfig(num_points=64, num_directions=50)
    dirs = stage.ray_directions(cfg, 0)
    ctx = ShapeContext(source=ShapeSource("s", "procedural", "x"), seed=0, mesh=mesh,
                       dataset_arrays={"ray_directions": dirs})
    ctx.data["medial_points"] = pts
    stage.run(ctx, cfg)
    dist, hit = ctx.row["ray_distances"], ctx.row["ray_hit"]
    for col in stage.columns(cfg):
        col.check(ctx.row[col.name])
    assert dist.dtype == np.float16 and hit.dtype == bool and hit.all()
    d64 = dirs.astype(np.float64)
    od = pts @ d64.T
    t_true = -od + np.sqrt(od**2 - (pts**2).sum(1)[:, None] + r * r)
    np.testing.assert_allclose(dist.astype(np.float64), t_true, atol=1e-4 + 5e-4 * 0.5)  # float16 rounding
    # clamp: every distance at most the clamp value, which is below the farthest sample
    clamped = stage.RaycastConfig(num_points=64, num_directions=50, clamp=True, clamp_quantile=0.5,
                                  clamp_neighbors=64)
    stage.run(ctx, clamped)
    assert ctx.row["ray_distances"].astype(float).max() < dist.astype(float).max()
    with pytest.raises(StageError, match="raycast needs the medial stage"):
        stage.run(ShapeContext(source=ShapeSource("s", "procedural", "x"), seed=0, mesh=mesh), cfg)
    with pytest.raises(StageError, match="raycast.num_points=2048 but the medial stage made 64 points"):
        stage.run(ctx, stage.RaycastConfig())
    with pytest.raises(ValueError, match="directions must be random or fibonacci"):
        stage.RaycastConfig(directions="grid")


def test_clamp_distances_reference():
    from gem3d_bench.pipelines.stages.raycast import clamp_distances

    pts = np.zeros((1, 3))
    surf = np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]])
    out = clamp_distances(np.array([[0.5, 2.5, 9.0, np.inf]]), pts, surf, quantile=0.5, neighbors=4)
    np.testing.assert_allclose(out, [[0.5, 2.5, 2.5, 2.5]])  # median of 1..4 = 2.5; misses become it


@pytest.mark.parametrize("backend", BACKENDS)
def test_grid_of_rays_equals_first_hit_of_every_pair(backend, monkeypatch):
    # ray_targets traces (point, direction) pairs in Morton order, directions normalised once:
    # bit for bit the plain first_hit of np.repeat / np.tile, hits and misses (an open mesh)
    mesh = trimesh.creation.icosphere(3, radius=0.3)
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[mesh.triangles_center[:, 2] < 0.2], process=False)
    rng = np.random.default_rng(5)
    pts = rng.uniform(-0.25, 0.25, (97, 3))
    dirs = random_directions(61, rng) * rng.uniform(0.5, 2.0, (61, 1))  # non-unit
    for nthreads in (1, 2):
        rc = R.make_raycaster(mesh, backend, nthreads=nthreads)
        ref, ref_hit = rc.first_hit(np.repeat(pts, len(dirs), 0), np.tile(dirs, (len(pts), 1)))
        monkeypatch.setattr(R, "_CHUNK", 1000)  # several calls of whole points, the last one short
        got, hit = rc.first_hit_grid(pts, dirs)
        monkeypatch.undo()
        assert got.shape == hit.shape == (97, 61) and got.dtype == np.float64
        np.testing.assert_array_equal(got, ref.reshape(97, 61))
        np.testing.assert_array_equal(hit, ref_hit.reshape(97, 61))
        assert 0.05 < (~hit).mean() < 0.95  # both hits and misses
    # distances alone (embree's DISTANCE query) equal those of the full query with face ids
    o, d = np.repeat(pts, len(dirs), 0), np.tile(dirs, (len(pts), 1))
    t_only, _ = R.make_raycaster(mesh, backend).first_hit(o, d)
    t_full, _, face = R.make_raycaster(mesh, backend).first_hit(o, d, return_index=True)
    np.testing.assert_array_equal(t_only, t_full)
    assert np.array_equal(face < 0, np.isinf(t_full))
    with pytest.raises(ValueError, match=r"directions must have shape \(D, 3\), got \(4,\)"):
        R.make_raycaster(mesh, backend).first_hit_grid(pts, np.ones(4))
