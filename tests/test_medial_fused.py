"""Issue #24, fourth round: the medial and raypairs stages' compiled ray builders and searches against the paths
they replace (kept behind switches as the references), bit for bit; each also against a plain reference."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

import gem3d_bench.geometry.extent as gex
import gem3d_bench.geometry.medial as gm
import gem3d_bench.geometry.medial_coverage as gmc
import gem3d_bench.geometry.medial_envelope as gme
import gem3d_bench.geometry.raycast as grc
import gem3d_bench.geometry.sampling as gsm
import gem3d_bench.pipelines.stages.rayclamp as rcl
import gem3d_bench.pipelines.stages.raypairs as srp
from gem3d_bench.geometry.bound_search import smallest_bound_sets
from gem3d_bench.geometry.raycast import make_raycaster
from test_medial import fps_fill_reference

SWITCHES = ((gme, "FAST_BOUNDS"), (gm, "FUSED_DIAMETER_RAYS"), (gmc, "FUSED_SEES"), (gmc, "BUCKET_FILL"),
            (gsm, "TABLE_SEARCH"), (rcl, "TOP_QUANTILE"), (srp, "FUSED_AGREE"), (gex, "FAST_EXTENT"))


def both(monkeypatch, fn, switches=SWITCHES):
    """fn() with the switches on (the package as it is) and off (the previous path)."""
    out = []
    for on in (True, False):
        for mod, name in switches:
            monkeypatch.setattr(mod, name, on)
        out.append(fn())
    return out


@pytest.fixture(scope="module")
def torus():
    return trimesh.creation.torus(major_radius=0.3, minor_radius=0.08, major_sections=96, minor_sections=32)


@pytest.fixture(scope="module")
def samples(torus):
    p, n, _ = gsm.sample_surface(torus, 3000, np.random.default_rng(3))
    return p, n


def inside_points(p, n, depth, m, seed):
    rng = np.random.default_rng(seed)
    i = rng.choice(len(p), m, replace=False)
    return p[i] - depth * n[i]


# ---- bound search (geometry/bound_search.py) ----

def test_bound_sets_are_the_exact_smallest_bounds():
    rng = np.random.default_rng(0)
    for n, scale in ((5, 0.1), (200, 0.05), (2048, 0.3), (700, 0.0)):
        s = rng.random((n, 3))
        r = rng.random(n) * scale
        x = rng.random((400, 3))
        idx, tie = smallest_bound_sets(x, s, r, 3)
        _, ref = gme.smallest_bounds_reference(x, s, r, 3)
        assert not tie.any()
        assert np.array_equal(np.sort(idx, axis=1), np.sort(ref, axis=1))
        b = np.linalg.norm(x[:, None] - s[idx], axis=2) - r[idx]
        assert np.all(np.diff(b, axis=1) >= 0)  # ascending bound
    # fewer medial points than k: all of them, never a tie
    idx, tie = smallest_bound_sets(rng.random((10, 3)), rng.random((2, 3)), np.zeros(2), 3)
    assert idx.shape == (10, 2) and not tie.any()


def test_bound_sets_flag_ties_and_envelope_gap_answers_them_with_the_kd_search():
    g = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3) / 6
    x = g[::5] + 1 / 12  # the centre of a grid cell: 8 medial points at the same distance
    idx, tie = smallest_bound_sets(x, g, np.zeros(len(g)), 3)
    assert tie.all()
    rng = np.random.default_rng(1)
    idx, tie = smallest_bound_sets(x + rng.normal(0, 0.01, x.shape), g, np.zeros(len(g)), 3)
    assert not tie.all()


def test_bound_sets_validate():
    with pytest.raises(ValueError, match=r"points must have shape \(S, 3\), got \(4, 2\)"):
        smallest_bound_sets(np.zeros((4, 2)), np.zeros((2, 3)), np.zeros(2))
    with pytest.raises(ValueError, match=r"medial must have shape \(N, 3\) with N > 0, got \(0, 3\)"):
        smallest_bound_sets(np.zeros((4, 3)), np.zeros((0, 3)), np.zeros(0))
    with pytest.raises(ValueError, match=r"bounds must have shape \(2,\) \(one per medial point\), got \(3,\)"):
        smallest_bound_sets(np.zeros((4, 3)), np.zeros((2, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="must be finite"):
        smallest_bound_sets(np.full((4, 3), np.nan), np.zeros((2, 3)), np.zeros(2))


def test_envelope_gap_and_bound_radii_are_the_previous_ones(torus, samples, monkeypatch):
    p, n = samples
    rc = make_raycaster(torus)
    med = inside_points(p, n, 0.04, 300, 0)
    x = p[::3]
    r_new, r_old = both(monkeypatch, lambda: gme.true_bound_radii(med, rc))
    assert np.array_equal(r_new, r_old)
    g_new, g_old = both(monkeypatch, lambda: gme.envelope_gap(x, med, r_new, rc))
    assert np.array_equal(g_new, g_old) and (g_new > 0).any()
    # ties at the third candidate (repeated points) are decided by smallest_bounds
    med2 = np.concatenate([med, med[:50]])
    r2 = np.concatenate([r_new, r_new[:50]])
    g_new, g_old = both(monkeypatch, lambda: gme.envelope_gap(x, med2, r2, rc))
    assert np.array_equal(g_new, g_old)
    np.testing.assert_allclose(g_new[:200], gme.envelope_gap_reference(x[:200], med2, r2, rc), atol=1e-6)


# ---- ray builders (geometry/ray_build.py) ----

@pytest.mark.parametrize("coherent", [True, False])
def test_shape_diameter_is_the_previous_one(torus, samples, monkeypatch, coherent):
    monkeypatch.setattr(grc, "COHERENT_RAYS", coherent)
    p, n = samples
    rc = make_raycaster(torus)
    new, old = both(monkeypatch, lambda: gm.shape_diameter(p, n, rc, rng=np.random.default_rng(5)))
    assert np.array_equal(new[0], old[0]) and new[1] == old[1]
    np.testing.assert_allclose(np.median(new[0]), 0.16, atol=0.02)  # a torus tube 0.16 across


def test_shape_diameter_rejects_what_the_previous_path_rejects(torus, samples, monkeypatch):
    p, n = samples
    rc = make_raycaster(torus)
    bad = p.copy()
    bad[7] = np.nan
    for on in (True, False):
        monkeypatch.setattr(gm, "FUSED_DIAMETER_RAYS", on)
        with pytest.raises(ValueError, match="origins contain NaN or inf"):
            gm.shape_diameter(bad, n, rc, rng=np.random.default_rng(5))


@pytest.mark.parametrize("coherent", [True, False])
def test_sees_is_the_previous_one(torus, samples, monkeypatch, coherent):
    monkeypatch.setattr(grc, "COHERENT_RAYS", coherent)
    p, n = samples
    rc = make_raycaster(torus)
    s = inside_points(p, n, 0.05, 3000, 1)
    x = p[np.random.default_rng(2).permutation(len(p))]
    o = np.concatenate([s, s[:10], s])
    t = np.concatenate([x, s[:10], p])  # zero-length rows: not seen
    new, old = both(monkeypatch, lambda: gmc.sees(o, t, rc, 1 / 256))
    assert np.array_equal(new, old)
    assert not new[3000:3010].any() and 0.05 < new.mean() < 0.95
    # a NaN target: not seen on both paths (the numpy path leaves the row out); an infinite origin: both raise
    t2 = t.copy()
    t2[5] = np.nan
    new, old = both(monkeypatch, lambda: gmc.sees(o, t2, rc, 1 / 256))
    assert np.array_equal(new, old) and not new[5]
    o2 = o.copy()
    o2[3] = np.inf
    for on in (True, False):
        monkeypatch.setattr(gmc, "FUSED_SEES", on)
        with pytest.raises(ValueError, match="directions must be finite and non-zero"):
            gmc.sees(o2, t, rc, 1 / 256)


def test_first_hit_prepared_ends_are_first_hits_max_distance(torus, samples):
    p, n = samples
    rc = make_raycaster(torus)
    o = inside_points(p, n, 0.03, 500, 4)
    d = p[:500] - o
    ends = np.linalg.norm(d, axis=1) * np.random.default_rng(0).uniform(0.5, 1.5, 500)
    want, _ = rc.first_hit(o, d, max_distance=ends)
    got = rc.first_hit_prepared(o.astype(np.float32), grc._unit_directions(d), ends.astype(np.float32))
    assert np.array_equal(got, want) and np.isinf(want).any() and np.isfinite(want).any()
    with pytest.raises(ValueError, match=r"ends must be \(500,\) float32 > 0, got float64 \(500,\)"):
        rc.first_hit_prepared(o.astype(np.float32), grc._unit_directions(d), ends)


# ---- sampling table search, bucketed fill, top-m quantile ----

def test_search_right_is_searchsorted():
    rng = np.random.default_rng(0)
    for f in (1, 2, 5, 1000, 70_000):
        cdf = np.cumsum(rng.integers(0, 3, f).astype(np.float64))  # zero steps: repeated values
        cdf = cdf / cdf[-1] if cdf[-1] > 0 else np.ones(f)
        keys = np.concatenate([rng.random(5000), cdf[:50], [0.0, 1.0, -1.0, 2.0, np.nextafter(1.0, 0), np.nan]])
        for bits in (3, 16):
            assert np.array_equal(gsm.search_right(cdf, keys, bits), np.searchsorted(cdf, keys, side="right"))


def test_sample_surface_is_the_previous_one_and_the_reference(torus, monkeypatch):
    new, old = both(monkeypatch, lambda: gsm.sample_surface(torus, 20_000, np.random.default_rng(9)))
    ref = gsm.sample_surface_reference(torus, 20_000, np.random.default_rng(9))
    for a, b, c in zip(new, old, ref):
        assert a.dtype == b.dtype and np.array_equal(a, b) and np.array_equal(a, c)


def test_bucketed_fill_is_the_plain_fps_continuation(monkeypatch):
    rng = np.random.default_rng(5)
    for n, m in ((600, 100), (1000, 1000), (2500, 400), (800, 900)):
        pool = rng.random((n, 3)) * [1, 1, 0.1]
        pool[: n // 10] = pool[n // 10: 2 * (n // 10)]  # exact duplicates: ties
        pool[n // 2: n // 2 + 60] = np.round(pool[n // 2: n // 2 + 60], 1)  # a lattice: equal distances
        chosen = rng.random((20, 3))
        new, old = both(monkeypatch, lambda: gmc._fps_continue(pool, chosen, m))
        assert np.array_equal(new, old) and np.array_equal(new, fps_fill_reference(pool, chosen, m))


def test_top_quantile_is_the_sorted_one_and_the_reference(monkeypatch):
    rng = np.random.default_rng(0)
    for n, size, q in ((500, 100_000, 0.99), (50, 1000, 0.99), (10, 5000, 0.5), (40, 4000, 1.0), (40, 4000, 0.0)):
        owner = rng.integers(0, n, size)
        owner[owner == 3] = 4  # an empty group: NaN
        vals = np.round(rng.random(size) * 5, 2)  # many equal values
        vals[rng.random(size) < 0.05] = np.inf
        vals[rng.random(size) < 0.01] = np.nan
        new, old = both(monkeypatch, lambda: rcl.grouped_quantile(owner, vals, n, q))
        ref = rcl.grouped_quantile_reference(owner, vals, n, q)
        assert np.array_equal(new, old, equal_nan=True) and np.array_equal(new, ref, equal_nan=True)
        assert np.isnan(new[3])


def test_longest_side_is_nps_ptp(torus, monkeypatch):
    new, old = both(monkeypatch, lambda: gex.longest_side(torus))
    assert new == old == float(np.ptp(torus.vertices, axis=0).max()) and isinstance(new, float)
    moved = trimesh.Trimesh(torus.vertices * [1.0, 3.0, 0.5] + 7.25, torus.faces, process=False)
    assert gex.longest_side(moved) == float(np.ptp(moved.vertices, axis=0).max())
    with pytest.raises(ValueError):  # what np.ptp raises on no vertices
        gex.longest_side(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False))


# ---- the whole extraction ----

def test_extract_medial_and_envelope_miss_are_the_previous_ones(torus, monkeypatch):
    from gem3d_bench.pipelines.stages.medial import envelope_miss

    def run():
        rc = make_raycaster(torus)
        res = gm.extract_medial(torus, num_samples=1500, num_points=256, rng=np.random.default_rng(0), raycaster=rc,
                                iterations=20, coverage_samples=20_000)
        miss = envelope_miss(torus, res.points, rc, 2000, 128, np.random.default_rng(1))
        return res.points, res.radii, res.info["selection_filled"], miss

    new, old = both(monkeypatch, run)
    assert new[2] > 0  # the fill ran
    for a, b in zip(new, old):
        assert np.array_equal(a, b)


def test_shared_released_pairs_are_the_previous_ones(torus, samples, monkeypatch):
    p, n = samples
    rc = make_raycaster(torus)
    med = inside_points(p, n, 0.08, 400, 6)  # on the tube's axis, near enough to agree on hits
    x, _, _ = gsm.sample_surface(torus, 20_000, np.random.default_rng(8))

    def run():
        return srp.shared_released(x, med, rc, k=8, tol=1 / 256, agree_tol=5e-3, quantile=0.99, pairs=True)

    new, old = both(monkeypatch, run)
    assert np.array_equal(new[0], old[0], equal_nan=True) and new[1] == old[1]
    assert len(new[2][0]) > 100
    for a, b in zip(new[2], old[2]):
        assert a.dtype == b.dtype and np.array_equal(a, b)
