"""Point-cloud pairs shared by the approximate-EMD kernel tests (gathered and float32-weight kernels)."""
from __future__ import annotations

import numpy as np


def surface(rng, kind, n):
    u, v = rng.random(n) * 2 * np.pi, rng.random(n) * 2 * np.pi
    if kind == "torus":
        return np.stack([(0.3 + 0.1 * np.cos(v)) * np.cos(u), (0.3 + 0.1 * np.cos(v)) * np.sin(u),
                         0.1 * np.sin(v)], 1)
    p = rng.standard_normal((n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p * np.array([0.45, 0.2, 0.1])


def emd_cases():
    rng = np.random.default_rng(24)
    yield "uniform", rng.random((300, 3)) - 0.5, rng.random((300, 3)) - 0.5
    yield "sizes differ", rng.random((257, 3)) * 0.5, rng.random((130, 3)) * 0.5 + 0.05
    yield "surfaces", surface(rng, "torus", 1024), surface(rng, "ellipsoid", 1024)
    t = surface(rng, "torus", 400)
    yield "identical", t, t.copy()
    yield "duplicates", np.round(rng.random((200, 3)) * 4) / 4, np.round(rng.random((200, 3)) * 4) / 4
    # far apart: the sharp levels see no column at all (rows with no run), the flat ones some
    yield "far apart", rng.random((90, 3)) * 0.2, rng.random((70, 3)) * 0.2 + np.array([1.5, 0.0, 0.0])
    yield "one point", np.zeros((1, 3)), rng.random((5, 3))
