import glob

import numpy as np
import pytest
import trimesh

from gem3d_bench.geometry.topology import mesh_topology
from gem3d_bench.geometry.decimate import decimate
from gem3d_bench.geometry.distance import band_distance, point_triangle_sq, points_mesh_distance, points_triangles_sq
from gem3d_bench.geometry.watertight import _simple_loops, make_watertight
from mesh_damage import damage_mesh

RES = 96  # test grids: voxel 1/96 of the unit cube; every feature below is >= 6 voxels


def _normalise(m: trimesh.Trimesh) -> trimesh.Trimesh:
    v = np.asarray(m.vertices, float)
    lo, hi = v.min(0), v.max(0)
    return trimesh.Trimesh((v - (lo + hi) / 2) / (hi - lo).max(), m.faces, process=False)


def _plate_with_holes(k: int) -> trimesh.Trimesh:
    """A 0.8 x 0.3 x 0.1 plate with k round through-holes (genus k), from marching cubes of its SDF."""
    from skimage.measure import marching_cubes

    n = 120
    x = np.linspace(-0.5, 0.5, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    q = np.stack([np.abs(X) - 0.4, np.abs(Y) - 0.15, np.abs(Z) - 0.05])
    box = np.linalg.norm(np.maximum(q, 0), axis=0) + np.minimum(q.max(0), 0)
    holes = np.full_like(X, np.inf)
    for cx in np.linspace(-0.3, 0.3, k) if k > 1 else [0.0] * k:
        holes = np.minimum(holes, np.hypot(X - cx, Y) - 0.05)
    sdf = np.maximum(box, -holes)
    v, f, _, _ = marching_cubes(sdf, 0.0, spacing=(x[1] - x[0],) * 3)
    return trimesh.Trimesh(v - 0.5, f[:, ::-1], process=False)


SHAPES = {
    "box": (lambda: trimesh.creation.box(extents=[1.0, 0.6, 0.4]), 0),
    "torus": (lambda: trimesh.creation.torus(major_radius=0.3, minor_radius=0.08, major_sections=48,
                                             minor_sections=24), 1),
    "annulus": (lambda: trimesh.creation.annulus(r_min=0.2, r_max=0.4, height=0.2, sections=48), 1),
    "plate3": (lambda: _plate_with_holes(3), 3),
}


# -- kernels against naive references ---------------------------------------------------------
def _naive_point_triangle(p, a, b, c):
    """Reference: plane distance if the projection falls inside (barycentric), else nearest edge."""

    def seg(p, a, b):
        ab = b - a
        t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-300), 0, 1)
        return np.sum((p - a - t * ab) ** 2)

    n = np.cross(b - a, c - a)
    nn = np.dot(n, n)
    if nn > 1e-20:
        q = p - np.dot(p - a, n) / nn * n
        # barycentric coordinates of q
        v0, v1, v2 = b - a, c - a, q - a
        d00, d01, d11, d20, d21 = v0 @ v0, v0 @ v1, v1 @ v1, v2 @ v0, v2 @ v1
        den = d00 * d11 - d01 * d01
        bv = (d11 * d20 - d01 * d21) / den
        bw = (d00 * d21 - d01 * d20) / den
        if bv >= 0 and bw >= 0 and bv + bw <= 1:
            return np.dot(p - q, p - q)
    return min(seg(p, a, b), seg(p, b, c), seg(p, c, a))


def test_point_triangle_distance_matches_naive():
    rng = np.random.default_rng(0)
    tris = rng.normal(size=(300, 3, 3))
    tris[:20, 2] = tris[:20, 0] + 0.5 * (tris[:20, 1] - tris[:20, 0])  # degenerate (collinear)
    tris[20:30, 1] = tris[20:30, 0]  # two equal corners
    pts = rng.normal(size=(300, 3)) * 1.5
    for p, t in zip(pts, tris):
        got = point_triangle_sq(*p, *t[0], *t[1], *t[2])
        assert got == pytest.approx(_naive_point_triangle(p, *t), rel=1e-9, abs=1e-12)


def test_band_distance_matches_brute_force():
    rng = np.random.default_rng(1)
    shape = (14, 12, 10)
    tris = rng.uniform(2, 9, size=(25, 3, 3))
    tris[:5] = tris[:5, :1] + rng.normal(scale=0.3, size=(5, 3, 3))  # small ones
    radius = 1.5
    got = band_distance(tris, shape, radius)
    grid = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(-1, 3).astype(float)
    ref = np.sqrt(points_triangles_sq(grid, tris)).reshape(shape)
    inside = ref < radius
    assert inside.sum() > 100
    np.testing.assert_allclose(got[inside], ref[inside], rtol=1e-5, atol=1e-5)
    assert np.all(got[~inside] == np.float32(radius))


def test_points_mesh_distance_matches_brute_force():
    rng = np.random.default_rng(4)
    m = _normalise(SHAPES["plate3"][0]())
    big = np.array([[-2.0, -2, 0.3], [2, -2, 0.3], [0, 2, 0.3]])  # one huge triangle over many cells
    v = np.concatenate([m.vertices, big])
    f = np.concatenate([m.faces, [[len(m.vertices), len(m.vertices) + 1, len(m.vertices) + 2]]])
    pts = np.concatenate([m.sample(300), rng.uniform(-1.5, 1.5, size=(300, 3))])  # on, near and far
    got = points_mesh_distance(pts, v, f)
    ref = np.sqrt(points_triangles_sq(pts, np.asarray(v, float)[f]))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match=r"points must have shape \(P, 3\), got \(4,\)"):
        points_mesh_distance(np.zeros(4), v, f)


def test_simple_loops_split_bowtie_and_flipped():
    # two triangular holes touching at vertex 0, one edge reversed (a flipped face next to it)
    g = np.array([[1, 2], [0, 2], [0, 3], [3, 4], [4, 0], [0, 1]])
    loops = _simple_loops(g)
    assert sorted(sorted(np.unique(lp).tolist()) for lp in loops) == [[0, 1, 2], [0, 3, 4]]
    assert sum(len(lp) for lp in loops) == len(g)


def test_missing_big_triangle_is_patched():
    # a 6-face bipyramid missing one face: the patch is a sixth of the area (above the area
    # rule) but a three-edge loop is one missing triangle, so it is closed and genus 0 again
    v = np.array([[0, 0, 0.4], [0, 0, -0.4], [0.4, 0, 0], [-0.2, 0.35, 0], [-0.2, -0.35, 0]], float)
    f = np.array([[0, 2, 3], [0, 3, 4], [0, 4, 2], [1, 3, 2], [1, 4, 3], [1, 2, 4]])
    out, info = make_watertight(trimesh.Trimesh(v, f[1:], process=False), resolution=RES)
    assert info["holes_patched"] == 1 and info["input_closed"] and info["offset_voxels"] == 0.25
    assert _check_solid(out)["genus"] == 0


def test_auto_offset_by_closedness():
    m = _normalise(SHAPES["torus"][0]())
    _, info = make_watertight(m, resolution=RES)
    assert info["input_closed"] and info["offset_voxels"] == 0.25
    n = 10
    u, w = np.meshgrid(np.linspace(-0.4, 0.4, n), np.linspace(-0.3, 0.3, n), indexing="ij")
    idx = np.arange(n * n).reshape(n, n)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    sheet = trimesh.Trimesh(np.stack([u, w, 0 * u], -1).reshape(-1, 3),
                            np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]), process=False)
    _, info = make_watertight(sheet, resolution=RES)
    assert not info["input_closed"] and info["offset_voxels"] == 0.5 and info["holes_left_open"] == 1
    with pytest.raises(ValueError, match="offset_voxels must be 'auto' or a number"):
        make_watertight(m, offset_voxels="thin")


def test_decimate_keeps_topology_and_shape():
    m = trimesh.creation.torus(major_radius=0.3, minor_radius=0.1, major_sections=120, minor_sections=60)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    vd, fd, status = decimate(v, f, 2000)
    assert status == "ok" and len(fd) <= 2000
    out = trimesh.Trimesh(vd, fd, process=False)
    t = mesh_topology(out)
    assert t["genus"] == 1 and t["is_watertight"] and t["is_winding_consistent"]
    # geometry: decimated vertices stay on the torus (analytic distance), volume within 2%
    rho = np.hypot(vd[:, 0], vd[:, 1])
    err = np.abs(np.hypot(rho - 0.3, vd[:, 2]) - 0.1)
    assert err.max() < 0.01
    assert out.volume == pytest.approx(m.volume, rel=0.02)
    # an open mesh is refused, unchanged
    _, f2, status2 = decimate(v, f[1:], 100)
    assert status2 == "skipped" and len(f2) == len(f) - 1


# -- the kernel on procedural shapes ------------------------------------------------------------
def _check_solid(out):
    assert out.is_watertight and out.is_winding_consistent and out.volume > 0
    t = mesh_topology(out, merge=False)
    assert t["is_vertex_manifold"]
    return t


@pytest.mark.parametrize("name", sorted(SHAPES))
@pytest.mark.parametrize("damaged", [False, True])
def test_genus_kept(name, damaged):
    make, genus = SHAPES[name]
    m = _normalise(make())
    assert mesh_topology(m)["genus"] == genus
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    if damaged:
        v, f = damage_mesh(v, f, np.random.default_rng(3), delete=0.03, flip=0.03, duplicate=0.03)
        assert mesh_topology((v, f))["genus"] == -1  # really open
    out, info = make_watertight(trimesh.Trimesh(v, f, process=False), resolution=RES)
    t = _check_solid(out)
    assert t["genus"] == genus and t["num_components"] == 1
    assert info["holes_patched"] > 0 if damaged else info["holes_patched"] == 0
    # surface about half a voxel off the input: mean distance well below one voxel
    import igl

    d2, _, _ = igl.point_mesh_squared_distance(out.sample(3000), np.asarray(m.vertices), np.asarray(m.faces))
    assert np.sqrt(d2).mean() < 1.0 / RES


def test_thin_offset_keeps_genus_closer_to_input():
    import igl

    m = _normalise(_plate_with_holes(3))
    d = {}
    for eps in (0.25, 0.5):
        out, info = make_watertight(m, resolution=RES, offset_voxels=eps)
        assert _check_solid(out)["genus"] == 3 and info["sheet_nodes"] == 0  # closed part: no sheets
        d2, _, _ = igl.point_mesh_squared_distance(out.sample(3000), np.asarray(m.vertices), np.asarray(m.faces))
        d[eps] = np.sqrt(d2).mean() * RES
    assert d[0.25] < d[0.5] < 0.6


def _naive_blocked(tris, shape):
    """Reference: Möller–Trumbore test of every +axis grid edge against every triangle."""
    out = np.zeros(shape, np.uint8)
    nodes = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(-1, 3).astype(float)
    for k in range(3):
        dvec = np.zeros(3)
        dvec[k] = 1.0
        for a, b, c in tris:
            e1, e2 = b - a, c - a
            pv = np.cross(dvec, e2)
            det = e1 @ pv
            if abs(det) < 1e-12:
                continue
            tv = nodes - a
            u = tv @ pv / det
            qv = np.cross(tv, e1)
            v = qv @ dvec / det
            t = qv @ e2 / det
            hit = (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1) & (nodes[:, k] + 1 < shape[k])
            out.reshape(-1)[hit] |= np.uint8(1 << k)
    return out


def test_blocked_edges_match_naive_reference():
    rng = np.random.default_rng(2)
    shape = (12, 11, 10)
    tris = rng.uniform(1.3, 8.7, size=(15, 3, 3)) + rng.uniform(-0.01, 0.01, size=(15, 3, 3))
    _, blocked = band_distance(tris, shape, 1.5, return_blocked=True)
    ref = _naive_blocked(tris, shape)
    assert ref.sum() > 50
    assert np.array_equal(blocked, ref)


def test_open_sheet_becomes_thin_solid():
    # a wavy open sheet (grid of triangles, one boundary loop with many edges: never patched)
    n = 30
    u, w = np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.3, 0.3, n), indexing="ij")
    v = np.stack([u, w, 0.05 * np.sin(6 * u)], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    sheet = trimesh.Trimesh(v, f, process=False)
    out, info = make_watertight(sheet, resolution=RES)
    t = _check_solid(out)
    assert t["genus"] == 0 and t["num_components"] == 1 and info["holes_patched"] == 0
    # thickness = volume / sheet area ≈ 2 * offset = one voxel (plus the rim)
    thick = out.volume / sheet.area
    assert 0.8 / RES < thick < 1.6 / RES


def test_internal_faces_and_double_sided_soup():
    box = trimesh.creation.box(extents=[1.0, 0.6, 0.4])
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    # double-sided copy of every face, plus an internal wall at x = 0
    wall_v = np.array([[0, -0.3, -0.2], [0, 0.3, -0.2], [0, 0.3, 0.2], [0, -0.3, 0.2]], float)
    vv = np.concatenate([v, wall_v])
    ff = np.concatenate([f, f[:, ::-1], np.array([[8, 9, 10], [8, 10, 11]])])
    out, _ = make_watertight(trimesh.Trimesh(vv, ff, process=False), resolution=RES)
    t = _check_solid(out)
    assert t["genus"] == 0 and t["num_components"] == 1
    # solid box volume, inflated by at most the half-voxel offset on every side (interpolation
    # across the distance kink at off-grid faces puts the level up to 0.3 voxel closer)
    h = 0.5 / RES
    assert 0.24 + 0.5 * box.area * h < out.volume <= (1 + 2 * h) * (0.6 + 2 * h) * (0.4 + 2 * h)


def test_decimation_cap_and_specks():
    m = _normalise(SHAPES["torus"][0]())
    crumb = trimesh.creation.box(extents=[1e-3] * 3).apply_translation([0.45, 0.45, 0.0])
    both = trimesh.util.concatenate([m, crumb])
    out, info = make_watertight(both, resolution=RES, max_faces=3000)
    t = _check_solid(out)
    assert len(out.faces) <= 3000 and info["decimation"] == "ok" and info["faces_marching_cubes"] > 3000
    assert t["genus"] == 1 and t["num_components"] == 1 and info["specks_dropped"] == 1


def test_frame_half_extent_one():
    m = _normalise(SHAPES["torus"][0]())
    m2 = trimesh.Trimesh(np.asarray(m.vertices) * 2.0, m.faces, process=False)  # [-1, 1]^3 frame
    out, info = make_watertight(m2, resolution=RES, half_extent=1.0)
    assert _check_solid(out)["genus"] == 1
    assert info["grid_shape"][0] <= RES + 10  # the grid spans the frame at the same resolution


def test_validation_messages():
    m = trimesh.creation.box()
    with pytest.raises(ValueError, match=r"offset_voxels must be in \[0.1, 2\], got 0.05"):
        make_watertight(m, offset_voxels=0.05)
    with pytest.raises(ValueError, match="resolution must be >= 8, got 4"):
        make_watertight(m, resolution=4)
    with pytest.raises(ValueError, match=r"mesh.faces must be a non-empty integer array of shape \(F, 3\)"):
        make_watertight(trimesh.Trimesh(m.vertices, np.zeros((0, 3), int), process=False))
    with pytest.raises(ValueError, match="mesh must have vertices and faces"):
        make_watertight(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="max_grid_nodes"):
        make_watertight(trimesh.Trimesh(m.vertices * 100, m.faces, process=False), resolution=64)


def test_damage_mesh_counts():
    m = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces
    v, f = damage_mesh(m.vertices, m.faces, np.random.default_rng(0), delete=0.05, flip=0.02, duplicate=0.01)
    assert len(f) == 1280 - 64 + 13
    t = mesh_topology((v, f))
    assert t["num_boundary_edges"] > 0 and not t["is_winding_consistent"]
    _, f1 = damage_mesh(v[:4], np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]]), np.random.default_rng(0))
    assert len(f1) == 4 - 1 + 1  # at least one face each


# -- the stage ------------------------------------------------------------------------------------
def test_stage_writes_declared_columns():
    from gem3d_bench.pipelines.stage import STAGES, ShapeContext, ShapeSource
    from gem3d_bench.pipelines.stages import watertight as stage_mod

    m = _normalise(SHAPES["torus"][0]())
    cfg = stage_mod.WatertightConfig(resolution=RES, quality_points=2000)
    ctx = ShapeContext(ShapeSource("t", "procedural", "-"), seed=0)
    ctx.mesh = ctx.source_mesh = m
    STAGES["watertight"].run(ctx, cfg)
    cols = STAGES["watertight"].columns(cfg)
    assert {c.name for c in cols} == set(ctx.row)
    for c in cols:
        c.encode([ctx.row[c.name]])  # dtype/shape contract
    assert ctx.mesh is not m and ctx.source_mesh is m
    r = ctx.row
    assert ctx.data["topology"][1]["genus"] == 1 and r["watertight_num_components"] == 1 and not r["watertight_kept_input"]
    assert r["mesh_vertices"].dtype == np.float32 and r["mesh_faces"].dtype == np.int32
    assert 0.1 / RES < r["chamfer_to_input_l1_mean"] < 0.5 / RES  # closed torus: the quarter-voxel offset
    assert r["chamfer_l1_sym"] == pytest.approx(0.5 * (r["chamfer_to_input_l1_mean"]
                                                       + r["chamfer_from_input_l1_mean"]))
    assert r["volume"] == pytest.approx(m.volume, rel=0.1)
    assert r["volume"] == pytest.approx(ctx.mesh.volume, rel=1e-12)  # trimesh's mass properties, to rounding
    # keep_if_closed: a clean torus is kept as it is
    ctx2 = ShapeContext(ShapeSource("t", "procedural", "-"), seed=0)
    ctx2.mesh = ctx2.source_mesh = m
    STAGES["watertight"].run(ctx2, stage_mod.WatertightConfig(keep_if_closed=True, quality_points=500))
    assert ctx2.row["watertight_kept_input"] and len(ctx2.row["mesh_faces"]) == len(m.faces)
    assert ctx2.row["chamfer_to_input_l1_mean"] < 1e-7  # the kept vertices are rounded to the stored float32
    with pytest.raises(ValueError, match="offset_voxels"):
        stage_mod.WatertightConfig(offset_voxels=0.05)


# -- real fixtures --------------------------------------------------------------------------------
def _real_files(shared):
    sn = sorted(glob.glob(str(shared / "shapenet/ShapeNetCore.v2/*/*/models/model_normalized.obj")))
    th = sorted(glob.glob(str(shared / "thingi10k/raw_meshes/*.stl")))
    return sn[::14][:3] + th[::43][:3]


def test_real_fixtures_come_out_solid(shared_data):
    from gem3d_bench.geometry.io import load_mesh

    files = _real_files(shared_data)
    assert files
    for p in files:
        m = _normalise(load_mesh(p))
        out, _ = make_watertight(m, resolution=128)
        assert out.is_watertight and out.is_winding_consistent and out.volume > 0, p
        assert len(out.faces) <= 200_000


@pytest.mark.parametrize("offset", [0.25, 0.5])
def test_thin_closed_part_grows_by_the_offset_not_shrinks(offset):
    """A closed plate 3.5 voxels thick: the output is the input grown outward by the offset.

    Regression: enclosed solid nodes used to be clamped to ~0 in the marching-cubes field, which
    pulled the surface up to a voxel inward (volume -31% at a quarter-voxel offset).
    """
    from gem3d_bench.datasets.procedural import plate_with_holes
    from gem3d_bench.geometry.normalize import apply, normalization

    m = plate_with_holes(5)
    c, s = normalization(m.vertices)
    m = trimesh.Trimesh(apply(m.vertices, c, s), m.faces, process=False)
    out, _ = make_watertight(m, resolution=256, offset_voxels=offset)
    thickness = m.extents[2]
    expected = m.volume * (1 + 2 * offset / 256 / thickness)  # slab grown by the offset on both faces
    assert m.volume < out.volume < expected * 1.1
    assert abs(out.volume / expected - 1) < 0.06


# -- keep_if_closed (issue #12 item 4) ------------------------------------------------------------
def _soup(m: trimesh.Trimesh) -> trimesh.Trimesh:
    """The same surface as an STL file stores it: three own vertices per face, none shared."""
    v = np.asarray(m.vertices, np.float64)[np.asarray(m.faces)].reshape(-1, 3)
    return trimesh.Trimesh(v, np.arange(len(v)).reshape(-1, 3), process=False, validate=False)


def test_keep_if_closed_tests_the_merged_mesh_not_the_soup():
    from gem3d_bench.pipelines.stage import STAGES, ShapeContext, ShapeSource
    from gem3d_bench.pipelines.stages import watertight as stage_mod

    torus = trimesh.creation.torus(0.3, 0.1, major_sections=24, minor_sections=12)
    soup = _soup(torus)
    got = stage_mod.closed_clean(soup)
    assert got is not None and len(got[0]) == len(torus.vertices) and len(got[1]) == len(torus.faces)
    ctx = ShapeContext(ShapeSource("t", "procedural", "-"), seed=0)
    ctx.mesh = ctx.source_mesh = soup
    STAGES["watertight"].run(ctx, stage_mod.WatertightConfig(keep_if_closed=True, quality_points=300))
    assert ctx.row["watertight_kept_input"] and len(ctx.row["mesh_vertices"]) == len(torus.vertices)
    assert ctx.data["topology"][1]["genus"] == 1
    # what stays refused: inward orientation, a zero-area face, an open surface, self-intersections
    box = trimesh.creation.box((0.5, 0.4, 0.3))
    assert stage_mod.closed_clean(_soup(box)) is not None
    assert stage_mod.closed_clean(_soup(trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False))) is None
    assert stage_mod.closed_clean(_soup(trimesh.Trimesh(box.vertices, box.faces[1:], process=False))) is None
    sliver = trimesh.Trimesh(np.vstack([box.vertices, box.vertices[[0, 1]].mean(0)]), box.faces, process=False)
    assert stage_mod.closed_clean(sliver) is not None  # an unused vertex is dropped by merging
    v = np.asarray(box.vertices, float)
    a, b = trimesh.Trimesh(v, box.faces), trimesh.Trimesh(v + [0.1, 0.05, 0.02], box.faces)
    both = trimesh.util.concatenate([a, b])  # two overlapping closed boxes: they intersect
    assert stage_mod.closed_clean(_soup(both)) is None


def test_keep_if_closed_on_closed_thingi10k_fixtures(shared_data):
    """Closed, clean files by the dataset's metadata: before the fix 7 of 88 closed files were kept."""
    import csv

    from gem3d_bench.geometry.io import load_mesh
    from gem3d_bench.pipelines.stages import watertight as stage_mod

    meta = shared_data / "thingi10k" / "metadata"
    closed = {r["ID"] for r in csv.DictReader(open(meta / "input_summary.csv")) if r["Closed"] == "TRUE"}
    geo = {r["file_id"]: r for r in csv.DictReader(open(meta / "geometry_data.csv"))}
    files = sorted(p for p in (shared_data / "thingi10k" / "raw_meshes").glob("*.stl")
                   if p.stem in closed and p.stem in geo and int(geo[p.stem]["num_faces"]) <= 20_000)
    if len(files) < 10:
        pytest.skip(f"only {len(files)} closed Thingi10K fixtures under {shared_data}")
    clean = [p for p in files if all(geo[p.stem][k] == v for k, v in (
        ("num_self_intersections", "0"), ("oriented", "1"), ("vertex_manifold", "1"), ("edge_manifold", "1"),
        ("num_geometrical_degenerated_faces", "0"), ("num_boundary_edges", "0")))]
    kept = {p.stem for p in files if stage_mod.closed_clean(load_mesh(p)) is not None}
    kept_clean = kept & {p.stem for p in clean}
    # measured on all 88 closed files: 52 kept (7 before the fix); 50 of the 54 clean by the metadata (the
    # other 4: two inward-oriented, one meshlab self-intersection, one with zero-area faces after merging)
    assert len(kept_clean) >= 0.85 * len(clean), (len(kept_clean), len(clean))
    assert len(kept) >= 0.5 * len(files), (len(kept), len(files))
    nonmanifold = {p.stem for p in files if geo[p.stem]["vertex_manifold"] == "0"}
    assert not kept & nonmanifold


def test_pruned_distance_query_equals_brute_force_exactly():
    # many triangles per cell, sheets spanning hundreds of cells, queries on, near and far from
    # the mesh: skipping repeats and triangles whose box is no closer must not change the minimum
    rng = np.random.default_rng(11)
    sph = trimesh.creation.icosphere(4, radius=0.3)  # 5120 small faces
    sheets = np.array([[[-1, -1, 0.35], [1, -1, 0.35], [0, 1, 0.36]], [[-1, 0.5, -1], [1, 0.5, -1], [0, 0.52, 1]]])
    tris = np.concatenate([np.asarray(sph.triangles), sheets])
    v, f = tris.reshape(-1, 3), np.arange(3 * len(tris)).reshape(-1, 3)
    pts = np.concatenate([sph.sample(400, seed=1) + rng.normal(scale=1e-3, size=(400, 3)),
                          rng.uniform(-1.2, 1.2, size=(200, 3)), v[:50]])  # near, far, on vertices
    got = points_mesh_distance(pts, v, f)
    np.testing.assert_array_equal(got, np.sqrt(points_triangles_sq(pts, tris)))
    assert (got == 0).sum() >= 50 and got.max() > 0.5
    with pytest.raises(ValueError, match=r"faces index vertices outside \[0, 15366\): range \[0, 15366\]"):
        points_mesh_distance(pts, v, np.concatenate([f, [[0, 1, len(v)]]]))


def test_decimation_heap_and_cost_match_plain_versions():
    from gem3d_bench.geometry.decimate import _collapse_cost, _sift_down

    # bottom-up sift-down ends where the plain one does, ties included (heaps of few distinct costs)
    rng = np.random.default_rng(2)
    for trial in range(200):
        n = int(rng.integers(1, 60))
        costs = np.sort(rng.integers(0, 4, n))  # sorted: a valid min-heap with many ties
        h = np.stack([costs, np.arange(n)], 1).astype(np.int64)
        h[0, 0] = int(rng.integers(0, 5))  # a new root, as after a pop
        ref = h.copy()
        j = 0
        while 2 * j + 1 < n:  # the plain sift: stop at the first smaller child that is >= the element
            l, r = 2 * j + 1, 2 * j + 2
            s = r if r < n and ref[r, 0] < ref[l, 0] else l
            if ref[s, 0] >= ref[j, 0]:
                break
            ref[[j, s]] = ref[[s, j]]
            j = s
        _sift_down(h, 0, n)
        np.testing.assert_array_equal(h, ref)
    # the scalar cost equals the quadric formula written with arrays; the bits order like the floats
    Q = rng.normal(size=(2, 10))
    Q[:, [0, 4, 7, 9]] = np.abs(Q[:, [0, 4, 7, 9]]) + 1
    V = rng.normal(size=(2, 3))
    cost, px, py, pz = _collapse_cost(Q, V, 0, 1, 0.01)
    q = Q[0] + Q[1]
    A = np.array([[q[0], q[1], q[2]], [q[1], q[4], q[5]], [q[2], q[5], q[7]]])
    lam = 1e-3 * (q[0] + q[4] + q[7]) / 3.0 + 1e-300
    p = np.linalg.solve(A + lam * np.eye(3), -q[[3, 6, 8]] + lam * (V[0] + V[1]) / 2)
    np.testing.assert_allclose([px, py, pz], p, rtol=1e-9, atol=1e-12)
    p4 = np.append(p, 1.0)
    K = np.array([[q[0], q[1], q[2], q[3]], [q[1], q[4], q[5], q[6]], [q[2], q[5], q[7], q[8]],
                  [q[3], q[6], q[8], q[9]]])
    expect = max(p4 @ K @ p4, 0.0) + 0.01 * np.sum((V[0] - V[1]) ** 2)
    assert cost == pytest.approx(expect, rel=1e-9, abs=1e-12)
    c = np.sort(np.concatenate([[0.0, -0.0 + 0.0, 5e-324], rng.exponential(size=50)]))
    assert np.all(np.diff(c.view(np.int64)) >= 0) and (-0.0 + 0.0) == 0.0
