"""Issue #24, seconds per shape (third round): the compiled kd-tree (geometry/knn.py) against pykdtree, the medial
iterations' warm re-queries against the pykdtree path, and the mesh distances in Morton order against input
order; each bit for bit."""
import numpy as np
import pytest
import trimesh

import gem3d_bench.geometry.distance as D
from gem3d_bench.geometry import knn as K
from gem3d_bench.geometry import medial as M
from gem3d_bench.geometry.raycast import make_raycaster, morton_perm
from gem3d_bench.geometry.sampling import sample_surface


def point_sets(rng):
    """Random, clustered, gridded (many exact ties) and repeated (every point twice) point sets."""
    grid = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3) / 5
    return {"random": rng.normal(size=(700, 3)), "clustered": rng.normal(size=(400, 3)) * [1, 0.01, 0.3],
            "grid": grid, "repeated": np.repeat(rng.uniform(size=(150, 3)), 2, axis=0)}


@pytest.mark.parametrize("leaf", [1, 4, 16])
def test_knn_query_equals_pykdtree(leaf):
    rng = np.random.default_rng(0)
    for name, p in point_sets(rng).items():
        tree = K.build_knn_tree(p, leaf_size=leaf)
        q = np.concatenate([p[:50], rng.normal(size=(200, 3)), p[:40] + 0.5 / 5])  # on points, anywhere, on ties
        for k in (1, 8, len(p)):
            d, i = K.knn_query(tree, q, k)
            d0, i0 = K.knn_reference(p, q, k)
            assert d.dtype == np.float64 and i.dtype == np.int64 and d.shape == i.shape == (len(q), k)
            np.testing.assert_array_equal(d, d0, err_msg=f"{name} k={k}")
            np.testing.assert_array_equal(i, i0, err_msg=f"{name} k={k}")


def test_knn_ties_are_flagged_and_left_to_pykdtree(monkeypatch):
    p = np.repeat(np.random.default_rng(1).uniform(size=(100, 3)), 2, axis=0)
    tree = K.build_knn_tree(p)
    calls = []
    ref = K.knn_reference
    monkeypatch.setattr(K, "knn_reference", lambda *a: calls.append(len(a[1])) or ref(*a))
    K.knn_query(tree, p[:30], 3)
    assert calls == [30]  # every query has its twin at distance 0: all tied
    calls.clear()
    K.knn_query(tree, np.random.default_rng(2).uniform(size=(30, 3)), 3)
    # a random query sees two copies of each point: its 1st and 2nd, 3rd and 4th distances tie
    assert calls == [30]


def test_knn_validates_inputs():
    with pytest.raises(ValueError, match=r"points must have shape \(n, 3\) with n >= 1, got \(0, 3\)"):
        K.build_knn_tree(np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"points must have shape \(n, 3\) with n >= 1, got \(5, 2\)"):
        K.build_knn_tree(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="points contain NaN or inf"):
        K.build_knn_tree(np.full((5, 3), np.nan))
    tree = K.build_knn_tree(np.eye(3))
    with pytest.raises(ValueError, match=r"queries must have shape \(Q, 3\), got \(4,\)"):
        K.knn_query(tree, np.zeros(4), 1)
    with pytest.raises(ValueError, match=r"k must be in \[1, 3\] for a tree of 3 points, got 4"):
        K.knn_query(tree, np.zeros((2, 3)), 4)
    with pytest.raises(ValueError, match=r"cand must have 1 to 3 columns for a tree of 3 points, got \(2, 5\)"):
        K.requery_candidates(tree, np.zeros((2, 3)), [0], np.zeros((2, 5), np.int64), np.zeros((2, 3)),
                             np.zeros(2), True)
    ok = dict(q=np.zeros((2, 3)), cand=np.zeros((2, 2), np.int64), cand_c=np.zeros((2, 3)), cand_r=np.zeros(2))
    with pytest.raises(ValueError, match=r"cand_r must be a C-contiguous float64 array of shape \(2,\), got "
                                         r"float32 \(2,\)"):
        K.requery_candidates(tree, ids=[0], warm=True, **{**ok, "cand_r": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match=r"ids must be a 1-D array of rows in \[0, 2\), got shape \(2,\), "
                                         r"range \[0, 2\]"):
        K.requery_candidates(tree, ids=[0, 2], warm=True, **ok)


@pytest.mark.parametrize("name", ["random", "clustered", "repeated"])
def test_warm_requery_equals_a_pykdtree_query(name):
    rng = np.random.default_rng(3)
    p = point_sets(rng)[name]
    kc = 24
    q_old = p[rng.choice(len(p), 200, replace=False)] * 0.9 + rng.normal(scale=0.01, size=(200, 3))
    _, cand = K.knn_reference(p, q_old, kc)
    q = q_old + rng.normal(scale=0.05, size=q_old.shape)  # moved: far enough that the old list is stale
    cand_c, cand_r = q_old.copy(), np.full(len(q), -1.0)
    ids = np.arange(0, len(q), 2)  # only these rows are re-queried
    keep = cand.copy()
    left = K.requery_candidates(K.build_knn_tree(p), q, ids, cand, cand_c, cand_r, True)
    d0, i0 = K.knn_reference(p, q, kc)
    done = ids[~left]
    np.testing.assert_array_equal(cand[done], i0[done])
    np.testing.assert_array_equal(cand_r[done], d0[done, -1])
    np.testing.assert_array_equal(cand_c[done], q[done])
    # rows not asked for, and rows left over (ties), are untouched
    untouched = np.setdiff1d(np.arange(len(q)), done)
    np.testing.assert_array_equal(cand[untouched], keep[untouched])
    assert (cand_r[untouched] == -1).all()
    if name == "repeated":
        assert left.all()  # every point has a twin: its kc-th and (kc+1)-th distances may tie, all left over
    else:
        assert not left.any() and (keep[done] != i0[done]).any()  # the lists did change
    # a cold call (rows along a Morton curve, each bounded by the previous row's answer) gives the same
    cand2, cand_c2, cand_r2 = np.zeros_like(cand), np.zeros_like(cand_c), np.zeros_like(cand_r)
    rows = morton_perm(q)
    left = K.requery_candidates(K.build_knn_tree(p, leaf_size=8), q, rows, cand2, cand_c2, cand_r2, False)
    done = rows[~left]
    assert len(done) == len(q) or name == "repeated"
    np.testing.assert_array_equal(cand2[done], i0[done])
    np.testing.assert_array_equal(cand_r2[done], d0[done, -1])
    np.testing.assert_array_equal(cand_c2[done], q[done])
    assert (cand2[rows[left]] == 0).all()


@pytest.fixture(scope="module")
def capsule():
    s = trimesh.creation.icosphere(3, radius=0.1)
    return trimesh.convex.convex_hull(np.concatenate([s.vertices + [0, 0, z] for z in (-0.3, 0.3)]))


def test_medial_iterations_fast_requery_equals_pykdtree_path(capsule, monkeypatch):
    rng = np.random.default_rng(5)
    p, n, _ = sample_surface(capsule, 1500, rng)
    rc = make_raycaster(capsule)
    beta, _ = M.shape_diameter(p, n, rc, rng=rng)
    q0 = p - 0.5 * beta[:, None] * n
    out = {}
    for fast in (True, False):
        monkeypatch.setattr(M, "FAST_REQUERY", fast)
        out[fast] = M.medial_iterations(p, n, beta, q0, candidates=24, iterations=30, raycaster=rc)
    np.testing.assert_array_equal(out[True][0], out[False][0])
    assert out[True][1] == out[False][1]  # the same counts, re-queries included
    assert out[True][1]["requeries"] > 100  # the re-query path was exercised


def test_extract_medial_fast_requery_equals_reference(capsule, monkeypatch):
    res = {}
    for fast in (True, False):
        monkeypatch.setattr(M, "FAST_REQUERY", fast)
        res[fast] = M.extract_medial(capsule, num_samples=1500, num_points=256, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(res[True].points, res[False].points)
    np.testing.assert_array_equal(res[True].radii, res[False].radii)


def test_points_mesh_distance_in_morton_order_equals_input_order(monkeypatch):
    rng = np.random.default_rng(6)
    m = trimesh.creation.torus(0.3, 0.08, major_sections=64, minor_sections=24)
    pts = np.concatenate([m.sample(3000, seed=1) + rng.normal(scale=2e-3, size=(3000, 3)),
                          rng.uniform(-0.6, 0.6, size=(1500, 3))])
    assert len(pts) >= D.COHERENT_MIN
    got = D.points_mesh_distance(pts, m.vertices, m.faces)
    monkeypatch.setattr(D, "COHERENT_QUERIES", False)
    ref = D.points_mesh_distance(pts, m.vertices, m.faces)
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(got[:500], np.sqrt(D.points_triangles_sq(pts[:500], np.asarray(m.triangles))))


def test_morton_perm_is_a_permutation_and_validates():
    p = np.random.default_rng(8).uniform(size=(5000, 3))
    o = morton_perm(p)
    assert o.dtype == np.int64 and np.array_equal(np.sort(o), np.arange(5000))
    assert np.linalg.norm(np.diff(p[o], axis=0), axis=1).mean() < 0.2 * np.linalg.norm(np.diff(p, axis=0), axis=1).mean()
    with pytest.raises(ValueError, match=r"points must have shape \(M, 3\), got \(3,\)"):
        morton_perm(np.zeros(3))
    with pytest.raises(ValueError, match="points contain NaN or inf"):
        morton_perm(np.array([[0.0, np.inf, 0.0]]))
