"""FPS against a naive O(N·k) reference; area-weighted surface sampling."""
import numpy as np
import pytest
import trimesh

from gem3d_bench.geometry.sampling import farthest_point_sample, sample_surface


def naive_fps(p, k, start):
    chosen = [start]
    d = np.full(len(p), np.inf)
    for _ in range(k - 1):
        d = np.minimum(d, ((p - p[chosen[-1]]) ** 2).sum(1))
        chosen.append(int(np.argmax(d)))  # argmax = first maximum, as the kernel
    return np.array(chosen)


@pytest.mark.parametrize("n,k,start", [(50, 10, 0), (1000, 128, 17), (3000, 3000, 5), (20000, 300, 3)])
def test_fps_matches_naive(n, k, start):
    p = np.random.default_rng(n).random((n, 3))
    np.testing.assert_array_equal(farthest_point_sample(p, k, start=start), naive_fps(p, k, start))


def test_bucket_fps_matches_naive_on_surface_with_ties():
    # a surface sample (the real use) and a lattice full of exact distance ties
    pts = sample_surface(trimesh.creation.torus(0.3, 0.08), 12000, np.random.default_rng(1))[0]
    np.testing.assert_array_equal(farthest_point_sample(pts, 400, start=11), naive_fps(pts, 400, 11))
    g = np.stack(np.meshgrid(*[np.arange(17.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert len(g) >= 4096  # takes the bucket path
    np.testing.assert_array_equal(farthest_point_sample(g, 200, start=0), naive_fps(g, 200, 0))


def test_fps_indices_distinct_and_cover():
    p = np.random.default_rng(0).random((500, 3))
    idx = farthest_point_sample(p, 100)
    assert len(set(idx.tolist())) == 100
    # greedy FPS is a 2-approximation of the k-center optimum; its covering radius shrinks with k
    r = lambda ix: np.sqrt(((p[:, None] - p[ix][None]) ** 2).sum(-1).min(1).max())
    assert r(idx) < r(idx[:25])


@pytest.mark.parametrize("bad,match", [(np.zeros((5, 2)), r"shape \(N, 3\)"), (np.zeros((0, 3)), "k must be")])
def test_fps_validation(bad, match):
    with pytest.raises(ValueError, match=match):
        farthest_point_sample(bad, 1)


def test_fps_rejects_nan():
    p = np.zeros((4, 3))
    p[1, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        farthest_point_sample(p, 2)


def test_sample_surface_is_area_weighted_and_on_surface():
    # two boxes of very different size: sample counts follow area
    a = trimesh.creation.box(extents=[1, 1, 1])
    b = trimesh.creation.box(extents=[2, 2, 2])
    b.apply_translation([5, 0, 0])
    m = trimesh.util.concatenate([a, b])
    pts, nrm, face = sample_surface(m, 20000, np.random.default_rng(0))
    frac_small = (pts[:, 0] < 2.5).mean()
    assert abs(frac_small - 6 / 30) < 0.015  # areas 6 and 24
    # every point lies on a box face: max |coord| equals the half extent on one axis
    small = pts[pts[:, 0] < 2.5]
    assert np.allclose(np.abs(small).max(1), 0.5)
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0)
    assert face.dtype == np.int64


def test_sample_surface_deterministic_given_seed():
    m = trimesh.creation.icosphere(2)
    a = sample_surface(m, 100, np.random.default_rng(5))[0]
    b = sample_surface(m, 100, np.random.default_rng(5))[0]
    np.testing.assert_array_equal(a, b)


def test_sample_surface_equals_numpy_reference_bit_for_bit():
    from gem3d_bench.geometry.sampling import sample_surface_reference

    rng = np.random.default_rng(7)
    m = trimesh.creation.torus(major_radius=0.3, minor_radius=0.1, major_sections=30, minor_sections=15)
    v = np.concatenate([m.vertices, rng.normal(size=(3, 3))])
    n = len(m.vertices)
    # a zero-area face (repeated corner) and a collinear one: zero normals, never sampled
    f = np.concatenate([m.faces, [[n, n, n + 1], [n, n + 1, n + 1]]])
    f[5] = [f[5, 0], f[5, 0], f[5, 2]]
    mesh = trimesh.Trimesh(v, f, process=False)
    for k in (1, 17, 5000):
        got = sample_surface(mesh, k, np.random.default_rng(k))
        ref = sample_surface_reference(mesh, k, np.random.default_rng(k))
        for a, b in zip(got, ref):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
    pts, nrm, face = sample_surface(mesh, 5000, np.random.default_rng(1))
    assert not np.isin(face, [5, len(f) - 2, len(f) - 1]).any()  # zero area: zero probability
    with pytest.raises(ValueError, match="zero or non-finite surface area"):
        sample_surface(trimesh.Trimesh(v, [[0, 0, 1]], process=False), 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="mesh has no faces"):
        sample_surface(trimesh.Trimesh(v, np.zeros((0, 3), int), process=False), 3, np.random.default_rng(0))
