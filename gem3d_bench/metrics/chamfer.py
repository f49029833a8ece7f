"""Chamfer distance in the three conventions papers actually use, on an exact nearest-neighbour kernel.

Conventions (``d(p, S) = min_{s in S} |p - s|``, Euclidean, unsquared):

* ``"pointflow"`` — ``mean_x d(x, Y)^2 + mean_y d(y, X)^2``: squared, sum of the two means.
  Achlioptas et al. 2018 / PointFlow (Yang et al. 2019) generation metrics (MMD-CD, COV-CD,
  1-NNA-CD); their tables show it ×10³ on 2048-point clouds in the datasets' normalised frame.
* ``"onet_l1"`` — ``(mean_x d(x, Y) + mean_y d(y, X)) / 2``: unsquared, halved. Occupancy
  Networks' "Chamfer-L1" (Mescheder et al. 2019, Table 1; 100k points, unit cube with padding).
* ``"3ds2vs"`` — ``mean_x d(x, Y) + mean_y d(y, X)``: unsquared, summed. 3DILG/3DShape2VecSet,
  which GEM3D follows (GEM3D Tables 2-3 and the supplement, shown ×10² in the [-1, 1]^3 frame).
  It is exactly twice ``"onet_l1"``.

There is deliberately no default: callers name the convention.

Nearest-neighbour kernel (backend ``"numba"``): each cloud is reordered into the leaves of a
balanced kd-tree (median splits on the widest axis, ≤ ``LEAF_SIZE`` points per leaf, coordinates
stored axis-major). Queries run leaf by leaf: a query leaf A first takes its box-to-box lower
bounds to every reference leaf (one vectorised pass) and compares all its points with the
reference leaf whose box centre is nearest, which gives every point a tight initial bound; any
other leaf is visited only when its box-to-box bound is below A's largest current distance and
some point of A is nearer to its box than to its current neighbour. A visit compares all points
of A with all points of the leaf, query points innermost, so the element-wise min vectorises and
has no branches (this, the point-to-box filter and breaking the latency chains of the small
reductions made it about 2.2x faster than per-point scans). All arithmetic is float64 with the
same formula as the brute force and without fast-math, and the box bounds round the same way
as the distances they bound, so results are exact (ties between equally near points resolve to
either; the distance is the same). Backend ``"torch"`` computes blocked
brute-force distances in float64 on any torch device.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numba as nb
import numpy as np

from ._validate import as_point_pair, check_choice, finish, is_torch

CONVENTIONS = ("pointflow", "onet_l1", "3ds2vs")
LEAF_SIZE = 16


def available_backends() -> list[str]:
    """Nearest-neighbour backends usable here ("numba" always; "torch" when torch imports)."""
    out = ["numba"]
    try:
        import torch  # noqa: F401

        out.append("torch")
    except ImportError:
        pass
    return out


# ----------------------------------------------------------------------------------------
# kd-leaf index
# ----------------------------------------------------------------------------------------
class CloudIndex(NamedTuple):
    """Leaf-ordered copies of B point clouds.

    pts : (B, 3, N) float64 — points in leaf order, axis-major
    perm : (B, N) int64 — original index of each leaf-ordered point
    start : (B, L + 1) int64 — leaf l of cloud b holds points start[b, l] : start[b, l + 1]
    nleaf : (B,) int64
    box : (B, L, 6) float64 — leaf bounds (min xyz, max xyz)
    lengths : (B,) int64
    boxt : (B, 6, L) float64 — ``box`` bound-major, so loops over leaves vectorise
    """

    pts: np.ndarray
    perm: np.ndarray
    start: np.ndarray
    nleaf: np.ndarray
    box: np.ndarray
    lengths: np.ndarray
    boxt: np.ndarray


def max_leaves(n: int, leaf: int = LEAF_SIZE) -> int:
    # halving splits of n points until <= leaf give at most 2 * ceil(n / leaf) leaves
    return max(1, 2 * ((n + leaf - 1) // leaf))


@nb.njit(cache=True, nogil=True)
def _select(p, perm, lo, hi, k, axis):
    # Hoare quickselect on perm[lo:hi+1] by p[perm[i], axis] so that position k holds the k-th value
    while lo < hi:
        pivot = p[perm[(lo + hi) // 2], axis]
        i = lo
        j = hi
        while i <= j:
            while p[perm[i], axis] < pivot:
                i += 1
            while p[perm[j], axis] > pivot:
                j -= 1
            if i <= j:
                t = perm[i]
                perm[i] = perm[j]
                perm[j] = t
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return


@nb.njit(cache=True, nogil=True)
def _build_one(p, n, leaf, out_pts, out_perm, out_start, out_box):
    """p : (N, 3) float64; fills one cloud's slices of a CloudIndex, returns the leaf count."""
    perm = np.arange(n)
    stack = np.empty((128, 2), np.int64)
    top = 0
    stack[0, 0] = 0
    stack[0, 1] = n
    top = 1
    nl = 0
    while top > 0:
        top -= 1
        s = stack[top, 0]
        e = stack[top, 1]
        lo0 = np.inf
        lo1 = np.inf
        lo2 = np.inf
        hi0 = -np.inf
        hi1 = -np.inf
        hi2 = -np.inf
        for i in range(s, e):
            q = perm[i]
            lo0 = min(lo0, p[q, 0])
            lo1 = min(lo1, p[q, 1])
            lo2 = min(lo2, p[q, 2])
            hi0 = max(hi0, p[q, 0])
            hi1 = max(hi1, p[q, 1])
            hi2 = max(hi2, p[q, 2])
        if e - s <= leaf:
            out_start[nl] = s
            out_box[nl, 0] = lo0
            out_box[nl, 1] = lo1
            out_box[nl, 2] = lo2
            out_box[nl, 3] = hi0
            out_box[nl, 4] = hi1
            out_box[nl, 5] = hi2
            nl += 1
            continue
        w0 = hi0 - lo0
        w1 = hi1 - lo1
        w2 = hi2 - lo2
        axis = 0
        if w1 > w0 and w1 >= w2:
            axis = 1
        elif w2 > w0 and w2 > w1:
            axis = 2
        m = s + (e - s) // 2
        _select(p, perm, s, e - 1, m, axis)
        # right half first so the left one pops first: leaves come out in DFS (spatial) order
        stack[top, 0] = m
        stack[top, 1] = e
        top += 1
        stack[top, 0] = s
        stack[top, 1] = m
        top += 1
    out_start[nl] = n
    for i in range(n):
        q = perm[i]
        out_perm[i] = q
        out_pts[0, i] = p[q, 0]
        out_pts[1, i] = p[q, 1]
        out_pts[2, i] = p[q, 2]
    return nl


@nb.njit(cache=True, parallel=True)
def _build_batch(points, lengths, leaf, pts, perm, start, nleaf, box):
    for b in nb.prange(points.shape[0]):
        nleaf[b] = _build_one(points[b], lengths[b], leaf, pts[b], perm[b], start[b], box[b])


def build_index(points: np.ndarray, lengths: np.ndarray, leaf: int = LEAF_SIZE) -> CloudIndex:
    """points : (B, N, 3) float64 (validated), lengths : (B,) int64 → CloudIndex."""
    assert points.ndim == 3 and points.shape[2] == 3 and points.dtype == np.float64
    b, n, _ = points.shape
    nl = max_leaves(n, leaf)
    pts = np.zeros((b, 3, n))
    perm = np.zeros((b, n), np.int64)
    start = np.zeros((b, nl + 1), np.int64)
    nleaf = np.zeros(b, np.int64)
    box = np.zeros((b, nl, 6))
    _build_batch(np.ascontiguousarray(points), lengths.astype(np.int64), leaf, pts, perm, start, nleaf, box)
    return CloudIndex(pts, perm, start, nleaf, box, lengths.astype(np.int64),
                      np.ascontiguousarray(box.transpose(0, 2, 1)))


# ----------------------------------------------------------------------------------------
# nearest-neighbour query between two indexed clouds
# ----------------------------------------------------------------------------------------
@nb.njit(cache=True, nogil=True, inline="always")
def _max4(v, n):
    # four independent chains: one compare-and-select chain is latency-bound
    m0 = 0.0
    m1 = 0.0
    m2 = 0.0
    m3 = 0.0
    k = 0
    while k + 3 < n:
        m0 = max(m0, v[k])
        m1 = max(m1, v[k + 1])
        m2 = max(m2, v[k + 2])
        m3 = max(m3, v[k + 3])
        k += 4
    while k < n:
        m0 = max(m0, v[k])
        k += 1
    return max(max(m0, m1), max(m2, m3))


@nb.njit(cache=True, nogil=True, inline="always")
def _argmin4(v, n):
    # as _max4: four chains, merged at the end (which of equal minima wins does not matter)
    i0 = 0
    i1 = 0
    i2 = 0
    i3 = 0
    m0 = np.inf
    m1 = np.inf
    m2 = np.inf
    m3 = np.inf
    k = 0
    while k + 3 < n:
        if v[k] < m0:
            m0 = v[k]
            i0 = k
        if v[k + 1] < m1:
            m1 = v[k + 1]
            i1 = k + 1
        if v[k + 2] < m2:
            m2 = v[k + 2]
            i2 = k + 2
        if v[k + 3] < m3:
            m3 = v[k + 3]
            i3 = k + 3
        k += 4
    while k < n:
        if v[k] < m0:
            m0 = v[k]
            i0 = k
        k += 1
    if m1 < m0:
        m0 = m1
        i0 = i1
    if m3 < m2:
        m2 = m3
        i2 = i3
    return i0 if m0 <= m2 else i2


@nb.njit(cache=True, nogil=True, inline="always")
def _leaf_block(x0, x1, x2, na, yp, b0, b1, od):
    """od[q] = min(od[q], min_j |x_q - y_j|^2) for the na query points against y[b0:b1].

    Query points innermost: an element-wise min vectorises (a min reduction does not in numba).
    """
    for j in range(b0, b1):
        yx = yp[0, j]
        yy = yp[1, j]
        yz = yp[2, j]
        for q in range(na):
            ex = x0[q] - yx
            ey = x1[q] - yy
            ez = x2[q] - yz
            od[q] = min(od[q], ex * ex + ey * ey + ez * ez)


@nb.njit(cache=True, nogil=True, inline="always")
def _leaf_block_idx(x0, x1, x2, na, yp, b0, b1, od, oj):
    """As :func:`_leaf_block`, also keeping in oj[q] the (leaf-ordered) index of the minimum."""
    for j in range(b0, b1):
        yx = yp[0, j]
        yy = yp[1, j]
        yz = yp[2, j]
        for q in range(na):
            ex = x0[q] - yx
            ey = x1[q] - yy
            ez = x2[q] - yz
            d = ex * ex + ey * ey + ez * ez
            better = d < od[q]
            od[q] = d if better else od[q]
            oj[q] = j if better else oj[q]


@nb.njit(cache=True, nogil=True)
def nn_pair(xp, xstart, xnl, xbox, yp, ystart, ynl, yboxt, out_d2, out_j, lb, cd):
    """Exact squared nearest-neighbour distances of every point of X in Y (both leaf-ordered).

    xp : (3, Nx), yp : (3, Ny) float64 leaf-ordered points; xstart, xnl, xbox, ystart, ynl as in
    CloudIndex, yboxt : (6, Ly) float64 (CloudIndex.boxt); out_d2 : (>= nx,) float64 and out_j :
    (>= nx,) int64 leaf-ordered index into Y (or None: distances only, a tighter loop), both in
    X's leaf order; lb, cd : (>= ynl,) float64 scratch.

    Per query leaf A: box-to-box lower bounds to every leaf of Y (a vectorised pass), a full
    A x B block against the leaf B whose centre is nearest, then every other leaf with a bound
    below A's current worst distance: a vectorised point-to-box test skips it unless some point
    of A can still improve, otherwise one more block. Blocks are branch-free and vectorised.
    """
    for a in range(xnl):
        a0 = xstart[a]
        a1 = xstart[a + 1]
        amn0 = xbox[a, 0]
        amn1 = xbox[a, 1]
        amn2 = xbox[a, 2]
        amx0 = xbox[a, 3]
        amx1 = xbox[a, 4]
        amx2 = xbox[a, 5]
        c0 = amn0 + amx0  # doubled centres: only their order matters
        c1 = amn1 + amx1
        c2 = amn2 + amx2
        for bl in range(ynl):
            g0 = max(yboxt[0, bl] - amx0, amn0 - yboxt[3, bl], 0.0)
            g1 = max(yboxt[1, bl] - amx1, amn1 - yboxt[4, bl], 0.0)
            g2 = max(yboxt[2, bl] - amx2, amn2 - yboxt[5, bl], 0.0)
            lb[bl] = g0 * g0 + g1 * g1 + g2 * g2
            e0 = yboxt[0, bl] + yboxt[3, bl] - c0
            e1 = yboxt[1, bl] + yboxt[4, bl] - c1
            e2 = yboxt[2, bl] + yboxt[5, bl] - c2
            cd[bl] = e0 * e0 + e1 * e1 + e2 * e2
        first = _argmin4(cd, ynl)
        na = a1 - a0
        od = out_d2[a0:a1]
        x0 = xp[0, a0:a1]
        x1 = xp[1, a0:a1]
        x2 = xp[2, a0:a1]
        for q in range(na):
            od[q] = np.inf
        if out_j is None:
            _leaf_block(x0, x1, x2, na, yp, ystart[first], ystart[first + 1], od)
        else:
            _leaf_block_idx(x0, x1, x2, na, yp, ystart[first], ystart[first + 1], od, out_j[a0:a1])
        worst = _max4(od, na)
        for bl in range(ynl):
            if bl == first or lb[bl] >= worst:
                continue
            bmn0 = yboxt[0, bl]
            bmn1 = yboxt[1, bl]
            bmn2 = yboxt[2, bl]
            bmx0 = yboxt[3, bl]
            bmx1 = yboxt[4, bl]
            bmx2 = yboxt[5, bl]
            # most leaves that pass the box-to-box bound cannot improve any single point
            hit = 0
            for q in range(na):
                g0 = max(bmn0 - x0[q], x0[q] - bmx0, 0.0)
                g1 = max(bmn1 - x1[q], x1[q] - bmx1, 0.0)
                g2 = max(bmn2 - x2[q], x2[q] - bmx2, 0.0)
                hit += (g0 * g0 + g1 * g1 + g2 * g2) < od[q]
            if hit == 0:
                continue
            if out_j is None:
                _leaf_block(x0, x1, x2, na, yp, ystart[bl], ystart[bl + 1], od)
            else:
                _leaf_block_idx(x0, x1, x2, na, yp, ystart[bl], ystart[bl + 1], od, out_j[a0:a1])
            worst = _max4(od, na)


@nb.njit(cache=True, nogil=True)
def pair_sums(xi_pts, xi_start, xi_nl, xi_box, xi_boxt, xn, yi_pts, yi_start, yi_nl, yi_box, yi_boxt, yn,
              d2buf, lb, cd):
    """Both directions of one pair → (sum d^2 x→y, sum d x→y, sum d^2 y→x, sum d y→x).

    Arguments are one cloud's slices of two CloudIndex (``*_boxt`` = CloudIndex.boxt) and the
    valid sizes xn, yn; d2buf : (>= max(xn, yn),), lb, cd : (>= max leaves,) float64 scratch.
    """
    nn_pair(xi_pts, xi_start, xi_nl, xi_box, yi_pts, yi_start, yi_nl, yi_boxt, d2buf, None, lb, cd)
    s2xy = 0.0
    s1xy = 0.0
    for i in range(xn):
        s2xy += d2buf[i]
        s1xy += np.sqrt(d2buf[i])
    nn_pair(yi_pts, yi_start, yi_nl, yi_box, xi_pts, xi_start, xi_nl, xi_boxt, d2buf, None, lb, cd)
    s2yx = 0.0
    s1yx = 0.0
    for i in range(yn):
        s2yx += d2buf[i]
        s1yx += np.sqrt(d2buf[i])
    return s2xy, s1xy, s2yx, s1yx


@nb.njit(cache=True, parallel=True)
def _batch_sums(xp, xs, xnl, xb, xbt, xl, yp, ys, ynl, yb, ybt, yl, out):
    nb_ = xp.shape[0]
    nmax = max(xp.shape[2], yp.shape[2])
    lmax = max(xb.shape[1], yb.shape[1])
    for b in nb.prange(nb_):
        d2buf = np.empty(nmax)
        lb = np.empty(lmax)
        cd = np.empty(lmax)
        r = pair_sums(xp[b], xs[b], xnl[b], xb[b], xbt[b], xl[b], yp[b], ys[b], ynl[b], yb[b], ybt[b], yl[b],
                      d2buf, lb, cd)
        out[b, 0] = r[0]
        out[b, 1] = r[1]
        out[b, 2] = r[2]
        out[b, 3] = r[3]


@nb.njit(cache=True, parallel=True)
def _batch_nn(xp, xs, xnl, xb, xl, xperm, yp, ys, ynl, ybt, yperm, out_d2, out_idx):
    lmax = ybt.shape[2]
    for b in nb.prange(xp.shape[0]):
        n = xl[b]
        d2buf = np.empty(n)
        jbuf = np.empty(n, np.int64)
        lb = np.empty(lmax)
        cd = np.empty(lmax)
        nn_pair(xp[b], xs[b], xnl[b], xb[b], yp[b], ys[b], ynl[b], ybt[b], d2buf, jbuf, lb, cd)
        for i in range(n):
            out_d2[b, xperm[b, i]] = d2buf[i]
            out_idx[b, xperm[b, i]] = yperm[b, jbuf[i]]


def combine(s2xy, s1xy, s2yx, s1yx, nx, ny, convention: str):
    """Per-direction sums (arrays) → Chamfer distance in ``convention`` (float64 arrays)."""
    if convention == "pointflow":
        return s2xy / nx + s2yx / ny
    if convention == "onet_l1":
        return 0.5 * (s1xy / nx + s1yx / ny)
    if convention == "3ds2vs":
        return s1xy / nx + s1yx / ny
    raise AssertionError(convention)


# ----------------------------------------------------------------------------------------
# torch backend (blocked brute force, float64)
# ----------------------------------------------------------------------------------------
def _torch_nn_one(x, y, block: int = 4096):
    """x : (n, 3), y : (m, 3) float64 tensors on one device → (d2 (n,), idx (n,)) tensors."""
    import torch

    d2s, idxs = [], []
    for s in range(0, x.shape[0], block):
        d = torch.cdist(x[s:s + block], y, compute_mode="donot_use_mm_for_euclid_dist")
        v, i = d.min(dim=1)
        d2s.append(v * v)
        idxs.append(i)
    return torch.cat(d2s), torch.cat(idxs)


def _torch_device(x: Any, y: Any, device: Any):
    import torch

    if device is not None:
        return torch.device(device)
    for a in (x, y):
        if is_torch(a):
            return a.device
    return torch.device("cpu")


def _torch_nn_batch(xa, ya, xl, yl, device):
    import torch

    b, n = xa.shape[0], xa.shape[1]
    out_d2 = np.full((b, n), np.nan)
    out_idx = np.full((b, n), -1, np.int64)
    xt = torch.as_tensor(xa, dtype=torch.float64, device=device)
    yt = torch.as_tensor(ya, dtype=torch.float64, device=device)
    for i in range(b):
        d2, idx = _torch_nn_one(xt[i, :xl[i]], yt[i, :yl[i]])
        out_d2[i, :xl[i]] = d2.cpu().numpy()
        out_idx[i, :xl[i]] = idx.cpu().numpy()
    return out_d2, out_idx


# ----------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------
def _check_backend(backend):
    backend = backend or "numba"
    check_choice(backend, "backend", ("numba", "torch"))
    if backend not in available_backends():
        raise ValueError(f"backend {backend!r} is not available here (available: {available_backends()})")
    return backend


def nearest_neighbor(x, y, *, x_lengths=None, y_lengths=None, backend: str | None = None, device=None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """For every point of x, its nearest point in y.

    x : (B, N, 3) or (N, 3); y : (B, M, 3) or (M, 3) (numpy or torch); optional lengths (B,)

    Returns sqdist (B, N) or (N,) float64 (squared Euclidean distance; NaN for padding) and
    index (B, N) or (N,) int64 into y (-1 for padding). Ties: within a leaf of y the point met first in leaf order
    wins, the nearest-centre leaf is searched first, then the others by index (numba backend; the kernel
    :func:`.chamfer_ordered.nn_pair_idx2` gives :func:`nn_pair`'s distances and indices bit for bit).
    """
    backend = _check_backend(backend)
    xa, ya, xl, yl, batched = as_point_pair(x, y, x_lengths, y_lengths)
    if backend == "torch":
        d2, idx = _torch_nn_batch(xa, ya, xl, yl, _torch_device(x, y, device))
    else:
        # the two-point blocks with the index kept (issue #24): _batch_nn's distances and indices, bit for bit
        from .chamfer_ordered import batch_nn_idx2

        xi = build_index(xa, xl)
        yi = build_index(ya, yl)
        d2 = np.full(xa.shape[:2], np.nan)
        idx = np.full(xa.shape[:2], -1, np.int64)
        batch_nn_idx2(xi.pts, xi.start, xi.nleaf, xi.box, xi.lengths, xi.perm,
                      yi.pts, yi.start, yi.nleaf, yi.boxt, yi.perm, d2, idx)
    if not batched:
        return d2[0], idx[0]
    return d2, idx


def chamfer_distance(x, y, *, convention: str, x_lengths=None, y_lengths=None,
                     backend: str | None = None, device=None) -> np.ndarray:
    """Chamfer distance between paired point clouds.

    x : (B, N, 3) or (N, 3) float (numpy or torch); y : (B, M, 3) or (M, 3)
    convention : "pointflow" (squared, summed means), "onet_l1" (unsquared, halved) or
        "3ds2vs" (unsquared, summed) — see the module docstring; required
    x_lengths, y_lengths : optional (B,) int, valid points per padded cloud
    backend : "numba" (default, exact kd-leaf search on CPU cores) or "torch" (float64 brute force)
    device : torch device for backend "torch" (default: the inputs' device, else CPU)

    Returns (B,) float64, or a 0-d float64 array for unbatched input.
    """
    check_choice(convention, "convention", CONVENTIONS)
    backend = _check_backend(backend)
    xa, ya, xl, yl, batched = as_point_pair(x, y, x_lengths, y_lengths)
    if backend == "torch":
        dxy, _ = _torch_nn_batch(xa, ya, xl, yl, _torch_device(x, y, device))
        dyx, _ = _torch_nn_batch(ya, xa, yl, xl, _torch_device(x, y, device))
        s2xy, s2yx = np.nansum(dxy, axis=1), np.nansum(dyx, axis=1)
        s1xy, s1yx = np.nansum(np.sqrt(dxy), axis=1), np.nansum(np.sqrt(dyx), axis=1)
    else:
        from .chamfer_ordered import batch_sums_ordered  # faster leaf blocks, the same bits as _batch_sums

        xi = build_index(xa, xl)
        yi = build_index(ya, yl)
        sums = np.zeros((xa.shape[0], 4))
        batch_sums_ordered(xi.pts, xi.start, xi.nleaf, xi.box, xi.boxt, xi.lengths,
                           yi.pts, yi.start, yi.nleaf, yi.box, yi.boxt, yi.lengths, sums)
        s2xy, s1xy, s2yx, s1yx = sums.T
    return finish(combine(s2xy, s1xy, s2yx, s1yx, xl, yl, convention), batched)
