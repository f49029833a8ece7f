"""The mesh-fusion reference of bench/mesh_fusion.py (issue #12 item 1) on procedural shapes, small settings."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import trimesh


def _bench_module(name):
    # loaded by path: putting bench/ on sys.path would shadow installed packages (bench/ray.py vs ray)
    spec = importlib.util.spec_from_file_location(f"bench_{name}", Path(__file__).resolve().parents[1] / "bench"
                                                  / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_mf = _bench_module("mesh_fusion")
fibonacci_sphere, mesh_fusion, render_depths, view_rotations = (_mf.fibonacci_sphere, _mf.mesh_fusion,
                                                                _mf.render_depths, _mf.view_rotations)

from gem3d_bench.geometry.distance import points_mesh_distance  # noqa: E402
from gem3d_bench.geometry.sampling import sample_surface  # noqa: E402
from gem3d_bench.geometry.topology import mesh_topology  # noqa: E402


def test_views_on_the_unit_sphere_look_at_the_centre():
    pts = fibonacci_sphere(100)
    assert np.allclose(np.linalg.norm(pts, axis=1), 1.0)
    assert np.linalg.norm(pts.mean(0)) < 0.02  # spread evenly: no hemisphere favoured
    rots = view_rotations(100)
    assert np.allclose(rots @ rots.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(rots), 1.0)
    # camera centre c = -R^T (0, 0, 1): on the sphere point, the centre maps to (0, 0, 1) in the camera
    cams = -np.einsum("kji,j->ki", rots, np.array([0.0, 0.0, 1.0]))
    assert np.allclose(cams, pts, atol=1e-12)


def test_depth_of_a_sphere_at_the_image_centre():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    rots = view_rotations(3)
    d = render_depths(sphere.vertices, sphere.faces, rots, size=64, focal=64.0, principal=32.0,
                      depth_offset_voxels=0.0)
    # the central pixel's 3x3 minimum: the nearest point of the sphere, 1 - r, at any view
    assert np.allclose(d[:, 32, 32], 0.7, atol=2e-3)
    assert np.all(d[:, 0, 0] == np.float32(1.75))  # a corner misses the sphere: the far plane
    d_off = render_depths(sphere.vertices, sphere.faces, rots, size=64, focal=64.0, principal=32.0,
                          voxel=1.0 / 256, depth_offset_voxels=1.5)
    assert np.allclose(d - d_off, 1.5 / 256, atol=1e-6)  # the offset moves every pixel towards the camera


# the torus (about 25 s) runs in CI (CI=true), the box always
@pytest.mark.parametrize("name,genus", [pytest.param("torus", 1, marks=pytest.mark.slow), ("box", 0)])
def test_fusion_gives_a_closed_mesh_near_the_input(name, genus):
    m = (trimesh.creation.torus(0.35, 0.12) if name == "torus" else trimesh.creation.box((1.0, 0.6, 0.3)))
    res = 64
    out, info = mesh_fusion(m, resolution=res, n_views=100, image_size=160)
    topo = mesh_topology(out, merge=False)
    assert topo["is_watertight"] and topo["is_winding_consistent"] and topo["num_components"] == 1
    assert topo["genus"] == genus
    assert out.volume > m.volume  # mesh-fusion thickens (depth offset + erosion), never thins
    rng = np.random.default_rng(0)
    p_out, _, _ = sample_surface(out, 5000, rng)
    p_in, _, _ = sample_surface(m, 5000, rng)
    voxel = 1.0 / (res * info["scale"])  # the fusion grid's voxel in the input's frame
    d_out = points_mesh_distance(p_out, m.vertices, m.faces)
    d_in = points_mesh_distance(p_in, out.vertices, out.faces)
    # measured 0.61 (torus) and 0.84 (box) voxel both ways, max 1.0 / 1.7: the thickening; a grid
    # half a voxel off adds ~0.5, a transposed one (the box is 1 x 0.6 x 0.3) several voxels
    assert d_out.mean() < 1.25 * voxel and d_in.mean() < 1.25 * voxel
    assert d_out.max() < 3.0 * voxel and d_in.max() < 3.0 * voxel


def test_mesh_fusion_rejects_bad_input():
    m = trimesh.creation.box()
    with pytest.raises(ValueError, match="resolution must be >= 8, got 4"):
        mesh_fusion(m, resolution=4)
    with pytest.raises(ValueError, match="padding must be in"):
        mesh_fusion(m, padding=0.7)
    with pytest.raises(ValueError, match="no faces"):
        mesh_fusion(trimesh.Trimesh(np.zeros((3, 3)), np.zeros((0, 3), np.int64), process=False))


def test_genus_bins_of_the_bench():
    genus_histogram = _bench_module("watertight").genus_histogram

    h = genus_histogram([0, 0, 1, 2, 3, 4, 5, 9, 10, 19, 20, 360, -1])
    assert h == {"0": 2, "1": 1, "2": 1, "3-4": 2, "5-9": 2, "10-19": 2, ">=20": 2, "not closed": 1}
