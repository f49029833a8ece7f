"""Envelope meshing: bound radii, the naive and accelerated envelope fields, marching cubes.

References computed here: the field by its formula over all (point, medial) pairs, the k smallest bounds
by brute force, analytic balls and capsules for constant-radius decoders.
"""
import math

import numpy as np
import pytest
import torch

from gem3d_bench.geometry.medial import fibonacci_directions
from gem3d_bench.metrics.occupancy import occupancy_grid
from gem3d_bench.model.meshing import (bound_radii, envelope_field, envelope_field_naive, envelope_grid,
                                       fibonacci_sphere, grid_coordinates, mesh_envelope, mesh_from_field,
                                       smallest_bounds)

torch.set_num_threads(2)


class TinyRadius:
    """A small random MLP radius function: r = base + amp·tanh(MLP(z_i, d)), non-constant in d and i."""

    def __init__(self, n, seed=0, base=0.06, amp=0.03, hidden=16):
        g = torch.Generator().manual_seed(seed)
        self.z = torch.randn(n, 6, generator=g)
        self.w1 = torch.randn(9, hidden, generator=g) * 1.5 / 3.0
        self.w2 = torch.randn(hidden, generator=g) / 4.0
        self.base, self.amp = base, amp
        self.calls = 0

    def __call__(self, i, d):
        assert i.dtype == torch.int64 and d.dtype == torch.float32 and d.shape == (len(i), 3)
        self.calls += len(i)
        h = torch.tanh(torch.cat([self.z[i], d], 1) @ self.w1)
        return self.base + self.amp * torch.tanh(h @ self.w2)


def constant(r0):
    return lambda i, d: torch.full((len(i),), float(r0))


def random_skeleton(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * 0.6 - 0.3


def field_by_formula(fn, medial, points):
    """(P, N) matrix f_i(x) = ‖x − s_i‖ − r̂_i(d) and distances, from one flat radius call."""
    diff = points[:, None, :] - medial[None]
    dist = diff.norm(dim=-1)
    dirs = diff / dist[..., None]
    idx = torch.arange(len(medial)).repeat(len(points))
    r = fn(idx, dirs.reshape(-1, 3)).reshape(dist.shape)
    return dist - r, dist


def test_fibonacci_sphere_is_the_geometry_directions():
    d = fibonacci_sphere(500)
    assert d.shape == (500, 3) and d.dtype == torch.float32
    assert np.allclose(d.numpy(), fibonacci_directions(500), atol=1e-7)
    assert torch.allclose(d.norm(dim=1), torch.ones(500), atol=1e-6)


def test_bound_radii_quantile_and_max():
    fn = TinyRadius(7, seed=1)
    dirs = fibonacci_sphere(300)
    r = fn(torch.arange(7).repeat_interleave(300), dirs.repeat(7, 1)).reshape(7, 300).double().numpy()
    q08 = bound_radii(fn, 7, num_dirs=300, quantile=0.8, chunk=1000)  # chunk: several medial points per call
    assert q08.shape == (7,) and q08.dtype == torch.float32
    assert np.allclose(q08.numpy(), np.quantile(r, 0.8, axis=1), atol=1e-6)
    qmax = bound_radii(fn, 7, num_dirs=300, quantile=1.0)
    assert np.allclose(qmax.numpy(), r.max(1), atol=1e-7)
    assert bool((qmax > q08).all())  # the released 0.8 rule is not a bound
    assert torch.allclose(bound_radii(constant(0.1), 3), torch.full((3,), 0.1))
    with pytest.raises(ValueError, match="quantile must be in"):
        bound_radii(fn, 7, quantile=1.5)
    with pytest.raises(ValueError, match="num_medial must be a positive int, got 0"):
        bound_radii(fn, 0)
    with pytest.raises(ValueError, match=r"radius_fn must return a tensor of shape \(Q,\) = \(1000,\), got Tensor \(1000, 1\)"):
        bound_radii(lambda i, d: torch.ones(len(i), 1), 1)


def test_naive_field_is_the_formula_and_chunk_independent():
    medial = random_skeleton(20, 2)
    fn = TinyRadius(20, seed=2)
    pts = torch.rand(300, 3, generator=torch.Generator().manual_seed(2)) - 0.5
    pts[0] = medial[3]  # a query on a medial point: direction (0, 0, 1)
    f, _ = field_by_formula(fn, medial, pts[1:])
    F = envelope_field_naive(fn, medial, pts)
    assert F.shape == (300,) and F.dtype == torch.float32
    assert torch.allclose(F[1:], f.amin(1), atol=1e-6)
    up = fn(torch.tensor([3]), torch.tensor([[0.0, 0.0, 1.0]]))
    assert F[0].item() <= -up.item() + 1e-6
    # chunks of 2 points (40 queries), each split into radius calls of at most 30 queries
    assert torch.allclose(envelope_field_naive(fn, medial, pts[:60], chunk=45), F[:60], atol=1e-6)


@pytest.mark.parametrize("cell", [None, 0.01, 0.3])
def test_smallest_bounds_match_brute_force(cell):
    medial = random_skeleton(150, 3)
    bounds = torch.rand(150, generator=torch.Generator().manual_seed(3)) * 0.1
    pts = torch.rand(6000, 3, generator=torch.Generator().manual_seed(4)) - 0.5
    vals, idx = smallest_bounds(medial, pts, bounds, 3, cell)
    ref = torch.topk(torch.cdist(pts, medial, compute_mode="donot_use_mm_for_euclid_dist") - bounds, 3,
                     largest=False)
    assert vals.shape == (6000, 3) and idx.dtype == torch.int64
    assert torch.allclose(vals, ref.values, atol=1e-6)
    # the reported indices carry the reported values
    again = (pts[:, None, :] - medial[idx]).norm(dim=-1) - bounds[idx]
    assert torch.allclose(again, vals, atol=1e-6)
    one, _ = smallest_bounds(medial[:2], pts, bounds[:2], 5)
    assert one.shape == (6000, 2)  # k capped at N
    with pytest.raises(ValueError, match="cell must be a positive number, got 0.0"):
        smallest_bounds(medial, pts, bounds, 3, cell=0.0)


def _band_setup(seed):
    n = 64
    medial = random_skeleton(n, seed)
    fn = TinyRadius(n, seed=seed)
    g = torch.Generator().manual_seed(seed + 100)
    # points near the envelopes (most within the band) and uniform points in the frame
    near = medial[torch.randint(0, n, (3000,), generator=g)]
    dirs = torch.nn.functional.normalize(torch.randn(3000, 3, generator=g), dim=1)
    near = near + dirs * (0.03 + 0.07 * torch.rand(3000, 1, generator=g))
    pts = torch.cat([near, torch.rand(2000, 3, generator=g) - 0.5])
    return medial, fn, pts


def test_accelerated_field_equals_naive_in_band_with_true_bounds():
    band = 0.02
    medial, fn, pts = _band_setup(5)
    f, dist = field_by_formula(fn, medial, pts)
    naive = f.amin(1)
    # quantile=1.0 bounds the 1000 sampled directions only; between them the MLP can exceed the sample
    # maximum a little, so add a margin and check that it makes R_i a true bound on every queried pair
    bounds = bound_radii(fn, len(medial), quantile=1.0) + 0.003
    b = dist - bounds                                        # (P, N) lower bounds b_i(x)
    assert bool((b <= f + 1e-6).all())
    in_band = naive.abs() <= band
    assert int(in_band.sum()) > 800
    exact = envelope_field(fn, medial, pts, bounds, band=band, exact=True)
    assert torch.allclose(exact[in_band], naive[in_band], atol=1e-6)
    bmin = b.amin(1)
    out = bmin > band
    # outside the evaluated region the field is the smallest bound: a lower bound, and > band
    assert torch.allclose(exact[out], bmin[out], atol=1e-6) and bool((naive[out] > band).all())
    # released top-3 rule: exact where a minimising envelope is among the 3 smallest bounds, an upper
    # bound of F elsewhere (a minimum over a subset of the envelopes)
    top3 = envelope_field(fn, medial, pts, bounds, num_candidates=3, band=band)
    cand = torch.topk(b, 3, dim=1, largest=False).indices
    hit = (f.gather(1, cand).amin(1) - naive).abs() <= 1e-6
    ev = bmin <= band
    assert torch.allclose(top3[ev & hit], naive[ev & hit], atol=1e-6)
    assert bool((top3[ev] >= naive[ev] - 1e-6).all())
    assert torch.allclose(top3[~ev], bmin[~ev], atol=1e-6)
    assert float(hit[in_band].double().mean()) > 0.9
    # ... and with this skeleton it does miss the minimiser somewhere, which exact=True fixes
    assert bool((ev & ~hit).any()) and bool((top3[ev & ~hit] > naive[ev & ~hit] + 1e-5).all())
    # more candidates never hurt, and all N candidates are the naive field
    allc = envelope_field(fn, medial, pts, bounds, num_candidates=len(medial), band=band)
    assert torch.allclose(allc[ev], naive[ev], atol=1e-6)


def test_accelerated_field_with_released_quantile():
    # With the 0.8-quantile R_i is exceeded by r̂_i in ~20 % of the directions, so b_i ≤ f_i fails there:
    # points inside an envelope can have min b > band (left unevaluated, F̃ = b) and the minimising envelope
    # can be missing from the candidates. What still holds: where the decoder ran, F̃ is a minimum over a
    # subset of the envelopes, so F̃ ≥ F; and F̃ = min b where it did not.
    band = 0.02
    medial, fn, pts = _band_setup(6)
    f, dist = field_by_formula(fn, medial, pts)
    naive = f.amin(1)
    bounds = bound_radii(fn, len(medial), quantile=0.8)
    b = dist - bounds
    assert bool((b > f + 1e-4).any())  # the premise of the exact statements really fails
    acc = envelope_field(fn, medial, pts, bounds, band=band)
    bmin = b.amin(1)
    ev = bmin <= band
    assert bool((acc[ev] >= naive[ev] - 1e-6).all())
    assert torch.allclose(acc[~ev], bmin[~ev], atol=1e-6)
    # the failure mode is real here: some points within the band of F are left unevaluated
    assert bool((~ev & (naive.abs() <= band)).any())


def test_coarse_to_fine_grid_matches_field_on_every_refined_sample():
    band = 0.02
    medial = random_skeleton(40, 7) * 0.8
    fn = TinyRadius(40, seed=7)
    bounds = bound_radii(fn, 40, quantile=1.0)
    res = 40
    full = envelope_grid(fn, medial, res, bounds=bounds, band=band, block=1)
    xs = grid_coordinates(res)
    pts = torch.stack(torch.meshgrid(xs, xs, xs, indexing="ij"), -1).reshape(-1, 3)
    assert torch.allclose(full.reshape(-1), envelope_field(fn, medial, pts, bounds, band=band), atol=1e-6)
    evaluated = (smallest_bounds(medial, pts, bounds, 1)[0][:, 0] <= band).reshape(res, res, res)
    for block in (4, 8, 5):  # levels 4 → 2; 8 → 4 → 2; 5 alone (odd: no halving); 40 is no multiple of 8
        fn.calls = 0
        coarse = envelope_grid(fn, medial, res, bounds=bounds, band=band, block=block)
        assert coarse.shape == (res, res, res)
        same = (coarse - full).abs() <= 1e-6
        # every sample that can matter (smallest bound ≤ band) is refined; the others hold a lower bound > band
        assert bool(same[evaluated].all()), block
        assert bool((coarse[~same] > band).all()) and bool((coarse[~same] <= full[~same] + 1e-6).all())
        assert fn.calls == 3 * int(evaluated.sum())  # the decoder ran exactly where min b ≤ band


def _ball_occupancy(res, centre, radius):
    xs = grid_coordinates(res).double().numpy()
    gx, gy, gz = np.meshgrid(xs, xs, xs, indexing="ij")
    return (gx - centre[0]) ** 2 + (gy - centre[1]) ** 2 + (gz - centre[2]) ** 2 < radius ** 2


def test_single_point_constant_radius_is_a_ball():
    c = np.array([0.05, -0.02, 0.03])
    mesh = mesh_envelope(constant(0.3), torch.tensor(c[None], dtype=torch.float32), resolution=128)
    assert mesh.is_watertight and mesh.volume > 0  # closed, outward oriented
    out = np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center - c)
    assert bool((out > 0).all())
    assert np.abs(np.linalg.norm(mesh.vertices - c, axis=1) - 0.3).max() < 0.5 / 128
    occ = occupancy_grid(mesh, 128, bounds=0.5)
    ball = _ball_occupancy(128, c, 0.3)
    iou = np.count_nonzero(occ & ball) / np.count_nonzero(occ | ball)
    assert iou >= 0.99, iou


def _capsule_distance(x, a, b, r):
    ab = b - a
    t = np.clip(((x - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(x - (a + t[:, None] * ab), axis=1) - r


def test_segment_of_points_constant_radius_is_a_capsule():
    a, b, r = np.array([-0.3, -0.1, 0.05]), np.array([0.25, 0.15, -0.1]), 0.12
    t = np.linspace(0, 1, 300)[:, None]
    medial = torch.tensor(a + t * (b - a), dtype=torch.float32)
    res = 96
    mesh = mesh_envelope(constant(r), medial, resolution=res)
    assert mesh.is_watertight and mesh.volume > 0
    d = np.abs(_capsule_distance(mesh.vertices, a, b, r))
    assert d.max() < 1.0 / res, d.max()
    expect = math.pi * r * r * np.linalg.norm(b - a) + 4 / 3 * math.pi * r ** 3
    assert mesh.volume == pytest.approx(expect, rel=0.02)


def test_mesh_stays_in_the_frame_and_is_closed_at_the_boundary():
    mesh = mesh_envelope(constant(0.62), torch.zeros(1, 3), resolution=48, half_extent=0.5)
    v = mesh.vertices
    assert v.min() >= -0.5 and v.max() <= 0.5
    assert mesh.is_watertight and mesh.volume > 0
    # the ball of radius 0.62 is cut by the frame faces: the caps lie on them
    assert np.isclose(np.abs(v).max(axis=1), 0.5).sum() > 100
    small = mesh_envelope(constant(0.2), torch.tensor([[0.1, 0.1, 0.1]]), resolution=32, half_extent=0.25)
    assert small.vertices.min() >= -0.25 and small.vertices.max() <= 0.25


def test_empty_field_and_input_errors():
    far = torch.tensor([[3.0, 3.0, 3.0]])
    with pytest.raises(ValueError, match=r"no surface in the frame: no grid point is inside .* 16\^3 grid"):
        mesh_envelope(constant(0.1), far, resolution=16)
    with pytest.raises(ValueError, match=r"medial must be a float tensor of shape \(N, 3\), got Tensor \(5, 2\)"):
        mesh_envelope(constant(0.1), torch.zeros(5, 2))
    with pytest.raises(ValueError, match=r"bounds must be a tensor of shape \(2,\) .* got Tensor \(3,\)"):
        envelope_field(constant(0.1), torch.zeros(2, 3), torch.zeros(4, 3), torch.zeros(3))
    with pytest.raises(ValueError, match=r"points must be a float tensor of shape \(P, 3\), got Tensor \(4,\)"):
        envelope_field_naive(constant(0.1), torch.zeros(2, 3), torch.zeros(4))
    with pytest.raises(ValueError, match="band must be a finite number >= 0, got -1.0"):
        envelope_field(constant(0.1), torch.zeros(2, 3), torch.zeros(4, 3), torch.ones(2), band=-1)
    with pytest.raises(ValueError, match="resolution must be an integer in"):
        mesh_envelope(constant(0.1), torch.zeros(1, 3), resolution=1)
    with pytest.raises(ValueError, match=r"field must be a cubic \(R, R, R\) grid with R >= 2, got shape \(4, 4\)"):
        mesh_from_field(np.zeros((4, 4)))


def test_min_bound_is_the_brute_force_minimum_and_bound_directions_can_be_given():
    from gem3d_bench.model.meshing import min_bound

    g = torch.Generator().manual_seed(5)
    medial = torch.rand(300, 3, generator=g) - 0.5
    bounds = torch.rand(300, generator=g) * 0.1
    pts = torch.rand(5000, 3, generator=g) - 0.5
    ref = (torch.linalg.norm(pts[:, None, :] - medial[None], dim=-1) - bounds).amin(1)
    assert torch.allclose(min_bound(medial, pts, bounds), ref, atol=1e-6)
    # given directions replace the Fibonacci set: the max over (±x) of r = 1 + d_x is 2
    dirs = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0]])
    r = bound_radii(lambda i, d: 1.0 + d[:, 0], 3, quantile=1.0, directions=dirs)
    assert torch.allclose(r, torch.full((3,), 2.0))
    with pytest.raises(ValueError, match=r"directions must be a \(D, 3\) tensor, got Tensor \(2,\)"):
        bound_radii(lambda i, d: d[:, 0], 3, directions=torch.ones(2))


def test_cpu_path_250_bound_directions_stays_within_tolerance_of_1000():
    """The CPU path (--bound-dirs 250) against the default 1000 directions on a hand-made anisotropic radius
    function: stated tolerance 0.5 % on the bounds, 99.9 % of the grid signs, 0.05 voxel mean vertex offset."""
    from scipy.spatial import cKDTree

    from gem3d_bench.model.meshing import mesh_from_field

    g = torch.Generator().manual_seed(3)
    t = torch.linspace(-0.3, 0.3, 150)
    medial = torch.stack([t, 0.1 * torch.sin(6 * t), torch.zeros_like(t)], 1)
    amp = 0.04 + 0.02 * torch.rand(150, generator=g)

    def fn(i, d):
        return amp[i] * (1 + 0.3 * d[:, 1] ** 2 + 0.2 * d[:, 0] * d[:, 2])

    b1000, b250 = bound_radii(fn, 150, 1000), bound_radii(fn, 150, 250)
    assert float(((b250 - b1000) / b1000).abs().max()) < 0.005
    g1000 = envelope_grid(fn, medial, 48, bounds=b1000)
    g250 = envelope_grid(fn, medial, 48, bounds=b250)
    assert float(((g1000 < 0) == (g250 < 0)).double().mean()) >= 0.999
    m1, m2 = mesh_from_field(g1000), mesh_from_field(g250)
    d = (cKDTree(m1.vertices).query(m2.vertices)[0].mean() + cKDTree(m2.vertices).query(m1.vertices)[0].mean()) / 2
    assert d * 48 < 0.05
