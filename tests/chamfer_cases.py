"""Point clouds and one-direction kernel calls shared by the Chamfer kernel tests (test_metrics_chamfer_f32 /
_ordered / _simd / _keyed) and the approximate-EMD kernel tests (emd_cases)."""
import numpy as np


def surface(rng, kind, n):
    """(n, 3) float64 points on a torus, an ellipsoid, or (any other kind) a sphere rounded to 0.01, which gives
    duplicate points and exact distance ties."""
    u, v = rng.random(n) * 2 * np.pi, rng.random(n) * 2 * np.pi
    if kind == "torus":
        return np.stack([(0.3 + 0.1 * np.cos(v)) * np.cos(u), (0.3 + 0.1 * np.cos(v)) * np.sin(u),
                         0.1 * np.sin(v)], 1)
    p = rng.standard_normal((n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    if kind == "ellipsoid":
        return p * np.array([0.45, 0.2, 0.1])
    return np.round(p * 0.4, 2)


def kernel_cases(seed: int, many_leaves: bool = False) -> dict:
    """name → (x, y): the per-point cases of the float32 kernels (surfaces, ties, leaf shapes, 1-point clouds);
    ``many_leaves`` adds 8192-point clouds (256 leaves of 32 points)."""
    rng = np.random.default_rng(seed)
    far = surface(rng, "ellipsoid", 512) + 3.0
    same = surface(rng, "torus", 1024)
    cases = {
        "surfaces": (surface(rng, "torus", 2048), surface(rng, "ellipsoid", 2048)),
        "duplicates and ties": (surface(rng, "sphere", 1024), surface(rng, "sphere", 1024)),
        "uneven leaves": (surface(rng, "torus", 700), surface(rng, "ellipsoid", 333)),  # leaves of 21-22 points
        "mixed leaves": (surface(rng, "torus", 2016), surface(rng, "sphere", 1000)),  # leaves of 31 and 32 points
        "identical": (same, same.copy()),
        "far apart": (surface(rng, "torus", 512), far),
        "uniform": (rng.random((1024, 3)), rng.random((1024, 3))),
        "one point": (rng.random((1, 3)), rng.random((64, 3))),
        "one point each": (rng.random((1, 3)), rng.random((1, 3))),
        "tiny reference": (rng.random((512, 3)), rng.random((3, 3))),
    }
    if many_leaves:
        cases["many leaves"] = (surface(rng, "torus", 8192), surface(rng, "ellipsoid", 8192))
    return cases


def brute32(x, y):
    """Squared nearest distances of float32 points, float64 arithmetic (x (n, 3), y (m, 3))."""
    x, y = x.astype(np.float32).astype(np.float64), y.astype(np.float32).astype(np.float64)
    return np.concatenate([((x[s:s + 256, None] - y[None]) ** 2).sum(-1).min(1) for s in range(0, len(x), 256)])


def nn32(x, y, kernel):
    """Per-point squared distances (float32, x's input order) of one direction with one float32 kernel: "index"
    (chamfer_f32.nn_pair32), "ordered", "simd" / "simd_exact" and "keyed" / "keyed_exact" (the last four on
    split_halves of the index, as pairwise_chamfer calls them), "keyed_binned" ("keyed" on
    chamfer_build.build_indices_binned's index)."""
    from gem3d_bench.metrics.chamfer import build_index
    from gem3d_bench.metrics.chamfer_f32 import F32_LEAF_SIZE, nn_pair32
    from gem3d_bench.metrics.chamfer_keyed import nn_pair32_keyed, scan_keys
    from gem3d_bench.metrics.chamfer_ordered import nn_pair32_ordered
    from gem3d_bench.metrics.chamfer_simd import nn_pair32_simd, split_halves

    if kernel == "keyed_binned":
        from gem3d_bench.metrics.chamfer_build import build_indices_binned

        xi, yi = build_indices_binned(x[None], np.array([len(x)]), y[None], np.array([len(y)]), F32_LEAF_SIZE)
    else:
        xi = build_index(x[None], np.array([len(x)]), F32_LEAF_SIZE)
        yi = build_index(y[None], np.array([len(y)]), F32_LEAF_SIZE)
    if kernel.startswith(("simd", "keyed")) and kernel != "keyed_binned":
        xi, yi = split_halves(xi), split_halves(yi)
    lmax = max(xi.box.shape[1], yi.box.shape[1])
    lb, cd = np.empty(lmax), np.empty(lmax)
    d2 = np.full(len(x), np.nan, np.float32)
    xp, yp = xi.pts[0].astype(np.float32), yi.pts[0].astype(np.float32)
    args = (xp, xi.start[0], xi.nleaf[0], xi.box[0], yp, yi.start[0], yi.nleaf[0], yi.boxt[0],
            yi.boxt[0].astype(np.float32), d2)
    if kernel == "index":
        nn_pair32(*args, lb, cd)
    elif kernel == "ordered":
        nn_pair32_ordered(*args, lb, cd, np.empty(lmax, np.int64))
    elif kernel in ("simd", "simd_exact"):
        nn_pair32_simd(*args, lb, cd, np.empty(lmax, np.int64), np.empty(lmax, np.int64), kernel == "simd")
    elif kernel in ("keyed", "keyed_exact", "keyed_binned"):
        nn_pair32_keyed(*args, lb, cd, np.empty(scan_keys(lmax), np.int64), np.empty(1), kernel != "keyed_exact")
    else:
        raise ValueError(f"unknown kernel {kernel!r}")
    out = np.empty_like(d2)
    out[xi.perm[0]] = d2
    return out
