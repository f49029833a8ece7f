"""The exact candidate pass (``exact=True``, ``--candidates exact``): ``meshing_exact.exact_pass`` against the
dense reference ``meshing._exact_pass``, bit for bit, under the released 0.8-quantile bounds and under true
bounds; the early-stopping variant (equal under true bounds, never below the exact pass otherwise).
"""
import numpy as np
import pytest
import torch
import trimesh

from gem3d_bench.geometry.raycast import make_raycaster
from gem3d_bench.model import meshing, meshing_exact
from gem3d_bench.model.meshing import _exact_pass, bound_radii, envelope_field, envelope_grid, smallest_bounds
from gem3d_bench.model.meshing_exact import exact_pairs, exact_pass, exact_pass_shrinking
from gem3d_bench.model.perfect_radius import TrueRadius

torch.set_num_threads(2)


class Lumpy:
    """A hand-made radius function far from isotropic: r_i(d) = a_i + c_i·max(0, d·u_i)², so the 0.8-quantile
    R_i is exceeded in a cone around u_i (the released bounds are not bounds) and R_i varies a lot over i."""

    def __init__(self, n, seed):
        g = torch.Generator().manual_seed(seed)
        self.a = 0.01 + 0.03 * torch.rand(n, generator=g)
        self.c = 0.6 * torch.rand(n, generator=g)
        self.u = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
        self.calls = 0

    def __call__(self, i, d):
        self.calls += len(i)
        return self.a[i] + self.c[i] * (d * self.u[i]).sum(1).clamp_min(0).square()


def _setup(seed, n=60, p=6000):
    g = torch.Generator().manual_seed(seed)
    medial = torch.rand(n, 3, generator=g) * 0.6 - 0.3
    pts = torch.rand(p, 3, generator=g) - 0.5
    return medial, Lumpy(n, seed), pts


def _k_candidate(fn, medial, pts, bounds, band=0.2):
    """out after the 3-candidate pass and the rows it evaluated, as envelope_field makes them."""
    out = envelope_field(fn, medial, pts, bounds, band=band)
    values, _ = smallest_bounds(medial, pts, bounds, 3)
    return out, torch.nonzero(values[:, 0] <= band)[:, 0]


@pytest.mark.parametrize("quantile,cell", [(0.8, None), (0.8, 0.02), (0.8, 0.3), (1.0, None)])
def test_exact_pass_equals_the_dense_reference_bit_for_bit(quantile, cell):
    medial, fn, pts = _setup(1)
    bounds = bound_radii(fn, len(medial), quantile=quantile)
    out, act = _k_candidate(fn, medial, pts, bounds)
    assert act.numel() > 2000
    ref, fast = out.clone(), out.clone()
    _exact_pass(fn, medial, pts, bounds, act, ref, chunk=1 << 18)
    st = {}
    exact_pass(fn, medial, pts, bounds, act, fast, chunk=1000, cell=cell, stats=st)
    assert torch.equal(ref, fast)
    # the exact pass changes values here (else the comparison would be empty), only downwards
    assert int((ref < out).sum()) > 100 and bool((ref <= out).all())
    # the same pairs as the reference's dense matrix
    b = meshing._distances(pts[act], medial) - bounds
    assert st["pairs"] == int((b < out[act][:, None]).sum())


def test_exact_pairs_are_the_dense_pairs_with_their_bounds():
    medial, fn, pts = _setup(2, n=40, p=3000)
    bounds = bound_radii(fn, len(medial))
    thr = torch.rand(len(pts), generator=torch.Generator().manual_seed(9)) * 0.3 - 0.1
    dense = meshing._distances(pts, medial) - bounds
    want = set(map(tuple, torch.nonzero(dense < thr[:, None]).tolist()))
    got, vals = set(), {}
    for rows, cols, b in exact_pairs(medial, pts, bounds, thr, cell=0.05):
        for r, c, v in zip(rows.tolist(), cols.tolist(), b.tolist()):
            assert (r, c) not in got
            got.add((r, c))
            vals[(r, c)] = v
    assert got == want and len(want) > 1000
    assert all(vals[(r, c)] == float(dense[r, c]) for r, c in list(want)[:500])  # the same float32 bound


def test_envelope_field_exact_runs_the_fast_pass():
    medial, fn, pts = _setup(3)
    bounds = bound_radii(fn, len(medial))
    fast = envelope_field(fn, medial, pts, bounds, band=0.2, exact=True)
    out, act = _k_candidate(fn, medial, pts, bounds)
    _exact_pass(fn, medial, pts, bounds, act, out, chunk=1 << 18)
    assert torch.equal(fast, out)


def test_shrinking_variant_is_exact_under_true_bounds_and_never_below_otherwise():
    medial, fn, pts = _setup(4)
    true = bound_radii(fn, len(medial), quantile=1.0) + 1e-3   # sampled maxima plus a margin: true bounds
    out, act = _k_candidate(fn, medial, pts, true)
    ex, sh = out.clone(), out.clone()
    exact_pass(fn, medial, pts, true, act, ex, chunk=1 << 18)
    st = {}
    exact_pass_shrinking(fn, medial, pts, true, act, sh, chunk=1 << 18, stats=st, rounds=(2, 4))
    assert torch.equal(ex, sh) and st["pairs"] < st["pairs_exact"]
    rel = bound_radii(fn, len(medial), quantile=0.8)
    out, act = _k_candidate(fn, medial, pts, rel)
    ex, sh = out.clone(), out.clone()
    exact_pass(fn, medial, pts, rel, act, ex, chunk=1 << 18)
    exact_pass_shrinking(fn, medial, pts, rel, act, sh, chunk=1 << 18, rounds=(2, 4))
    assert bool((sh >= ex).all()) and bool((sh <= out).all())
    assert bool((sh > ex).any())  # the released bounds are not bounds: stopping early loses something here


def test_exact_grid_on_a_perfect_radius_shape_matches_the_reference(monkeypatch):
    # two slabs, a thick block between them holding large-radius points: the grid with the fast pass is the grid
    # with the reference pass, sample for sample
    slab = trimesh.creation.box((0.5, 0.5, 0.04))
    mesh = trimesh.util.concatenate([slab.copy().apply_translation((0, 0, z)) for z in (-0.2, 0.2)])
    mesh = trimesh.util.concatenate([mesh, trimesh.creation.box((0.2, 0.2, 0.3))])
    g = np.linspace(-0.2, 0.2, 5)
    med = np.concatenate([np.stack(np.meshgrid(g, g, [z], indexing="ij"), -1).reshape(-1, 3) for z in (-0.2, 0.2)]
                         + [np.array([[0.0, 0.0, 0.0], [0.05, 0.05, 0.05]])])
    fn = TrueRadius(med, make_raycaster(mesh))
    m = torch.as_tensor(med, dtype=torch.float32)
    fast = envelope_grid(fn, m, resolution=24, exact=True, num_dirs=200)

    def reference(radius_fn, medial, points, bounds, act, out, chunk, cell=None, stats=None):
        _exact_pass(radius_fn, medial, points, bounds, act, out, chunk)

    monkeypatch.setattr(meshing_exact, "exact_pass", reference)
    ref = envelope_grid(fn, m, resolution=24, exact=True, num_dirs=200)
    assert torch.equal(fast, ref)
    assert bool((ref != envelope_grid(fn, m, resolution=24, num_dirs=200)).any())  # exact changed something
