import numpy as np
import pytest

from gem3d_bench.metrics import fscore, normal_consistency
from gem3d_bench.metrics.chamfer import available_backends


@pytest.mark.parametrize("backend", available_backends())
def test_hand_computed_strict_threshold(backend):
    x = np.array([[0.0, 0, 0], [0.5, 0, 0]])
    y = np.array([[0.0, 0, 0]])
    # the second point of x lies exactly at the threshold: not counted (strict <)
    f = fscore(x, y, threshold=0.5, backend=backend)
    assert f.precision == pytest.approx(0.5) and f.recall == pytest.approx(1.0)
    assert f.fscore == pytest.approx(2 * 0.5 * 1.0 / 1.5)
    f2 = fscore(x, y, threshold=0.5000001, backend=backend)
    assert f2.precision == 1.0 and f2.fscore == 1.0
    far = fscore(x + 10, y, threshold=0.1, backend=backend)
    assert far.precision == 0 and far.recall == 0 and far.fscore == 0  # defined as 0, no NaN
    assert f.fscore.shape == () and f.fscore.dtype == np.float64


def test_against_brute_force_batched():
    rng = np.random.default_rng(0)
    X = rng.random((3, 300, 3))
    Y = rng.random((3, 200, 3))
    lx, ly = np.array([300, 120, 7]), np.array([200, 200, 50])
    res = fscore(X, Y, threshold=0.05, x_lengths=lx, y_lengths=ly)
    for i in range(3):
        x, y = X[i, :lx[i]], Y[i, :ly[i]]
        d = np.sqrt(((x[:, None] - y[None]) ** 2).sum(-1))
        p, r = (d.min(1) < 0.05).mean(), (d.min(0) < 0.05).mean()
        assert res.precision[i] == pytest.approx(p) and res.recall[i] == pytest.approx(r)
        assert res.fscore[i] == pytest.approx(0 if p + r == 0 else 2 * p * r / (p + r))


def test_bad_threshold_and_input():
    x = np.zeros((4, 3))
    for t in (0, -1, np.nan, "a"):
        with pytest.raises(ValueError, match="threshold must be a positive"):
            fscore(x, x, threshold=t)
    with pytest.raises(ValueError, match=r"y must have last dimension 3, got shape \(4, 2\)"):
        fscore(x, np.zeros((4, 2)), threshold=0.1)


def test_normal_consistency():
    rng = np.random.default_rng(1)
    x = rng.random((50, 3))
    n = rng.standard_normal((50, 3))
    # identical clouds and normals (up to sign and length): 1
    assert normal_consistency(x, n, x, -3 * n) == pytest.approx(1.0)
    # perpendicular normals: 0
    nx = np.tile([1.0, 0, 0], (50, 1))
    ny = np.tile([0.0, 1, 0], (50, 1))
    assert normal_consistency(x, nx, x, ny) == pytest.approx(0.0)
    # against brute force
    y = rng.random((40, 3))
    m = rng.standard_normal((40, 3))
    d = ((x[:, None] - y[None]) ** 2).sum(-1)
    un, um = n / np.linalg.norm(n, axis=1, keepdims=True), m / np.linalg.norm(m, axis=1, keepdims=True)
    acc = np.abs((un * um[d.argmin(1)]).sum(1)).mean()
    comp = np.abs((um * un[d.argmin(0)]).sum(1)).mean()
    assert normal_consistency(x, n, y, m) == pytest.approx(0.5 * (acc + comp), rel=1e-12)
    with pytest.raises(ValueError, match=r"x_normals must match x"):
        normal_consistency(x, n[:10], y, m)
