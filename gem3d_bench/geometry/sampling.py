"""Surface sampling and farthest point sampling (FPS).

``sample_surface`` draws area-weighted uniform samples with a caller-given
generator (so a shape's samples depend only on its seed). ``farthest_point_sample``
is the standard greedy FPS (each new point maximises its distance to the chosen
set), compiled with numba; ties resolve to the lowest index, so the result is a
pure function of the input and ``start``.
"""
from __future__ import annotations

import numba as nb
import numpy as np


def sample_surface(mesh, n: int, rng: np.random.Generator):
    """Uniform area-weighted samples on a triangle mesh.

    mesh : trimesh.Trimesh with F > 0 faces of positive total area
    n : number of samples
    rng : numpy Generator (the only source of randomness)

    Returns points (n, 3) float64, normals (n, 3) float64 (unit face normals, zero for
    degenerate faces), face_index (n,) int64.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    tris = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
    if len(tris) == 0:
        raise ValueError("mesh has no faces")
    e1 = tris[:, 1] - tris[:, 0]
    e2 = tris[:, 2] - tris[:, 0]
    cross = np.cross(e1, e2)
    dbl_area = np.linalg.norm(cross, axis=1)
    total = dbl_area.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("mesh has zero or non-finite surface area")
    cdf = np.cumsum(dbl_area)
    cdf /= cdf[-1]
    face = np.searchsorted(cdf, rng.random(n), side="right")
    np.minimum(face, len(tris) - 1, out=face)
    u = rng.random((n, 2))
    flip = u.sum(axis=1) > 1.0  # fold the unit square onto the triangle
    u[flip] = 1.0 - u[flip]
    pts = tris[face, 0] + u[:, :1] * e1[face] + u[:, 1:] * e2[face]
    with np.errstate(invalid="ignore", divide="ignore"):
        fn = cross / dbl_area[:, None]
    fn[~np.isfinite(fn)] = 0.0
    return pts, fn[face], face.astype(np.int64)


@nb.njit(cache=True, nogil=True)
def _fps_kernel(pts: np.ndarray, k: int, start: int) -> np.ndarray:
    n = pts.shape[0]
    out = np.empty(k, dtype=np.int64)
    dist = np.full(n, np.inf)
    cur = start
    for i in range(k):
        out[i] = cur
        cx, cy, cz = pts[cur, 0], pts[cur, 1], pts[cur, 2]
        best = -1.0
        best_j = 0
        for j in range(n):
            dx = pts[j, 0] - cx
            dy = pts[j, 1] - cy
            dz = pts[j, 2] - cz
            d = dx * dx + dy * dy + dz * dz
            if d < dist[j]:
                dist[j] = d
            if dist[j] > best:
                best = dist[j]
                best_j = j
        cur = best_j
    return out


def farthest_point_sample(points: np.ndarray, k: int, *, start: int = 0) -> np.ndarray:
    """Greedy farthest point sampling.

    points : (N, 3) float array (computed in float64)
    k : number of indices to return, 1 <= k <= N
    start : index of the first chosen point

    Returns indices (k,) int64 into ``points``, distinct, in selection order.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    n = pts.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, {n}] for {n} points, got {k}")
    if not 0 <= start < n:
        raise ValueError(f"start must be in [0, {n}), got {start}")
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    if not np.isfinite(pts).all():
        raise ValueError("points contain NaN or inf")
    return _fps_kernel(pts, int(k), int(start))


def fps_surface(mesh, k: int, dense: int, rng: np.random.Generator):
    """FPS of a dense uniform surface sample (the convention of GEM3D's evaluation).

    Returns points (k, 3) float64, normals (k, 3) float64, plus the dense sample
    (dense_points (dense, 3), dense_normals (dense, 3)) so callers can reuse it.
    """
    pts, nrm, _ = sample_surface(mesh, dense, rng)
    start = int(rng.integers(dense))
    idx = farthest_point_sample(pts, k, start=start)
    return pts[idx], nrm[idx], pts, nrm
