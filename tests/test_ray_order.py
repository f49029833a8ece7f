"""Issue #24, seconds per shape: rays traced in a coherent (Morton) order, raypairs' compiled patch rays and the
counting-sort quantile, each against the previous path kept in the package (bit for bit)."""
import numpy as np
import pytest
import trimesh

import gem3d_bench.geometry.raycast as grc
from gem3d_bench.geometry import medial as M
from gem3d_bench.geometry.raycast import available_backends, make_raycaster, ray_order
from gem3d_bench.geometry.sampling import sample_surface
from gem3d_bench.pipelines.stage import ShapeContext, ShapeSource
from gem3d_bench.pipelines.stages import raypairs as RP
from gem3d_bench.pipelines.stages import rayclamp as RC

BACKENDS = available_backends()


@pytest.fixture(scope="module")
def torus():
    return trimesh.creation.torus(0.3, 0.08, major_sections=48, minor_sections=16)


def ring(rng, n=40):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([0.3 * np.cos(a), 0.3 * np.sin(a), np.zeros(n)], axis=1) + rng.uniform(-0.03, 0.03, (n, 3))


def test_ray_order_is_a_grouped_morton_permutation(monkeypatch):
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (3000, 3))
    order = ray_order(p, per=4)
    assert order.shape == (12000,) and np.array_equal(np.sort(order), np.arange(12000))
    g = order.reshape(-1, 4)
    assert np.array_equal(g - g[:, :1], np.broadcast_to(np.arange(4), g.shape))  # a group's rays stay together
    # consecutive groups are near each other along the curve: much nearer than in random order
    pts = p[g[:, 0] // 4]
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).mean() < 0.2 * np.linalg.norm(np.diff(p, axis=0), axis=1).mean()
    assert np.array_equal(grc.point_order(p, per=4), order[::4] // 4)  # the points' order alone
    assert ray_order(p[:100], per=4) is None  # 400 rays < ORDER_MIN: input order
    assert grc.point_order(p[:100], per=4) is None
    monkeypatch.setattr(grc, "COHERENT_RAYS", False)
    assert ray_order(p, per=4) is None and grc.point_order(p, per=4) is None
    with pytest.raises(ValueError, match=r"points must have shape \(M, 3\), got \(5, 2\)"):
        ray_order(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="per must be >= 1, got 0"):
        ray_order(p, per=0)


def test_morton_kernel_equals_a_plain_sort_of_the_codes():
    """The compiled radix sort against the codes written out bit by bit and a stable argsort (ties: input order)."""
    rng = np.random.default_rng(7)
    p = np.concatenate([rng.uniform(-2, 3, (600, 3)), np.repeat(rng.uniform(-2, 3, (20, 3)), 5, axis=0)])
    lo = p.min(axis=0)
    scale = 1024.0 / (p.max(axis=0) - lo).max()
    codes = []
    for row in p:
        q = [min(max(int((row[a] - lo[a]) * scale), 0), 1023) for a in range(3)]
        codes.append(sum(((q[a] >> b) & 1) << (3 * b + a) for b in range(10) for a in range(3)))
    np.testing.assert_array_equal(grc._morton_perm(p), np.argsort(np.array(codes), kind="stable"))


@pytest.mark.parametrize("backend", BACKENDS)
def test_first_hit_in_any_order_equals_input_order(torus, backend):
    rc = make_raycaster(torus, backend, nthreads=1)
    rng = np.random.default_rng(1)
    o = rng.uniform(-0.5, 0.5, (5000, 3))
    d = rng.normal(size=(5000, 3))
    ends = rng.uniform(0.05, 1.0, 5000)
    perm = rng.permutation(5000)
    for kw in ({}, {"max_distance": ends}, {"return_index": True}, {"max_distance": ends, "return_index": True}):
        a = rc.first_hit(o, d, **kw)
        b = rc.first_hit(o, d, order=perm, **kw)
        c = rc.first_hit(o, d, order=ray_order(o), **kw)
        assert 0.05 < a[1].mean() < 0.95  # hits and misses both occur
        for x, y, z in zip(a, b, c):
            np.testing.assert_array_equal(x, y)
            np.testing.assert_array_equal(x, z)
    with pytest.raises(ValueError, match=r"order must be a permutation of range\(5000\), got int64 array of shape \(4999,\)"):
        rc.first_hit(o, d, order=perm[:-1])
    dup = perm.copy()
    dup[0] = dup[1]
    with pytest.raises(ValueError, match=r"order must be a permutation of range\(5000\)"):
        rc.first_hit(o, d, order=dup)
    with pytest.raises(ValueError, match=r"got float64 array of shape \(5000,\)"):
        rc.first_hit(o, d, order=perm.astype(float))


@pytest.mark.parametrize("backend", BACKENDS)
def test_first_hit_prepared_equals_first_hit(torus, backend):
    rc = make_raycaster(torus, backend, nthreads=1)
    rng = np.random.default_rng(2)
    o = rng.uniform(-0.5, 0.5, (3000, 3))
    d = rng.normal(size=(3000, 3))
    want = rc.first_hit(o, d)[0]
    got = rc.first_hit_prepared(o.astype(np.float32), grc._unit_directions(d))
    np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match=r"must both be \(N, 3\) float32, got float64 \(3000, 3\)"):
        rc.first_hit_prepared(o, grc._unit_directions(d))


def test_grouped_quantile_equals_the_lexsort_reference():
    rng = np.random.default_rng(3)
    for trial in range(30):
        n = int(rng.integers(1, 200))
        r = int(rng.integers(0, 3000))
        owner = rng.integers(0, n, r)
        values = np.round(rng.random(r), int(rng.integers(1, 4)))  # rounded: many ties
        values[rng.random(r) < 0.05] = np.inf  # misses are left out
        q = [0.0, 0.99, 0.5, 1.0, float(rng.random())][trial % 5]
        got = RC.grouped_quantile(owner, values, n, q)
        want = RC.grouped_quantile_reference(owner, values, n, q)
        np.testing.assert_array_equal(got, want)  # bit for bit, NaN for the empty groups included
    # hand case: group 0 = {1, 2, 3, 4} -> 0.99-quantile 3 + 0.97 * 1; group 1 empty; group 2 = {5}
    got = RC.grouped_quantile([0, 0, 2, 0, 0, 1], [4.0, 1.0, 5.0, 3.0, 2.0, np.inf], 3, 0.99)
    assert got[0] == 3.0 + (4.0 - 3.0) * (0.99 * 3 - 2) and np.isnan(got[1]) and got[2] == 5.0
    with pytest.raises(ValueError, match=r"owner must lie in \[0, 3\), got range \[0, 3\]"):
        RC.grouped_quantile([0, 3], [1.0, 2.0], 3, 0.5)
    with pytest.raises(ValueError, match=r"must both have shape \(R,\), got \(2,\) and \(3,\)"):
        RC.grouped_quantile([0, 1], [1.0, 2.0, 3.0], 3, 0.5)


@pytest.mark.parametrize("coherent", [True, False])
def test_patch_casts_equal_the_numpy_path(torus, monkeypatch, coherent):
    monkeypatch.setattr(grc, "COHERENT_RAYS", coherent)
    rng = np.random.default_rng(4)
    rc = make_raycaster(torus, nthreads=1)
    s = ring(rng)
    x = sample_surface(torus, 3000, rng)[0]
    x[7] = s[3]  # a zero-length ray: no direction, t = inf
    idx, t, length = RC.patch_casts(x, s, rc, 8)
    idx0, o0, v0, t0 = RP.nearest_rays(x, s, rc, 8)
    np.testing.assert_array_equal(idx, idx0)
    np.testing.assert_array_equal(t, t0)
    np.testing.assert_array_equal(length, np.linalg.norm(v0, axis=2))
    assert length[7, 0] == 0 and t[7, 0] == np.inf and np.isfinite(t).mean() > 0.99
    with pytest.raises(ValueError, match=r"samples must be \(S, 3\) and medial \(n >= 1, 3\), got \(3000, 3\) and \(0, 3\)"):
        RC.patch_casts(x, np.zeros((0, 3)), rc, 8)


def test_raypairs_fast_path_equals_the_reference_row(torus, monkeypatch):
    """The stage's row with the compiled, Morton-ordered patch rays against the numpy, input-order path."""
    rng = np.random.default_rng(5)
    med = ring(rng)
    dense = sample_surface(torus, 3000, rng)[0]
    cfg = RP.RaypairsConfig(num_samples=3000, num_pairs=5000, coverage_samples=3000, clamp_samples=3000)
    monkeypatch.setattr(grc, "ORDER_MIN", 64)  # the small test shape is reordered too
    rows = {}
    for fast in (True, False):
        monkeypatch.setattr(RP, "FAST_PATCH_RAYS", fast)
        monkeypatch.setattr(grc, "COHERENT_RAYS", fast)
        ctx = ShapeContext(source=ShapeSource("t/torus", "procedural", "x"), seed=0, mesh=torus)
        ctx.data["medial_points"] = med
        ctx.row["medial_num_full"] = len(med)
        ctx.data["dense_sample"] = (dense, np.zeros_like(dense))
        RP.run(ctx, cfg)
        rows[fast] = ctx.row
    a, b = rows[True], rows[False]
    assert a["ray_pair_count"] == b["ray_pair_count"] > 0
    assert a["visibility_coverage"] == b["visibility_coverage"] > 0.5
    for name in ("ray_pair_medial", "ray_pair_points", "ray_clamp"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert np.isfinite(a["ray_clamp"]).sum() > len(med) // 2


def test_medial_points_do_not_depend_on_the_ray_order(torus, monkeypatch):
    """extract_medial (shape diameter, coverage selection) and the envelope estimate's bound radii traced in
    Morton order give the input order's results bit for bit."""
    from gem3d_bench.geometry.medial_envelope import true_bound_radii

    monkeypatch.setattr(grc, "ORDER_MIN", 64)
    out = {}
    for coherent in (True, False):
        monkeypatch.setattr(grc, "COHERENT_RAYS", coherent)
        rc = make_raycaster(torus, nthreads=1)
        res = M.extract_medial(torus, rng=np.random.default_rng(6), raycaster=rc, num_samples=1200, num_points=300,
                               coverage_samples=6000)
        out[coherent] = res, true_bound_radii(res.points, rc)
    (a, ra), (b, rb) = out[True], out[False]
    assert a.points.shape == (300, 3) and a.info["selection_rounds"] >= 0
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.radii, b.radii)
    np.testing.assert_array_equal(ra, rb)
    assert (ra > 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_fused_ray_preparation_equals_the_numpy_path(torus, backend, monkeypatch):
    # issue #24, third round: first_hit's compiled preparation (FUSED_RAY_PREP) against the numpy path
    rc = make_raycaster(torus, backend, nthreads=1)
    rng = np.random.default_rng(4)
    o = rng.uniform(-0.5, 0.5, (6000, 3))
    d = rng.normal(size=(6000, 3)) * rng.uniform(1e-3, 1e3, (6000, 1))  # unnormalised, of any length
    ends = rng.uniform(0.05, 1.0, 6000)
    perm = rng.permutation(6000)
    cases = [(o, d, {}), (o, d, {"max_distance": ends, "return_index": True, "order": perm}),
             (o.astype(np.float32), d.astype(np.float32), {"order": ray_order(o)}),
             (np.broadcast_to(o[:1], o.shape), d[:, ::-1], {"max_distance": ends}),  # non-contiguous inputs
             (o[:0], d[:0], {"max_distance": ends[:0], "order": perm[:0]})]
    for oo, dd, kw in cases:
        got = rc.first_hit(oo, dd, **kw)
        monkeypatch.setattr(grc, "FUSED_RAY_PREP", False)
        want = rc.first_hit(oo, dd, **kw)
        monkeypatch.setattr(grc, "FUSED_RAY_PREP", True)
        assert len(got) == len(want)
        for x, y in zip(got, want):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
    # the same errors, in the same precedence (directions, origins, ends, order)
    bad_o, bad_d, bad_t, bad_p = o.copy(), d.copy(), ends.copy(), perm.copy()
    bad_o[5, 1] = 1e39  # finite in float64, inf in float32
    bad_d[7] = 0.0
    bad_t[9] = np.nan
    bad_p[0] = bad_p[1]
    for args, kw, msg in [((o, bad_d), {"max_distance": bad_t, "order": bad_p}, "directions must be finite and non-zero"),
                          ((bad_o, d), {"max_distance": bad_t, "order": bad_p}, "origins contain NaN or inf"),
                          ((o, d), {"max_distance": bad_t, "order": bad_p}, r"max_distance must be > 0 \(and not NaN\)"),
                          ((o, d), {"order": bad_p}, r"order must be a permutation of range\(6000\), got int64 array"),
                          ((o, d), {"order": perm + 1}, r"order must be a permutation of range\(6000\)"),
                          ((o, d[:10]), {}, r"directions must have the shape of origins \(6000, 3\), got \(10, 3\)"),
                          ((o, d), {"max_distance": ends[:5]}, r"max_distance must have shape \(6000,\)")]:
        for fused in (True, False):
            monkeypatch.setattr(grc, "FUSED_RAY_PREP", fused)
            with pytest.raises(ValueError, match=msg), np.errstate(over="ignore"):  # 1e39 to float32
                rc.first_hit(*args, **kw)
