"""Topological closing of the outside (geometry/closing.py): kernels against naive references, and
the watertight kernel on shells whose patches leave cracks (the ShapeNet failure, built procedurally)."""
import itertools

import numpy as np
import pytest
import trimesh
from mesh_damage import cracked_tub
from scipy import ndimage

from gem3d_bench.geometry.closing import (_FACE, _N18, _PAIRS, _euler_gain, separate_body_diagonal_outside,
                                          separate_diagonal_outside, t6_outside)
from gem3d_bench.geometry.topology import mesh_topology
from gem3d_bench.geometry.watertight import make_watertight

RES = 96


# -- kernels against naive references -------------------------------------------------------------
def _naive_t6(out, x):
    """Components (6-adjacency) of outside ∩ N18(x) that contain a face neighbour of x: BFS."""
    i, j, k = x
    nodes = {tuple(o) for o in _N18 if out[i + o[0], j + o[1], k + o[2]]}
    seen, count = set(), 0
    for s in nodes:
        if s in seen or sum(map(abs, s)) != 1:
            continue
        count += 1
        stack = [s]
        seen.add(s)
        while stack:
            a = stack.pop()
            for d in itertools.product((-1, 0, 1), repeat=3):
                if sum(map(abs, d)) != 1:
                    continue
                b = (a[0] + d[0], a[1] + d[1], a[2] + d[2])
                if b in nodes and b not in seen:
                    seen.add(b)
                    stack.append(b)
    return count


def test_t6_matches_bfs_on_random_neighbourhoods():
    rng = np.random.default_rng(0)
    dummy = np.zeros((1, 1, 1), np.uint8)
    for trial in range(3000):
        out = rng.random((3, 3, 3)) < rng.uniform(0.2, 0.8)
        out[1, 1, 1] = False
        assert t6_outside(out, dummy, False, 1, 1, 1, _N18, _FACE, _PAIRS) == _naive_t6(out, (1, 1, 1))


def test_t6_respects_blocked_edges():
    out = np.zeros((3, 3, 3), bool)
    out[0, 1, 1] = True  # the -x face neighbour
    blocked = np.zeros((3, 3, 3), np.uint8)
    assert t6_outside(out, blocked, True, 1, 1, 1, _N18, _FACE, _PAIRS) == 1
    blocked[0, 1, 1] = 1  # the edge (0,1,1)-(1,1,1) crosses a triangle
    assert t6_outside(out, blocked, True, 1, 1, 1, _N18, _FACE, _PAIRS) == 0


def _euler_voxels(s):
    """χ of the union of closed unit voxels centred at the True nodes: V − E + F − C by brute force."""
    cells = [set(), set(), set(), set()]
    for node in zip(*np.nonzero(s)):
        for d in itertools.product((-1, 0, 1), repeat=3):
            # a cell of the voxel: the centre offset by ±1/2 along the nonzero axes of d
            cells[3 - sum(x != 0 for x in d)].add(tuple(2 * n + x for n, x in zip(node, d)))
    return len(cells[0]) - len(cells[1]) + len(cells[2]) - len(cells[3])


def test_euler_gain_matches_brute_force():
    rng = np.random.default_rng(1)
    for trial in range(40):
        solid = rng.random((6, 6, 6)) < 0.35
        sealed = (rng.random((6, 6, 6)) < 0.2) & ~solid
        want = _euler_voxels(solid | sealed) - _euler_voxels(solid)
        assert _euler_gain(solid, sealed) == want


def test_euler_gain_of_a_plugged_ring_is_one():
    solid = np.zeros((5, 5, 3), bool)
    solid[1:4, 1:4, 1] = True
    solid[2, 2, 1] = False  # a square ring of voxels: a solid torus, χ = 0
    sealed = np.zeros_like(solid)
    sealed[2, 2, 1] = True  # the plug makes a disc, χ = 1: one handle closed
    assert _euler_voxels(solid) == 0 and _euler_gain(solid, sealed) == 1


def _asymptotic_joins(phi):
    """Faces where marching cubes' asymptotic decider joins the two positive corners (a·c > b·d)."""
    bad = 0
    for ax in range(3):
        o = [a for a in range(3) if a != ax]
        def at(d0, d1):
            sl = [slice(None)] * 3
            sl[o[0]] = slice(d0, phi.shape[o[0]] - 1 + d0)
            sl[o[1]] = slice(d1, phi.shape[o[1]] - 1 + d1)
            return phi[tuple(sl)].astype(np.float64)
        v00, v10, v01, v11 = at(0, 0), at(1, 0), at(0, 1), at(1, 1)
        m1 = (v00 > 0) & (v11 > 0) & (v10 < 0) & (v01 < 0) & (v00 * v11 > v10 * v01 * (1 + 1e-6))
        m2 = (v10 > 0) & (v01 > 0) & (v00 < 0) & (v11 < 0) & (v10 * v01 > v00 * v11 * (1 + 1e-6))
        bad += int(m1.sum() + m2.sum())
    return bad


def test_diagonal_fixes_leave_no_joining_face_and_only_lower_positives():
    rng = np.random.default_rng(2)
    phi = rng.normal(size=(12, 12, 12)).astype(np.float32)
    assert _asymptotic_joins(phi) > 0
    before = phi.copy()
    separate_diagonal_outside(phi)
    assert _asymptotic_joins(phi) == 0
    assert np.array_equal(np.sign(phi), np.sign(before)) and (phi <= before).all()
    separate_body_diagonal_outside(phi)
    assert np.array_equal(np.sign(phi), np.sign(before)) and (phi <= before).all()
    # every cube with an unjoined body-diagonal positive pair now has its positives below 0.1 × min|neg|
    for i, j, k in itertools.product(range(11), repeat=3):
        c = phi[i:i + 2, j:j + 2, k:k + 2]
        pos = c > 0
        lab, _ = ndimage.label(pos)
        pairs = [((0, 0, 0), (1, 1, 1)), ((1, 0, 0), (0, 1, 1)), ((0, 1, 0), (1, 0, 1)), ((0, 0, 1), (1, 1, 0))]
        if 2 <= pos.sum() <= 6 and any(pos[a] and pos[b] and lab[a] != lab[b] for a, b in pairs):
            assert c[pos].max() <= 0.1 * (-c[~pos]).min() * (1 + 1e-6)


# -- the watertight kernel on cracked shells ------------------------------------------------------
def _cracked_tub(gap_voxels: float) -> trimesh.Trimesh:
    """mesh_damage.cracked_tub with slits ``gap_voxels`` voxels of a RES grid wide."""
    return cracked_tub(gap_voxels / RES)


@pytest.mark.parametrize("gap_voxels", [1.3, 2.2])
def test_cracks_between_panels_are_sealed(gap_voxels):
    m = _cracked_tub(gap_voxels)
    plain, pinfo = make_watertight(m, resolution=RES, close_voxels=0)
    # the closing alone (issue #26's gap bridges off: they span these slits before the closing runs)
    closed, cinfo = make_watertight(m, resolution=RES, bridge_gaps=False)
    g_plain = mesh_topology(plain, merge=False)["genus"]
    t = mesh_topology(closed, merge=False)
    assert g_plain >= 1  # the slits open tunnels through the one-voxel walls without the closing
    assert t["genus"] == 0 and t["num_components"] == 1 and closed.is_watertight
    assert cinfo["handles_closed"] >= 1 and cinfo["sealed_nodes"] > 0
    assert pinfo["handles_closed"] == 0 and pinfo["gap_bridges"] == 0
    # the default: bridges and closing together, the same topology
    both, binfo = make_watertight(m, resolution=RES)
    t = mesh_topology(both, merge=False)
    assert t["genus"] == 0 and t["num_components"] == 1 and binfo["gap_bridges"] > 0


def _sheet(*rects):
    """Single-sheet axis-aligned rectangles (x0, x1, y0, y1) in the plane z = 0, as separate patches."""
    parts = [trimesh.Trimesh([(x0, y0, 0), (x1, y0, 0), (x1, y1, 0), (x0, y1, 0)], [[0, 1, 2], [0, 2, 3]],
                             process=False) for x0, x1, y0, y1 in rects]
    return trimesh.util.concatenate(parts)


def test_wide_holes_stay_open_and_slits_are_not_glued():
    # a square frame sheet (hole 0.4 wide = 38 voxels) keeps its handle
    frame = [(-0.4, 0.4, 0.2, 0.4), (-0.4, 0.4, -0.4, -0.2), (-0.4, -0.2, -0.2, 0.2)]
    ring = _sheet(*frame, (0.2, 0.4, -0.2, 0.2))
    out, info = make_watertight(ring, resolution=RES)
    assert mesh_topology(out, merge=False)["genus"] == 1 and info["handles_closed"] == 0
    # the same frame cut by a 1.5-voxel slit is a C: the closing's core glues the slit into a ring, but the
    # slit opens at its ends, so the growth carves it out again and adds no handle
    g = 1.5 / RES
    c_shape = _sheet(*frame, (0.2, 0.4, -0.2, -g / 2), (0.2, 0.4, g / 2, 0.2))
    plain, _ = make_watertight(c_shape, resolution=RES, close_voxels=0)
    out, info = make_watertight(c_shape, resolution=RES, bridge_gaps=False)
    assert mesh_topology(plain, merge=False)["genus"] == 0
    assert mesh_topology(out, merge=False)["genus"] == 0 and info["handles_closed"] == 0
    # issue #26: a crack between two separate patches narrower than the closing width is an assembly gap:
    # the gap bridges glue it (the C of separate panels becomes the ring) ...
    out, info = make_watertight(c_shape, resolution=RES)
    assert mesh_topology(out, merge=False)["genus"] == 1 and info["gap_bridges"] > 0
    # ... while a slit cut into one connected sheet is modelled: no bridge, the C stays a C
    out, info = make_watertight(_one_sheet_c(g), resolution=RES)
    assert mesh_topology(out, merge=False)["genus"] == 0 and info["gap_bridges"] == 0


def _one_sheet_c(g):
    """The frame with a slit g wide in its right side as one connected sheet (cells of one vertex grid)."""
    xs, ys = [-0.4, -0.2, 0.2, 0.4], [-0.4, -0.2, -g / 2, g / 2, 0.2, 0.4]
    v = np.array([(x, y, 0.0) for x in xs for y in ys])
    faces = []
    for i in range(3):
        for j in range(5):
            if (i == 1 and 1 <= j <= 3) or (i == 2 and j == 2):  # the hole, the slit
                continue
            a, b, c, d = i * 6 + j, (i + 1) * 6 + j, (i + 1) * 6 + j + 1, i * 6 + j + 1
            faces += [(a, b, c), (a, c, d)]
    return trimesh.Trimesh(v, faces, process=False)


def test_closing_size_is_configurable():
    m = _cracked_tub(3.5)  # slits wider than 2 × the default 1.25 voxels stay open ...
    out, info = make_watertight(m, resolution=RES)
    assert mesh_topology(out, merge=False)["genus"] >= 1 and info["handles_closed"] == 0
    assert info["gap_bridges"] == 0  # nor do bridges span them (they span cracks up to 2 x close_voxels)
    out, info = make_watertight(m, resolution=RES, close_voxels=2.5)  # ... unless the closing is larger
    assert mesh_topology(out, merge=False)["genus"] == 0 and info["gap_bridges"] > 0
    out, info = make_watertight(m, resolution=RES, close_voxels=2.5, bridge_gaps=False)  # the closing alone
    assert mesh_topology(out, merge=False)["genus"] == 0 and info["handles_closed"] >= 1


def test_closed_inputs_keep_narrow_holes():
    # a small closed torus whose hole is about 2.5 voxels wide: real (the input is closed), never sealed
    tor = trimesh.creation.torus(major_radius=0.035, minor_radius=0.022, major_sections=64, minor_sections=32)
    out, info = make_watertight(tor, resolution=RES, half_extent=0.5)
    assert info["input_closed"] and info["sealed_nodes"] == 0 and info["handles_closed"] == 0
    assert mesh_topology(out, merge=False)["genus"] == 1


def test_close_voxels_validation():
    m = trimesh.creation.box(extents=[0.5, 0.5, 0.5])
    with pytest.raises(ValueError, match="close_voxels"):
        make_watertight(m, resolution=RES, close_voxels=-1)
