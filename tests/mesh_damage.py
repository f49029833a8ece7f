"""Synthetic mesh defects for watertighting tests and benches (not part of the package)."""
from __future__ import annotations

import numpy as np


def damage_mesh(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, *, delete: float = 0.03,
                flip: float = 0.03, duplicate: float = 0.03):
    """Typical Thingi10K defects, for evaluating watertighting: holes, flipped and duplicated faces.

    vertices : (V, 3) float ; faces : (F, 3) int ; delete / flip / duplicate : fractions of the
    faces (each at least one face when > 0), chosen at random with ``rng``.

    Returns vertices (V, 3) float64 (unchanged), faces (F', 3) int64.
    """
    f = np.array(faces, dtype=np.int64)
    n = len(f)

    def count(frac):
        return 0 if frac <= 0 else min(n - 1, max(1, int(round(frac * n))))

    keep = np.ones(n, bool)
    keep[rng.choice(n, count(delete), replace=False)] = False
    f = f[keep]
    fl = rng.choice(len(f), count(flip), replace=False)
    f[fl] = f[fl][:, ::-1]
    dup = f[rng.choice(len(f), count(duplicate), replace=False)]
    return np.asarray(vertices, dtype=np.float64), np.concatenate([f, dup])
