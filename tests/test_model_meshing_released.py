"""``--meshing released``: the released direction set, per-candidate band rule and grid, against a
straightforward re-implementation of the released rule on a hand-made radius function."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gem3d_bench.model.meshing import bound_radii, envelope_field
from gem3d_bench.model.meshing_released import (RELEASED, fibonacci_sphere_released, mesh_from_released_field,
                                                released_axis, released_field_naive, released_grid)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _shape():
    g = torch.Generator().manual_seed(0)
    medial = (torch.rand(40, 3, generator=g) - 0.5) * 0.5
    amp = torch.rand(40, generator=g) * 0.08 + 0.04

    def fn(i, d):  # anisotropic: the 0.8-quantile is not a true bound
        return amp[i] * (1 + 0.4 * d[:, 0] * d[:, 1] + 0.3 * d[:, 2] ** 2)

    return medial, fn


def test_released_directions_run_along_y_with_both_poles():
    d = fibonacci_sphere_released(5).double()
    phi = math.pi * (math.sqrt(5.0) - 1.0)
    # by hand: y_i = 1 − i/2, x = cos(iφ)·sqrt(1 − y²), z = sin(iφ)·sqrt(1 − y²)
    assert torch.allclose(d[0], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    assert torch.allclose(d[4], torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64), atol=1e-7)
    r = math.sqrt(1 - 0.25)
    assert torch.allclose(d[1], torch.tensor([math.cos(phi) * r, 0.5, math.sin(phi) * r], dtype=torch.float64),
                          atol=1e-7)
    assert torch.allclose(fibonacci_sphere_released(1000).norm(dim=1), torch.ones(1000), atol=1e-6)
    with pytest.raises(ValueError, match="n must be a positive int, got 0"):
        fibonacci_sphere_released(0)


def test_released_axis_is_the_padded_arange():
    ax = released_axis(128, 0.5, 5, 1.02)
    step = 1.02 / 128
    assert len(ax) == 138 and ax[0] == pytest.approx(-0.51 - 5 * step) and ax[1] - ax[0] == pytest.approx(step)
    assert len(released_axis(128, 0.5, 8, 1.0)) == 144
    with pytest.raises(ValueError, match="padding must be an int >= 0, got -1"):
        released_axis(128, 0.5, -1, 1.0)


def test_per_candidate_rule_on_a_hand_case():
    # two medial points on the x axis; the query sits in the band of point 0 only
    medial = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])
    bounds = torch.tensor([0.1, 0.1])
    radius = {0: 0.05, 1: 0.25}  # point 1's real radius towards x is larger than its bound

    def fn(i, d):
        return torch.tensor([radius[int(k)] for k in i])

    x = torch.tensor([[0.11, 0.0, 0.0]])
    # b_0 = 0.01 ≤ 0.02: f_0 = 0.11 − 0.05 = 0.06; b_1 = 0.19 − 0.1 = 0.09 > band: kept as 0.09
    rel = envelope_field(fn, medial, x, bounds, 2, 0.02, per_candidate=True)
    assert float(rel[0]) == pytest.approx(0.06)
    # today's rule evaluates both candidates once the smallest bound is in the band: f_1 = 0.19 − 0.25
    today = envelope_field(fn, medial, x, bounds, 2, 0.02)
    assert float(today[0]) == pytest.approx(-0.06)
    assert float(released_field_naive(fn, medial, x, bounds, 2, 0.02)[0]) == pytest.approx(0.06)


@pytest.mark.parametrize("use", ["reconstruct", "generate"])
def test_released_grid_equals_the_straightforward_released_rule(use):
    medial, fn = _shape()
    dirs = fibonacci_sphere_released(1000)
    bounds = bound_radii(fn, 40, 1000, 0.8, directions=dirs)
    # the released bound: torch.quantile(r, 0.8) over the released directions
    r = torch.stack([fn(torch.full((1000,), i), dirs) for i in range(40)])
    assert torch.allclose(bounds, torch.quantile(r, 0.8, dim=1))
    field, axis = released_grid(fn, medial, 32, use=use, bounds=bounds)
    xs = torch.as_tensor(axis, dtype=torch.float32)
    pts = torch.stack(torch.meshgrid(xs, xs, xs, indexing="ij"), -1).reshape(-1, 3)
    ref = released_field_naive(fn, medial, pts, bounds, RELEASED[use]["num_candidates"], 0.02).reshape(field.shape)
    step = float(axis[1] - axis[0])
    near = ref <= 0.02 + step  # every sample marching cubes can read (see meshing_released's docstring)
    assert int(near.sum()) > 1000
    assert float((field - ref)[near].abs().max()) < 1e-6
    assert bool((field[~near] > 0.02).all())
    a = mesh_from_released_field(field, axis, use=use)
    b = mesh_from_released_field(ref, axis, use=use)
    assert len(a.faces) == len(b.faces) > 100 and np.array_equal(a.faces, b.faces)
    assert np.abs(a.vertices - b.vertices).max() < 1e-6
    # vertices as released: (idx − L/2)·scale/(L − 2p); a sample index j maps onto its own position
    n, p, sc = len(axis), RELEASED[use]["padding"], RELEASED[use]["shape_scale"]
    assert (np.arange(n) - n / 2) * sc / (n - 2 * p) == pytest.approx(axis, abs=1e-9)


def test_released_mesh_without_inside_is_a_value_error():
    medial = torch.tensor([[0.011, 0.017, 0.023]])  # no sample within 1e-4 of it
    with pytest.raises(ValueError, match="no surface on the released grid"):
        field, axis = released_grid(lambda i, d: torch.full((len(i),), 1e-4), medial, 16)
        mesh_from_released_field(field, axis)
