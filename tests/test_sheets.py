"""Issue #26: double-sided sheets and fragmented shells (geometry/sheets.py and its use in make_watertight)."""
from __future__ import annotations

import glob

import numpy as np
import pytest
import trimesh

from gem3d_bench.geometry.sheets import (_nearest_other, _nearest_other_reference, coincident_copies,
                                         coincident_copies_reference, gap_bridges)
from gem3d_bench.geometry.topology import mesh_topology
from gem3d_bench.geometry.watertight import make_watertight
from sheet_shapes import box_patches, boundary_vertices, double_sided, mug, sphere_patches

RES = 64
H = 1.0 / RES  # voxel of the [-0.5, 0.5]^3 frame at RES


def _genus(v, f, res=RES, **kw):
    out, info = make_watertight(trimesh.Trimesh(v, f, process=False), resolution=res, **kw)
    t = mesh_topology(out, merge=False, speck_size=2.0 / res)
    assert t["is_watertight"] and out.volume > 0
    t["volume"] = float(out.volume)
    return t, info


# --- kernels against their references -------------------------------------------------------------
def test_coincident_copies_matches_reference():
    rng = np.random.default_rng(1)
    v = rng.uniform(-0.5, 0.5, size=(40, 3))
    f = rng.choice(40, size=(30, 3), replace=True)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    # copies of the first 10 faces on their own vertices, moved by at most 1e-4, half of them reversed
    vc = v[f[:10].reshape(-1)] + rng.uniform(-1e-4, 1e-4, size=(30, 3))
    fc = np.arange(30).reshape(10, 3) + len(v)
    fc[::2] = fc[::2, ::-1]
    vv, ff = np.concatenate([v, vc]), np.concatenate([f, fc])
    keep = coincident_copies(vv, ff, 1e-3)
    assert (keep == coincident_copies_reference(vv, ff, 1e-3)).all()
    assert (~keep[len(f):]).all() and keep[:len(f)].all()
    assert coincident_copies(vv, ff, 1e-6).all()  # closer than tol only
    assert coincident_copies(vv, ff, 0.0).all()
    with pytest.raises(ValueError, match=r"tol must be >= 0, got -1"):
        coincident_copies(vv, ff, -1)
    with pytest.raises(ValueError, match=r"vertices must have shape \(V, 3\), got \(4, 2\)"):
        coincident_copies(np.zeros((4, 2)), ff, 1e-3)


def test_nearest_other_component_matches_brute_force():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 1, size=(300, 3))
    comp = rng.integers(0, 4, size=300)
    comp[:150] = 0  # one crowded component: the k nearest are often all its own
    for width in (0.05, 0.2):
        got, want = _nearest_other(pts, comp, width, k=4), _nearest_other_reference(pts, comp, width)
        has = want >= 0
        assert (got >= 0).tolist() == has.tolist()
        d_got = np.linalg.norm(pts[got[has]] - pts[has], axis=1)
        d_want = np.linalg.norm(pts[want[has]] - pts[has], axis=1)
        assert np.allclose(d_got, d_want) and (comp[got[has]] != comp[has]).all()


def test_gap_bridges_span_narrow_cracks_only():
    def strips(gap):
        a = np.array([[0, 0, 0], [1, 0, 0], [1, 0.2, 0], [0, 0.2, 0]], float)
        b = a + [0, 0.2 + gap, 0]
        return np.concatenate([a, b]), np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])

    v, f = strips(0.01)
    tri, n = gap_bridges(v, f, 0.02, 0.05)
    assert n > 0 and len(tri) > 0
    # every bridge corner lies on one of the two facing edges (y = 0.2 or y = 0.21), inside the crack
    assert np.isin(np.round(tri[..., 1], 9), [0.2, 0.21]).all()
    assert np.abs(tri[..., 2]).max() == 0
    # the bridges cover the crack along its whole length
    assert tri[..., 0].min() == 0 and tri[..., 0].max() == 1
    tri, n = gap_bridges(*strips(0.03), 0.02, 0.05)
    assert len(tri) == 0 and n == 0
    with pytest.raises(ValueError, match=r"width and step must be > 0, got 0, 0.05"):
        gap_bridges(v, f, 0, 0.05)


# --- the shapes of the issue ------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["exact", "own vertices", "stitched at the rim"])
def test_double_sided_mug_keeps_genus_one(kind):
    v, f = mug()
    if kind == "exact":
        vv, ff = double_sided(v, f)
    elif kind == "own vertices":
        vv, ff = double_sided(v, f, noise=1e-5)
    else:  # the copies share the rim: the two layers close up into a "solid" of zero thickness
        vv, ff = double_sided(v, f, noise=1e-5, stitch=boundary_vertices(f, len(v)))
    t, info = _genus(vv, ff)
    assert t["genus"] == 1 and t["num_components"] == 1
    assert info["input_duplicate_faces"] + info["double_layer_faces"] == len(f)  # every copy found
    assert (info["input_duplicate_faces"] == len(f)) == (kind == "exact")
    if kind != "exact":
        # one sheet: an open input (the half-voxel offset and the closing), not a closed zero-thickness solid
        assert info["double_layer_faces"] > 0 and not info["input_closed"]
    if kind == "stitched at the rim":
        _, before = _genus(vv, ff, double_layers=False, bridge_gaps=False)
        assert before["input_closed"] and before["double_layer_faces"] == 0


def test_fragmented_double_sided_mug_keeps_genus_one():
    v, f = mug(patches_around=8, patches_up=3, gap=2.0 * H)
    vv, ff = double_sided(v, f, noise=1e-5)
    t, info = _genus(vv, ff)
    assert t["genus"] == 1 and t["num_components"] == 1
    assert info["gap_bridges"] > 0 and info["double_layer_faces"] == len(f)


def test_fragmented_shell_keeps_genus_zero_and_the_cause():
    v, f = box_patches(n=4, gap=2.0 * H)  # 96 loose patches, cracks of 2 voxels (< 2 * close_voxels)
    assert mesh_topology((v, f))["num_components"] == 96
    t, info = _genus(v, f)
    assert t["genus"] == 0 and t["num_components"] == 1 and info["gap_bridges"] > 0
    # the cause: the holes where four cracks meet are wider (sqrt(2) x 2 voxels across) than the closing's
    # core radius; through them the outside reaches the inside and the patches come apart
    t_before, _ = _genus(v, f, bridge_gaps=False)
    assert t_before["num_components"] > 1
    # cracks wider than the closing width are real gaps: no bridge spans them, the patches stay apart
    t_wide, info_wide = _genus(*box_patches(n=4, gap=3.0 * H))
    assert t_wide["num_components"] > 1


def test_sphere_of_loose_patches_keeps_genus_zero_and_stays_solid():
    res = 128
    v, f = sphere_patches(n=3, radius=0.4, gap=2.4 / res)  # 54 patches, cracks of 2.4 to 3 voxels
    assert mesh_topology((v, f))["num_components"] == 54
    ball = 4 / 3 * np.pi * 0.4 ** 3
    t, info = _genus(v, f, res=res)
    assert t["genus"] == 0 and t["num_components"] == 1 and info["gap_bridges"] > 0
    assert abs(t["volume"] / ball - 1) < 0.05  # a solid ball, not a hollow shell
    # before issue #26: a handle at each junction whose hole the closing's core passes (genus 23 measured)
    t_before, info_before = _genus(v, f, res=res, double_layers=False, bridge_gaps=False)
    assert t_before["genus"] > 10 and info_before["handles_closed"] > 0 and t_before["volume"] < 0.5 * ball


def test_double_layer_is_needed_for_the_bridges():
    # a fragmented shell whose patches are double layers on their own vertices: without merging the
    # layers, every boundary sample's nearest other patch is its own copy and no crack gets a bridge
    v, f = box_patches(n=4, gap=2.0 * H)
    vv, ff = double_sided(v, f, noise=1e-6)
    t, info = _genus(vv, ff)
    assert t["genus"] == 0 and t["num_components"] == 1 and info["double_layer_faces"] == len(f)
    t_off, _ = _genus(vv, ff, double_layers=False)
    assert t_off["num_components"] > 1


# --- the fixtures keep today's genus ----------------------------------------------------------------
# genus at resolution 256 of the 41 ShapeNet fixtures before issue #26 (bench/watertight.py --only sheets)
FIXTURE_GENUS = {
    "4de5861211ad5b95e7ef9fff09638f8e": 0, "4de653411d132abdf1e2558bb9cfc329": 0,
    "4dfe2199fdd333d09837a3d08a6a1966": 3, "4e4ae13865bf47f41adbb4c4e06ad649": 6,
    "b08727e640554b493321831d2245cf06": 3, "b46801f946f4dd403af30a3946d92feb": 2,
    "babd4a4655d271b8ccd0340812259a39": 0, "bc98f11895cecfeb3321831d2245cf06": 0,
    "bdac92a52bc53cb4b362845c6edb57fc": 0, "bf8e5bbe0e0938d98afd316e82119b42": 0,
    "50c0de8fb13d6421dbbc9440457e303e": 0, "50cdaa9e33fc853ecb2a965e75be701c": 34,
    "50db85e4889831dff155d75bbf62b80": 9, "a047cb14c22517e6f33e284fed03c3fc": 0,
    "a58e45ec5204f09559cbde03ded257fd": 10, "a76a3d33ac6c3c65d46c340938e2ff1c": 4,
    "a857f9d4838b885f2056b4bd5d870b47": 7, "c069553c08631597cb2a965e75be701c": 6,
    "24d7494c6b92c6e7c1bbb501b1d87871": 99, "341a2d3df9800314fa260f4362cac599": 1,
    "341c9b0583d31770492d9da2668ec34c": 27, "341e18eafb46f892a6fee8e2140acec9": 13,
    "341e24df542e0676d42b9650f19dd425": 0, "341fcdd8a40a2612456cbf78e1e89022": 5,
    "353bbd3b916426d24502f857a1cf320e": 0, "356fc758685e9054347185e772ead5bd": 2,
    "357e2dd1512b96168e2b488ea5fa466a": 4, "360b02dcfeabe768492d9da2668ec34c": 0,
    "362f53ee8de161fac653c0205ce8ff57": 9, "dac4af24e2facd7d3000ca4b04fcd6ac": 0,
    "1ea9ea99ac8ed233bf355ac8109b9988": 1, "1eaf8db2dd2b710c7d5b1b70ae595e60": 1,
    "1f035aa5fc6da0983ecac81e09b15ea9": 1, "3a7439cfaa9af51faf1af397e14a566d": 2,
    "3c0467f96e26b8c6a93445a1757adf6": 0, "4b7888feea81219ab5f4a9188bfa0ef6": 1,
    "4d9764afa3fbeb1b6c69dceb67157a66": 1, "5a79d10c5665b9dc895b56cd0d702185": 5,
    "5aac06335039030132f8337ee2b84248": 1, "5b6bf22e5c355592882cef3540bf556": 1,
    "7d286b812a03c60e310bbd45bf9024da": 2,
}

FIXTURE_GENUS_AFTER_26 = {"24d7494c6b92c6e7c1bbb501b1d87871": 98, "341c9b0583d31770492d9da2668ec34c": 26}


@pytest.mark.shared
@pytest.mark.slow
def test_shapenet_fixtures_keep_their_genus(shared_data):
    from gem3d_bench.geometry.io import load_mesh
    from gem3d_bench.geometry.normalize import apply, normalization
    from gem3d_bench.geometry.watertight import DEFAULT_CLOSE_VOXELS, DOUBLE_LAYER_VOXELS, _clean

    files = sorted(glob.glob(str(shared_data / "shapenet/ShapeNetCore.v2/*/*/models/model_normalized.obj")))
    assert len(files) == len(FIXTURE_GENUS)
    # two fixtures lose a spurious handle with the gap bridges (the car 99 -> 98; the chair 27 -> 26, and
    # its two components become one): bench/watertight.py --only sheets
    want = {**FIXTURE_GENUS, **FIXTURE_GENUS_AFTER_26}
    assert all(FIXTURE_GENUS_AFTER_26[k] < FIXTURE_GENUS[k] for k in FIXTURE_GENUS_AFTER_26)
    h = 1.0 / 256
    got, untouched = {}, 0
    for p in files:
        m = load_mesh(p)
        c, s = normalization(m.vertices)
        mesh = trimesh.Trimesh(apply(m.vertices, c, s), m.faces, process=False)
        key = p.split("/")[-3]
        # issue #26 changes the kernel's input only through dropped near copies and added bridges: where
        # there are none (bridges are looked for even where the closing does not run), the kernel is the
        # one that gave FIXTURE_GENUS, step for step (bench/watertight.py --only sheets ran all 41)
        info = {}
        v, f = _clean(mesh.vertices, mesh.faces, info, DOUBLE_LAYER_VOXELS * h)
        if info["double_layer_faces"] == 0 and len(gap_bridges(v, f, 2 * DEFAULT_CLOSE_VOXELS * h, h)[0]) == 0:
            untouched += 1
            continue
        out, _ = make_watertight(mesh, resolution=256)
        t = mesh_topology(out, merge=False, speck_size=2.0 / 256)
        got[key] = t["genus"] if t["is_watertight"] else -1
    assert untouched < len(files) and set(FIXTURE_GENUS_AFTER_26) <= set(got)
    assert got == {k: want[k] for k in got}
