"""All-pairs Chamfer and EMD matrices between two sets of point clouds (for MMD, COV, 1-NNA).

``pairwise_chamfer(S, R)`` builds the kd-leaf index of every cloud once (|S| + |R| builds,
see :mod:`.chamfer`; float64: the kernels of :mod:`.chamfer_ordered`, float32: the vector blocks of
:mod:`.chamfer_simd` visited in the order of :mod:`.chamfer_keyed`, on indices built by :mod:`.chamfer_build`
(both sets in one parallel region); build_index + split_halves, the previous vector kernel, the ordered
float32 kernel and the index-order ones of :mod:`.chamfer` and
:mod:`.chamfer_f32` staying as references) and then evaluates the |S| x |R| pairs tile by tile, in
parallel over the CPU cores (numba threads; float32: pairs handed out one at a time, so a thread on a
busy core takes fewer); scratch memory is O(N) per thread, so memory stays at the size of the inputs
plus the output matrix. With ``device=`` (a torch
device such as ``"cuda"``) the pairs are evaluated as blocked float64 brute force on that device instead,
with at most ``max_block_bytes`` of distance matrices alive at once.

``pairwise_emd(S, R, method="approx")`` runs Fan et al.'s matcher (:mod:`.emd_gather`'s kernel; with
``precision="float32"`` :mod:`.emd_f32`'s float32-weight one) on every pair, in parallel over cores;
``method="exact"`` solves one assignment problem per pair (slow: about a second per pair at 2048 points) in a
thread pool.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numba as nb
import numpy as np

from ._validate import as_batched_points, check_choice, describe
from .chamfer import CONVENTIONS, LEAF_SIZE, build_index, combine, pair_sums
from .chamfer_build import build_indices_binned
from .chamfer_f32 import F32_LEAF_SIZE, pair_sums32
from .chamfer_ordered import ORDERED_LEAF_SIZE, pair_sums32_ordered, pair_sums_ordered
from .chamfer_keyed import pair_sums32_keyed, scan_keys
from .chamfer_simd import pair_sums32_simd, split_halves, take_next
from .emd import METHODS, emd_exact_pair
from .emd_f32 import approx_match_cost_f32
from .emd_gather import GATHER_LEAF_SIZE, approx_match_cost_gathered

PRECISIONS = ("float64", "float32")
TILE = 64  # clouds per tile side: a tile's indices stay in the L2/L3 caches
# the CPU matrix kernels (_cpu_chamfer_matrix's ``kernel``): float32 "keyed_binned" (default: "keyed" on the index
# of chamfer_build.build_indices_binned, the same leaves built faster), "keyed" (the previous default, fused
# distances, the leaves picked by integer keys, chamfer_keyed), "keyed_exact" (the per-point distances of "ordered",
# bit for bit), "simd" (fused), "simd_exact", "ordered", "index" (the index-order kernels, previous=True); float64
# "ordered" (default) and "index"
KERNELS = {"float32": ("keyed_binned", "keyed", "keyed_exact", "simd", "simd_exact", "ordered", "index"),
           "float64": ("ordered", "index")}


@nb.njit(cache=True, parallel=True)
def _tile_sums(si, sp, ss, snl, sb, sbt, sl, ri, rp, rs, rnl, rb, rbt, rl, out):
    """out[a, b, :] = per-direction sums for S cloud si[a] vs R cloud ri[b] (:mod:`.chamfer_ordered` kernel)."""
    na = si.shape[0]
    nb_ = ri.shape[0]
    nmax = max(sp.shape[2], rp.shape[2])
    lmax = max(sb.shape[1], rb.shape[1])
    for t in nb.prange(na * nb_):
        a = t // nb_
        b = t % nb_
        i = si[a]
        j = ri[b]
        d2buf = np.empty(nmax)
        lb = np.empty(lmax)
        cd = np.empty(lmax)
        order = np.empty(lmax, np.int64)
        r = pair_sums_ordered(sp[i], ss[i], snl[i], sb[i], sbt[i], sl[i], rp[j], rs[j], rnl[j], rb[j], rbt[j], rl[j],
                              d2buf, lb, cd, order)
        out[a, b, 0] = r[0]
        out[a, b, 1] = r[1]
        out[a, b, 2] = r[2]
        out[a, b, 3] = r[3]


@nb.njit(cache=True, parallel=True)
def _tile_sums_previous(si, sp, ss, snl, sb, sbt, sl, ri, rp, rs, rnl, rb, rbt, rl, out):
    """As :func:`_tile_sums` with the index-order kernel (:func:`.chamfer.pair_sums`, the reference)."""
    na = si.shape[0]
    nb_ = ri.shape[0]
    nmax = max(sp.shape[2], rp.shape[2])
    lmax = max(sb.shape[1], rb.shape[1])
    for t in nb.prange(na * nb_):
        a = t // nb_
        b = t % nb_
        i = si[a]
        j = ri[b]
        d2buf = np.empty(nmax)
        lb = np.empty(lmax)
        cd = np.empty(lmax)
        r = pair_sums(sp[i], ss[i], snl[i], sb[i], sbt[i], sl[i], rp[j], rs[j], rnl[j], rb[j], rbt[j], rl[j],
                      d2buf, lb, cd)
        out[a, b, 0] = r[0]
        out[a, b, 1] = r[1]
        out[a, b, 2] = r[2]
        out[a, b, 3] = r[3]


@nb.njit(cache=True, parallel=True)
def _tile_sums32(si, sp, ss, snl, sb, sbt, sbt32, sl, ri, rp, rs, rnl, rb, rbt, rbt32, rl, out):
    """As :func:`_tile_sums` with the float32 kernel (``sp``, ``rp``: float32 point copies)."""
    na = si.shape[0]
    nb_ = ri.shape[0]
    nmax = max(sp.shape[2], rp.shape[2])
    lmax = max(sb.shape[1], rb.shape[1])
    for t in nb.prange(na * nb_):
        a = t // nb_
        b = t % nb_
        i = si[a]
        j = ri[b]
        d2buf = np.empty(nmax, np.float32)
        lb = np.empty(lmax)
        cd = np.empty(lmax)
        order = np.empty(lmax, np.int64)
        r = pair_sums32_ordered(sp[i], ss[i], snl[i], sb[i], sbt[i], sbt32[i], sl[i], rp[j], rs[j], rnl[j], rb[j],
                                rbt[j], rbt32[j], rl[j], d2buf, lb, cd, order)
        out[a, b, 0] = r[0]
        out[a, b, 1] = r[1]
        out[a, b, 2] = r[2]
        out[a, b, 3] = r[3]


@nb.njit(cache=True, parallel=True)
def _tile_sums32_simd(si, sp, ss, snl, sb, sbt, sbt32, sl, ri, rp, rs, rnl, rb, rbt, rbt32, rl, out, fused,
                      workers):
    """As :func:`_tile_sums32` with :mod:`.chamfer_simd`'s kernel (indices from :func:`.chamfer_simd.split_halves`).

    workers : one per numba thread (``numba.get_num_threads()``). The pairs are handed out one at a time from an
    atomic counter (:func:`.chamfer_simd.take_next`), not in equal static shares, so a thread whose core is busy with
    other work takes fewer pairs; each pair's value is computed on its own, so the matrix does not depend on which
    thread took which pair.
    """
    na = si.shape[0]
    nb_ = ri.shape[0]
    nmax = max(sp.shape[2], rp.shape[2])
    lmax = max(sb.shape[1], rb.shape[1])
    counter = np.zeros(1, np.int64)
    for _w in nb.prange(workers):
        d2buf = np.empty(nmax, np.float32)
        lb = np.empty(lmax)
        cd = np.empty(lmax)
        order = np.empty(lmax, np.int64)
        ic = np.empty(lmax, np.int64)
        sqbuf = np.empty(nmax)
        t = take_next(counter)
        while t < na * nb_:
            a = t // nb_
            b = t % nb_
            i = si[a]
            j = ri[b]
            r = pair_sums32_simd(sp[i], ss[i], snl[i], sb[i], sbt[i], sbt32[i], sl[i], rp[j], rs[j], rnl[j], rb[j],
                                 rbt[j], rbt32[j], rl[j], d2buf, lb, cd, order, ic, sqbuf, fused)
            out[a, b, 0] = r[0]
            out[a, b, 1] = r[1]
            out[a, b, 2] = r[2]
            out[a, b, 3] = r[3]
            t = take_next(counter)


@nb.njit(cache=True, parallel=True)
def _tile_sums32_keyed(si, sp, ss, snl, sb, sbt, sbt32, sl, ri, rp, rs, rnl, rb, rbt, rbt32, rl, out, fused, workers):
    """As :func:`_tile_sums32_simd` with :mod:`.chamfer_keyed`'s kernel (the pairs handed out one at a time)."""
    na = si.shape[0]
    nb_ = ri.shape[0]
    nmax = max(sp.shape[2], rp.shape[2])
    lmax = max(sb.shape[1], rb.shape[1])
    counter = np.zeros(1, np.int64)
    for _w in nb.prange(workers):
        d2buf = np.empty(nmax, np.float32)
        lb = np.empty(lmax)
        cd = np.empty(lmax)
        keys = np.empty(scan_keys(lmax), np.int64)
        bound = np.empty(1)
        sqbuf = np.empty(nmax)
        t = take_next(counter)
        while t < na * nb_:
            a = t // nb_
            b = t % nb_
            i = si[a]
            j = ri[b]
            r = pair_sums32_keyed(sp[i], ss[i], snl[i], sb[i], sbt[i], sbt32[i], sl[i], rp[j], rs[j], rnl[j], rb[j],
                                  rbt[j], rbt32[j], rl[j], d2buf, lb, cd, keys, bound, sqbuf, fused)
            out[a, b, 0] = r[0]
            out[a, b, 1] = r[1]
            out[a, b, 2] = r[2]
            out[a, b, 3] = r[3]
            t = take_next(counter)


@nb.njit(cache=True, parallel=True)
def _tile_sums32_previous(si, sp, ss, snl, sb, sbt, sbt32, sl, ri, rp, rs, rnl, rb, rbt, rbt32, rl, out):
    """As :func:`_tile_sums32` with the index-order kernel (:func:`.chamfer_f32.pair_sums32`, the reference)."""
    na = si.shape[0]
    nb_ = ri.shape[0]
    nmax = max(sp.shape[2], rp.shape[2])
    lmax = max(sb.shape[1], rb.shape[1])
    for t in nb.prange(na * nb_):
        a = t // nb_
        b = t % nb_
        i = si[a]
        j = ri[b]
        d2buf = np.empty(nmax, np.float32)
        lb = np.empty(lmax)
        cd = np.empty(lmax)
        r = pair_sums32(sp[i], ss[i], snl[i], sb[i], sbt[i], sbt32[i], sl[i], rp[j], rs[j], rnl[j], rb[j], rbt[j],
                        rbt32[j], rl[j], d2buf, lb, cd)
        out[a, b, 0] = r[0]
        out[a, b, 1] = r[1]
        out[a, b, 2] = r[2]
        out[a, b, 3] = r[3]


@nb.njit(cache=True, parallel=True)
def _tile_emd(si, sp, ss, snl, sb, sl, ri, rp, rs, rnl, rb, rl, out):
    na = si.shape[0]
    nb_ = ri.shape[0]
    for t in nb.prange(na * nb_):
        a = t // nb_
        b = t % nb_
        i = si[a]
        j = ri[b]
        c, _ = approx_match_cost_gathered(sp[i], ss[i], snl[i], sb[i], sl[i], rp[j], rs[j], rnl[j], rb[j], rl[j])
        out[a, b] = c / max(sl[i], rl[j])


@nb.njit(cache=True, parallel=True)
def _tile_emd32(si, sp, ss, snl, sb, sl, ri, rp, rs, rnl, rb, rl, out):
    """As :func:`_tile_emd` with the float32-weight kernel (:func:`.emd_f32.approx_match_cost_f32`)."""
    na = si.shape[0]
    nb_ = ri.shape[0]
    for t in nb.prange(na * nb_):
        a = t // nb_
        b = t % nb_
        i = si[a]
        j = ri[b]
        c, _ = approx_match_cost_f32(sp[i], ss[i], snl[i], sb[i], sl[i], rp[j], rs[j], rnl[j], rb[j], rl[j])
        out[a, b] = c / max(sl[i], rl[j])


class _Threads:
    """Temporarily set numba's thread count (None = leave as is)."""

    def __init__(self, n):
        self.n = n

    def __enter__(self):
        if self.n is not None:
            self.old = nb.get_num_threads()
            nb.set_num_threads(max(1, min(int(self.n), nb.config.NUMBA_NUM_THREADS)))

    def __exit__(self, *exc):
        if self.n is not None:
            nb.set_num_threads(self.old)


def _tiles(na: int, nb: int):
    """Index blocks (ia, ib) covering an (na, nb) matrix in TILE x TILE tiles."""
    for a0 in range(0, na, TILE):
        for b0 in range(0, nb, TILE):
            yield np.arange(a0, min(a0 + TILE, na)), np.arange(b0, min(b0 + TILE, nb))


def tile_ranges(na: int, nb: int, tile: int) -> list[tuple[int, int, int, int]]:
    """(a0, a1, b0, b1) blocks covering an (na, nb) matrix in tile x tile pieces (row-major).

    Every pair's value is computed on its own, so any tiling gives the same matrix entries:
    the split is free to follow the cluster (one Ray task per tile) instead of the caches.
    """
    if tile < 1:
        raise ValueError(f"tile must be a positive integer, got {tile!r}")
    return [(a0, min(a0 + tile, na), b0, min(b0 + tile, nb))
            for a0 in range(0, na, tile) for b0 in range(0, nb, tile)]


def upper_block_ranges(n: int, block: int) -> list[tuple[int, int, int, int]]:
    """(i0, i1, j0, j1) blocks of the upper block triangle (j0 >= i0) of an (n, n) symmetric matrix."""
    if block < 1:
        raise ValueError(f"block must be a positive integer, got {block!r}")
    return [(i, min(i + block, n), j, min(j + block, n)) for i in range(0, n, block) for j in range(i, n, block)]


def _sets(S, R, S_lengths, R_lengths):
    sa, sl, sbat = as_batched_points(S, "S", S_lengths, "S_lengths")
    ra, rl, rbat = as_batched_points(R, "R", R_lengths, "R_lengths")
    if not sbat:
        raise ValueError(f"S must be a batch of clouds (|S|, N, 3), got {describe(sa[0])}")
    if not rbat:
        raise ValueError(f"R must be a batch of clouds (|R|, N, 3), got {describe(ra[0])}")
    return sa, sl, ra, rl


def _torch_pairwise_chamfer(sa, sl, ra, rl, convention, device, max_block_bytes):
    import torch

    dev = torch.device(device)
    st = torch.as_tensor(sa, dtype=torch.float64, device=dev)
    rt = torch.as_tensor(ra, dtype=torch.float64, device=dev)
    ns, nr = len(sa), len(ra)
    n, m = sa.shape[1], ra.shape[1]
    per_pair = n * m * 8 * 2  # distances + temporaries
    cols = max(1, min(nr, max_block_bytes // per_pair))
    out = np.empty((ns, nr))
    big = torch.finfo(torch.float64).max
    for i in range(ns):
        x = st[i, :sl[i]]
        for c0 in range(0, nr, cols):
            c1 = min(nr, c0 + cols)
            y = rt[c0:c1]  # (b, m, 3)
            d = torch.cdist(x[None].expand(c1 - c0, -1, -1), y, compute_mode="donot_use_mm_for_euclid_dist")
            valid = torch.arange(m, device=dev)[None, :] < torch.as_tensor(rl[c0:c1], device=dev)[:, None]
            d = torch.where(valid[:, None, :], d, torch.full_like(d, big))
            dxy = d.min(dim=2).values  # (b, n)
            dyx = d.min(dim=1).values  # (b, m)
            dyx = torch.where(valid, dyx, torch.zeros_like(dyx))
            s2xy = (dxy * dxy).sum(1).cpu().numpy()
            s1xy = dxy.sum(1).cpu().numpy()
            s2yx = (dyx * dyx).sum(1).cpu().numpy()
            s1yx = dyx.sum(1).cpu().numpy()
            out[i, c0:c1] = combine(s2xy, s1xy, s2yx, s1yx, sl[i], rl[c0:c1], convention)
    return out


def pairwise_chamfer(S, R, *, convention: str, S_lengths=None, R_lengths=None, device=None,
                     n_threads: int | None = None, max_block_bytes: int = 1 << 28,
                     precision: str = "float64") -> np.ndarray:
    """Chamfer distance between every cloud of S and every cloud of R.

    S : (|S|, N, 3) float (numpy or torch), R : (|R|, M, 3); optional lengths (|S|,), (|R|,)
    convention : "pointflow", "onet_l1" or "3ds2vs" (see :mod:`.chamfer`); required
    device : None → kd-leaf search on CPU cores (numba); a torch device → float64 brute force there
    n_threads : numba threads for this call (default: numba's setting)
    max_block_bytes : memory cap of one block of distance matrices on a torch device
    precision : CPU kernel: "float64" (exact distances) or "float32" (float32 distances, float64 sums: within
        ``chamfer_f32.F32_RTOL`` relative of "float64"; faster, bench/metrics_recon.py). float64 runs the
        two-point leaf blocks of :mod:`.chamfer_ordered`, float32 the vector blocks of :mod:`.chamfer_simd` with the
        leaves picked by integer keys (:mod:`.chamfer_keyed`) on the binned index build (:mod:`.chamfer_build`;
        issue #24)

    Returns D (|S|, |R|) float64, D[i, j] = CD(S[i], R[j]).
    """
    check_choice(convention, "convention", CONVENTIONS)
    check_choice(precision, "precision", PRECISIONS)
    sa, sl, ra, rl = _sets(S, R, S_lengths, R_lengths)
    if device is not None:
        return _torch_pairwise_chamfer(sa, sl, ra, rl, convention, device, max_block_bytes)
    with _Threads(n_threads):
        return _cpu_chamfer_matrix(sa, sl, ra, rl, convention, precision)


def _cpu_chamfer_matrix(sa, sl, ra, rl, convention: str, precision: str, previous: bool = False,
                        kernel: str | None = None) -> np.ndarray:
    """Validated (|S|, N, 3), (|R|, M, 3) float64 + lengths → (|S|, |R|) float64 on the numba kernels.

    kernel : one of ``KERNELS[precision]`` (None: the first, the default); previous=True means "index": the
    index-order kernels :func:`.chamfer.pair_sums` (16-point leaves) / :func:`.chamfer_f32.pair_sums32` (the
    references, bench/metrics_recon.py). float64 "ordered": the same distance for every point as "index", summed in
    the order of ``ORDERED_LEAF_SIZE``-point leaves, so within ``chamfer_ordered.ORDERED_RTOL``
    (tests/test_metrics_chamfer_ordered.py). float32: "ordered" gives "index"'s bits; "simd_exact" the same
    per-point distances, summed in the order of :func:`.chamfer_simd.split_halves` (within 1e-12 relative);
    "simd" fused distances (within ``chamfer_simd.FUSED_ULPS`` per point, tests/test_metrics_chamfer_simd.py);
    "keyed" / "keyed_exact" the same kernels with the leaves picked by integer keys (:mod:`.chamfer_keyed`), on the
    same index: per-point distances within ``FUSED_ULPS`` of "simd" / bit for bit those of "simd_exact"
    (tests/test_metrics_chamfer_keyed.py); "keyed_binned" (the default) "keyed" on the index of
    :func:`.chamfer_build.build_indices_binned`: "keyed"'s bits where no split value ties, otherwise per-point
    distances within ``FUSED_ULPS`` of "keyed" (tests/test_metrics_chamfer_build.py).
    """
    if kernel is None:
        kernel = "index" if previous else KERNELS[precision][0]
    check_choice(kernel, f"kernel (precision {precision})", KERNELS[precision])
    leaf = F32_LEAF_SIZE if precision == "float32" else LEAF_SIZE if kernel == "index" else ORDERED_LEAF_SIZE
    keyed = kernel.startswith("keyed")
    simd = kernel.startswith("simd")
    if kernel == "keyed_binned":  # the leaves of build_index + split_halves (ties aside), binned selection
        si, ri = build_indices_binned(sa, sl, ra, rl, leaf)
    else:
        si, ri = build_index(sa, sl, leaf), build_index(ra, rl, leaf)
        if keyed or simd:
            si, ri = split_halves(si, copy=False), split_halves(ri, copy=False)
    if precision == "float32":
        sp32, rp32 = si.pts.astype(np.float32), ri.pts.astype(np.float32)
        sbt32, rbt32 = si.boxt.astype(np.float32), ri.boxt.astype(np.float32)
    out = np.empty((len(sa), len(ra)))
    for ia, ib in _tiles(len(sa), len(ra)):
        sums = np.empty((len(ia), len(ib), 4))
        if keyed:
            _tile_sums32_keyed(ia, sp32, si.start, si.nleaf, si.box, si.boxt, sbt32, si.lengths, ib, rp32,
                               ri.start, ri.nleaf, ri.box, ri.boxt, rbt32, ri.lengths, sums, kernel != "keyed_exact",
                               nb.get_num_threads())
        elif simd:
            _tile_sums32_simd(ia, sp32, si.start, si.nleaf, si.box, si.boxt, sbt32, si.lengths, ib, rp32,
                              ri.start, ri.nleaf, ri.box, ri.boxt, rbt32, ri.lengths, sums, kernel == "simd",
                              nb.get_num_threads())
        elif precision == "float32":
            (_tile_sums32_previous if kernel == "index" else _tile_sums32)(
                ia, sp32, si.start, si.nleaf, si.box, si.boxt, sbt32, si.lengths,
                ib, rp32, ri.start, ri.nleaf, ri.box, ri.boxt, rbt32, ri.lengths, sums)
        else:
            (_tile_sums_previous if kernel == "index" else _tile_sums)(
                ia, si.pts, si.start, si.nleaf, si.box, si.boxt, si.lengths,
                ib, ri.pts, ri.start, ri.nleaf, ri.box, ri.boxt, ri.lengths, sums)
        out[np.ix_(ia, ib)] = combine(
            sums[..., 0], sums[..., 1], sums[..., 2], sums[..., 3],
            sl[ia][:, None], rl[ib][None, :], convention)
    return out


def pairwise_emd(S, R, *, method: str, S_lengths=None, R_lengths=None, n_threads: int | None = None,
                 precision: str = "float64") -> np.ndarray:
    """Earth mover's distance (mean per point) between every cloud of S and every cloud of R.

    S : (|S|, N, 3), R : (|R|, M, 3) float (numpy or torch); optional lengths
    method : "approx" (Fan et al. 2017, as PointFlow) or "exact" (needs equal sizes); required
    n_threads : threads for this call (default: all numba threads / CPU cores)
    precision : "approx" only: "float64" (the default kernel, :mod:`.emd_gather`) or "float32" (float32 weights,
        everything else float64: within ``emd_f32.F32_EMD_RTOL`` relative of "float64", faster; issue #24)

    Returns D (|S|, |R|) float64.
    """
    check_choice(method, "method", METHODS)
    check_choice(precision, "precision", PRECISIONS)
    if method == "exact" and precision != "float64":
        raise ValueError(f"precision {precision!r} applies to method='approx' only (exact EMD is float64)")
    sa, sl, ra, rl = _sets(S, R, S_lengths, R_lengths)
    if method == "exact":
        if np.any(sl[:, None] != rl[None, :]):
            raise ValueError(f"exact EMD needs clouds of equal size, got S {describe(sa)} (lengths "
                             f"{np.unique(sl).tolist()}) and R {describe(ra)} (lengths {np.unique(rl).tolist()})")
        out = np.empty((len(sa), len(ra)))
        jobs = [(i, j) for i in range(len(sa)) for j in range(len(ra))]
        workers = n_threads or os.cpu_count() or 1

        def one(ij):
            i, j = ij
            return emd_exact_pair(sa[i, :sl[i]], ra[j, :rl[j]])

        with ThreadPoolExecutor(max_workers=workers) as ex:
            for (i, j), v in zip(jobs, ex.map(one, jobs)):
                out[i, j] = v
        return out
    with _Threads(n_threads):
        si = build_index(sa, sl, GATHER_LEAF_SIZE)
        ri = build_index(ra, rl, GATHER_LEAF_SIZE)
        out = np.empty((len(sa), len(ra)))
        for ia, ib in _tiles(len(sa), len(ra)):
            block = np.empty((len(ia), len(ib)))
            (_tile_emd32 if precision == "float32" else _tile_emd)(
                ia, si.pts, si.start, si.nleaf, si.box, si.lengths, ib, ri.pts, ri.start, ri.nleaf, ri.box, ri.lengths,
                block)
            out[np.ix_(ia, ib)] = block
    return out
