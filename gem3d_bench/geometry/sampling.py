"""Surface sampling and farthest point sampling (FPS).

``sample_surface`` draws area-weighted uniform samples with a caller-given
generator (so a shape's samples depend only on its seed). ``farthest_point_sample``
is the standard greedy FPS (each new point maximises its distance to the chosen
set); ties resolve to the lowest index, so the result is a pure function of the
input and ``start``.

For large inputs FPS runs on buckets: points are ordered along a Morton curve and
cut into runs of ``BUCKET`` points with their bounding boxes. A new centre can only
lower the distances of a bucket whose box is closer than the bucket's current
largest distance, so most buckets are skipped once the sample gets dense — the same
selection as the plain O(N·k) loop (tested against it), about 10× faster at
100k → 2048.
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _face_cdf(v, f):
    """Cross products (F, 3) of the edges from corner 0 and the cumulative doubled areas (F,) of v[f].

    The numpy expressions of sample_surface_reference, operation by operation (no fast-math:
    the same float64 results).
    """
    m = f.shape[0]
    cross = np.empty((m, 3))
    cdf = np.empty(m)
    acc = 0.0
    for i in range(m):
        a, b, c = f[i, 0], f[i, 1], f[i, 2]
        e1x, e1y, e1z = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
        e2x, e2y, e2z = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
        cx = e1y * e2z - e1z * e2y
        cy = e1z * e2x - e1x * e2z
        cz = e1x * e2y - e1y * e2x
        cross[i, 0], cross[i, 1], cross[i, 2] = cx, cy, cz
        acc += np.sqrt(cx * cx + cy * cy + cz * cz)
        cdf[i] = acc
    return cross, cdf


@nb.njit(cache=True)
def _points_on_faces(v, f, cross, face, u):
    """Points v[f[face, 0]] + u0 e1 + u1 e2 and unit face normals (0 where not finite), (n, 3) each."""
    n = face.shape[0]
    pts = np.empty((n, 3))
    nrm = np.empty((n, 3))
    for i in range(n):
        t = face[i]
        a, b, c = f[t, 0], f[t, 1], f[t, 2]
        dbl = np.sqrt(cross[t, 0] * cross[t, 0] + cross[t, 1] * cross[t, 1] + cross[t, 2] * cross[t, 2])
        for k in range(3):
            pts[i, k] = v[a, k] + u[i, 0] * (v[b, k] - v[a, k]) + u[i, 1] * (v[c, k] - v[a, k])
            x = cross[t, k] / dbl if dbl != 0.0 else np.nan
            nrm[i, k] = x if np.isfinite(x) else 0.0
    return pts, nrm


# Issue #24 (fourth round): the sampled faces are found through a table of the CDF at 2^16 even steps (each key
# then bisects the few faces between two entries: np.searchsorted's binary search over 200k faces took 39 ms for
# 100k keys, cache misses at every level) and the barycentric fold runs in the compiled pass. False: np.searchsorted
# and the numpy fold, the previous path, kept as the reference (the same faces and points bit for bit, tested).
TABLE_SEARCH = True
TABLE_BITS = 16


@nb.njit(cache=True, nogil=True)
def search_right(cdf, keys, bits):  # pragma: no cover - compiled
    """``np.searchsorted(cdf, keys, side="right")`` for a non-decreasing cdf (F,) float64 without NaN: (K,) int64.

    A table of the answers at the 2^bits points b / 2^bits (exact in float64) brackets the answer of a key in
    [0, 1): key k lies in [b, b + 1) / 2^bits with b = floor(k · 2^bits) (exact: a power of two), so its answer
    lies between the table's entries b and b + 1 and is bisected there; other keys bisect the whole array.
    """
    f = cdf.shape[0]
    size = 1 << bits
    scale = np.float64(size)
    tab = np.empty(size + 1, dtype=np.int64)
    j = 0
    for b in range(size + 1):
        edge = b / scale
        while j < f and cdf[j] <= edge:
            j += 1
        tab[b] = j
    out = np.empty(keys.shape[0], dtype=np.int64)
    for i in range(keys.shape[0]):
        k = keys[i]
        lo, hi = 0, f
        if np.isnan(k):  # numpy orders NaN after every number
            lo = f
        elif k >= 0.0 and k < 1.0:
            b = int(k * scale)
            lo, hi = tab[b], tab[b + 1]
        while lo < hi:  # the first index in [lo, hi) with cdf > k (hi if none)
            mid = (lo + hi) >> 1
            if cdf[mid] <= k:
                lo = mid + 1
            else:
                hi = mid
        out[i] = lo
    return out


@nb.njit(cache=True, nogil=True)
def _fold_points_on_faces(v, f, cross, face, u):  # pragma: no cover - compiled
    """_points_on_faces after the fold of sample_surface_reference (``u ← 1 − u`` where u0 + u1 > 1; u is
    modified), with face clipped to F − 1 as np.minimum does."""
    last = f.shape[0] - 1
    for i in range(face.shape[0]):
        if face[i] > last:
            face[i] = last
        if u[i, 0] + u[i, 1] > 1.0:
            u[i, 0] = 1.0 - u[i, 0]
            u[i, 1] = 1.0 - u[i, 1]
    return _points_on_faces(v, f, cross, face, u)


def sample_surface(mesh, n: int, rng: np.random.Generator):
    """Uniform area-weighted samples on a triangle mesh.

    mesh : trimesh.Trimesh (or anything with ``vertices`` (V, 3) and ``faces`` (F, 3) int) with
        F > 0 faces of positive total area
    n : number of samples
    rng : numpy Generator (the only source of randomness)

    Returns points (n, 3) float64, normals (n, 3) float64 (unit face normals, zero for
    degenerate faces), face_index (n,) int64.

    Two numba passes (areas of all faces, then only the sampled faces) on the vertex and face
    arrays: the values of :func:`sample_surface_reference`, without its (F, 3, 3) temporaries
    (~3x faster on 200k faces, ``bench/profile_stages.py``).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0:
        raise ValueError("mesh has no faces")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"mesh faces index vertices outside [0, {len(v)}): range [{f.min()}, {f.max()}]")
    cross, cdf = _face_cdf(v, f)
    total = cdf[-1]
    if not np.isfinite(total) or total <= 0:
        raise ValueError("mesh has zero or non-finite surface area")
    cdf /= cdf[-1]
    if TABLE_SEARCH:
        face = search_right(cdf, rng.random(n), TABLE_BITS)
        pts, nrm = _fold_points_on_faces(v, f, cross, face, rng.random((n, 2)))
        return pts, nrm, face
    face = np.searchsorted(cdf, rng.random(n), side="right")
    np.minimum(face, len(f) - 1, out=face)
    u = rng.random((n, 2))
    flip = u.sum(axis=1) > 1.0  # fold the unit square onto the triangle
    u[flip] = 1.0 - u[flip]
    face = face.astype(np.int64)
    pts, nrm = _points_on_faces(v, f, cross, face, u)
    return pts, nrm, face


def sample_surface_reference(mesh, n: int, rng: np.random.Generator):
    """:func:`sample_surface` in numpy on ``mesh.triangles`` (the same values; test and bench baseline).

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


BUCKET = 128
_BUCKET_MIN_N = 4096  # below this the plain loop is as fast


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between the low 21 bits of each value (Morton interleave)."""
    v = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def morton_order(points: np.ndarray) -> np.ndarray:
    """points : (N, 3) float → permutation (N,) int64 along a 3-D Morton (Z-order) curve."""
    lo = points.min(axis=0)
    ext = float((points.max(axis=0) - lo).max()) or 1.0
    q = np.minimum((points - lo) / ext * 2**20, 2**20 - 1).astype(np.uint64)
    code = _spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << np.uint64(1)) | (_spread_bits(q[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")


@nb.njit(cache=True, nogil=True)
def _fps_bucket_kernel(p: np.ndarray, perm: np.ndarray, bucket: int, k: int, start: int) -> np.ndarray:
    n = p.shape[0]
    nb_ = (n + bucket - 1) // bucket
    q = np.empty((n, 3))
    for t in range(n):
        q[t] = p[perm[t]]
    lo = np.empty((nb_, 3))
    hi = np.empty((nb_, 3))
    for b in range(nb_):
        for d in range(3):
            lo[b, d] = np.inf
            hi[b, d] = -np.inf
        for t in range(b * bucket, min(n, (b + 1) * bucket)):
            for d in range(3):
                lo[b, d] = min(lo[b, d], q[t, d])
                hi[b, d] = max(hi[b, d], q[t, d])
    dist = np.full(n, np.inf)
    bmax = np.full(nb_, np.inf)
    barg = np.empty(nb_, np.int64)  # position in q of the bucket's farthest point
    for b in range(nb_):
        barg[b] = b * bucket
    out = np.empty(k, np.int64)
    cur = start
    for i in range(k):
        out[i] = cur
        cx, cy, cz = p[cur, 0], p[cur, 1], p[cur, 2]
        for b in range(nb_):
            dx = max(lo[b, 0] - cx, 0.0, cx - hi[b, 0])
            dy = max(lo[b, 1] - cy, 0.0, cy - hi[b, 1])
            dz = max(lo[b, 2] - cz, 0.0, cz - hi[b, 2])
            # box distance is a lower bound of every point's distance; margin for rounding
            if dx * dx + dy * dy + dz * dz > bmax[b] * (1.0 + 1e-9):
                continue
            best = -1.0
            bt = b * bucket
            for t in range(b * bucket, min(n, (b + 1) * bucket)):
                ex = q[t, 0] - cx
                ey = q[t, 1] - cy
                ez = q[t, 2] - cz
                d = ex * ex + ey * ey + ez * ez
                if d < dist[t]:
                    dist[t] = d
                v = dist[t]
                if v > best or (v == best and perm[t] < perm[bt]):
                    best = v
                    bt = t
            bmax[b] = best
            barg[b] = bt
        best = -1.0
        bt = barg[0]
        for b in range(nb_):  # ties across buckets: lowest original index, as the plain loop
            v = bmax[b]
            if v > best or (v == best and perm[barg[b]] < perm[bt]):
                best = v
                bt = barg[b]
        cur = perm[bt]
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
    if n >= _BUCKET_MIN_N:
        return _fps_bucket_kernel(pts, morton_order(pts), BUCKET, int(k), int(start))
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
