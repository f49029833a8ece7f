import itertools

import numpy as np
import pytest

from gem3d_bench.metrics import earth_movers_distance, emd_approx_pair, emd_exact_pair
from gem3d_bench.metrics.emd import _exp_array, approx_transported_mass
from gem3d_bench.metrics.reference import numpy_approxmatch


def brute_exact(x, y):
    d = np.sqrt(((x[:, None] - y[None]) ** 2).sum(-1))
    return min(d[np.arange(len(x)), list(p)].mean() for p in itertools.permutations(range(len(y))))


def test_hand_computed():
    x = np.array([[0.0, 0, 0], [1, 0, 0]])
    y = np.array([[0.0, 0, 1], [1, 0, 1]])
    assert earth_movers_distance(x, y, method="exact") == pytest.approx(1.0)
    # crossing is worse: the optimum pairs (0,0) with (0,0,1), never diagonally
    y2 = np.array([[1.0, 0, 0], [0, 0, 0]])
    assert earth_movers_distance(x, y2, method="exact") == pytest.approx(0.0)
    out = earth_movers_distance(x, y, method="approx")
    assert out.shape == () and out.dtype == np.float64


@pytest.mark.parametrize("n", [1, 2, 3, 5, 7])
def test_exact_against_permutations(n):
    rng = np.random.default_rng(n)
    for _ in range(3):
        x, y = rng.random((n, 3)), rng.random((n, 3))
        assert emd_exact_pair(x, y) == pytest.approx(brute_exact(x, y), rel=1e-12)


def test_exact_against_independent_matching():
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import min_weight_full_bipartite_matching

    rng = np.random.default_rng(1)
    x, y = rng.random((60, 3)), rng.random((60, 3))
    d = np.sqrt(((x[:, None] - y[None]) ** 2).sum(-1))
    r, c = min_weight_full_bipartite_matching(csr_matrix(d + 1e-12))  # LAPJVsp, another algorithm
    assert earth_movers_distance(x, y, method="exact") == pytest.approx(d[r, c].mean(), rel=1e-10)


def test_exp_kernel():
    z = -np.concatenate([np.linspace(0, 100, 20001), [0.0, 1e-300, 50.5, 99.999]])
    out = np.empty_like(z)
    _exp_array(z, out)
    np.testing.assert_allclose(out, np.exp(z), rtol=2e-15, atol=0)
    _exp_array(np.array([-100.5, -1e4]), out[:2])
    assert (out[:2] == 0).all()  # below the cutoff


@pytest.mark.parametrize("n,m,scale", [(40, 40, 1.0), (300, 300, 0.5), (257, 130, 1.0), (64, 200, 2.0)])
def test_approx_against_numpy_transcription(n, m, scale):
    rng = np.random.default_rng(n + m)
    x = rng.random((n, 3)) * scale
    y = rng.random((m, 3)) * scale + 0.05
    # float32 square roots in the cost: relative error < 6e-8 (module docstring)
    assert emd_approx_pair(x, y) == pytest.approx(numpy_approxmatch(x, y), rel=1e-7)


def test_approx_upper_bounds_exact_random_and_real(shared_data):
    rng = np.random.default_rng(5)
    for _ in range(3):
        x, y = rng.random((256, 3)) - 0.5, rng.random((256, 3)) - 0.5
        a, e = emd_approx_pair(x, y), emd_exact_pair(x, y)
        assert e <= a <= 1.6 * e
    f = shared_data / "gem3d_outputs" / "reference_pointclouds" / "03636649_eb1c735af1339e294b3c42e318f3affc.npz"
    pts = np.load(f)["points"].astype(np.float64)
    skel = np.load(str(f).replace(".npz", "_clean_skel.npz"))
    skel = skel[skel.files[0]].astype(np.float64)
    pairs = [(pts[rng.choice(len(pts), 1024, replace=False)], pts[rng.choice(len(pts), 1024, replace=False)]),
             (pts[rng.choice(len(pts), 1024, replace=False)], skel[rng.choice(len(skel), 1024, replace=False)])]
    for x, y in pairs:
        a, e = emd_approx_pair(x, y), emd_exact_pair(x, y)
        assert e <= a <= 1.6 * e, (a, e)
        assert approx_transported_mass(x, y) > 0.99


def test_batched_padded_torch():
    rng = np.random.default_rng(2)
    X = rng.random((3, 120, 3))
    Y = rng.random((3, 120, 3))
    lens = np.array([120, 50, 90])
    single = [emd_approx_pair(X[i, :lens[i]], Y[i, :lens[i]]) for i in range(3)]
    Xp, Yp = X.copy(), Y.copy()
    for i in range(3):
        Xp[i, lens[i]:] = np.nan
        Yp[i, lens[i]:] = 7.0
    got = earth_movers_distance(Xp, Yp, method="approx", x_lengths=lens, y_lengths=lens)
    np.testing.assert_allclose(got, single, rtol=1e-12)
    ex = earth_movers_distance(Xp, Yp, method="exact", x_lengths=lens, y_lengths=lens)
    np.testing.assert_allclose(ex, [emd_exact_pair(X[i, :lens[i]], Y[i, :lens[i]]) for i in range(3)], rtol=1e-12)
    import torch
    got_t = earth_movers_distance(torch.from_numpy(X), torch.from_numpy(Y), method="approx")
    np.testing.assert_allclose(got_t, earth_movers_distance(X, Y, method="approx"), rtol=1e-14)


def test_bad_input():
    x = np.zeros((10, 3))
    with pytest.raises(ValueError, match=r"exact EMD needs clouds of equal size, got x shape \(1, 10, 3\).*"
                                         r"y shape \(1, 9, 3\)"):
        earth_movers_distance(x, np.zeros((9, 3)), method="exact")
    with pytest.raises(ValueError, match=r"method must be one of 'exact', 'approx', got 'sinkhorn'"):
        earth_movers_distance(x, x, method="sinkhorn")
    with pytest.raises(ValueError, match=r"y contains NaN or inf"):
        earth_movers_distance(x, np.full((10, 3), np.nan), method="approx")
    with pytest.raises(ValueError, match=r"x must have last dimension 3, got shape \(10, 4\)"):
        earth_movers_distance(np.zeros((10, 4)), x, method="approx")
    with pytest.raises(ValueError, match=r"y is an empty point cloud"):
        earth_movers_distance(x, np.zeros((0, 3)), method="approx")


@pytest.mark.parametrize("gap", [0, 1, 16, 4096])
def test_approx_rows_do_not_depend_on_buffer_addresses(gap):
    """The row kernels' sums must not depend on where their scratch buffers lie in memory.

    LLVM guards a vectorised loop that stores by address checks; when buffers lie close
    together the scalar fallback runs, and a reduction in that loop would sum in another order.
    The first-level sum once lived in such a loop: its last bits then followed the heap layout
    (a Ray worker and the driver disagreed on ``mmd_emd`` in the 17th digit). Adjacent views of
    one buffer (gap 0, 1, 16 float64) trip those checks; a gap of 4096 does not.
    """
    from gem3d_bench.metrics.chamfer import build_index
    from gem3d_bench.metrics.emd import _first_rows, _fused_rows

    rng = np.random.default_rng(5)
    n = m = 37
    xp = build_index(rng.normal(size=(1, n, 3)), np.array([n])).pts[0]
    yp = build_index(rng.normal(size=(1, m, 3)), np.array([m])).pts[0]
    runs = np.array([[0, m]], np.int64)

    def rows(g):
        buf = np.zeros(4 * (m + g))
        remain_r, e, col, ratio_r = (buf[i * (m + g): i * (m + g) + m] for i in range(4))
        remain_r[:] = np.linspace(0.5, 1.5, m)
        ratio_r[:] = np.linspace(0.2, 0.9, m)
        ratio_l, remain_l = np.zeros(n), np.ones(n)
        _first_rows(xp, 0, n, yp, runs, 1, 0.5, remain_l, remain_r, ratio_l, col, e)
        first = np.concatenate([ratio_l, col])
        nxt = np.zeros(n)
        cost = _fused_rows(xp, 0, n, yp, runs, 1, 2.0, 0.5, True, remain_l, remain_r, ratio_l, ratio_r, nxt, col, e)
        return np.concatenate([first, [cost], remain_l, nxt, col])

    far = rows(100_000)
    assert np.array_equal(rows(gap), far)  # bit for bit, not approximately
