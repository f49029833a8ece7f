"""The k medial points of smallest bound ``‖x − s_i‖ − R_i`` of each surface point, in one compiled search.

Why (issue #24): the medial stage's ``medial_envelope_miss`` needs, for 5,000 surface samples, the 3 medial
points of smallest bound over all 2048 (``medial_envelope.smallest_bounds``: 16 k-d trees by R, their 8 nearest,
a merge and a brute-force pass where a group is not decided; 0.16 CPU s a shape, mostly pykdtree and the
merge's sorts). Here the medial points are cut into blocks of ``BLOCK`` along their Morton curve, each with its
bounding box and largest R; a query visits the blocks by their lower bound ``dist(x, box) − max R`` and stops
once that bound exceeds the (k+1)-th smallest bound found (with a margin for rounding). Every visited pair's
bound is the float64 ``sqrt((dx·dx + dy·dy) + dz·dz) − R``, the operations of the k-d tree and of
``np.linalg.norm`` in ``smallest_bounds``.

Results: the same *sets* of k indices as ``smallest_bounds`` (which is exact), sorted by bound, ties by index.
Where the k-th and (k+1)-th smallest bounds of a point are equal or within a relative 1e-12 (a tie that the
other search may break the other way) the point is flagged, and ``medial_envelope.envelope_gap`` answers it
with ``smallest_bounds`` itself, so its output is the same bit for bit (tested against it and against the plain
``smallest_bounds_reference``).
"""
from __future__ import annotations

import numba as nb
import numpy as np

BLOCK = 32  # medial points per block (a query scans a few blocks fully)
TIE_RTOL = 1e-12  # k-th and (k+1)-th bounds closer than this (relative to the distances) are a tie


def smallest_bound_sets(points, medial, bounds, k: int = 3, *, block: int = BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` medial points of smallest bound of each point, and where that set is decided by a near tie.

    points : (S, 3) float, finite; medial : (N, 3) float, finite, N >= 1; bounds : (N,) float, finite (R_i)
    Returns idx (S, k') int64 (k' = min(k, N); ascending bound, equal bounds by index) and tie (S,) bool: the
    k'-th and (k'+1)-th smallest bounds are within :data:`TIE_RTOL` (never where k' = N).
    """
    x = np.ascontiguousarray(points, dtype=np.float64)
    s = np.ascontiguousarray(medial, dtype=np.float64)
    r = np.ascontiguousarray(bounds, dtype=np.float64).reshape(-1)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"points must have shape (S, 3), got {x.shape}")
    if s.ndim != 2 or s.shape[1] != 3 or len(s) == 0:
        raise ValueError(f"medial must have shape (N, 3) with N > 0, got {s.shape}")
    if r.shape != (len(s),):
        raise ValueError(f"bounds must have shape ({len(s)},) (one per medial point), got {r.shape}")
    if k < 1 or block < 1:
        raise ValueError(f"k and block must be >= 1, got {k} and {block}")
    if not (np.isfinite(x).all() and np.isfinite(s).all() and np.isfinite(r).all()):
        raise ValueError("points, medial and bounds must be finite")
    from .raycast import morton_perm

    perm = morton_perm(s)
    return _bound_sets_kernel(x, s[perm], r[perm], perm, min(int(k), len(s)), int(block), TIE_RTOL)


@nb.njit(cache=True, nogil=True)
def _bound_sets_kernel(x, sp, rp, perm, kk, block, rtol):  # pragma: no cover - compiled
    """smallest_bound_sets on the medial points in Morton order (sp, rp; perm their input indices)."""
    n = sp.shape[0]
    nblk = (n + block - 1) // block
    lo = np.empty((nblk, 3))
    hi = np.empty((nblk, 3))
    rmax = np.empty(nblk)
    for b in range(nblk):
        a, e = b * block, min(n, (b + 1) * block)
        rmax[b] = rp[a]
        for c in range(3):
            lo[b, c] = sp[a, c]
            hi[b, c] = sp[a, c]
        for t in range(a + 1, e):
            rmax[b] = max(rmax[b], rp[t])
            for c in range(3):
                lo[b, c] = min(lo[b, c], sp[t, c])
                hi[b, c] = max(hi[b, c], sp[t, c])
    m = min(kk + 1, n)  # slots kept: one more than asked, to see a tie at the k-th
    out = np.empty((x.shape[0], kk), dtype=np.int64)
    tie = np.zeros(x.shape[0], dtype=np.bool_)
    lb = np.empty(nblk)
    vals = np.empty(m)
    dist = np.empty(m)
    ids = np.empty(m, dtype=np.int64)
    for i in range(x.shape[0]):
        px, py, pz = x[i, 0], x[i, 1], x[i, 2]
        for b in range(nblk):
            dx = max(lo[b, 0] - px, 0.0, px - hi[b, 0])
            dy = max(lo[b, 1] - py, 0.0, py - hi[b, 1])
            dz = max(lo[b, 2] - pz, 0.0, pz - hi[b, 2])
            lb[b] = np.sqrt(dx * dx + dy * dy + dz * dz) - rmax[b]
        visit = np.argsort(lb)
        cnt = 0
        for bi in range(nblk):
            b = visit[bi]
            if cnt == m:
                w = vals[m - 1]
                # every bound in the block is >= lb (up to rounding: the margin) > w: none enters the m smallest
                if lb[b] > w + 1e-9 * (1.0 + abs(w) + rmax[b]):
                    break
            for t in range(b * block, min(n, (b + 1) * block)):
                ex, ey, ez = px - sp[t, 0], py - sp[t, 1], pz - sp[t, 2]
                d = np.sqrt(ex * ex + ey * ey + ez * ez)
                v = d - rp[t]
                j = perm[t]
                if cnt == m and not (v < vals[m - 1] or (v == vals[m - 1] and j < ids[m - 1])):
                    continue
                pos = cnt if cnt < m else m - 1
                while pos > 0 and (vals[pos - 1] > v or (vals[pos - 1] == v and ids[pos - 1] > j)):
                    vals[pos] = vals[pos - 1]
                    dist[pos] = dist[pos - 1]
                    ids[pos] = ids[pos - 1]
                    pos -= 1
                vals[pos] = v
                dist[pos] = d
                ids[pos] = j
                if cnt < m:
                    cnt += 1
        for j in range(kk):
            out[i, j] = ids[j]
        if m > kk and vals[kk] - vals[kk - 1] <= rtol * (1.0 + dist[kk] + dist[kk - 1] + abs(vals[kk])):
            tie[i] = True
    return out, tie
