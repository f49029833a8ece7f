"""The envelope ceiling (perfect-decoder meshing, ``model/perfect_radius.py``) and the envelope-gap kernel.

Small version of ``bench/envelope_ceiling.py``: two procedural shapes whose ceiling is F1 = 100 (a sphere seen
from its centre; a box through the medial extraction) and a thin-walled shape with a known ceiling (two
parallel slabs, medial points in one only: the other slab's half of the surface is lost, recall ≈ 0.5,
F1 = 2r / (1 + r) ≈ 66.7). Grids of 64³ keep it fast; the bench runs 128³.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from gem3d_bench.geometry.medial import extract_medial
from gem3d_bench.geometry.medial_envelope import envelope_gap, envelope_gap_reference, true_bound_radii
from gem3d_bench.geometry.raycast import make_raycaster
from gem3d_bench.geometry.sampling import sample_surface
from gem3d_bench.model.perfect_radius import TrueRadius, envelope_ceiling


def _slabs():
    """Two 0.6 x 0.6 x 0.06 slabs 0.3 apart (walls of ~4 voxels at 64^3 over [-0.5, 0.5])."""
    a = trimesh.creation.box((0.6, 0.6, 0.06), transform=trimesh.transformations.translation_matrix((0, 0, -0.2)))
    b = trimesh.creation.box((0.6, 0.6, 0.06), transform=trimesh.transformations.translation_matrix((0, 0, 0.2)))
    return trimesh.util.concatenate([a, b])


def test_true_radius_is_the_first_hit_distance():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    fn = TrueRadius(np.zeros((1, 3)), make_raycaster(mesh))
    dirs = torch.nn.functional.normalize(torch.randn(50, 3, generator=torch.Generator().manual_seed(0)), dim=1)
    r = fn(torch.zeros(50, dtype=torch.int64), dirs)
    assert r.dtype == torch.float32 and r.shape == (50,)
    # an icosphere's faces lie inside the sphere: between the inscribed radius and 0.4
    assert float(r.min()) > 0.398 and float(r.max()) <= 0.4 + 1e-6
    again = fn(torch.zeros(50, dtype=torch.int64), dirs)
    assert torch.equal(r, again) and fn.rays_cast == 50 and fn.rays_asked == 100  # the second call is cached


def test_true_radius_validates():
    rc = make_raycaster(trimesh.creation.box())
    with pytest.raises(ValueError, match=r"medial must have shape \(N, 3\).*\(4,\)"):
        TrueRadius(np.zeros(4), rc)
    fn = TrueRadius(np.zeros((2, 3)), rc)
    with pytest.raises(ValueError, match=r"index must lie in \[0, 2\), got range \[0, 5\]"):
        fn.distances(np.array([0, 5]), np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"same length.*\(1,\) and \(2, 3\)"):
        fn.distances(np.array([0]), np.ones((2, 3)))


def test_sphere_seen_from_its_centre_has_ceiling_100():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.35)
    c = envelope_ceiling(mesh, np.zeros((1, 3)), make_raycaster(mesh), resolution=64, points=100_000)
    assert c["fscore"] == 1.0 and c["far_share"] < 1e-3
    assert c["chamfer_3ds2vs"] < 0.02  # sampling noise of 100k points in [-1, 1], plus the 64^3 facets


def test_box_through_the_medial_stage_has_ceiling_100():
    mesh = trimesh.creation.box((0.8, 0.5, 0.3))
    rc = make_raycaster(mesh)
    med = extract_medial(mesh, num_samples=1500, num_points=128, rng=np.random.default_rng(0), raycaster=rc).points
    c = envelope_ceiling(mesh, med, rc, resolution=64, points=100_000)
    assert c["fscore"] == 1.0 and c["far_share"] < 0.01


def test_thin_walls_seen_from_one_side_have_the_known_ceiling():
    mesh = _slabs()
    rc = make_raycaster(mesh)
    g = np.linspace(-0.25, 0.25, 6)
    med = np.stack(np.meshgrid(g, g, [-0.2], indexing="ij"), -1).reshape(-1, 3)  # mid-plane of the lower slab
    c = envelope_ceiling(mesh, med, rc, resolution=64, points=100_000)
    assert c["precision"] > 0.99
    assert abs(c["recall"] - 0.5) < 0.02  # the upper slab (half of the area) is lost
    assert abs(c["fscore"] - 2 * 0.5 / 1.5) < 0.02
    assert abs(c["far_share"] - 0.5) < 0.02
    # both slabs seen: the ceiling is back to 100
    both = np.concatenate([med, med + [0, 0, 0.4]])
    assert envelope_ceiling(mesh, both, rc, resolution=64, points=100_000)["fscore"] > 0.999


def test_envelope_gap_matches_its_reference_and_the_ceiling():
    mesh = _slabs()
    rc = make_raycaster(mesh)
    g = np.linspace(-0.25, 0.25, 6)
    med = np.stack(np.meshgrid(g, g, [-0.2], indexing="ij"), -1).reshape(-1, 3)
    x = sample_surface(mesh, 400, np.random.default_rng(3))[0]
    bounds = true_bound_radii(med, rc)
    assert bounds.shape == (36,) and np.all(bounds > 0.029)  # at least the half thickness
    fast = envelope_gap(x, med, bounds, rc, pool=len(med))
    ref = envelope_gap_reference(x, med, bounds, rc)
    np.testing.assert_allclose(fast, ref, atol=1e-6)
    upper = x[:, 2] > 0
    assert np.all(fast[~upper] < 1e-5)  # seen: the lower slab's surface is on the envelope
    assert np.all(fast[upper] > 0.1)    # the upper slab: 0.17 or more from any lower-slab point's view
    # the default pool of 32 nearest finds the same candidates here
    np.testing.assert_allclose(envelope_gap(x, med, bounds, rc), ref, atol=1e-6)


def test_envelope_gap_validates():
    rc = make_raycaster(trimesh.creation.box())
    with pytest.raises(ValueError, match=r"bounds must have shape \(2,\).*\(3,\)"):
        envelope_gap(np.zeros((4, 3)), np.zeros((2, 3)), np.ones(3), rc)
    with pytest.raises(ValueError, match=r"points must have shape \(S, 3\), got \(4, 2\)"):
        envelope_gap(np.zeros((4, 2)), np.zeros((2, 3)), np.ones(2), rc)
    with pytest.raises(ValueError, match=r"quantile must be in \[0, 1\], got 2"):
        true_bound_radii(np.zeros((2, 3)), rc, quantile=2)


def test_repair_envelope_swaps_fill_points_for_the_lost_surface():
    from gem3d_bench.geometry.medial_envelope import repair_envelope

    mesh = _slabs()
    rc = make_raycaster(mesh)
    g = np.linspace(-0.25, 0.25, 6)
    lower = np.stack(np.meshgrid(g, g, [-0.2], indexing="ij"), -1).reshape(-1, 3)
    fill = lower[:10] + [0.01, 0.01, 0.0]  # the removable tail: more points in the lower slab
    chosen = np.concatenate([lower, fill])
    pool = np.concatenate([lower + [0.02, 0.0, 0.0], lower + [0.0, 0.0, 0.4]])  # the upper slab's mid-plane too
    x, n, _ = sample_surface(mesh, 2000, np.random.default_rng(5))
    voxel = 1 / 64
    before = np.mean(envelope_gap(x, chosen, true_bound_radii(chosen, rc), rc) > voxel)
    assert 0.4 < before < 0.6  # the upper slab
    out, counts = repair_envelope(chosen, len(fill), pool, x, n, rc, voxel=voxel, budget=10)
    assert out.shape == chosen.shape
    np.testing.assert_array_equal(out[:len(lower)], lower)  # only the fill may leave
    assert counts["envelope_lost"] == int(round(before * len(x))) and 1 <= counts["envelope_swapped"] <= 10
    after = np.mean(envelope_gap(x, out, true_bound_radii(out, rc), rc) > voxel)
    assert after < 0.05
    same, c0 = repair_envelope(chosen, len(fill), pool, x, n, rc, voxel=voxel, budget=0)
    np.testing.assert_array_equal(same, chosen)
    assert c0["envelope_swapped"] == 0


def test_medial_stage_writes_the_envelope_miss():
    from gem3d_bench.pipelines.stages.medial import MedialConfig, envelope_miss

    mesh = _slabs()
    rc = make_raycaster(mesh)
    g = np.linspace(-0.25, 0.25, 6)
    lower = np.stack(np.meshgrid(g, g, [-0.2], indexing="ij"), -1).reshape(-1, 3)
    miss = envelope_miss(mesh, lower, rc, 4000, 64, np.random.default_rng(0))
    assert abs(miss - 0.5) < 0.03  # the same half as the ceiling's far share
    assert envelope_miss(mesh, np.concatenate([lower, lower + [0, 0, 0.4]]), rc, 4000, 64,
                         np.random.default_rng(0)) < 0.01
    assert np.isnan(envelope_miss(mesh, lower, rc, 0, 64, np.random.default_rng(0)))
    with pytest.raises(ValueError, match=r"envelope_budget must be in \[0, 1\], got 2"):
        MedialConfig(envelope_budget=2)
    with pytest.raises(ValueError, match=r"quality_samples >= 0 and quality_resolution >= 2, got -1, 128"):
        MedialConfig(quality_samples=-1)


def test_smallest_bounds_is_exact_and_a_far_thick_point_takes_the_candidates():
    from gem3d_bench.geometry.medial_envelope import smallest_bounds, smallest_bounds_reference

    rng = np.random.default_rng(2)
    x = rng.uniform(-0.5, 0.5, (400, 3))
    for n, rmax in ((50, 0.3), (600, 0.05), (600, 0.6)):  # all brute force; pruned, mostly exact; pruned, mostly not
        s, r = rng.uniform(-0.5, 0.5, (n, 3)), rng.uniform(0, rmax, n) ** 2 / rmax  # few large R
        want = smallest_bounds_reference(x, s, r, 3)
        for kw in ({}, {"bins": 4, "near": 8, "chunk": 5000}):
            vals, idx = smallest_bounds(x, s, r, 3, **kw)
            np.testing.assert_array_equal(idx, want[1])
            np.testing.assert_allclose(vals, want[0], atol=1e-12)
    # a thick box 0.02 under a thin plate: the box's points (large R) have smaller bounds on the plate's lower
    # face than the plate's own points, which are nearer; the 3 candidates are then box points that cannot see
    # that face (the plate is lost under the meshing's rule), which a search among the nearest points misses
    box = trimesh.creation.box(extents=[0.6, 0.6, 0.3]).apply_translation([0, 0, -0.15])
    plate = trimesh.creation.box(extents=[0.6, 0.6, 0.01]).apply_translation([0, 0, 0.025])
    mesh = trimesh.util.concatenate([box, plate])
    rc = make_raycaster(mesh)
    g = np.linspace(-0.25, 0.25, 11)
    plate_pts = np.stack(np.meshgrid(g, g, [0.025], indexing="ij"), -1).reshape(-1, 3)
    g3 = np.linspace(-0.1, 0.1, 3)
    box_pts = np.stack(np.meshgrid(g3, g3, [-0.15], indexing="ij"), -1).reshape(-1, 3)
    med = np.concatenate([plate_pts, box_pts])
    bounds = true_bound_radii(med, rc)
    assert bounds[len(plate_pts):].min() > 3 * bounds[:len(plate_pts)].max()
    xf = np.stack([rng.uniform(-0.15, 0.15, 200), rng.uniform(-0.15, 0.15, 200), np.full(200, 0.02)], 1)
    exact = envelope_gap(xf, med, bounds, rc)
    np.testing.assert_allclose(exact, envelope_gap_reference(xf, med, bounds, rc), atol=1e-6)
    assert np.all(smallest_bounds(xf, med, bounds, 3)[1] >= len(plate_pts))  # the box's points win
    assert np.mean(exact > 1 / 128) > 0.9  # the plate's lower face is lost
    assert np.all(envelope_gap(xf, med, bounds, rc, pool=8) < 1e-5)  # the 8 nearest (plate points) see it


def test_thin_slab_beside_a_thick_block_is_recovered_by_the_exact_candidates():
    # a 0.4 block holding 27 medial points of large bound radius, a 0.05 slab 0.04 above it with 16 points in its
    # mid-plane: near the slab the block's points take the 3 candidate slots without seeing it (the mug and
    # airplane fixtures' failure, issue 21); the exact candidate search evaluates the slab's points there too
    from gem3d_bench.model.perfect_radius import solid_ceiling

    block = trimesh.creation.box((0.4, 0.4, 0.4)).apply_translation((0, 0, -0.15))
    slab = trimesh.creation.box((0.7, 0.7, 0.05)).apply_translation((0, 0, 0.115))
    mesh = trimesh.util.concatenate([block, slab])
    rc = make_raycaster(mesh)
    g = np.linspace(-0.1, 0.1, 3)
    h = np.arange(-0.3, 0.301, 0.2)
    med = np.concatenate([np.stack(np.meshgrid(g, g, g - 0.15, indexing="ij"), -1).reshape(-1, 3),
                          np.stack(np.meshgrid(h, h, [0.115], indexing="ij"), -1).reshape(-1, 3)])
    grid = solid_ceiling(mesh, resolution=64)["fscore"]
    three = envelope_ceiling(mesh, med, rc, resolution=64)
    exact = envelope_ceiling(mesh, med, rc, resolution=64, exact=True)
    assert grid > 0.99
    assert three["fscore"] < grid - 0.1 and three["recall"] < 0.8   # the 3-candidate rule loses the slab's parts
    assert exact["fscore"] > grid - 0.02 and exact["far_share"] < 0.02


def test_bench_table_joins_the_solid_ceiling_of_other_rules_and_checks_candidates(tmp_path, capsys, monkeypatch):
    import importlib.util
    import json
    import sys
    from pathlib import Path

    # the bench puts bench/ first on sys.path, where bench/ray.py would shadow the ray package for every process
    # spawned later in this session (multiprocessing hands sys.path on): put the path back after the test
    monkeypatch.setattr(sys, "path", list(sys.path))
    path = Path(__file__).resolve().parents[1] / "bench" / "envelope_ceiling.py"
    spec = importlib.util.spec_from_file_location("envelope_ceiling_bench", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    base = {"set": "shapenet", "shape": "a/b", "points": 2048, "coverage": 1.0, "cd": 1.0, "far": 0.0, "miss": 0.0,
            "seconds_medial": 1.0, "seconds_mesh": 2.0}
    rows = [dict(base, variant="default", f1=71.0, f1_solid=99.8, cd_solid=0.9, far_solid=0.0),
            dict(base, variant="default/exact", f1=99.7)]   # a second run without the solid (--no-solid)
    f = tmp_path / "rows.jsonl"
    f.write_text("".join(json.dumps(r) + "\n" for r in rows))
    bench.main(["--table-from", str(f)])
    out = capsys.readouterr().out
    exact_line = next(line for line in out.splitlines() if line.split()[1:2] == ["default/exact"])
    assert "99.70" in exact_line and "99.80" in exact_line and "0.10" in exact_line  # F1, F1sol, gap
    assert "shapenet/default/exact: 1 shapes" in out
    with pytest.raises(SystemExit, match=r"--candidates must list some of \['3', 'exact', 'shrinking'\], got \['4'\]"):
        bench.main(["--candidates", "4", "--sets", "unseen"])
