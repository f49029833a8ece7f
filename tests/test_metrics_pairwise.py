import numpy as np
import pytest

from gem3d_bench.metrics import chamfer_distance, earth_movers_distance, pairwise_chamfer, pairwise_emd
from gem3d_bench.metrics.chamfer import CONVENTIONS
from gem3d_bench.metrics.pairwise import TILE


def _sets(rng, ns, nr, n, m):
    S = rng.random((ns, n, 3))
    R = rng.random((nr, m, 3)) + 0.1
    return S, R


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_pairwise_chamfer_matches_pairs_across_tiles(convention):
    rng = np.random.default_rng(0)
    S, R = _sets(rng, TILE + 3, 5, 24, 17)  # more rows than one tile
    sl = rng.integers(1, 25, len(S))
    rl = rng.integers(1, 18, len(R))
    D = pairwise_chamfer(S, R, convention=convention, S_lengths=sl, R_lengths=rl)
    assert D.shape == (len(S), len(R)) and D.dtype == np.float64
    for i in range(0, len(S), 7):
        for j in range(len(R)):
            ref = chamfer_distance(S[i, :sl[i]], R[j, :rl[j]], convention=convention)
            assert D[i, j] == pytest.approx(float(ref), rel=1e-13)
    D1 = pairwise_chamfer(S, R, convention=convention, S_lengths=sl, R_lengths=rl, n_threads=1)
    np.testing.assert_array_equal(D, D1)


def _surface(rng, kind, n):
    u, v = rng.random(n) * 2 * np.pi, rng.random(n) * 2 * np.pi
    if kind == "torus":
        return np.stack([(0.3 + 0.1 * np.cos(v)) * np.cos(u), (0.3 + 0.1 * np.cos(v)) * np.sin(u), 0.1 * np.sin(v)], 1)
    p = rng.standard_normal((n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    if kind == "ellipsoid":
        return p * np.array([0.45, 0.2, 0.1])
    return np.round(p * 0.4, 2)  # quantised sphere: duplicate points and exact ties


def _brute_nn_d2(x, y):
    d2 = np.concatenate([((x[s:s + 512, None] - y[None]) ** 2).sum(-1).min(1) for s in range(0, len(x), 512)])
    return d2


def test_pairwise_chamfer_exact_on_surface_clouds():
    # the regime the kernel is tuned for: 2048-point surface samples of different shapes, one far away
    rng = np.random.default_rng(5)
    S = np.stack([_surface(rng, k, 2048) for k in ("torus", "ellipsoid", "sphere")])
    R = np.stack([_surface(rng, k, 2048) for k in ("sphere", "torus")] + [_surface(rng, "ellipsoid", 2048) + 3.0])
    sl = np.array([2048, 1500, 2048])
    rl = np.array([2048, 2048, 999])
    for conv in CONVENTIONS:
        D = pairwise_chamfer(S, R, convention=conv, S_lengths=sl, R_lengths=rl)
        for i in range(3):
            for j in range(3):
                x, y = S[i, :sl[i]], R[j, :rl[j]]
                a, b = _brute_nn_d2(x, y), _brute_nn_d2(y, x)
                ref = {"pointflow": a.mean() + b.mean(), "onet_l1": 0.5 * (np.sqrt(a).mean() + np.sqrt(b).mean()),
                       "3ds2vs": np.sqrt(a).mean() + np.sqrt(b).mean()}[conv]
                assert D[i, j] == pytest.approx(ref, rel=1e-12)


def test_pairwise_chamfer_torch_device():
    import torch
    rng = np.random.default_rng(1)
    S, R = _sets(rng, 4, 6, 300, 200)
    rl = np.array([200, 10, 150, 1, 200, 77])
    for conv in CONVENTIONS:
        a = pairwise_chamfer(S, R, convention=conv, R_lengths=rl)
        b = pairwise_chamfer(torch.from_numpy(S), torch.from_numpy(R), convention=conv, R_lengths=rl, device="cpu",
                             max_block_bytes=300 * 200 * 16 * 2)  # forces several column blocks
        np.testing.assert_allclose(a, b, rtol=1e-12)


def test_pairwise_emd():
    rng = np.random.default_rng(2)
    S, R = _sets(rng, 3, 4, 64, 64)
    D = pairwise_emd(S, R, method="approx")
    for i in range(3):
        ref = earth_movers_distance(np.repeat(S[i:i + 1], 4, 0), R, method="approx")
        np.testing.assert_allclose(D[i], ref, rtol=1e-12)
    E = pairwise_emd(S[:2, :7], R[:2, :7], method="exact", n_threads=2)
    for i in range(2):
        for j in range(2):
            assert E[i, j] == pytest.approx(float(earth_movers_distance(S[i, :7], R[j, :7], method="exact")))
    assert (D[:2, :2] >= pairwise_emd(S[:2], R[:2], method="exact") - 1e-12).all()


def test_bad_input():
    S = np.zeros((3, 5, 3))
    with pytest.raises(ValueError, match=r"S must be a batch of clouds \(\|S\|, N, 3\), got shape \(5, 3\)"):
        pairwise_chamfer(np.zeros((5, 3)), S, convention="3ds2vs")
    with pytest.raises(ValueError, match=r"R contains NaN or inf"):
        pairwise_chamfer(S, np.full((2, 5, 3), np.nan), convention="3ds2vs")
    with pytest.raises(ValueError, match=r"convention must be one of"):
        pairwise_chamfer(S, S, convention="l1")
    with pytest.raises(ValueError, match=r"exact EMD needs clouds of equal size"):
        pairwise_emd(S, np.zeros((2, 4, 3)), method="exact")


def test_cuda_device_agrees_when_available():
    import torch

    if not torch.cuda.is_available():
        pytest.skip(f"no CUDA device (torch {torch.__version__}): the cuda path needs a GPU machine")
    rng = np.random.default_rng(4)
    S, R = _sets(rng, 5, 3, 500, 400)
    for conv in CONVENTIONS:
        np.testing.assert_allclose(pairwise_chamfer(S, R, convention=conv, device="cuda"),
                                   pairwise_chamfer(S, R, convention=conv), rtol=1e-12)
        x = torch.from_numpy(S[:3]).cuda()
        np.testing.assert_allclose(chamfer_distance(x, torch.from_numpy(R).cuda(), convention=conv, backend="torch"),
                                   chamfer_distance(S[:3], R, convention=conv), rtol=1e-12)
