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
    """λ = 0.1 on the exact gradient with a fixed step is the overshoot the issue describes.

    Measured on the plain iteration (keep_inside=False): keeping points inside and re-centring them
    hides part of the overshoot, which is not what this test is about.
    """
    diag = np.linalg.norm(torus.extents)
    plain = M.extract_medial(torus, rng=np.random.default_rng(0), grad_scale=1.0, step_control=False,
                             num_samples=3000, keep_inside=False)
    init = M.extract_medial(torus, rng=np.random.default_rng(0), iterations=0, num_samples=3000, keep_inside=False)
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
    assert set(cols) == {"medial_points", "medial_radii", "medial_num_full", "medial_num_shallow",
                         "medial_envelope_miss"}
    assert ctx.row["medial_num_shallow"] == 0  # a capsule's surface is seen from its axis
    assert 0.0 <= ctx.row["medial_envelope_miss"] < 0.01  # ... and bounded by its own axis points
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


# -- keeping points inside (issue #12 item 2) -------------------------------------------------
def naive_iterations_inside(p, n, beta, q0, rc, *, k, sigma2, lam_eff, tau, iterations, growth, max_mult, tol):
    """The naive loop above plus the take-back rule, one point and one ray at a time."""
    q = [np.array(x) for x in q0]
    mult, crossed, gprev, active = [1.0] * len(q), [False] * len(q), [np.zeros(3) for _ in q], [True] * len(q)
    for _ in range(iterations):
        if not any(active):
            break
        for i in range(len(q)):
            if not active[i]:
                continue
            d2 = ((p - q[i]) ** 2).sum(axis=1)
            nb = np.argsort(d2, kind="stable")[:k]
            f, grad = M.kernel_sdf_grad(q[i][None], p[nb][None], n[nb][None], sigma2)
            grad = grad[0]
            if grad @ gprev[i] < 0:
                mult[i] *= 0.5
                crossed[i] = True
            elif not crossed[i] and mult[i] * growth <= max_mult:
                mult[i] *= growth
            s = lam_eff * mult[i]
            qn = q[i] - s * grad
            gprev[i] = grad
            if np.linalg.norm(qn - p[i]) > tau * beta[i]:
                active[i] = False
                continue
            step = qn - q[i]
            t, hit = rc.first_hit(q[i][None], step[None])
            if hit[0] and t[0] <= np.linalg.norm(step) * (1 + 1e-6) + 1e-7:  # the step crosses the surface
                mult[i] *= 0.5
                crossed[i] = True
                active[i] = (lam_eff * mult[i]) ** 2 * min(1.0, grad @ grad) >= tol * tol
                continue
            q[i] = qn
            if s * s * min(1.0, grad @ grad) < tol * tol:
                active[i] = False
    return np.array(q)


@pytest.fixture(scope="module")
def thin_slab():
    """A 0.8 × 0.8 plate 0.01 thick (the tray's proportions): its medial set is the mid-plane z = 0."""
    return trimesh.creation.box(extents=(0.8, 0.8, 0.01))


def test_take_back_matches_naive_loop(thin_slab):
    rng = np.random.default_rng(11)
    rc = make_raycaster(thin_slab)
    p, n, _ = sample_surface(thin_slab, 400, rng)
    beta, _ = M.shape_diameter(p, n, rc, rng=rng)
    q0 = p - 0.5 * beta[:, None] * n
    kw = dict(k=20, sigma2=0.002, tau=0.6, iterations=30, growth=1.5, max_mult=16.0, tol=1e-5)
    q, counts = M.medial_iterations(p, n, beta, q0, raycaster=rc, **kw)
    ref = naive_iterations_inside(p, n, beta, q0, rc, lam_eff=0.1 * M.GRAD_SCALE_RELEASED, **kw)
    np.testing.assert_allclose(q, ref, rtol=0, atol=1e-12)
    assert counts["backtracked"] > 0  # the take-back path was exercised
    assert (np.abs(q[:, 2]) < 0.005).all()  # nobody left the plate
    plain, _ = M.medial_iterations(p, n, beta, q0, **kw)
    assert (np.abs(plain[:, 2]) >= 0.005).sum() > 0.1 * len(p)  # ... which the plain iteration does


def test_thin_slab_points_stay_inside_on_the_mid_plane(thin_slab):
    h = 0.005
    res = M.extract_medial(thin_slab, rng=np.random.default_rng(0), num_points=None, num_samples=3000)
    q = res.points
    assert res.num_full == 3000 and res.info["dropped_outside"] == 0
    assert (np.abs(q[:, 2]) < h).all() and (np.abs(q[:, :2]) < 0.4).all()  # every point inside
    inner = (np.abs(q[:, :2]) < 0.4 - 0.02).all(axis=1)  # away from the rim, where the axis forks to the edges
    z = np.abs(q[inner, 2]) / h
    assert z.max() <= 0.5 and np.median(z) <= 0.25, (z.max(), np.median(z))
    plain = M.extract_medial(thin_slab, rng=np.random.default_rng(0), num_points=None, num_samples=3000,
                             keep_inside=False)
    assert plain.num_full < 0.85 * 3000  # without keep_inside a quarter of the plate's points is lost


def test_tray_keeps_its_points_inside(shared_data):
    import igl

    from gem3d_bench.geometry.normalize import apply, normalization

    m = trimesh.load(shared_data / "misc/cad/1002_tray_bottom.STL", force="mesh", process=True)
    c, s = normalization(m.vertices)
    tray = trimesh.Trimesh(apply(m.vertices, c, s), m.faces, process=False)  # 0.9% thick
    res = M.extract_medial(tray, rng=np.random.default_rng(0), num_points=None)
    assert res.num_full >= 0.99 * res.info["num_samples"]
    w = igl.winding_number(np.asarray(tray.vertices, dtype=np.float64), np.asarray(tray.faces, dtype=np.int64),
                           res.points)
    assert (w > 0.5).all()  # inside by the winding number, independent of the ray caster
    plain = M.extract_medial(tray, rng=np.random.default_rng(0), num_points=None, keep_inside=False)
    assert plain.num_full < 0.9 * plain.info["num_samples"]  # the loss the issue reports (27%)


def test_tube_wall_medial_surface_and_coverage():
    """A tube with a one-voxel wall (radii 0.046–0.05): points on the mid-surface r = 0.048, coverage ~ 1."""
    from gem3d_bench.geometry.medial_coverage import visibility_coverage

    tube = trimesh.creation.annulus(r_min=0.046, r_max=0.05, height=0.8, sections=256)
    rc = make_raycaster(tube)
    res = M.extract_medial(tube, rng=np.random.default_rng(0), raycaster=rc)
    assert res.num_full == 6000 and res.points.shape == (2048, 3)
    err = np.abs(np.linalg.norm(res.points[:, :2], axis=1) - 0.048)
    assert err.max() < 0.002 and np.median(err) < 0.0005  # inside the wall, near its middle
    dense = sample_surface(tube, 20000, np.random.default_rng(9))[0]
    assert visibility_coverage(dense, res.points, rc, 0.8 / 256) >= 0.995


# -- visibility coverage and the coverage selection ---------------------------------------------
@pytest.fixture(scope="module")
def two_balls():
    """Two disjoint spheres (radius 0.2 at x = ∓0.25): a point sees only its own sphere's surface."""
    return trimesh.util.concatenate([trimesh.creation.icosphere(3, radius=0.2).apply_translation([c, 0, 0])
                                     for c in (-0.25, 0.25)])


def naive_covered(x, medial, k, rc, tol):
    """Per sample: brute-force k nearest, one ray each."""
    out = []
    for xi in x:
        order = np.argsort(np.linalg.norm(medial - xi, axis=1), kind="stable")[:k]
        seen = False
        for j in order:
            t, hit = rc.first_hit(medial[j][None], (xi - medial[j])[None])
            seen |= bool(hit[0] and abs(t[0] - np.linalg.norm(xi - medial[j])) <= tol)
        out.append(seen)
    return np.array(out)


def test_coverage_matches_naive_reference(two_balls):
    from gem3d_bench.geometry import medial_coverage as C

    rng = np.random.default_rng(3)
    rc = make_raycaster(two_balls)
    x = sample_surface(two_balls, 300, rng)[0]
    # points in the left ball only: its samples are seen, the right ball's are not (the left surface is in between)
    med = [-0.25, 0, 0] + rng.uniform(-0.1, 0.1, (30, 3))
    for k in (1, 8):
        want = naive_covered(x, med, k, rc, 1 / 256)
        got, dk = C.covered(x, med, k, rc, 1 / 256)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got, C.visible_candidates(x, med, k, rc, 1 / 256)[1].any(axis=1))
        assert C.visibility_coverage(x, med, rc, 1 / 256, k=k) == pytest.approx(want.mean(), abs=1e-15)
        exact = np.sort(np.linalg.norm(x[:, None] - med[None], axis=2), axis=1)[:, k - 1]
        np.testing.assert_allclose(dk, exact)
        # the cheaper modes: the same answer; "bound" is exact where unseen and an upper bound elsewhere
        got_b, dk_b = C.covered(x, med, k, rc, 1 / 256, dist="bound")
        got_n, dk_n = C.covered(x, med, k, rc, 1 / 256, dist="none")
        np.testing.assert_array_equal(got_b, want)
        np.testing.assert_array_equal(got_n, want)
        assert np.isnan(dk_n).all()
        np.testing.assert_allclose(dk_b[~want], exact[~want])
        assert (dk_b[want] >= exact[want]).all()
        if k > 1:
            assert (dk_b[want] > exact[want] * 1.01).any()  # a bound, not the distance itself
    assert 0.4 < want.mean() < 0.6  # both outcomes occur
    with pytest.raises(ValueError, match="dist must be 'exact', 'bound' or 'none', got 'fast'"):
        C.covered(x, med, 8, rc, 1 / 256, dist="fast")


def test_select_for_coverage_adds_points_where_samples_are_unseen(two_balls):
    from gem3d_bench.geometry import medial_coverage as C

    rng = np.random.default_rng(4)
    rc = make_raycaster(two_balls)
    pts = np.concatenate([[-0.25, 0, 0] + rng.uniform(-0.1, 0.1, (200, 3)),
                          [0.25, 0, 0] + rng.uniform(-0.1, 0.1, (200, 3))])
    xs, xn, _ = sample_surface(two_balls, 4000, rng)
    fresh = sample_surface(two_balls, 4000, np.random.default_rng(5))[0]
    # a core of one point (in the left ball): the right ball's samples are unseen until points are added there
    chosen, counts = C.select_for_coverage(pts, xs, xn, rc, num_points=10, tol=1 / 256, start=0, budget=0.9)
    assert chosen.shape == (10, 3) and len(np.unique(chosen, axis=0)) == 10
    np.testing.assert_array_equal(chosen[0], pts[0])  # the FPS core comes first
    assert counts["core"] == 1 and counts["added_set"] + counts["added_chord"] + counts["filled"] == 9
    assert counts["added_set"] + counts["added_chord"] > 0 and (chosen[1:, 0] > 0).any()
    assert M.inside_mask(chosen, two_balls, rc).all()
    assert C.visibility_coverage(fresh, pts[:1], rc, 1 / 256) < 0.6
    assert C.visibility_coverage(fresh, chosen, rc, 1 / 256) >= 0.99
    with pytest.raises(ValueError, match="budget must be in \\[0, 1\\), got 1.0"):
        C.select_for_coverage(pts, xs, xn, rc, num_points=40, tol=1 / 256, start=0, budget=1.0)
    with pytest.raises(ValueError, match="num_points must be in \\[1, 400\\) for 400 points, got 400"):
        C.select_for_coverage(pts, xs, xn, rc, num_points=400, tol=1 / 256, start=0)


def test_greedy_cover_picks_new_coverage_only():
    from gem3d_bench.geometry.medial_coverage import _greedy_cover

    # samples 0..4; candidate 7 covers 0,1,2; candidate 3 covers 2,3; candidate 5 covers 1; candidate 9 covers 4
    cand = np.array([[7, 5], [7, 5], [7, 3], [3, 3], [9, 9]])
    valid = np.array([[1, 0], [1, 1], [1, 1], [1, 0], [1, 0]], dtype=bool)
    np.testing.assert_array_equal(_greedy_cover(cand, valid, 10), [7, 3, 9])  # 5 adds nothing after 7
    np.testing.assert_array_equal(_greedy_cover(cand, valid, 1), [7])
    assert len(_greedy_cover(cand, np.zeros_like(valid), 10)) == 0


# -- the released algorithm's reference in bench/ (kept from rotting) ----------------------------
@pytest.fixture(scope="module")
def released():
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "medial_released.py"
    spec = importlib.util.spec_from_file_location("medial_released", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


def test_released_reference_on_a_sphere(released):
    """Its points converge to the centre region of a sphere (the medial axis is the centre) and stay inside."""
    import igl

    ball = trimesh.creation.icosphere(1, radius=0.1)  # edges 0.062: subdivided once to 162 vertices
    res = released.released_medial(ball, rng=np.random.default_rng(0), num_points=64)
    assert res.num_init == 162 and res.info["iterations"] == 50
    assert 1 <= res.num_full <= res.num_unique <= res.num_init and len(res.points) == min(64, res.num_full)
    w = igl.winding_number(np.asarray(ball.vertices, dtype=np.float64), np.asarray(ball.faces, dtype=np.int64),
                           res.points)
    assert (w > 0.5).all()  # every kept point inside
    r = np.linalg.norm(res.points, axis=1)
    assert np.median(r) < 0.01  # most of them at the centre: rounding to 0.002 merged them
    assert res.info["upward_normals"] >= 1  # the +z pole vertex: the released rotation degenerates there


def test_released_helpers(released):
    rng = np.random.default_rng(1)
    t = M.random_directions(50, rng)
    t[0] = [0.0, 0.0, -1.0]
    rot = released.cone_rotations(t)
    # +z onto the target, rotations; the released 1e-8 in the denominator costs ~1e-5 near the antipode
    np.testing.assert_allclose(rot[1:] @ np.array([0.0, 0.0, 1.0]), t[1:], atol=1e-4)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", rot[1:], rot[1:]), np.broadcast_to(np.eye(3), (49, 3, 3)),
                               atol=1e-4)
    np.testing.assert_array_equal(rot[0], np.eye(3))  # the released formula's degenerate case
    # gradient through the weights only, against finite differences with the values held fixed
    q = rng.normal(scale=0.01, size=(5, 3))
    nb = q[:, None, :] + rng.normal(scale=0.003, size=(5, 20, 3))
    f = rng.normal(scale=0.01, size=(5, 20))

    def value(qq):
        d2 = ((qq[:, None, :] - nb) ** 2).sum(-1)
        w = np.exp(-d2 / 0.002)
        return (w * f).sum(1) / w.sum(1)

    g = released.weights_gradient(q, nb, f)
    for ax in range(3):
        e = np.zeros(3)
        e[ax] = 1e-7
        np.testing.assert_allclose(g[:, ax], (value(q + e) - value(q - e)) / 2e-7, rtol=1e-5, atol=1e-9)
    pts = rng.uniform(size=(200, 3))
    idx = released.farthest_points(pts, 20, np.random.default_rng(0))
    assert len(set(idx.tolist())) == 20


def fps_fill_reference(pool, chosen, m):
    """The FPS fill of medial_coverage._fps_continue as a numpy loop: m picks (int) from pool (P, 3) after chosen."""
    from pykdtree.kdtree import KDTree

    d, _ = KDTree(np.ascontiguousarray(chosen, dtype=np.float64)).query(pool, k=1)
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    out = []
    for _ in range(min(m, len(pool))):
        j = int(np.argmax(d))
        out.append(j)
        d = np.minimum(d, np.linalg.norm(pool - pool[j], axis=1))
        d[j] = -1.0
    return np.array(out)


def test_fps_continue_kernel_matches_numpy_loop():
    from gem3d_bench.geometry.medial_coverage import _fps_continue

    reference = fps_fill_reference
    rng = np.random.default_rng(5)
    for n, m in ((500, 100), (300, 300), (50, 80)):
        pool = rng.random((n, 3))
        pool[: n // 10] = pool[n // 10: 2 * (n // 10)]  # exact duplicates: ties
        chosen = rng.random((20, 3))
        assert np.array_equal(_fps_continue(pool, chosen, m), reference(pool, chosen, m))


@pytest.fixture(scope="module")
def box_under_plate():
    """A thick box whose top face lies 0.02 under a 0.01-thick plate: the face's 8 nearest medial points are
    the plate's, which cannot see it (the plate's own lower face is in the way); the box's are 0.15 deep."""
    box = trimesh.creation.box(extents=[0.6, 0.6, 0.3]).apply_translation([0, 0, -0.15])
    plate = trimesh.creation.box(extents=[0.6, 0.6, 0.01]).apply_translation([0, 0, 0.025])
    return trimesh.util.concatenate([box, plate])


def test_shallow_points_cover_a_face_no_medial_point_can(box_under_plate):
    rc = make_raycaster(box_under_plate)
    x = sample_surface(box_under_plate, 20000, np.random.default_rng(3))[0]
    tol = 0.6 / 256
    cov, info = {}, {}
    for shallow in (False, True):
        r = M.extract_medial(box_under_plate, num_samples=3000, num_points=512, rng=np.random.default_rng(0),
                             raycaster=rc, coverage_samples=20000, coverage_shallow=shallow)
        assert M.inside_mask(r.points, box_under_plate, rc).all()
        cov[shallow], info[shallow] = _coverage(x, r.points, rc, tol), r.info
    assert info[False]["selection_added_shallow"] == 0
    assert info[True]["selection_added_shallow"] > 10
    assert cov[False] < 0.93  # measured 0.894: the box's top face is unseen
    assert cov[True] > 0.99  # measured 0.996


def test_fill_keeps_the_coverage_picks(box_under_plate, monkeypatch):
    from gem3d_bench.geometry import medial_coverage as C

    rc = make_raycaster(box_under_plate)
    x = sample_surface(box_under_plate, 20000, np.random.default_rng(3))[0]
    orig = C.select_for_coverage
    cov = {}
    for repairs in (0, 4):
        monkeypatch.setattr(C, "select_for_coverage", lambda *a, _r=repairs, **k: orig(*a, repairs=_r, **k))
        r = M.extract_medial(box_under_plate, num_samples=3000, num_points=512, rng=np.random.default_rng(0),
                             raycaster=rc, coverage_samples=20000)
        assert len(r.points) == 512 and len(np.unique(r.points, axis=0)) == 512
        cov[repairs] = (_coverage(x, r.points, rc, 0.6 / 256), r.info["selection_fill_banned"])
    assert cov[0][1] == 0 and cov[4][1] > 0
    assert cov[4][0] > cov[0][0] + 0.003  # measured 0.9959 against 0.9901: the plain FPS fill undid picks


def _coverage(x, pts, rc, tol):
    from gem3d_bench.geometry.medial_coverage import visibility_coverage

    return visibility_coverage(x, pts, rc, tol)
