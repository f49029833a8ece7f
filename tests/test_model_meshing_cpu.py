"""The CPU meshing path (``--meshing cpu``): today's mesh from fewer radius evaluations.

References: :func:`boundary_samples_naive` (sample by sample), today's :func:`envelope_grid` /
:func:`mesh_envelope` on the same arguments (the mesh must be the same), and a count of radius queries.
"""
import numpy as np
import pytest
import torch

from gem3d_bench.model.meshing import bound_radii, envelope_grid, mesh_envelope, mesh_from_field
from gem3d_bench.model.meshing_cpu import (SKIP_MARGIN_VOXELS, bound_radii_and_max, boundary_samples,
                                           boundary_samples_naive, envelope_grid_lazy, mesh_envelope_cpu)

torch.set_num_threads(2)


class CountingRadius:
    """r = base + amp·tanh(MLP(z_i, d)): varies with the direction, so 0.8-quantile bounds are not bounds."""

    def __init__(self, n, seed=0, base=0.06, amp=0.03, hidden=16):
        g = torch.Generator().manual_seed(seed)
        self.z = torch.randn(n, 6, generator=g)
        self.w1 = torch.randn(9, hidden, generator=g) * 0.5
        self.w2 = torch.randn(hidden, generator=g) / 4.0
        self.base, self.amp, self.calls = base, amp, 0

    def __call__(self, i, d):
        self.calls += len(i)
        h = torch.tanh(torch.cat([self.z[i], d], 1) @ self.w1)
        return self.base + self.amp * torch.tanh(h @ self.w2)


def sheet_and_rod(n, seed):
    """(n, 3) float32: a plate (thick once its envelopes merge) and a thin rod, so both passes matter."""
    rng = np.random.default_rng(seed)
    m = n * 2 // 3
    plate = np.stack([rng.uniform(-0.25, 0.25, m), rng.normal(0, 0.01, m), rng.uniform(-0.25, 0.25, m)], 1)
    rod = np.stack([np.full(n - m, 0.3), rng.uniform(-0.4, 0.4, n - m), np.full(n - m, 0.0)], 1)
    return torch.from_numpy(np.concatenate([plate, rod]).astype(np.float32))


def read_samples(field):
    """Where marching cubes reads a value: non-negative samples and the negative ones next to them / the faces."""
    return (field >= 0) | boundary_samples(field < 0)


def test_boundary_samples_match_the_naive_rule_and_check_input():
    g = torch.Generator().manual_seed(3)
    for shape in ((5, 6, 7), (1, 1, 1), (4, 4, 4)):
        inside = torch.rand(shape, generator=g) < 0.7
        assert torch.equal(boundary_samples(inside), boundary_samples_naive(inside))
    full = torch.ones(5, 5, 5, dtype=torch.bool)
    got = boundary_samples(full)
    assert got.sum() == 5 ** 3 - 3 ** 3 and not got[1:-1, 1:-1, 1:-1].any()  # only the faces touch the pad
    with pytest.raises(ValueError, match=r"inside must be a 3-D bool tensor, got Tensor \(4, 4\) torch.bool"):
        boundary_samples(torch.ones(4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"got Tensor \(2, 2, 2\) torch.float32"):
        boundary_samples(torch.ones(2, 2, 2))


@pytest.mark.parametrize("k", [1, 3])
def test_lazy_grid_is_todays_where_marching_cubes_reads_it(k):
    medial = sheet_and_rod(300, 0)
    fn = CountingRadius(300)
    bounds = bound_radii(fn, 300, 200)
    fn.calls = 0
    today = envelope_grid(fn, medial, 40, bounds=bounds, num_candidates=k)
    today_calls, fn.calls = fn.calls, 0
    st = {}
    lazy = envelope_grid_lazy(fn, medial, 40, bounds=bounds, num_candidates=k, stats=st)
    assert torch.equal(lazy < 0, today < 0)
    read = read_samples(today)
    assert torch.allclose(lazy[read], today[read], atol=1e-6, rtol=0)
    # the other samples are negative upper bounds of today's value
    assert bool((lazy[~read] < 0).all()) and bool((lazy[~read] >= today[~read] - 1e-6).all())
    assert fn.calls == st["first_queries"] + st["rest_queries"] + st["boundary_queries"]
    if k == 1:
        assert fn.calls == today_calls and torch.equal(lazy, today)
    else:
        # interior samples of the plate take one evaluation instead of three
        assert st["active"] > st["boundary"] > 0 and fn.calls < 0.8 * today_calls, (fn.calls, today_calls, st)
    a, b = mesh_from_field(today), mesh_from_field(lazy)
    assert np.array_equal(a.faces, b.faces) and np.allclose(a.vertices, b.vertices, atol=1e-6, rtol=0)


def test_cpu_mesh_is_todays_mesh_for_the_same_bound_directions():
    medial = sheet_and_rod(200, 1)
    fn = CountingRadius(200, seed=1)
    st = {}
    a = mesh_envelope(fn, medial, 32, num_dirs=100)
    b = mesh_envelope_cpu(fn, medial, 32, num_dirs=100, stats=st, skip=False)
    assert np.array_equal(a.faces, b.faces) and np.allclose(a.vertices, b.vertices, atol=1e-6, rtol=0)
    assert st["bound_queries"] == 200 * 100 and st["shell"] > 0
    # the default skips candidates by the sampled maximum radius: fewer queries, the mesh within 0.05 voxel
    st2 = {}
    c = mesh_envelope_cpu(fn, medial, 32, num_dirs=100, stats=st2)
    assert st2["bound_queries"] == 200 * 100
    assert st2["rest_queries"] + st2["boundary_queries"] < st["rest_queries"] + st["boundary_queries"]
    from scipy.spatial import cKDTree

    d = np.concatenate([cKDTree(a.vertices).query(c.vertices)[0], cKDTree(c.vertices).query(a.vertices)[0]]) * 32
    assert d.max() < 0.05, d.max()
    # a constant radius: a ball of one point, the whole grid refined (block 1), still today's mesh
    one = torch.zeros(1, 3)
    c = lambda i, d: torch.full((len(i),), 0.3)  # noqa: E731
    ma, mb = mesh_envelope(c, one, 16, block=1), mesh_envelope_cpu(c, one, 16, block=1, skip=False)
    assert np.array_equal(ma.faces, mb.faces) and np.allclose(ma.vertices, mb.vertices, atol=1e-6)
    assert mb.is_watertight


class LinearRadius:
    """r_i(d) = a_i + c_i·(d·u_i): its maximum over all directions is a_i + c_i exactly (a true bound)."""

    def __init__(self, n, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.a = 0.03 + 0.02 * torch.rand(n, generator=g)
        self.c = 0.02 * torch.rand(n, generator=g)
        self.u = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
        self.calls = 0

    def __call__(self, i, d):
        self.calls += len(i)
        return self.a[i] + self.c[i] * (d * self.u[i]).sum(1)


def test_bound_radii_and_max_and_the_exact_skip_with_true_maxima():
    fn = CountingRadius(50, seed=4)
    r, top = bound_radii_and_max(fn, 50, 300)
    assert torch.equal(r, bound_radii(fn, 50, 300)) and torch.equal(top, bound_radii(fn, 50, 300, quantile=1.0))
    with pytest.raises(ValueError, match=r"num_medial must be a positive int, got 0"):
        bound_radii_and_max(fn, 0)
    with pytest.raises(ValueError, match=r"quantile must be in \[0, 1\], got 1.5"):
        bound_radii_and_max(fn, 5, quantile=1.5)
    # with the true maxima the skip changes nothing marching cubes reads, and saves evaluations
    medial = sheet_and_rod(300, 5)
    lin = LinearRadius(300)
    bounds = bound_radii(lin, 300, 200)
    today = envelope_grid(lin, medial, 40, bounds=bounds)
    st0, st1 = {}, {}
    plain = envelope_grid_lazy(lin, medial, 40, bounds=bounds, stats=st0)
    skip = envelope_grid_lazy(lin, medial, 40, bounds=bounds, stats=st1, bounds_max=lin.a + lin.c)
    read = read_samples(today)
    for g in (plain, skip):
        assert torch.equal(g < 0, today < 0) and torch.allclose(g[read], today[read], atol=1e-6, rtol=0)
    assert st1["rest_queries"] + st1["boundary_queries"] < 0.8 * (st0["rest_queries"] + st0["boundary_queries"])
    assert st1["first_queries"] == st0["first_queries"] and SKIP_MARGIN_VOXELS > 0


def test_lazy_grid_input_errors():
    medial = torch.zeros(2, 3)
    fn = CountingRadius(2)
    with pytest.raises(ValueError, match=r"num_candidates must be >= 1, got 0"):
        envelope_grid_lazy(fn, medial, 8, num_candidates=0)
    with pytest.raises(ValueError, match=r"medial must be a float tensor of shape \(N, 3\), got Tensor \(2, 2\)"):
        envelope_grid_lazy(fn, torch.zeros(2, 2), 8)
    with pytest.raises(ValueError, match=r"resolution must be an integer in \[2, 2048\], got 1"):
        envelope_grid_lazy(fn, medial, 1)
    with pytest.raises(ValueError, match=r"bounds must be a tensor of shape \(2,\)"):
        envelope_grid_lazy(fn, medial, 8, bounds=torch.ones(3))
    with pytest.raises(ValueError, match=r"bounds_max must be a tensor of shape \(2,\) \(one radius per medial "
                                         r"point\), got list \(\)"):
        envelope_grid_lazy(fn, medial, 8, bounds=torch.ones(2), bounds_max=[1.0, 2.0])
    with pytest.raises(ValueError, match=r"max_margin must be a finite number >= 0, got -1.0"):
        envelope_grid_lazy(fn, medial, 8, max_margin=-1.0)
    with pytest.raises(ValueError, match="no surface"):
        mesh_envelope_cpu(lambda i, d: torch.zeros(len(i)), medial, 8)


def tiny_decoder_radius(medial, seed=0):
    """A random GEM3D decoder of the ``tiny`` preset (transformer + per-ray MLP), its output mapped to
    radii 0.02..0.06 (as in bench/model_meshing.py) so that the envelope has a surface in the frame."""
    from gem3d_bench.model import build
    from gem3d_bench.model.generate import radius_function

    torch.manual_seed(seed)
    ae = build("autoencoder", "tiny").eval()
    latents = torch.randn(medial.shape[0], ae.config.width, generator=torch.Generator().manual_seed(seed))
    fn = radius_function(ae.decoder, medial, latents)
    return lambda i, d: 0.04 + 0.02 * torch.tanh(20.0 * (fn(i, d) - 0.5))


def test_tiny_decoder_cpu_path_and_fewer_bound_directions():
    medial = sheet_and_rod(128, 2)
    fn = tiny_decoder_radius(medial)
    b1000, top = bound_radii_and_max(fn, 128, 500)
    today = envelope_grid(fn, medial, 32, bounds=b1000)
    lazy = envelope_grid_lazy(fn, medial, 32, bounds=b1000)
    read = read_samples(today)
    assert torch.equal(lazy < 0, today < 0) and torch.allclose(lazy[read], today[read], atol=1e-6, rtol=0)
    skip = envelope_grid_lazy(fn, medial, 32, bounds=b1000, bounds_max=top, max_margin=SKIP_MARGIN_VOXELS / 32)
    assert torch.equal(skip < 0, today < 0) and torch.allclose(skip[read], today[read], atol=1e-6, rtol=0)
    # 4x fewer directions (with the skip): the stated tolerance of the CPU path (bounds within
    # 1 %, at most 0.1 % of the samples change sign, vertices within a voxel of today's, 0.05 on average)
    b250, top250 = bound_radii_and_max(fn, 128, 125)
    assert float(((b250 - b1000) / b1000).abs().max()) < 0.01
    fast = envelope_grid_lazy(fn, medial, 32, bounds=b250, bounds_max=top250, max_margin=SKIP_MARGIN_VOXELS / 32)
    assert float(((fast < 0) != (today < 0)).double().mean()) <= 1e-3
    from scipy.spatial import cKDTree

    a, b = mesh_from_field(today), mesh_from_field(fast)
    d = np.concatenate([cKDTree(a.vertices).query(b.vertices)[0], cKDTree(b.vertices).query(a.vertices)[0]]) * 32
    assert d.max() < 1.0 and d.mean() < 0.05, (d.max(), d.mean())


def test_decode_mesh_cpu_rule_gives_todays_mesh():
    from gem3d_bench.model import build
    from gem3d_bench.model.generate import decode_mesh

    torch.manual_seed(0)
    ae = build("autoencoder", "tiny").eval()
    medial = sheet_and_rod(64, 3) * 0.5
    z = torch.randn(64, ae.config.width)
    kw = dict(resolution=16, num_dirs=50)
    a = decode_mesh(ae.decoder, medial, z, meshing="default", **kw)
    b = decode_mesh(ae.decoder, medial, z, meshing="cpu", **kw)
    assert len(a.faces) > 0 and np.array_equal(a.faces, b.faces)
    assert np.allclose(a.vertices, b.vertices, atol=1e-6, rtol=0)
