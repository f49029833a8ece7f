"""``score gen --executor ray``: the pairwise Chamfer / EMD matrices as tiles of Ray tasks.

The local run (:func:`gem3d_bench.metrics.generative.generative_point_metrics_detailed`) computes
the Chamfer matrices with ``pairwise_chamfer`` (the self matrices block by block over the upper
triangle, :data:`SELF_BLOCK` clouds a side) and finds EMD nearest neighbours by a pruned search
whose answer equals the full matrices'. Here every tile is one Ray task (one CPU, one thread):

* S x R: ``pairwise_chamfer(S[a0:a1], R[b0:b1])`` per tile — every pair is computed on its own,
  so the entries are the local matrix's bit for bit whatever the tiling;
* S x S and R x R: the local upper-triangle blocks, assembled with the same writes (block, then
  its transpose), so even the float rounding of CD(x, y) vs CD(y, x) matches;
* EMD: the full matrices, each pair by the local pair function (``emd_pair_function``) in the local
  argument order (``emd_order``, :mod:`gem3d_bench.metrics.generative`): by default ``match(ref, sample)``
  and both orders of every self pair (one upper-triangle task computes both); for the exact EMD or
  ``"sample_ref_triangle"`` one order, mirrored (a cluster has the CPUs a pruned search saves).

MMD / COV / 1-NNA are then computed from the matrices by :mod:`gem3d_bench.metrics.sets` — the
same functions as locally. The clouds are put into the object store once; tasks take references.
"""
from __future__ import annotations

import time

import numpy as np

from ..metrics.generative import EMD_ORDERS, chamfer_self_matrix, emd_pair_function
from ..metrics.pairwise import pairwise_chamfer, tile_ranges, upper_block_ranges
from ..metrics.sets import coverage, mmd, one_nna

SELF_BLOCK = chamfer_self_matrix.__defaults__[0]  # the local self-matrix block (assembly must match it)
TILE = 128  # S x R clouds per tile side: ~16k pairs, seconds of work per task at 2048 points


def _chamfer_tile(a: np.ndarray, b: np.ndarray, ia: tuple, ib: tuple, convention: str) -> np.ndarray:
    return pairwise_chamfer(a[ia[0]:ia[1]], b[ib[0]:ib[1]], convention=convention, n_threads=1)


def _emd_tile(a: np.ndarray, b: np.ndarray, ia: tuple, ib: tuple, method: str, upper: bool,
              swap: bool = False) -> np.ndarray:
    """EMD of a tile's pairs: ``(h, w)`` of ``match(a_i, b_j)`` (``match(b_j, a_i)`` with ``swap``).

    ``upper``: a self block, only pairs above the diagonal (the rest stay 0); with ``swap`` too it
    returns ``(2, h, w)``: both orders, ``[0]`` = match(a_i, b_j), ``[1]`` = match(b_j, a_i).
    """
    pair_fn, _ = emd_pair_function(method)
    h, w = ia[1] - ia[0], ib[1] - ib[0]
    out = np.zeros((2, h, w) if upper and swap else (h, w))
    for i in range(ia[0], ia[1]):
        for j in range(ib[0], ib[1]):
            if upper and j <= i:
                continue
            if upper and swap:
                out[0, i - ia[0], j - ib[0]] = pair_fn(a[i], b[j])
                out[1, i - ia[0], j - ib[0]] = pair_fn(b[j], a[i])
            else:
                out[i - ia[0], j - ib[0]] = pair_fn(b[j], a[i]) if swap else pair_fn(a[i], b[j])
    return out


class _Tiles:
    """Submits tile tasks and writes their blocks into the output matrices in submission order."""

    def __init__(self, ray):
        self.ray = ray
        self.chamfer = ray.remote(num_cpus=1, max_retries=2)(_chamfer_tile)
        self.emd = ray.remote(num_cpus=1, max_retries=2)(_emd_tile)
        self.jobs: list = []  # (ref, write function)
        self.count = 0

    def add(self, ref, write) -> None:
        self.jobs.append((ref, write))
        self.count += 1

    def collect(self) -> None:
        # results are written in submission order: the assembly of a self matrix depends on it
        for ref, write in self.jobs:
            write(self.ray.get(ref))
        self.jobs = []


def _chamfer_rect(t: _Tiles, a_ref, b_ref, na, nb, convention, out, tile):
    for a0, a1, b0, b1 in tile_ranges(na, nb, tile):
        def write(m, a0=a0, a1=a1, b0=b0, b1=b1):
            out[a0:a1, b0:b1] = m
        t.add(t.chamfer.remote(a_ref, b_ref, (a0, a1), (b0, b1), convention), write)


def _chamfer_self(t: _Tiles, x_ref, n, convention, out):
    for i0, i1, j0, j1 in upper_block_ranges(n, SELF_BLOCK):
        def write(m, i0=i0, i1=i1, j0=j0, j1=j1):  # as chamfer_self_matrix: the block, then its transpose
            out[i0:i1, j0:j1] = m
            out[j0:j1, i0:i1] = m.T
        t.add(t.chamfer.remote(x_ref, x_ref, (i0, i1), (j0, j1), convention), write)


def _emd_rect(t: _Tiles, a_ref, b_ref, na, nb, method, out, tile, swap=False):
    for a0, a1, b0, b1 in tile_ranges(na, nb, tile):
        def write(m, a0=a0, a1=a1, b0=b0, b1=b1):
            out[a0:a1, b0:b1] = m
        t.add(t.emd.remote(a_ref, b_ref, (a0, a1), (b0, b1), method, False, swap), write)


def _emd_self(t: _Tiles, x_ref, n, method, out, both=False):
    """Self matrix: one order mirrored, or (``both``) out[q, p] = match(x_p, x_q) as the local search."""
    for i0, i1, j0, j1 in upper_block_ranges(n, SELF_BLOCK):
        def write(m, i0=i0, i1=i1, j0=j0, j1=j1):
            rows, cols = np.nonzero(np.triu(np.ones(m.shape[-2:], dtype=bool), k=1 + i0 - j0))
            if both:  # pair (i, j), i < j: match(x_i, x_j) is j's distance to i, match(x_j, x_i) i's to j
                out[j0 + cols, i0 + rows] = m[0, rows, cols]
                out[i0 + rows, j0 + cols] = m[1, rows, cols]
            else:
                out[i0 + rows, j0 + cols] = m[rows, cols]
                out[j0 + cols, i0 + rows] = m[rows, cols]
        t.add(t.emd.remote(x_ref, x_ref, (i0, i1), (j0, j1), method, True, both), write)


def ray_generative_point_metrics(s: np.ndarray, r: np.ndarray, *, chamfer: str | None, emd: str | None,
                                 with_1nna: bool, address: str | None = None, tile: int = TILE,
                                 emd_order: str = "pointflow"):
    """As ``generative_point_metrics_detailed`` (same metric names and values) with the matrices on Ray.

    s : (|S|, N, 3) float64 samples, r : (|R|, N, 3) float64 references (validated by the caller)
    chamfer : convention or None; emd : "approx" / "exact" / None
    address : Ray cluster (None: RAY_ADDRESS, else a local cluster for this call)
    tile : S x R clouds per tile side (any value gives the same matrices)
    emd_order : "pointflow" or "sample_ref_triangle", as locally

    Returns a GenPointResult.
    """
    from ..metrics.generative import GenPointResult
    from ..pipelines.ray_backend import connect, ray_module

    ray = ray_module()
    started = connect(address)
    try:
        s = np.ascontiguousarray(s, dtype=np.float64)
        r = np.ascontiguousarray(r, dtype=np.float64)
        s_ref, r_ref = ray.put(s), ray.put(r)
        ns, nr = len(s), len(r)
        metrics: dict[str, float] = {}
        details: dict = {"timing": {}, "counts": {"samples": ns, "references": nr, "points": s.shape[1]}}
        tiles = _Tiles(ray)
        if chamfer is not None:
            t0 = time.perf_counter()
            d_sr = np.empty((ns, nr))
            _chamfer_rect(tiles, s_ref, r_ref, ns, nr, chamfer, d_sr, tile)
            if with_1nna:
                d_ss, d_rr = np.zeros((ns, ns)), np.zeros((nr, nr))
                _chamfer_self(tiles, s_ref, ns, chamfer, d_ss)
                _chamfer_self(tiles, r_ref, nr, chamfer, d_rr)
            n_tasks = tiles.count
            tiles.collect()
            metrics["mmd_cd"] = mmd(d_sr)
            metrics["cov_cd"] = coverage(d_sr)
            if with_1nna:
                np.fill_diagonal(d_ss, 0.0)
                np.fill_diagonal(d_rr, 0.0)
                res = one_nna(d_ss, d_rr, d_sr)
                metrics["1nna_cd"] = res.accuracy
                details["1nna_cd_sides"] = {"samples": res.accuracy_samples, "refs": res.accuracy_refs}
            details["chamfer"] = {"convention": chamfer, "backend": "metrics.pairwise (ray tiles)",
                                  "device": "cpu", "ray_tasks": n_tasks}
            details["timing"]["seconds_chamfer"] = time.perf_counter() - t0
        if emd is not None:
            t0 = time.perf_counter()
            start = tiles.count
            if emd_order not in EMD_ORDERS:
                raise ValueError(f"emd_order must be one of {', '.join(EMD_ORDERS)}, got {emd_order!r}")
            both = emd != "exact" and emd_order == "pointflow"  # the exact W1 is symmetric
            e_sr = np.empty((ns, nr))
            _emd_rect(tiles, s_ref, r_ref, ns, nr, emd, e_sr, tile, swap=both)
            if with_1nna:
                e_ss, e_rr = np.zeros((ns, ns)), np.zeros((nr, nr))
                _emd_self(tiles, s_ref, ns, emd, e_ss, both)
                _emd_self(tiles, r_ref, nr, emd, e_rr, both)
            n_tasks = tiles.count - start
            tiles.collect()
            own = ns * (ns - 1) + nr * (nr - 1)
            npairs = ns * nr + ((own if both else own // 2) if with_1nna else 0)
            _, backend = emd_pair_function(emd)
            details["emd"] = {"method": emd, "backend": backend, "search": "full matrices (ray tiles)",
                              "order": emd_order,
                              "pairs_total": npairs, "pairs_solved": npairs, "fraction_solved": 1.0,
                              "ray_tasks": n_tasks}
            metrics["mmd_emd"] = mmd(e_sr)
            metrics["cov_emd"] = coverage(e_sr)
            if with_1nna:
                res = one_nna(e_ss, e_rr, e_sr)
                metrics["1nna_emd"] = res.accuracy
                details["1nna_emd_sides"] = {"samples": res.accuracy_samples, "refs": res.accuracy_refs}
            details["timing"]["seconds_emd"] = time.perf_counter() - t0
        return GenPointResult(metrics, details)
    finally:
        if started:
            ray.shutdown()
