"""Medial extraction (GEM3D Algorithm 1): kernels against naive references, accuracy on analytic shapes."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from gem3d_bench.geometry import medial as M
from gem3d_bench.geometry.raycast import make_raycaster
from gem3d_bench.geometry.sampling import sample_surface


def rounded(centers, r, sub=4):
    """Convex hull of balls = Minkowski sum of a convex skeleton and a ball (its medial axis is the skeleton)."""
    s = trimesh.creation.icosphere(sub, radius=r)
    return trimesh.convex.convex_hull(np.concatenate([s.vertices + np.asarray(c) for c in centers]))


@pytest.fixture(scope="module")
def torus():
    return trimesh.creation.torus(major_radius=0.3, minor_radius=0.08, major_sections=192, minor_sections=48)


@pytest.fixture(scope="module")
def capsule():
    return rounded([[0, 0, -0.3], [0, 0, 0.3]], 0.1)


@pytest.fixture(scope="module")
def slab():
    return rounded([[sx * 0.3, sy * 0.3, 0] for sx in (-1, 1) for sy in (-1, 1)], 0.06)


def torus_axis_dist(q):
    return np.hypot(np.linalg.norm(q[:, :2], axis=1) - 0.3, q[:, 2])


def segment_dist(q):
    z = np.clip(q[:, 2], -0.3, 0.3)
    return np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2 + (q[:, 2] - z) ** 2)


def square_dist(q):
    c = np.clip(q[:, :2], -0.3, 0.3)
    return np.sqrt(((q[:, :2] - c) ** 2).sum(1) + q[:, 2] ** 2)


# -- directions -------------------------------------------------------------------------
def test_directions_unit_and_spread():
    for d in (M.fibonacci_directions(1000), M.random_directions(1000, np.random.default_rng(0))):
        assert d.shape == (1000, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
        assert np.abs(d.mean(axis=0)).max() < 0.1  # no hemisphere bias
    f = M.fibonacci_directions(500)
    # near-uniform: every direction of a fine random set has a Fibonacci direction within ~10°
    probe = M.random_directions(2000, np.random.default_rng(1))
    assert (probe @ f.T).max(axis=1).min() > np.cos(np.radians(10))
    c = M.cone_directions(50, 30.0)
    assert c[:, 2].min() >= np.cos(np.radians(30)) - 1e-12 and c[:, 2].max() <= 1.0
    with pytest.raises(ValueError, match="num must be >= 1, got 0"):
        M.fibonacci_directions(0)
    with pytest.raises(ValueError, match="cone_deg"):
        M.cone_directions(5, 0.0)


def test_frames_orthonormal():
    a = M.random_directions(200, np.random.default_rng(2))
    a[:3] = [[0, 0, 1], [0, 0, -1], [1, 0, 0]]
    t1, t2 = M._frames(a)
    for u, v in ((t1, t2), (t1, a), (t2, a)):
        np.testing.assert_allclose(np.einsum("ij,ij->i", u, v), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(t1, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", np.cross(t1, t2), a), 1.0, atol=1e-12)


# -- kernel SDF ---------------------------------------------------------------------------
def test_kernel_sdf_grad_matches_finite_differences():
    rng = np.random.default_rng(3)
    q = rng.normal(scale=0.05, size=(30, 3))
    nbr = q[:, None, :] + rng.normal(scale=0.05, size=(30, 20, 3))
    nrm = M.random_directions(600, rng).reshape(30, 20, 3)
    f, g = M.kernel_sdf_grad(q, nbr, nrm, 0.002)
    h = 1e-6
    for ax in range(3):
        e = np.zeros(3)
        e[ax] = h
        fp, _ = M.kernel_sdf_grad(q + e, nbr, nrm, 0.002)
        fm, _ = M.kernel_sdf_grad(q - e, nbr, nrm, 0.002)
        np.testing.assert_allclose(g[:, ax], (fp - fm) / (2 * h), rtol=1e-5, atol=1e-7)


def test_kernel_sdf_on_a_plane_is_the_signed_distance():
    rng = np.random.default_rng(4)
    pts = np.c_[rng.uniform(-0.1, 0.1, (1, 20, 2)).reshape(20, 2), np.zeros(20)][None]
    nrm = np.broadcast_to([0.0, 0.0, 1.0], pts.shape)
    f, g = M.kernel_sdf_grad(np.array([[0.01, -0.02, -0.037]]), pts, nrm, 0.002)
    np.testing.assert_allclose(f, [-0.037], atol=1e-15)
    np.testing.assert_allclose(g, [[0, 0, 1]], atol=1e-12)


# -- naive reference of the iterative phase ------------------------------------------------
def naive_iterations(p, n, beta, q0, *, k, sigma2, lam_eff, tau, iterations, growth, max_mult, tol):
    """Per-point loop: brute-force k-NN, chain-rule gradient, same step control."""
    q = [np.array(x) for x in q0]
    mult = [1.0] * len(q)
    crossed = [False] * len(q)
    gprev = [np.zeros(3) for _ in q]
    active = [True] * len(q)
    for _ in range(iterations):
        if not any(active):
            break
        for i in range(len(q)):
            if not active[i]:
                continue
            d2 = ((p - q[i]) ** 2).sum(axis=1)
            nb = np.argsort(d2, kind="stable")[:k]
            alpha = [np.exp(-(d2[j] - d2[nb[0]]) / sigma2) for j in nb]
            w = np.array(alpha) / sum(alpha)
            d = [q[i] - p[j] for j in nb]
            fj = [float(d[t] @ n[j]) for t, j in enumerate(nb)]
            dbar = sum(w[t] * d[t] for t in range(k))
            grad = np.zeros(3)
            for t, j in enumerate(nb):
                grad_w = w[t] * (-2.0 / sigma2) * (d[t] - dbar)
                grad += w[t] * n[j] + fj[t] * grad_w
            if grad @ gprev[i] < 0:
                mult[i] *= 0.5
                crossed[i] = True
            elif not crossed[i] and mult[i] * growth <= max_mult:
                mult[i] *= growth
            s = lam_eff * mult[i]
            qn = q[i] - s * grad
            gprev[i] = grad
            if np.linalg.norm(qn - p[i]) <= tau * beta[i]:
                q[i] = qn
                if s * s * min(1.0, grad @ grad) < tol * tol:
                    active[i] = False
            else:
                active[i] = False
    return np.array(q)


@pytest.mark.parametrize("candidates", [20, 48])
def test_iterations_match_naive_loop(capsule, candidates):
    rng = np.random.default_rng(5)
    p, n, _ = sample_surface(capsule, 300, rng)
    beta, _ = M.shape_diameter(p, n, make_raycaster(capsule), rng=rng)
    q0 = p - 0.5 * beta[:, None] * n
    kw = dict(k=20, sigma2=0.002, tau=0.6, iterations=30, growth=1.5, max_mult=16.0, tol=1e-5)
    q, counts = M.medial_iterations(p, n, beta, q0, candidates=candidates, **kw)
    ref = naive_iterations(p, n, beta, q0, lam_eff=0.1 * M.GRAD_SCALE_RELEASED, **kw)
    np.testing.assert_allclose(q, ref, rtol=0, atol=1e-12)
    assert np.abs(q - q0).max() > 1e-4  # the points did move
    if candidates == 20:
        assert counts["requeries"] > 0  # the re-query path was exercised


def test_iterations_validate_inputs():
    p = np.zeros((10, 3))
    with pytest.raises(ValueError, match="need at least k = 20 surface samples, got 10"):
        M.medial_iterations(p, p, np.ones(10), p)
    with pytest.raises(ValueError, match=r"q0 must have shape \(10, 3\), got \(9, 3\)"):
        M.medial_iterations(p, p, np.ones(10), p[:9])


# -- analytic shapes ----------------------------------------------------------------------
def max_gap_sorted(values, lo, hi):
    v = np.sort(np.clip(values, lo, hi))
    return max(np.diff(np.r_[lo, v, hi]).max(), 0.0)


@pytest.fixture(scope="module")
def medial_results(torus, capsule, slab):
    out = {}
    for name, mesh in (("torus", torus), ("capsule", capsule), ("slab", slab)):
        out[name] = M.extract_medial(mesh, rng=np.random.default_rng(0))
    return out


@pytest.mark.parametrize("name,radius", [("torus", 0.08), ("capsule", 0.1), ("slab", 0.06)])
def test_medial_accuracy_on_analytic_shapes(name, radius, medial_results, torus, capsule, slab):
    mesh = {"torus": torus, "capsule": capsule, "slab": slab}[name]
    dist_fn = {"torus": torus_axis_dist, "capsule": segment_dist, "slab": square_dist}[name]
    res = medial_results[name]
    diag = np.linalg.norm(mesh.extents)
    assert res.points.shape == (2048, 3) and res.radii.shape == (2048,)
    assert res.num_full >= 5000  # few points lost outside
    err = dist_fn(res.points)
    assert err.mean() <= 0.01 * diag, err.mean() / diag
    assert np.percentile(err, 99) <= 0.02 * diag
    # radius = distance to the surface = the offset radius on the axis
    assert abs(np.median(res.radii) - radius) < 0.03 * radius


def test_medial_covers_the_torus_circle(medial_results):
    ang = np.arctan2(medial_results["torus"].points[:, 1], medial_results["torus"].points[:, 0])
    a = np.sort(ang)
    gap = np.max(np.r_[np.diff(a), a[0] + 2 * np.pi - a[-1]])
    assert gap / (2 * np.pi) <= 0.03


def test_medial_covers_the_capsule_segment(medial_results):
    z = medial_results["capsule"].points[:, 2]
    assert max_gap_sorted(z, -0.3, 0.3) <= 0.03 * 0.6


def test_medial_covers_the_slab_square(medial_results):
    from scipy.spatial import cKDTree

    xy = medial_results["slab"].points[:, :2]
    g = np.stack(np.meshgrid(np.linspace(-0.3, 0.3, 61), np.linspace(-0.3, 0.3, 61)), -1).reshape(-1, 2)
    hole, _ = cKDTree(xy).query(g)
    assert hole.max() <= 0.03 * 0.6


def test_plain_lambda_overshoots_and_scaled_step_does_not(torus, medial_results):
    """λ = 0.1 on the exact gradient with a fixed step is the overshoot the issue describes."""
    diag = np.linalg.norm(torus.extents)
    plain = M.extract_medial(torus, rng=np.random.default_rng(0), grad_scale=1.0, step_control=False,
                             num_samples=3000)
    init = M.extract_medial(torus, rng=np.random.default_rng(0), iterations=0, num_samples=3000)
    e_plain = torus_axis_dist(plain.points).mean() / diag
    e_init = torus_axis_dist(init.points).mean() / diag
    e_ours = torus_axis_dist(medial_results["torus"].points).mean() / diag
    assert e_plain > 0.01 and e_plain > 3 * e_init  # plain λ: far worse than its own initialisation
    assert e_ours < 0.2 * e_init  # the calibrated iterations improve on the initialisation


def test_extract_medial_is_deterministic_and_validates(capsule):
    a = M.extract_medial(capsule, rng=np.random.default_rng(7), num_samples=800, num_points=100)
    b = M.extract_medial(capsule, rng=np.random.default_rng(7), num_samples=800, num_points=100)
    np.testing.assert_array_equal(a.points, b.points)
    assert a.points.shape == (100, 3) and a.num_full <= 800
    full = M.extract_medial(capsule, rng=np.random.default_rng(7), num_samples=800, num_points=None)
    assert len(full.points) == full.num_full
    with pytest.raises(ValueError, match="rng must be a numpy.random.Generator, got int"):
        M.extract_medial(capsule, rng=0)
    with pytest.raises(ValueError, match="num_samples must be > k = 20, got 5"):
        M.extract_medial(capsule, rng=np.random.default_rng(0), num_samples=5)


def test_inside_mask_and_surface_distance():
    sphere = trimesh.creation.icosphere(4, radius=0.3)
    pts = np.array([[0, 0, 0], [0.1, 0.1, 0.1], [0.29, 0, 0], [0.31, 0, 0], [0.5, 0.5, 0.5], [0, -0.25, 0]])
    inside = M.inside_mask(pts, sphere, make_raycaster(sphere))
    np.testing.assert_array_equal(inside, [True, True, True, False, False, True])
    d = M.surface_distance(pts, sphere)
    np.testing.assert_allclose(d, np.abs(0.3 - np.linalg.norm(pts, axis=1)), atol=5e-4)  # facet sagitta
    import igl

    d2, _, _ = igl.point_mesh_squared_distance(pts.astype(float), sphere.vertices, sphere.faces.astype(np.int64))
    np.testing.assert_allclose(d, np.sqrt(d2), atol=2e-6)  # exact on the mesh (float32 in open3d)


def test_surface_distance_fallback_without_open3d(monkeypatch):
    import sys

    sphere = trimesh.creation.icosphere(3, radius=0.3)
    pts = np.array([[0.0, 0, 0], [0.1, 0.2, 0.0], [0.4, 0, 0]])
    want = M.surface_distance(pts, sphere)
    monkeypatch.setitem(sys.modules, "open3d", None)  # import open3d -> ImportError
    np.testing.assert_allclose(M.surface_distance(pts, sphere), want, atol=2e-6)


def test_shape_diameter_of_a_slab_matches_the_chord_mean(slab):
    """Rays from the flat faces: β = mean over the cone of 2h / cos θ (uniform in solid angle)."""
    rng = np.random.default_rng(8)
    p, n, _ = sample_surface(slab, 2000, rng)
    flat = (np.abs(n[:, 2]) > 0.999) & (np.abs(p[:, :2]).max(axis=1) < 0.1)
    beta, miss = M.shape_diameter(p[flat], n[flat], make_raycaster(slab), rng=rng)
    c = np.cos(np.radians(30))
    expected = 0.12 * np.log(1 / c) / (1 - c)  # mean of 2h/z for z uniform in [cos 30°, 1]
    assert miss == 0.0
    np.testing.assert_allclose(beta, expected, rtol=2e-3)
    with pytest.raises(ValueError, match=r"normals must have the shape of points \(3, 3\), got \(2, 3\)"):
        M.shape_diameter(np.zeros((3, 3)), np.zeros((2, 3)), None, rng=rng)


# -- stage ----------------------------------------------------------------------------------
def test_medial_stage_writes_columns(capsule):
    from gem3d_bench.pipelines.stage import ShapeContext, ShapeSource, StageError
    from gem3d_bench.pipelines.stages import medial as stage

    cfg = stage.MedialConfig(num_points=256, num_samples=1500)
    ctx = ShapeContext(source=ShapeSource("a/b", "procedural", "x"), seed=0, mesh=capsule)
    stage.run(ctx, cfg)
    cols = {c.name: c for c in stage.columns(cfg)}
    assert set(cols) == {"medial_points", "medial_radii", "medial_num_full"}
    for name in ("medial_points", "medial_radii"):
        cols[name].check(ctx.row[name])
        assert ctx.row[name].dtype == np.float32
    assert 256 <= ctx.row["medial_num_full"] <= 1500
    assert segment_dist(ctx.row["medial_points"]).mean() < 0.005
    ctx2 = ShapeContext(source=ShapeSource("a/b", "procedural", "x"), seed=0, mesh=capsule)
    stage.run(ctx2, cfg)
    np.testing.assert_array_equal(ctx.row["medial_points"], ctx2.row["medial_points"])
    # padding when the converged set is smaller than num_points
    small = stage.MedialConfig(num_points=2048, num_samples=500, min_points=64)
    ctx3 = ShapeContext(source=ShapeSource("a/b", "procedural", "x"), seed=0, mesh=capsule)
    stage.run(ctx3, small)
    assert ctx3.row["medial_points"].shape == (2048, 3) and ctx3.row["medial_num_full"] <= 500
    with pytest.raises(StageError, match="medial needs a mesh"):
        stage.run(ShapeContext(source=ShapeSource("a/b", "procedural", "x"), seed=0), cfg)
    with pytest.raises(ValueError, match="backend must be auto, embree or open3d, got 'x'"):
        stage.MedialConfig(backend="x")
