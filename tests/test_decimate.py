"""The decimator against the linked-list kernel it replaced (bench/baseline_decimate.py): same output, bit for bit."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import trimesh

from gem3d_bench.geometry.decimate import decimate, is_closed_consistent
from gem3d_bench.geometry.distance import points_mesh_distance
from gem3d_bench.geometry.topology import mesh_topology


def _baseline():
    # loaded by path: bench/ on sys.path would shadow packages (bench/ray.py)
    path = Path(__file__).resolve().parents[1] / "bench" / "baseline_decimate.py"
    spec = importlib.util.spec_from_file_location("bench_baseline_decimate", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.decimate_current


def _two_tori(jitter, seed):
    a = trimesh.creation.torus(major_radius=0.3, minor_radius=0.1, major_sections=60, minor_sections=30)
    b = trimesh.creation.torus(major_radius=0.2, minor_radius=0.05, major_sections=50, minor_sections=20)
    v = np.concatenate([a.vertices, b.vertices + [0.0, 0.0, 0.4]])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    return v + np.random.default_rng(seed).normal(scale=jitter, size=v.shape), f.astype(np.int64)


def _marching_cubes_genus2(n=56):
    """A genus-2 solid as marching cubes gives it: many exactly equal edge costs (flat runs, one edge length)."""
    from skimage.measure import marching_cubes

    x = np.linspace(-1.2, 1.2, n)
    X, Y, Z = np.meshgrid(x, x * 0.6, x * 0.5, indexing="ij")
    d1 = (np.hypot(X - 0.45, Y) - 0.35) ** 2 + Z**2
    d2 = (np.hypot(X + 0.45, Y) - 0.35) ** 2 + Z**2
    vol = np.minimum(d1, d2) - 0.15**2
    v, f, _, _ = marching_cubes(vol, 0.0)
    return v.astype(np.float64), f[:, ::-1].astype(np.int64)  # outward-facing


# jitter 0 (ties of equal costs, about 25 s; test_guarantees_on_marching_cubes has ties too) runs in CI (CI=true),
# 1e-3 always
@pytest.mark.parametrize("jitter", [pytest.param(0.0, marks=pytest.mark.slow), 1e-3])
def test_same_output_as_the_baseline(jitter):
    # the same heap pushes and pops in the same order: the baseline's output bit for bit, down to a
    # coarse mesh (many merged vertices, refused collapses, ties of equal costs without jitter)
    old = _baseline()
    v, f = _two_tori(jitter, 0)
    for target in (4000, 800, 120):
        ov, of, ost = old(v, f, target)
        nv, nf, nst = decimate(v, f, target)
        assert nst == ost
        np.testing.assert_array_equal(nf, of)
        np.testing.assert_array_equal(nv, ov)


def test_guarantees_on_marching_cubes():
    # marching cubes: equal costs everywhere (the heap's tie order decides); the baseline's output and
    # the guarantees: topology, closedness, orientation, no fold-over, close to the input
    v, f = _marching_cubes_genus2()
    m0 = trimesh.Trimesh(v, f, process=False)
    t0 = mesh_topology(m0)
    assert t0["genus"] == 2 and t0["is_watertight"]
    target = len(f) // 6
    nv, nf, st = decimate(v, f, target)
    ov, of, _ = _baseline()(v, f, target)
    assert st == "ok" and len(nf) <= target and is_closed_consistent(nf)
    np.testing.assert_array_equal(nf, of)
    np.testing.assert_array_equal(nv, ov)
    out = trimesh.Trimesh(nv, nf, process=False)
    t = mesh_topology(out)
    assert t["genus"] == 2 and t["is_watertight"] and t["is_winding_consistent"]
    assert t["component_genus"] == t0["component_genus"] == (2,)
    assert out.volume == pytest.approx(m0.volume, rel=0.02)
    assert np.all(out.area_faces > 0)
    # no fold-over: every face's normal agrees with the input surface's nearest face
    _, _, tri = trimesh.proximity.closest_point(m0, out.triangles_center)
    assert np.min(np.sum(out.face_normals * m0.face_normals[tri], axis=1)) > 0
    d = points_mesh_distance(out.sample(20_000, seed=np.random.default_rng(0)), v, f)
    assert d.max() < 1.0  # grid units: within a voxel of the input surface


def test_components_kept_and_open_input_refused():
    v, f = _two_tori(0.0, 0)
    nv, nf, st = decimate(v, f, 600)
    t = mesh_topology(trimesh.Trimesh(nv, nf, process=False))
    assert st == "ok" and t["component_genus"] == (1, 1) and is_closed_consistent(nf)
    _, f2, st2 = decimate(v, f[1:], 100)
    assert st2 == "skipped" and len(f2) == len(f) - 1


def test_closed_consistent_matches_the_sorting_reference():
    from gem3d_bench.geometry.decimate import is_closed_consistent_reference

    v, f = _two_tori(0.0, 0)
    mc_v, mc_f = _marching_cubes_genus2(40)
    rng = np.random.default_rng(1)
    cases = {"tori": f, "marching cubes": mc_f}
    flipped = f.copy()
    flipped[7] = flipped[7, ::-1]
    cases["one face flipped"] = flipped
    cases["one face missing"] = np.delete(f, 11, axis=0)
    cases["one face twice"] = np.concatenate([f, f[:1]])
    cases["two copies of a closed mesh sharing vertices"] = np.concatenate([f, f])
    cases["renumbered, shuffled rows"] = rng.permutation(rng.permutation(f.max() + 1)[f])
    cases["an open strip"] = mc_f[: len(mc_f) // 2]
    want = {"tori": True, "marching cubes": True, "renumbered, shuffled rows": True}
    for name, faces in cases.items():
        assert is_closed_consistent(faces) == is_closed_consistent_reference(faces) == want.get(name, False), name
    assert not is_closed_consistent(np.zeros((0, 3), np.int64))
    # a face repeating a vertex is never part of a closed consistent mesh (the sorting test let a lone one pass)
    assert not is_closed_consistent(np.array([[0, 0, 1]])) and is_closed_consistent_reference(np.array([[0, 0, 1]]))


# --- the aligned, prefetched heap (decimate.FAST_HEAP, issue #24's fourth round) against the plain one -------------
def test_fast_heap_same_output_as_the_plain_heap(monkeypatch):
    # ties of equal costs (marching cubes) and distinct costs (jittered tori): the heap's pops, so the outputs, agree
    import gem3d_bench.geometry.decimate as dec

    cases = [(_marching_cubes_genus2(40), (2000, 300)), (_two_tori(1e-3, 2), (3000, 200))]
    for (v, f), targets in cases:
        for target in targets:
            out = {}
            for fast in (False, True):
                monkeypatch.setattr(dec, "FAST_HEAP", fast)
                out[fast] = decimate(v, f, target)
            assert out[True][2] == out[False][2] == "ok"
            assert len(out[True][1]) <= target
            np.testing.assert_array_equal(out[True][1], out[False][1])
            np.testing.assert_array_equal(out[True][0], out[False][0])


def test_sift_down_with_prefetch_moves_the_same_rows():
    # a heap with many equal keys popped to empty: the same row sequence (payloads decide between ties) both ways
    import numba as nb

    from gem3d_bench.geometry.decimate import _heap, _sift_down

    @nb.njit
    def pops(keys, pf):
        n = keys.shape[0]
        h = _heap(n, pf)
        for i in range(n):
            h[i, 0], h[i, 1] = keys[i], i
        for i in range(n // 2 - 1, -1, -1):
            _sift_down(h, i, n, pf)
        out = np.empty(n, np.int64)
        for t in range(n):
            out[t] = h[0, 1]
            n -= 1
            h[0, 0], h[0, 1] = h[n, 0], h[n, 1]
            _sift_down(h, 0, n, pf)
        return out

    keys = np.random.default_rng(3).integers(0, 40, 5000)
    a, b = pops(keys, False), pops(keys, True)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.diff(keys[a]) >= 0) and len(np.unique(a)) == len(keys)


def test_heap_rows_aligned():
    from gem3d_bench.geometry.decimate import _heap

    for cap in (1, 7, 64, 1000, 123457):
        h = _heap(cap, True)
        assert h.shape == (cap, 2) and h.dtype == np.int64
        assert h.ctypes.data % 64 == 16  # rows 4j+3 .. 4j+6 (a row's grandchildren) start a cache line
        assert _heap(cap, False).shape == (cap, 2)


def test_prefetch_is_only_a_hint():
    import numba as nb
    from numba.core.errors import TypingError

    from gem3d_bench.geometry.prefetch import prefetch

    @nb.njit
    def total(a, b):
        s = 0.0
        for i in range(a.shape[0]):
            prefetch(a, i + 100_000)  # past the end: no fault, no value changes
            prefetch(b, np.int32(i))
            s += a[i] + b[i, 1]
        return s

    a = np.arange(1000, dtype=np.float64)
    b = np.arange(2000, dtype=np.float64).reshape(1000, 2)
    assert total(a, b) == a.sum() + b[:, 1].sum()

    @nb.njit
    def bad(c):
        prefetch(c, 0)

    with pytest.raises(TypingError):
        bad(np.zeros((2, 2, 2)))
