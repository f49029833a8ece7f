import numpy as np
import pytest

from gem3d_bench.metrics import chamfer_distance, nearest_neighbor
from gem3d_bench.metrics.chamfer import CONVENTIONS, available_backends

BACKENDS = available_backends()


def brute_d2(x, y):
    return ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)


def brute_cd(x, y, convention):
    d = brute_d2(x, y)
    a, b = d.min(1), d.min(0)
    if convention == "pointflow":
        return a.mean() + b.mean()
    if convention == "onet_l1":
        return 0.5 * (np.sqrt(a).mean() + np.sqrt(b).mean())
    return np.sqrt(a).mean() + np.sqrt(b).mean()


@pytest.mark.parametrize("backend", BACKENDS)
def test_hand_computed(backend):
    x = np.array([[0.0, 0, 0], [1, 0, 0]])
    y = np.array([[0.0, 0, 0]])
    # x→y distances (0, 1), y→x distance (0)
    assert chamfer_distance(x, y, convention="pointflow", backend=backend) == pytest.approx(0.5)
    assert chamfer_distance(x, y, convention="onet_l1", backend=backend) == pytest.approx(0.25)
    assert chamfer_distance(x, y, convention="3ds2vs", backend=backend) == pytest.approx(0.5)
    x2 = np.array([[0.0, 0, 0], [2, 0, 0]])  # distances (0, 2): squared convention sees 4
    assert chamfer_distance(x2, y, convention="pointflow", backend=backend) == pytest.approx(2.0)
    assert chamfer_distance(x2, y, convention="3ds2vs", backend=backend) == pytest.approx(1.0)
    out = chamfer_distance(x, y, convention="3ds2vs", backend=backend)
    assert out.shape == () and out.dtype == np.float64


def _clouds(rng, kind, n):
    if kind == "uniform":
        return rng.random((n, 3))
    if kind == "clustered":  # tight clusters stress the pruning bounds
        c = rng.random((4, 3))
        return c[rng.integers(4, size=n)] + 1e-3 * rng.standard_normal((n, 3))
    if kind == "plane":  # flat: zero-width leaf boxes
        p = rng.random((n, 3))
        p[:, 2] = 0.25
        return p
    if kind == "line":  # boxes of zero width in two axes; many leaves tie on their bounds
        p = np.zeros((n, 3))
        p[:, 0] = rng.random(n)
        return p
    # grid with exact duplicates and ties
    g = np.round(rng.random((n, 3)) * 4) / 4
    return g


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kind", ["uniform", "clustered", "plane", "line", "grid"])
@pytest.mark.parametrize("n,m", [(1, 1), (5, 300), (300, 7), (257, 513), (1000, 1000)])
def test_against_brute_force(backend, kind, n, m):
    rng = np.random.default_rng(n * 31 + m)
    x, y = _clouds(rng, kind, n), _clouds(rng, kind, m)
    for conv in CONVENTIONS:
        got = chamfer_distance(x, y, convention=conv, backend=backend)
        assert got == pytest.approx(brute_cd(x, y, conv), rel=1e-12, abs=1e-15)
    d2, idx = nearest_neighbor(x, y, backend=backend)
    ref = brute_d2(x, y)
    np.testing.assert_allclose(d2, ref.min(1), rtol=1e-12, atol=1e-300)
    # the index points at a nearest point (ties may pick either)
    np.testing.assert_allclose(ref[np.arange(n), idx], ref.min(1), rtol=1e-12, atol=1e-300)
    if kind == "uniform":
        np.testing.assert_array_equal(idx, ref.argmin(1))


def test_batch_size_independence_and_padding():
    rng = np.random.default_rng(0)
    xs = [rng.random((k, 3)) for k in (10, 200, 77, 1)]
    ys = [rng.random((k, 3)) for k in (50, 3, 200, 64)]
    single = np.array([chamfer_distance(x, y, convention="3ds2vs") for x, y in zip(xs, ys)])
    N, M = 200, 200
    X = np.full((4, N, 3), np.nan)  # padding may hold anything
    Y = np.full((4, M, 3), 1e30)
    for i, (x, y) in enumerate(zip(xs, ys)):
        X[i, :len(x)] = x
        Y[i, :len(y)] = y
    batched = chamfer_distance(X, Y, convention="3ds2vs", x_lengths=[len(x) for x in xs],
                               y_lengths=np.array([len(y) for y in ys]))
    assert batched.shape == (4,)
    np.testing.assert_allclose(batched, single, rtol=1e-13)
    # same clouds in a batch of one and inside a larger batch
    same = rng.random((6, 100, 3))
    other = rng.random((6, 120, 3))
    full = chamfer_distance(same, other, convention="pointflow")
    for i in range(6):
        assert chamfer_distance(same[i:i + 1], other[i:i + 1], convention="pointflow")[0] == pytest.approx(full[i],
                                                                                                          rel=1e-14)
    d2, idx = nearest_neighbor(X, Y, x_lengths=[len(x) for x in xs], y_lengths=[len(y) for y in ys])
    assert np.isnan(d2[0, 10:]).all() and (idx[0, 10:] == -1).all()


def test_torch_inputs_and_backends_agree():
    import torch
    rng = np.random.default_rng(3)
    x = rng.random((3, 400, 3)).astype(np.float32)
    y = rng.random((3, 300, 3)).astype(np.float32)
    for conv in CONVENTIONS:
        a = chamfer_distance(x, y, convention=conv)
        b = chamfer_distance(torch.from_numpy(x), torch.from_numpy(y), convention=conv)
        c = chamfer_distance(torch.from_numpy(x), torch.from_numpy(y), convention=conv, backend="torch")
        assert b.dtype == np.float64
        np.testing.assert_allclose(a, b, rtol=1e-14)
        np.testing.assert_allclose(a, c, rtol=1e-12)


def test_real_cloud_against_scipy(shared_data):
    from scipy.spatial import cKDTree

    f = shared_data / "gem3d_outputs" / "reference_pointclouds" / "03636649_eb1c735af1339e294b3c42e318f3affc.npz"
    pts = np.load(f)["points"].astype(np.float64)
    rng = np.random.default_rng(0)
    a = pts[rng.choice(len(pts), 20000, replace=False)]
    b = pts[rng.choice(len(pts), 15000, replace=False)] + 1e-3
    dab = cKDTree(b).query(a)[0]
    dba = cKDTree(a).query(b)[0]
    got = chamfer_distance(a, b, convention="3ds2vs")
    assert got == pytest.approx(dab.mean() + dba.mean(), rel=1e-12)
    got = chamfer_distance(a, b, convention="pointflow")
    assert got == pytest.approx((dab ** 2).mean() + (dba ** 2).mean(), rel=1e-12)


@pytest.mark.parametrize("bad,msg", [
    (np.zeros((5, 2)), r"x must have last dimension 3, got shape \(5, 2\)"),
    (np.zeros(5), r"x must have shape \(B, N, 3\) or \(N, 3\), got shape \(5,\)"),
    (np.zeros((1, 2, 5, 3)), r"x must have shape .* got shape \(1, 2, 5, 3\)"),
    (np.zeros((0, 3)), r"x is an empty point cloud, got shape \(1, 0, 3\)|x is an empty point cloud"),
    (np.array([[0.0, np.nan, 0]]), r"x contains NaN or inf \(first at point 0\)"),
    (np.array([[0.0, np.inf, 0]]), r"x contains NaN or inf"),
    (np.array([["a", "b", "c"]]), r"x must hold real numbers, got shape \(1, 3\), dtype <U1"),
])
def test_bad_input(bad, msg):
    with pytest.raises(ValueError, match=msg):
        chamfer_distance(bad, np.zeros((4, 3)), convention="3ds2vs")


def test_bad_arguments():
    x = np.zeros((2, 4, 3))
    with pytest.raises(ValueError, match=r"convention must be one of 'pointflow', 'onet_l1', '3ds2vs', got 'l2'"):
        chamfer_distance(x, x, convention="l2")
    with pytest.raises(TypeError):
        chamfer_distance(x, x)  # no default convention
    with pytest.raises(ValueError, match=r"same batch size, got x shape \(2, 4, 3\).* y shape \(3, 4, 3\)"):
        chamfer_distance(x, np.zeros((3, 4, 3)), convention="3ds2vs")
    with pytest.raises(ValueError, match=r"both be batched"):
        chamfer_distance(x, np.zeros((4, 3)), convention="3ds2vs")
    with pytest.raises(ValueError, match=r"x_lengths must lie in \[1, 4\].*got min 0, max 4"):
        chamfer_distance(x, x, convention="3ds2vs", x_lengths=[0, 4])
    with pytest.raises(ValueError, match=r"y_lengths must be integers of shape \(2,\), got shape \(3,\)"):
        chamfer_distance(x, x, convention="3ds2vs", y_lengths=[1, 2, 3])
    with pytest.raises(ValueError, match=r"backend must be one of"):
        chamfer_distance(x, x, convention="3ds2vs", backend="faiss")
