"""emd_approx_torch (the dense torch form of Fan et al.'s matcher, for bench/gpu.py) against the references."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from gem3d_bench.metrics.emd import earth_movers_distance, emd_approx_torch  # noqa: E402
from gem3d_bench.metrics.reference import numpy_approxmatch  # noqa: E402


def test_matches_numpy_reference_and_numba_kernel():
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.5, 0.5, (3, 200, 3))
    y = rng.uniform(-0.5, 0.5, (3, 150, 3))  # unequal sizes: masses max(n, m) / n
    got = emd_approx_torch(x, y)
    ref = np.array([numpy_approxmatch(x[i], y[i]) for i in range(3)])
    np.testing.assert_allclose(got, ref, rtol=1e-10)
    np.testing.assert_allclose(got, earth_movers_distance(x, y, method="approx"), rtol=1e-8)
    # torch input, float32 computation: within float32 rounding
    g32 = emd_approx_torch(torch.as_tensor(x), torch.as_tensor(y), dtype=torch.float32)
    np.testing.assert_allclose(g32, ref, rtol=1e-4)


def test_hand_case_and_unbatched():
    # one point each: all mass moves at the first level, cost = the distance
    x = np.zeros((1, 3))
    y = np.array([[0.003, 0.004, 0.0]])
    # (the 1e-9 guards of the original leave ~1.5e-9 of the mass to the later, flatter levels)
    assert float(emd_approx_torch(x, y)) == pytest.approx(0.005, rel=1e-8)


def test_refuses_bad_input():
    with pytest.raises(ValueError, match=r"\(2, 4\)"):
        emd_approx_torch(np.zeros((2, 4)), np.zeros((2, 3)))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device: the cuda path needs a GPU machine")
def test_cuda_matches_cpu():
    rng = np.random.default_rng(4)
    x, y = rng.uniform(-0.5, 0.5, (2, 300, 3)), rng.uniform(-0.5, 0.5, (2, 300, 3))
    np.testing.assert_allclose(emd_approx_torch(x, y, device="cuda"), emd_approx_torch(x, y), rtol=1e-9)
