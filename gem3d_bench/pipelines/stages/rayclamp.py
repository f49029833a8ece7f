"""Per-medial-point ray clamps of the released GEM3D preprocessing (the *patch* rule); kernels, not a stage.

The ``raypairs`` stage calls :func:`patch_clamps` and stores the result as ``ray_clamp`` (this module
registers no stage of its own, so that the stage order is unchanged).

Released rule (``utils/spatial.py`` of the released code, ``get_skel_patch_sizes`` called by
``get_ray_if(clamp_mode="adaptive")``, with ``skel_nn=8`` from ``bash_scripts/preprocess_data.sh``): sample
the surface densely; every sample x joins the *patch* of each of its ``k = 8`` nearest medial points s; a
ray is cast from s towards x and its first-hit length recorded; the clamp of s is the 0.99-quantile
(numpy's "linear" rule) of the lengths in its patch. Medial points in no patch get no clamp (NaN): the
released code drops them from the training data.

Differences, documented: the released code samples 400,000 fresh surface points, here the dense sample of
the ``surface`` stage is used (100,000 by default, ``clamp_samples``); a patch ray that misses (a leak of the
mesh: the sample lies on the surface, so a ray from inside reaches it) is left out of the quantile here,
where numpy's quantile over the released list would return inf or NaN.
"""
from __future__ import annotations

import numba as nb
import numpy as np
from pykdtree.kdtree import KDTree

# Issue #24 (fifth round): patch_casts ends each patch ray just past its sample (``PATCH_END_MARGIN``; the sample lies
# on the surface, so nearly every first hit is nearer than that) and casts only the few rays with no hit before
# that end again, to infinity. A first hit nearer than the end is the unbounded cast's, bit for bit (the end only
# prunes the traversal beyond it; tested on every ray of 12 fixtures): 1.16x fewer CPU seconds on the 800k patch rays
# cast alone, 1.01-1.14x inside the stage (docs/SCALING.md). False: every ray to infinity, the previous path, kept as
# the reference.
BOUNDED_PATCH_RAYS = True
PATCH_END_MARGIN = 1e-3  # relative: the end at length · (1 + margin) (a hit at the sample is within ~1e-7 of it)


def patch_rays(samples, medial, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The patch rays: from each of a sample's k nearest medial points towards the sample.

    samples : (S, 3) float surface points; medial : (n, 3) float distinct medial points, n >= 1

    Returns owner (S·k',) int64 medial index of each ray, origins (S·k', 3) float64, vectors (S·k', 3)
    float64 (x − s, not normalised), k' = min(k, n).
    """
    x = np.ascontiguousarray(samples, dtype=np.float64)
    s = np.ascontiguousarray(medial, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or s.ndim != 2 or s.shape[1] != 3 or len(s) < 1:
        raise ValueError(f"samples must be (S, 3) and medial (n >= 1, 3), got {x.shape} and {s.shape}")
    kk = min(int(k), len(s))
    _, idx = KDTree(s).query(x, k=kk)
    owner = np.asarray(idx, dtype=np.int64).reshape(-1)
    origins = s[owner]
    return owner, origins, np.repeat(x, kk, axis=0) - origins


def patch_casts(samples, medial, raycaster, k: int, *, trace_order: bool = False) -> tuple:
    """The patch rays of :func:`patch_rays`, cast: what the raypairs stage needs of them, in input order.

    samples : (S, 3) float; medial : (n, 3) float, n >= 1; raycaster : ``geometry.raycast`` ray caster

    Returns idx (S, k') int64 (each sample's k' = min(k, n) nearest medial points, nearest first),
    t (S, k') float64 (first-hit distance of the ray from ``medial[idx]`` towards the sample; ``inf`` on a miss
    and on a zero-length ray) and length (S, k') float64 (``‖x − s‖``).

    Issue #24: the samples are queried and their rays built (one compiled pass: origins, float32 unit
    directions, lengths) and traced in the samples' Morton order (``geometry.raycast.ray_order``; the dense
    samples come in random order, and rays of neighbouring samples walk similar paths through the BVH), then
    put back in input order. The values of the numpy path (``raypairs.nearest_rays`` and ``np.linalg.norm``),
    bit for bit (tested; the lengths and directions are the same float64 operations in the same order).
    ``trace_order`` (issue #24, fourth round): leave the rows in trace order and also return perm (S,) int64, the
    input index of each row (the gathers back cost about 50 ms a shape for what only the pairs' order needs).
    """
    from ...geometry.raycast import point_order

    x = np.ascontiguousarray(samples, dtype=np.float64)
    s = np.ascontiguousarray(medial, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or s.ndim != 2 or s.shape[1] != 3 or len(s) < 1:
        raise ValueError(f"samples must be (S, 3) and medial (n >= 1, 3), got {x.shape} and {s.shape}")
    kk = min(int(k), len(s))
    perm = point_order(x, per=kk)  # None: input order (COHERENT_RAYS off, or few rays)
    xq = x if perm is None else x[perm]
    _, idx = KDTree(s).query(xq, k=kk)
    idx = np.ascontiguousarray(np.asarray(idx, dtype=np.int64).reshape(len(x), kk))
    o32, d32, length, ends = _patch_ray_kernel(xq, s, idx, PATCH_END_MARGIN)
    t = bounded_patch_hits(raycaster, o32, d32, length, ends) if BOUNDED_PATCH_RAYS else \
        raycaster.first_hit_prepared(o32, d32)
    t[~(length > 0)] = np.inf  # zero-length rays (a sample on a medial point) were traced along a dummy
    t, length = t.reshape(len(x), kk), length.reshape(len(x), kk)
    if trace_order:
        return idx, t, length, np.arange(len(x)) if perm is None else perm
    if perm is not None:  # back to input order
        back = np.empty(len(x), dtype=np.int64)
        back[perm] = np.arange(len(x))
        idx, t, length = idx[back], t[back], length[back]
    return idx, t, length


def bounded_patch_hits(raycaster, origins, units, length, ends=None) -> np.ndarray:
    """``raycaster.first_hit_prepared(origins, units)`` of rays whose first hit is expected near ``length``.

    origins, units : (N, 3) float32 as ``first_hit_prepared`` takes them; length : (N,) float64, the distance from
    each origin to a surface point on its ray (0: a ray whose result the caller discards; cast to a tiny end);
    ends : None, or (N,) float32 > 0, the first casts' ends (default ``length · (1 + PATCH_END_MARGIN)``, at least
    1e-30; ``_patch_ray_kernel`` writes them). Each ray is cast to its end first and, where it met nothing before
    that end, again to infinity. Returns (N,) float64 first-hit distances (inf: a miss), the unbounded casts' values
    whatever the ends.
    """
    ln = np.asarray(length, dtype=np.float64)
    if ln.shape != (len(origins),):
        raise ValueError(f"length must have shape ({len(origins)},), got {ln.shape}")
    if ends is None:
        ends = np.maximum(ln * (1.0 + PATCH_END_MARGIN), 1e-30).astype(np.float32)
    t = raycaster.first_hit_prepared(origins, units, ends)
    again = np.flatnonzero(~np.isfinite(t) & (ln > 0))
    if len(again):
        t[again] = raycaster.first_hit_prepared(np.ascontiguousarray(origins[again]),
                                                np.ascontiguousarray(units[again]))
    return t


@nb.njit(cache=True, nogil=True)
def _patch_ray_kernel(x, s, idx, margin):  # pragma: no cover - compiled
    """Origins s[idx] (float32), unit directions of x − s (normalised in float64, then float32; (1, 0, 0) where
    the length is 0), lengths ‖x − s‖ (float64): the numpy expressions of ``raycast._unit_directions`` and
    ``np.linalg.norm``, operation by operation (no fast-math); and ray ends (float32) ``max(length · (1 + margin),
    1e-30)`` for ``bounded_patch_hits``."""
    m, kk = idx.shape
    o32 = np.empty((m * kk, 3), dtype=np.float32)
    d32 = np.empty((m * kk, 3), dtype=np.float32)
    length = np.empty(m * kk)
    ends = np.empty(m * kk, dtype=np.float32)
    for i in range(m):
        for j in range(kk):
            r = i * kk + j
            c = idx[i, j]
            vx, vy, vz = x[i, 0] - s[c, 0], x[i, 1] - s[c, 1], x[i, 2] - s[c, 2]
            nrm = np.sqrt(vx * vx + vy * vy + vz * vz)
            length[r] = nrm
            ends[r] = np.float32(max(nrm * (1.0 + margin), 1e-30))
            o32[r, 0], o32[r, 1], o32[r, 2] = np.float32(s[c, 0]), np.float32(s[c, 1]), np.float32(s[c, 2])
            if nrm > 0:
                d32[r, 0], d32[r, 1], d32[r, 2] = np.float32(vx / nrm), np.float32(vy / nrm), np.float32(vz / nrm)
            else:
                d32[r, 0], d32[r, 1], d32[r, 2] = np.float32(1.0), np.float32(0.0), np.float32(0.0)
    return o32, d32, length, ends


@nb.njit(cache=True, nogil=True)
def agreeing_kernel(idx, s, x, t, tol):  # pragma: no cover - compiled
    """The released pairs from the cast rays of each sample's two nearest medial points (``raypairs._agreeing``).

    idx : (S, 2) int64 the two nearest; s : (n, 3) float64 medial points; x : (S, 3) float64 samples; t : (S, 2)
    float64 first-hit distances (inf: a miss); tol : the agreement tolerance. A pair counts where both rays hit
    and their hit points ``s + t · (x − s) / ‖x − s‖`` (direction 0 for a zero-length ray) are nearer than tol.
    Returns pairs (P, 2) int64, the mean of the two hit points (P, 3) float64 and the samples (P,) int64; the
    values of ``_agreeing``'s numpy expressions, operation by operation (no fast-math).
    """
    m = idx.shape[0]
    keep = np.zeros(m, dtype=np.bool_)
    ends = np.empty((m, 2, 3))
    count = 0
    for i in range(m):
        if not (np.isfinite(t[i, 0]) and np.isfinite(t[i, 1])):
            continue
        for j in range(2):
            c = idx[i, j]
            vx, vy, vz = x[i, 0] - s[c, 0], x[i, 1] - s[c, 1], x[i, 2] - s[c, 2]
            length = np.sqrt(vx * vx + vy * vy + vz * vz)
            ux = uy = uz = 0.0
            if length > 0:
                ux, uy, uz = vx / length, vy / length, vz / length
            ends[i, j, 0] = s[c, 0] + t[i, j] * ux
            ends[i, j, 1] = s[c, 1] + t[i, j] * uy
            ends[i, j, 2] = s[c, 2] + t[i, j] * uz
        dx = ends[i, 0, 0] - ends[i, 1, 0]
        dy = ends[i, 0, 1] - ends[i, 1, 1]
        dz = ends[i, 0, 2] - ends[i, 1, 2]
        if np.sqrt(dx * dx + dy * dy + dz * dz) < tol:
            keep[i] = True
            count += 1
    pair = np.empty((count, 2), dtype=np.int64)
    points = np.empty((count, 3))
    sample = np.empty(count, dtype=np.int64)
    a = 0
    for i in range(m):
        if keep[i]:
            pair[a, 0], pair[a, 1] = idx[i, 0], idx[i, 1]
            for c in range(3):
                points[a, c] = (ends[i, 0, c] + ends[i, 1, c]) / 2.0
            sample[a] = i
            a += 1
    return pair, points, sample


def patch_hit_lengths(samples, medial, raycaster, k: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """First-hit lengths of the patch rays: (owner (R,) int64, length (R,) float64, inf on a miss).

    Rays of zero length (a sample on a medial point) have no direction and are left out.
    """
    owner, origins, vec = patch_rays(samples, medial, k)
    ok = np.linalg.norm(vec, axis=1) > 0
    owner, origins, vec = owner[ok], origins[ok], vec[ok]
    length = np.full(len(owner), np.inf)
    if len(owner):
        length, _ = raycaster.first_hit(origins, vec)
    return owner, np.asarray(length, dtype=np.float64)


def grouped_quantile(owner, values, n: int, quantile: float) -> np.ndarray:
    """The ``quantile`` (numpy "linear") of the finite ``values`` of each group 0..n-1; NaN for empty groups.

    owner : (R,) int64 in [0, n); values : (R,) float. Returns (n,) float64.

    A counting sort by group and a sort of each group's values in numba (issue #24: the lexsort of the 800k
    patch lengths was 0.3-0.4 CPU s a shape); the same order statistics and the same interpolation, so the
    values of :func:`grouped_quantile_reference` bit for bit (tested).
    """
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {quantile}")
    owner = np.ascontiguousarray(owner, dtype=np.int64)
    values = np.ascontiguousarray(values, dtype=np.float64)
    if owner.shape != values.shape or owner.ndim != 1:
        raise ValueError(f"owner and values must both have shape (R,), got {owner.shape} and {values.shape}")
    if len(owner) and (owner.min() < 0 or owner.max() >= n):
        raise ValueError(f"owner must lie in [0, {n}), got range [{owner.min()}, {owner.max()}]")
    if TOP_QUANTILE:
        out, ok = _grouped_top_kernel(owner, values, int(n), float(quantile), TOP_MAX)
        if ok:
            return out
    return _grouped_quantile_kernel(owner, values, int(n), float(quantile))


# Issue #24 (fourth round): a high quantile needs only each group's largest few values (the 0.99-quantile of c
# values: positions floor(0.99 (c − 1)) and the next, about c / 100 + 1 from the top), kept per group in one pass
# over the values (``_grouped_top_kernel``) instead of a counting sort and a sort of every group; the same order
# statistics, so the same values bit for bit (tested). False, or more than TOP_MAX values needed in a group: the
# counting sort, the previous path, kept as the reference.
TOP_QUANTILE = True
TOP_MAX = 64


@nb.njit(cache=True, nogil=True)
def _grouped_top_kernel(owner, values, n, quantile, top_max):  # pragma: no cover - compiled
    """grouped_quantile from each group's ``c − floor(quantile (c − 1))`` largest finite values (descending);
    returns (out, True), or (anything, False) where a group needs more than top_max of them."""
    count = np.zeros(n, dtype=np.int64)
    for i in range(len(owner)):
        if np.isfinite(values[i]):
            count[owner[i]] += 1
    need = np.zeros(n, dtype=np.int64)
    out = np.full(n, np.nan)
    for g in range(n):
        c = count[g]
        if c > 0:
            need[g] = c - np.int64(np.floor(quantile * np.float64(c - 1)))
            if need[g] > top_max:
                return out, False
    top = np.empty((n, top_max))
    fill = np.zeros(n, dtype=np.int64)
    for i in range(len(owner)):
        v = values[i]
        if not np.isfinite(v):
            continue
        g = owner[i]
        m, f = need[g], fill[g]
        if f == m:
            if not v > top[g, m - 1]:
                continue  # not among the m largest (an equal value changes no order statistic)
            pos = m - 1
        else:
            pos = f
            fill[g] = f + 1
        while pos > 0 and top[g, pos - 1] < v:
            top[g, pos] = top[g, pos - 1]
            pos -= 1
        top[g, pos] = v
    for g in range(n):
        c = count[g]
        if c == 0:
            continue
        pos = quantile * np.float64(c - 1)
        lo = np.int64(np.floor(pos))
        hi = min(lo + 1, c - 1)
        a, b = top[g, c - 1 - lo], top[g, c - 1 - hi]  # ascending position p is descending index c − 1 − p
        out[g] = a + (b - a) * (pos - lo)
    return out, True


@nb.njit(cache=True, nogil=True)
def _grouped_quantile_kernel(owner, values, n, quantile):  # pragma: no cover - compiled
    count = np.zeros(n, dtype=np.int64)
    for i in range(len(owner)):
        if np.isfinite(values[i]):
            count[owner[i]] += 1
    start = np.zeros(n + 1, dtype=np.int64)
    for g in range(n):
        start[g + 1] = start[g] + count[g]
    buf = np.empty(start[n])
    fill = start[:n].copy()
    for i in range(len(owner)):
        if np.isfinite(values[i]):
            g = owner[i]
            buf[fill[g]] = values[i]
            fill[g] += 1
    out = np.full(n, np.nan)
    for g in range(n):
        c = count[g]
        if c == 0:
            continue
        seg = np.sort(buf[start[g]:start[g + 1]])
        pos = quantile * np.float64(c - 1)
        lo = np.int64(np.floor(pos))
        hi = min(lo + 1, c - 1)
        a, b = seg[lo], seg[hi]
        out[g] = a + (b - a) * (pos - lo)
    return out


def grouped_quantile_reference(owner, values, n: int, quantile: float) -> np.ndarray:
    """:func:`grouped_quantile` with a lexsort of all values (the kernel before issue #24, the reference)."""
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {quantile}")
    owner = np.asarray(owner, dtype=np.int64)
    values = np.asarray(values, dtype=np.float64)
    keep = np.isfinite(values)
    owner, values = owner[keep], values[keep]
    order = np.lexsort((values, owner))
    srt = values[order]
    count = np.bincount(owner, minlength=n)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    out = np.full(n, np.nan)
    has = count > 0
    pos = quantile * (count[has] - 1).astype(np.float64)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, count[has] - 1)
    a, b = srt[start[has] + lo], srt[start[has] + hi]
    out[has] = a + (b - a) * (pos - lo)
    return out


def patch_clamps(samples, medial, raycaster, *, k: int = 8, quantile: float = 0.99) -> np.ndarray:
    """The released clamp of each medial point (module docstring). Returns (n,) float64, NaN outside patches."""
    owner, length = patch_hit_lengths(samples, medial, raycaster, k)
    return grouped_quantile(owner, length, len(medial), quantile)


def patch_clamps_reference(samples, medial, raycaster, *, k: int = 8, quantile: float = 0.99) -> np.ndarray:
    """:func:`patch_clamps` the plain way: brute-force k nearest, one ray at a time, ``np.quantile`` per point."""
    x = np.asarray(samples, dtype=np.float64)
    s = np.asarray(medial, dtype=np.float64)
    kk = min(k, len(s))
    lengths = [[] for _ in range(len(s))]
    for xi in x:
        d2 = ((s - xi) ** 2).sum(1)
        for j in np.argsort(d2, kind="stable")[:kk]:
            v = xi - s[j]
            if np.linalg.norm(v) == 0:
                continue
            t, _ = raycaster.first_hit(s[j][None], v[None])
            if np.isfinite(t[0]):
                lengths[j].append(float(t[0]))
    return np.array([np.quantile(v, quantile) if v else np.nan for v in lengths])
