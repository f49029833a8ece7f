import itertools

import numpy as np
import pytest
import trimesh

from gem3d_bench.geometry.topology import (boundary_components, edge_table, face_components, merge_vertices,
                                           mesh_topology, unique_faces)

TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
# 6-vertex real projective plane (hemi-icosahedron): closed, non-orientable, chi = 1
RP2_F = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5], [0, 5, 1],
                  [1, 2, 4], [2, 3, 5], [3, 4, 1], [4, 5, 2], [5, 1, 3]])


def test_tetrahedron_hand_counts():
    t = mesh_topology((TETRA_V, TETRA_F))
    # V - E + F = 4 - 6 + 4
    assert t["euler"] == 2 and t["genus"] == 0 and t["num_components"] == 1
    assert t["is_watertight"] and t["is_winding_consistent"] and t["is_vertex_manifold"]
    assert (t["num_vertices"], t["num_faces"], t["num_boundary_edges"]) == (4, 4, 0)


def test_torus_genus_one():
    m = trimesh.creation.torus(major_radius=0.3, minor_radius=0.08, major_sections=24, minor_sections=12)
    t = mesh_topology(m)
    assert t["euler"] == 0 and t["genus"] == 1 and t["component_genus"] == (1,)


def test_two_disjoint_spheres():
    a = trimesh.creation.icosphere(subdivisions=1)
    b = trimesh.creation.icosphere(subdivisions=1).apply_translation([3, 0, 0])
    t = mesh_topology(trimesh.util.concatenate([a, b]))
    # each icosphere(1): V=42, E=120, F=80 → chi 2; together 4
    assert t["num_components"] == 2 and t["euler"] == 4 and t["genus"] == 0


def test_open_square_is_not_closed():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    t = mesh_topology((v, f))
    # V - E + F = 4 - 5 + 2 = 1 (a disc)
    assert t["euler"] == 1 and t["genus"] == -1 and not t["is_watertight"]
    assert t["num_boundary_edges"] == 4 and t["component_genus"] == (-1,)


def test_soup_with_repeated_vertices_is_merged():
    box = trimesh.creation.box()
    soup_v = box.vertices[box.faces].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    assert mesh_topology((soup_v, soup_f), merge=False)["genus"] == -1
    t = mesh_topology((soup_v + 1e-12, soup_f))
    assert t["genus"] == 0 and t["euler"] == 2 and t["num_vertices"] == 8


def test_pinch_vertex_splits_into_two_components():
    v2 = TETRA_V.copy() * -1.0  # second tetrahedron sharing vertex 0 (the origin)
    v = np.concatenate([TETRA_V, v2[1:]])
    f2 = TETRA_F.copy()
    f2 = np.where(f2 == 0, 0, f2 + 3)[:, ::-1]
    t = mesh_topology((v, np.concatenate([TETRA_F, f2])))
    assert t["num_components"] == 2 and t["genus"] == 0
    assert not t["is_vertex_manifold"] and t["is_watertight"]
    assert t["euler"] == 7 - 12 + 8


def test_non_orientable_closed_surface_has_no_genus():
    v = np.random.default_rng(0).normal(size=(6, 3))
    t = mesh_topology((v, RP2_F), merge=False)
    assert t["is_watertight"] and t["euler"] == 1 and t["genus"] == -1
    assert not t["is_winding_consistent"]


def test_flipped_face_keeps_genus_but_not_consistency():
    f = TETRA_F.copy()
    f[0] = f[0][::-1]
    t = mesh_topology((TETRA_V, f))
    assert t["genus"] == 0 and not t["is_winding_consistent"]


def test_specks_are_dropped():
    big = trimesh.creation.icosphere(subdivisions=2)
    tiny = trimesh.creation.icosphere(subdivisions=1, radius=0.004).apply_translation([1.5, 0, 0])
    m = trimesh.util.concatenate([big, tiny])
    t = mesh_topology(m)  # default: 1/128 of the 2.5-long bbox side ≈ 0.0195 > tiny's diagonal
    assert t["num_components"] == 1 and t["num_specks"] == 1 and t["euler"] == 2
    t0 = mesh_topology(m, speck_size=0.0)
    assert t0["num_components"] == 2 and t0["num_specks"] == 0 and t0["euler"] == 4


def _naive_edge_counts(faces):
    counts = {}
    for f in faces:
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            key = (min(a, b), max(a, b))
            counts[key] = counts.get(key, 0) + 1
    return counts


def test_edge_table_matches_naive_reference():
    rng = np.random.default_rng(1)
    f = rng.integers(0, 30, size=(200, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    edges, face_edge, counts, forward = edge_table(f)
    ref = _naive_edge_counts(f)
    assert {tuple(e): int(c) for e, c in zip(edges, counts)} == ref
    assert np.all(edges[face_edge[:, 0]] == np.sort(f[:, :2], axis=1))
    fwd_ref = {}
    for tri in f:
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            if a < b:
                fwd_ref[(a, b)] = fwd_ref.get((a, b), 0) + 1
    assert {tuple(e): int(c) for e, c in zip(edges, forward) if c} == fwd_ref


def test_face_components_and_unique_faces():
    f = np.array([[0, 1, 2], [2, 1, 3], [4, 5, 6], [2, 1, 0], [0, 2, 1]])
    n, lab = face_components(f)
    assert n == 2 and lab[0] == lab[1] == lab[3] and lab[2] != lab[0]
    assert unique_faces(f).tolist() == [[0, 1, 2], [2, 1, 3], [4, 5, 6]]


def test_boundary_components_of_holes():
    box = trimesh.creation.box()
    f = np.asarray(box.faces)
    g = boundary_components(f[1:])
    assert len(g) == 1 and len(g[0]) == 3
    # each boundary edge is traversed as the remaining faces traverse it (opposite to the removed face)
    removed = {(f[0][k], f[0][(k + 1) % 3]) for k in range(3)}
    assert {(b, a) for a, b in g[0]} == removed
    # two removed faces sharing only a vertex → one group of six edges
    for i, j in itertools.combinations(range(len(f)), 2):
        if len(set(f[i]) & set(f[j])) == 1:
            g = boundary_components(np.delete(f, [i, j], axis=0))
            assert [len(x) for x in g] == [6]
            break
    assert boundary_components(f) == []


def test_merge_vertices_tolerance():
    v = np.array([[0, 0, 0], [1, 0, 0], [1e-12, 0, 0], [0, 1, 0], [1, 0, 1e-3]], float)
    f = np.array([[0, 1, 3], [2, 3, 4]])
    mv, mf = merge_vertices(v, f)
    assert len(mv) == 4 and mf[0, 0] == mf[1, 0]
    mv0, _ = merge_vertices(v, f, rel_tol=0.0)
    assert len(mv0) == 5


def test_validation_messages():
    with pytest.raises(ValueError, match=r"faces must be an integer array of shape \(F, 3\), got \(2, 4\)"):
        mesh_topology((TETRA_V, np.zeros((2, 4), int)))
    with pytest.raises(ValueError, match=r"vertices must have shape \(V, 3\), got \(4, 2\)"):
        mesh_topology((TETRA_V[:, :2], TETRA_F))
    with pytest.raises(ValueError, match="outside"):
        mesh_topology((TETRA_V, TETRA_F + 1))
    with pytest.raises(ValueError, match="speck_size"):
        mesh_topology((TETRA_V, TETRA_F), speck_size=-1)
    assert mesh_topology((TETRA_V, np.zeros((0, 3), int)))["genus"] == -1


def _damaged_meshes(seed: int):
    """Closed, open, flipped, non-manifold, pinched, speckled and high-valence meshes (vertices, faces)."""
    rng = np.random.default_rng(seed)
    parts = [trimesh.creation.torus(major_radius=0.3, minor_radius=0.08, major_sections=16, minor_sections=8),
             trimesh.creation.icosphere(subdivisions=2).apply_translation([2, 0, 0]),
             trimesh.creation.cone(radius=0.5, height=1.0, sections=100).apply_translation([0, 2, 0]),  # valence 100
             trimesh.creation.icosphere(subdivisions=1, radius=0.003).apply_translation([-1, 0, 0])]  # a speck
    m = trimesh.util.concatenate(parts)
    v, f = np.asarray(m.vertices), np.asarray(m.faces).copy()
    out = [(v, f)]
    g = f.copy()
    g[rng.choice(len(g), 5, replace=False)] = g[rng.choice(len(g), 5, replace=False)][:, ::-1]  # flipped faces
    out.append((v, g))
    out.append((v, np.delete(f, rng.choice(len(f), 7, replace=False), axis=0)))  # holes
    fin = f[rng.choice(len(f), 3)]
    out.append((v, np.concatenate([f, np.stack([fin[:, 0], fin[:, 1], rng.integers(0, len(v), 3)], 1)])))  # 3-face edges
    pinch = f.copy()
    pinch[pinch == int(f[-1, 0])] = int(f[0, 0])  # glue a vertex of the speck onto the torus
    out.append((v, pinch))
    out.append((rng.normal(size=(6, 3)), RP2_F))
    out.append((v, rng.integers(0, len(v), size=(300, 3))))  # random soup with degenerate faces
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numba_topology_matches_reference_implementation(seed):
    from gem3d_bench.geometry.topology import mesh_topology_reference

    for v, f in _damaged_meshes(seed):
        for merge in (False, True):
            for speck in (None, 0.0, 0.05):
                got = mesh_topology((v, f), merge=merge, speck_size=speck)
                assert got == mesh_topology_reference((v, f), merge=merge, speck_size=speck)
    # the cases are not all alike: closed, open, non-manifold and non-orientable results occur
    res = [mesh_topology(vf, speck_size=0.0) for vf in _damaged_meshes(seed)]
    assert {r["is_watertight"] for r in res} == {True, False}
    assert any(r["num_nonmanifold_edges"] for r in res) and any(not r["is_vertex_manifold"] for r in res)
    assert any(not r["is_winding_consistent"] for r in res) and any(r["genus"] > 0 for r in res)


def _scipy_drop_specks(v, f, min_diag):
    """The watertighting's former speck filter (scipy vertex graph, np.minimum.at), as the reference."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(2 * len(f), np.int8), (np.concatenate([f[:, 0], f[:, 1]]),
                                                   np.concatenate([f[:, 1], f[:, 2]]))), shape=(len(v),) * 2)
    n_comp, lab = connected_components(g, directed=False)
    if n_comp <= 1:
        return v, f, 0, (n_comp, lab)
    lo, hi = np.full((n_comp, 3), np.inf), np.full((n_comp, 3), -np.inf)
    np.minimum.at(lo, lab, v)
    np.maximum.at(hi, lab, v)
    keep = np.linalg.norm(hi - lo, axis=1) >= min_diag
    if keep.all() or not keep.any():
        return v, f, 0, (n_comp, lab)
    f = f[keep[lab[f[:, 0]]]]
    used = np.zeros(len(v), bool)
    used[f.reshape(-1)] = True
    return v[used], (np.cumsum(used) - 1)[f], int((~keep).sum()), (n_comp, lab)


def test_drop_small_components_matches_scipy_reference():
    from gem3d_bench.geometry.topology import drop_small_components, vertex_components

    rng = np.random.default_rng(3)
    parts = [trimesh.creation.icosphere(2, radius=0.3)]
    parts += [trimesh.creation.icosphere(0, radius=r).apply_translation(rng.uniform(-1, 1, 3))
              for r in rng.uniform(0.002, 0.05, 12)]
    m = trimesh.util.concatenate(parts)
    v = np.concatenate([m.vertices, rng.normal(size=(5, 3))])  # unused vertices: components of their own
    f = np.asarray(m.faces)[rng.permutation(len(m.faces))]
    for min_diag in (0.0, 0.01, 0.05, 0.08, 10.0):
        *ref, (n_ref, lab_ref) = _scipy_drop_specks(v, f, min_diag)
        got = drop_small_components(v, f, min_diag)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])
        assert got[2] == ref[2]
        n, lab = vertex_components(f, len(v))
        assert n == n_ref == 13 + 5 and np.array_equal(lab, lab_ref)
    assert drop_small_components(v, f, 0.05)[2] > 0  # some specks dropped, the sphere kept
    with pytest.raises(ValueError, match=r"faces index vertices outside \[0, 3\)"):
        vertex_components(np.array([[0, 1, 3]]), 3)
