"""Point clouds shared by the Chamfer kernel tests (test_metrics_chamfer_f32 / _ordered / _simd)."""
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
