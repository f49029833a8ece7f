"""The float32 Chamfer-matrix kernel (pairwise_chamfer(precision="float32")) against the float64 reference."""
from __future__ import annotations

import numpy as np
import pytest

from gem3d_bench.metrics.chamfer import CONVENTIONS
from gem3d_bench.metrics.chamfer_f32 import F32_RTOL
from gem3d_bench.metrics.pairwise import TILE, pairwise_chamfer

from chamfer_cases import surface as _surface


def _brute(x, y):
    return np.concatenate([((x[s:s + 512, None] - y[None]) ** 2).sum(-1).min(1) for s in range(0, len(x), 512)])


def test_float32_within_tolerance_of_float64_and_brute_force():
    rng = np.random.default_rng(5)
    S = np.stack([_surface(rng, k, 2048) for k in ("torus", "ellipsoid", "sphere")])
    R = np.stack([_surface(rng, k, 2048) for k in ("sphere", "torus")] + [_surface(rng, "ellipsoid", 2048) + 3.0])
    sl, rl = np.array([2048, 1500, 2048]), np.array([2048, 2048, 999])
    for conv in CONVENTIONS:
        d64 = pairwise_chamfer(S, R, convention=conv, S_lengths=sl, R_lengths=rl)
        d32 = pairwise_chamfer(S, R, convention=conv, S_lengths=sl, R_lengths=rl, precision="float32")
        assert d32.dtype == np.float64
        np.testing.assert_allclose(d32, d64, rtol=F32_RTOL)
        assert not np.array_equal(d32, d64)  # it is the float32 kernel that ran
    x, y = S[0], R[1]  # torus vs torus, brute force by hand
    a, b = _brute(x, y), _brute(y, x)
    got = pairwise_chamfer(x[None], y[None], convention="3ds2vs", precision="float32")[0, 0]
    assert got == pytest.approx(np.sqrt(a).mean() + np.sqrt(b).mean(), rel=F32_RTOL)


def test_float32_hand_case_and_tiles():
    # two points vs one: d = 0.3 and 0.4 one way, 0.3 the other (pointflow: (0.09 + 0.16) / 2 + 0.09)
    x = np.array([[[0.0, 0.0, 0.0], [0.0, 0.7, 0.0]]])
    y = np.array([[[0.0, 0.3, 0.0]]])
    assert pairwise_chamfer(x, y, convention="pointflow", precision="float32")[0, 0] == pytest.approx(
        0.125 + 0.09, rel=1e-6)
    rng = np.random.default_rng(0)
    S, R = rng.random((TILE + 3, 40, 3)), rng.random((5, 33, 3))
    sl, rl = rng.integers(1, 41, len(S)), rng.integers(1, 34, len(R))
    a = pairwise_chamfer(S, R, convention="onet_l1", S_lengths=sl, R_lengths=rl, precision="float32")
    b = pairwise_chamfer(S, R, convention="onet_l1", S_lengths=sl, R_lengths=rl, precision="float32", n_threads=1)
    np.testing.assert_array_equal(a, b)  # each pair on its own: threads and tiles do not change a value
    np.testing.assert_allclose(a, pairwise_chamfer(S, R, convention="onet_l1", S_lengths=sl, R_lengths=rl),
                               rtol=F32_RTOL)


def test_precision_refused_with_its_name():
    with pytest.raises(ValueError, match="precision"):
        pairwise_chamfer(np.zeros((1, 4, 3)), np.zeros((1, 4, 3)), convention="3ds2vs", precision="half")
