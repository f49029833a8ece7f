"""The longest side of a mesh's bounding box, in one compiled pass.

Why (issue #24, fourth round): the medial and raypairs stages take it for their tolerances (one voxel of a 256³ or
128³ grid over the shape) as ``float(np.ptp(vertices, axis=0).max())``; numpy's axis-0 reduction of a (V, 3) array
took 10 ms on 100k vertices, four times a shape. Min and max are exact, so the compiled pass gives the same value.
"""
from __future__ import annotations

import numba as nb
import numpy as np

# False: np.ptp, the previous path, kept as the reference (the same value, tested)
FAST_EXTENT = True


@nb.njit(cache=True, nogil=True)
def _longest_side_kernel(v):  # pragma: no cover - compiled
    lo = v[0].copy()
    hi = v[0].copy()
    for i in range(1, v.shape[0]):
        for a in range(3):
            lo[a] = min(lo[a], v[i, a])
            hi[a] = max(hi[a], v[i, a])
    return max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2])


def longest_side(mesh) -> float:
    """``float(np.ptp(mesh.vertices, axis=0).max())``: mesh with ``vertices`` (V, 3) float. Finite vertices, V >= 1,
    go through the compiled pass (the same value); anything else through np.ptp (its result or its error)."""
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    if not FAST_EXTENT or v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.isfinite(v).all():
        return float(np.ptp(v, axis=0).max())
    return float(_longest_side_kernel(v))
