import numpy as np
import pytest
import trimesh

from gem3d_bench.metrics import occupancy_grid, volume_iou
from gem3d_bench.metrics.occupancy import frame_bounds


def lens_iou(r, d):
    lens = np.pi * (4 * r + d) * (2 * r - d) ** 2 / 12
    return lens / (2 * 4 / 3 * np.pi * r ** 3 - lens)


def naive_occupancy(v, f, res, lo, hi):
    """Independent reference: for each cell centre, parity of ray (+x) / triangle crossings (numpy)."""
    h = (hi - lo) / res
    c = [lo[a] + (np.arange(res) + 0.5) * h[a] for a in range(3)]
    tri = v[f]
    out = np.zeros((res, res, res), bool)
    for j, y in enumerate(c[1]):
        for k, z in enumerate(c[2]):
            a, b, cc = tri[:, 0], tri[:, 1], tri[:, 2]
            # barycentric in the (y, z) projection
            det = (b[:, 1] - a[:, 1]) * (cc[:, 2] - a[:, 2]) - (cc[:, 1] - a[:, 1]) * (b[:, 2] - a[:, 2])
            ok = np.abs(det) > 1e-15
            l1 = ((y - a[:, 1]) * (cc[:, 2] - a[:, 2]) - (cc[:, 1] - a[:, 1]) * (z - a[:, 2])) / np.where(ok, det, 1)
            l2 = ((b[:, 1] - a[:, 1]) * (z - a[:, 2]) - (y - a[:, 1]) * (b[:, 2] - a[:, 2])) / np.where(ok, det, 1)
            hit = ok & (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
            xs = (a[:, 0] + l1 * (b[:, 0] - a[:, 0]) + l2 * (cc[:, 0] - a[:, 0]))[hit]
            out[:, j, k] = (xs[None, :] <= c[0][:, None]).sum(1) % 2 == 1
    return out


def test_two_spheres_against_lens_volume_converging():
    r, d = 0.3, 0.2
    a = trimesh.creation.icosphere(subdivisions=5, radius=r)
    b = a.copy()
    b.apply_translation([d, 0.0, 0.0])
    exact = lens_iou(r, d)
    errs = [abs(volume_iou(a, b, resolution=res) - exact) for res in (32, 256)]
    assert errs[1] < errs[0]
    assert errs[1] < 4e-3  # grid error plus the icosphere's own volume deficit (~0.1%)
    # sphere volume itself converges to the mesh volume
    g = occupancy_grid(a, 128)
    assert g.sum() * (1.05 / 128) ** 3 == pytest.approx(a.volume, rel=5e-3)


def test_shifted_cubes_exact_and_converging():
    s, dx, dy = 0.5, 0.13, 0.07
    a = trimesh.creation.box((s, s, s))
    b = a.copy()
    b.apply_translation([dx, dy, 0.0])
    inter = (s - dx) * (s - dy) * s
    exact = inter / (2 * s ** 3 - inter)
    errs = [abs(volume_iou(a, b, resolution=res) - exact) for res in (16, 64, 256)]
    assert errs[2] < errs[0] and errs[2] < 5e-3
    assert volume_iou(a, a.copy(), resolution=64) == 1.0
    # split vertices (as STL stores them) are merged before the watertightness check
    soup = (np.asarray(a.triangles).reshape(-1, 3), np.arange(3 * len(a.faces)).reshape(-1, 3))
    assert volume_iou(a, soup, resolution=64) == 1.0
    far = b.copy()
    far.apply_translation([0.0, 0.0, 0.6])  # pushed partly out of the grid, disjoint from a
    assert volume_iou(a, far, resolution=64) == 0.0


def test_against_naive_parity_on_rotated_torus():
    m = trimesh.creation.torus(0.28, 0.1, major_sections=24, minor_sections=12)
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(0).random(3))
    m.apply_transform(rot)
    lo, hi = frame_bounds(0.5)
    got = occupancy_grid(m, 24)
    ref = naive_occupancy(np.asarray(m.vertices), np.asarray(m.faces), 24, lo, hi)
    assert got.sum() > 100
    np.testing.assert_array_equal(got, ref)
    # (vertices, faces) input gives the same grid, and so does a cube half extent
    np.testing.assert_array_equal(occupancy_grid((m.vertices, m.faces), 24, bounds=0.525), got)


def test_grid_aligned_box_is_consistent():
    # faces through cell centres and triangle edges along grid lines: ties everywhere
    res = 8
    lo, hi = np.full(3, -0.5), np.full(3, 0.5)
    c = -0.5 + (np.arange(res) + 0.5) / res  # centres
    m = trimesh.creation.box(bounds=[[c[1], c[2], c[1]], [c[6], c[5], c[6]]])
    g = occupancy_grid(m, res, bounds=(lo, hi))
    inner = np.zeros_like(g)
    inner[2:6, 3:5, 2:6] = True  # strictly inside
    outer = np.zeros_like(g)
    outer[1:7, 2:6, 1:7] = True  # inside or on the boundary
    assert not (g & ~outer).any() and (g | ~inner).all()
    # along every grid line the occupied cells form one interval (no parity leak)
    for j in range(res):
        for k in range(res):
            idx = np.flatnonzero(g[:, j, k])
            if len(idx):
                assert idx[-1] - idx[0] + 1 == len(idx)


def test_real_watertight_mesh_against_naive(shared_data):
    p = shared_data / "misc" / "cad" / "fertility.off"
    if not p.exists():
        pytest.skip("fertility.off not in shared data")
    m = trimesh.load(p, force="mesh")
    if not m.is_watertight:
        pytest.skip("fixture not watertight")
    m.apply_translation(-m.bounds.mean(0))
    m.apply_scale(0.9 / m.extents.max())
    lo, hi = frame_bounds(0.5)
    got = occupancy_grid(m, 20)
    ref = naive_occupancy(np.asarray(m.vertices), np.asarray(m.faces), 20, lo, hi)
    assert (got != ref).sum() <= 2  # the naive float test may disagree on a grazing line
    assert got.sum() > 50


def test_bad_input():
    box = trimesh.creation.box((0.5, 0.5, 0.5))
    holed = trimesh.Trimesh(box.vertices, box.faces[1:], process=False)
    with pytest.raises(ValueError, match=r"mesh_b is not watertight: 3 of 18 edges are not shared by exactly two"):
        volume_iou(box, holed, resolution=16)
    with pytest.raises(ValueError, match=r"mesh is not watertight"):
        occupancy_grid(holed, 16)
    with pytest.raises(ValueError, match=r"mesh vertices contain NaN or inf"):
        occupancy_grid((np.full((3, 3), np.nan), np.array([[0, 1, 2]])), 8)
    with pytest.raises(ValueError, match=r"mesh faces must be integers of shape \(F, 3\), got shape \(2, 4\)"):
        occupancy_grid((np.zeros((4, 3)), np.zeros((2, 4), int)), 8)
    with pytest.raises(ValueError, match=r"mesh has no faces"):
        occupancy_grid((np.zeros((4, 3)), np.zeros((0, 3), int)), 8)
    with pytest.raises(ValueError, match=r"mesh faces index outside \[0, 4\)"):
        occupancy_grid((np.zeros((4, 3)), np.array([[0, 1, 9]])), 8)
    with pytest.raises(ValueError, match=r"resolution must be an integer"):
        occupancy_grid(box, 0)
    with pytest.raises(ValueError, match=r"bounds must be .* lo < hi"):
        occupancy_grid(box, 8, bounds=([0, 0, 0], [1, -1, 1]))
    with pytest.raises(ValueError, match=r"mesh must be a trimesh.Trimesh or a \(vertices, faces\) pair, got str"):
        occupancy_grid("mesh.obj", 8)
