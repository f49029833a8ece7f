"""Issue #24, seconds per shape (fifth round): raypairs' patch rays cast to an end just past their sample, the rays
with no hit before it cast again to infinity (``rayclamp.BOUNDED_PATCH_RAYS``), against the unbounded casts kept
as the reference (bit for bit)."""
import numpy as np
import pytest
import trimesh

import gem3d_bench.geometry.raycast as grc
from gem3d_bench.geometry.raycast import available_backends, make_raycaster
from gem3d_bench.geometry.sampling import sample_surface
from gem3d_bench.pipelines.stages import raypairs as RP
from gem3d_bench.pipelines.stages import rayclamp as RC

BACKENDS = available_backends()


@pytest.fixture(scope="module")
def open_sphere():
    # a sphere with its top cap removed: rays through the hole miss, rays that graze its rim reach the far wall
    m = trimesh.creation.icosphere(3, radius=0.3)
    return trimesh.Trimesh(m.vertices, m.faces[m.triangles_center[:, 2] < 0.2], process=False)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bounded_patch_hits_equal_the_unbounded_casts(open_sphere, backend):
    rc = make_raycaster(open_sphere, backend, nthreads=1)
    rng = np.random.default_rng(11)
    o = rng.uniform(-0.15, 0.15, (4000, 3))  # inside the (convex) sphere
    x = sample_surface(open_sphere, 4000, rng)[0]
    length = np.linalg.norm(x - o, axis=1)
    # the "expected" lengths: most right, some far too short (the hit lies beyond the end: cast again), some
    # towards the hole (no hit at all), two of length 0 (discarded by the caller: any value)
    length[:500] *= 0.5
    o[500:700] = [0.0, 0.0, 0.0]
    x[500:700] = rng.uniform(-0.1, 0.1, (200, 3)) + [0.0, 0.0, 0.35]
    length[500:700] = np.linalg.norm(x[500:700], axis=1)
    d = grc._unit_directions(np.where((x - o == 0).all(axis=1)[:, None], 1.0, x - o))
    length[[900, 901]] = 0.0
    o32 = o.astype(np.float32)
    want = rc.first_hit_prepared(o32, d)
    got = RC.bounded_patch_hits(rc, o32, d, length)
    ok = length > 0
    np.testing.assert_array_equal(got[ok], want[ok])  # hits, far hits and misses: bit for bit
    assert np.isinf(want[500:700]).mean() > 0.5 and np.isfinite(want).mean() > 0.8
    assert (want[:500] > length[:500] * (1 + RC.PATCH_END_MARGIN)).all()  # each of them was cast twice
    with pytest.raises(ValueError, match=r"length must have shape \(4000,\), got \(3,\)"):
        RC.bounded_patch_hits(rc, o32, d, np.ones(3))


@pytest.mark.parametrize("bounded", [True, False])
def test_patch_casts_bounded_or_not_equal_the_numpy_path(open_sphere, monkeypatch, bounded):
    monkeypatch.setattr(RC, "BOUNDED_PATCH_RAYS", bounded)
    rng = np.random.default_rng(12)
    rc = make_raycaster(open_sphere, nthreads=1)
    s = rng.uniform(-0.15, 0.15, (40, 3))
    x = sample_surface(open_sphere, 3000, rng)[0]
    x[7] = s[3]  # a zero-length ray: t = inf
    idx, t, length = RC.patch_casts(x, s, rc, 8)
    idx0, _, v0, t0 = RP.nearest_rays(x, s, rc, 8)
    np.testing.assert_array_equal(idx, idx0)
    np.testing.assert_array_equal(t, t0)
    np.testing.assert_array_equal(length, np.linalg.norm(v0, axis=2))
    assert t[7, 0] == np.inf and 0.9 < np.isfinite(t).mean() < 1.0  # rays through the hole miss


def test_affected_samples_are_the_reference_ones():
    from gem3d_bench.geometry.affected import affected, affected_reference
    from pykdtree.kdtree import KDTree

    rng = np.random.default_rng(13)
    for trial in range(20):
        x = rng.uniform(-1, 1, (int(rng.integers(1, 3000)), 3))
        p = rng.uniform(-1, 1, (int(rng.integers(1, 130)), 3))
        bound = rng.uniform(0, 0.3, len(x))
        d = np.asarray(KDTree(p).query(x, k=1)[0], dtype=np.float64).reshape(-1)
        tie = rng.random(len(x)) < 0.2
        bound[tie] = d[tie]  # exactly pykdtree's distance: not nearer, never affected
        bound[rng.random(len(x)) < 0.02] = np.nan  # never
        bound[rng.random(len(x)) < 0.02] = np.inf  # always
        want = affected_reference(x, bound, p)
        got = affected(x, bound, p)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, want)
    assert 0 < len(want) < len(x)
    np.testing.assert_array_equal(affected(np.zeros((2, 3)), np.array([1.0, 1.0]), np.array([[0.5, 0, 0]])),
                                  [0, 1])  # hand case: distance 0.5 < 1 for both
    assert len(affected(np.zeros((1, 3)), np.array([0.5]), np.array([[0.5, 0, 0]]))) == 0  # 0.5 is not < 0.5
    with pytest.raises(ValueError, match=r"bound \(S,\) and picks \(P >= 1, 3\), got \(2, 3\), \(2,\) and \(0, 3\)"):
        affected(np.zeros((2, 3)), np.ones(2), np.zeros((0, 3)))


def test_coverage_selection_with_the_filter_is_the_previous_one(monkeypatch):
    import gem3d_bench.geometry.medial_coverage as gmc

    # a thin plate over a thick one: the thick plate's top face has its nearest points in the thin plate, which
    # cannot see it, so the rounds pick points and re-check the samples those picks affect
    a = trimesh.creation.box((0.6, 0.6, 0.3))
    b = trimesh.creation.box((0.6, 0.6, 0.01))
    b.apply_translation((0, 0, 0.16))
    m = trimesh.util.concatenate([a, b])
    rng = np.random.default_rng(0)
    pts = np.concatenate([np.c_[rng.uniform(-0.28, 0.28, (1500, 2)), np.zeros(1500)],
                          np.c_[rng.uniform(-0.28, 0.28, (1500, 2)), np.full(1500, 0.16)]])
    x, nx = sample_surface(m, 20000, rng)[:2]
    rc = make_raycaster(m, nthreads=1)
    casts = []
    sees = gmc.sees

    def counted(o, t, *a, **kw):
        casts[-1] += len(o)
        return sees(o, t, *a, **kw)

    monkeypatch.setattr(gmc, "sees", counted)
    out = []
    for filtered, reuse in ((True, True), (True, False), (False, True), (False, False)):  # the last: the reference
        monkeypatch.setattr(gmc, "FILTERED_AFFECTED", filtered)
        monkeypatch.setattr(gmc, "REUSE_NEAREST_SEES", reuse)
        casts.append(0)
        out.append(gmc.select_for_coverage(pts, x, nx, rc, num_points=256, tol=2e-3, start=0))
    assert out[0][1]["rounds"] > 0 and out[0][1]["added_chord"] + out[0][1]["added_shallow"] > 0
    for chosen, counts in out[:3]:
        np.testing.assert_array_equal(chosen, out[3][0])
        assert counts == out[3][1]
    assert casts[0] == casts[2] < casts[1] == casts[3]  # re-checks with the same nearest point cast nothing
