"""Normalisation into a canonical frame, recorded so outputs map back: x_norm = (x_raw - center) * scale."""
from __future__ import annotations

import numpy as np

from ..common.frames import FRAMES  # half extent of the target cube


def normalization(vertices: np.ndarray, frame: str = "unit_cube", padding: float = 0.0):
    """Centre the bounding box and scale its longest side to the frame's cube.

    vertices : (V, 3) float
    frame : "unit_cube" ([-0.5, 0.5]^3, GEM3D) or "sym_unit_cube" ([-1, 1]^3, 3DShape2VecSet)
    padding : fraction of the cube side left free on each side (0 = touch the faces)

    Returns center (3,) float64, scale float64.
    """
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {sorted(FRAMES)}, got {frame!r}")
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    center = (lo + hi) / 2.0
    extent = float((hi - lo).max())
    if not np.isfinite(extent) or extent <= 0:
        raise ValueError(f"degenerate bounding box (extent {extent})")
    scale = 2.0 * FRAMES[frame] * (1.0 - 2.0 * padding) / extent
    return center, scale


def apply(vertices: np.ndarray, center: np.ndarray, scale: float) -> np.ndarray:
    return (np.asarray(vertices, dtype=np.float64) - center) * scale

