"""Point-cloud pairs shared by the approximate-EMD kernel tests (gathered and float32-weight kernels)."""
from __future__ import annotations

import numpy as np

from chamfer_cases import surface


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
