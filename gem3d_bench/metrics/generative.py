"""Point-set generative metrics: MMD / COV / 1-NNA with Chamfer and EMD.

:func:`generative_point_metrics` computes the distance matrices once and returns
the metrics under stable names (``mmd_cd``, ``cov_cd``, ``1nna_cd``, ``mmd_emd``,
``cov_emd``, ``1nna_emd``). Rows are generated samples S, columns references R.

Chamfer matrices are computed in full (``pairwise_chamfer``; the two self matrices
block by block over one triangle). EMD is far too expensive for full matrices at
the paper's scale (|S| = 1011, |R| = 337 → 900k pairs), but MMD, COV and 1-NNA only
need nearest neighbours. :class:`EMDNearestNeighbours` finds them exactly by
best-first search over lower bounds of W₁ (the mean matched distance of the
optimal bijection):

* centroid distance ‖μx − μy‖ ≤ W₁ (Jensen);
* 1-D Wasserstein of projections onto fixed directions ≤ W₁ (projection is
  1-Lipschitz), with the sorted projections averaged in blocks of equal rank
  (triangle inequality keeps it a lower bound, at 1/32 of the cost);
* one-sided mean nearest-neighbour distance, max over both directions ≤ W₁ (each
  point's match is at least as far as its nearest neighbour), evaluated lazily.

Only candidates whose bound does not exceed the best exact value found so far are
solved, so the result equals the brute-force matrix's; the fraction of pairs
solved is reported. An approximate EMD (``emd="approx"``) is searched the same way:
a matching that moves all the mass costs at least W₁, which Fan et al.'s matcher does
for shapes in a unit frame (25-45% above W₁). It leaves mass unmatched (uncharged)
for clouds far apart relative to its widest kernel; every solved pair is checked
against its bound and one violation switches to full matrices (with a warning).
For the approximate EMD the pruned result therefore equals the full matrices' only
as far as those checks can see; for the exact EMD it always does.

Argument order of the EMD pair function (``emd_order``)
-------------------------------------------------------
Fan et al.'s matcher is not symmetric (swapping its arguments changes a pair by up to a few
percent). The default ``"pointflow"`` evaluates it as PointFlow's ``compute_all_metrics`` does, so
the numbers are those of PointFlow's tables: the cross matrix is ``match(ref_i, sample_j)``, and
the self matrices are full (both orders), a point's own-set distance to ``p`` being
``match(p, point)`` (the column of PointFlow's 1-NN matrix). ``"sample_ref_triangle"`` is the
toolkit's earlier variant: ``match(sample, ref)`` and one triangle of each self matrix. The exact
EMD is symmetric, so both orders give the same values and each pair is solved once.
"""
from __future__ import annotations

import heapq
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .emd import emd_approx_pair, emd_exact_pair
from .pairwise import pairwise_chamfer, pairwise_emd
from .sets import coverage, mmd, nearest_reference, one_nna, one_nna_from_minima

CHAMFER_CONVENTIONS = ("pointflow", "onet_l1", "3ds2vs")
EMD_ORDERS = ("pointflow", "sample_ref_triangle")  # see the module docstring


# --- inputs ----------------------------------------------------------------------------

def _check_clouds(name: str, x, min_count: int = 2) -> np.ndarray:
    if isinstance(x, (list, tuple)):
        shapes = {np.shape(c) for c in x}
        if len(shapes) > 1:
            raise ValueError(f"{name} have different shapes {sorted(shapes)[:4]}; give (B, N, 3) with one N")
        x = np.stack([np.asarray(c) for c in x]) if len(x) else np.zeros((0, 0, 3))
    a = np.asarray(x)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (B, N, 3), got {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name} must be numeric, got dtype {a.dtype}")
    if a.shape[0] < min_count:
        raise ValueError(f"{name} needs at least {min_count} clouds, got shape {a.shape}")
    if a.shape[1] < 1:
        raise ValueError(f"{name} has empty clouds, shape {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


# --- pair kernels -------------------------------------------------------------------------------

def chamfer_matrix(s: np.ndarray, r: np.ndarray, convention: str, device=None) -> np.ndarray:
    """s : (|S|, N, 3), r : (|R|, M, 3) float64 → (|S|, |R|) float64 Chamfer matrix (``pairwise_chamfer``).

    device : None for the CPU kd-leaf kernels, else a torch device (float64 brute force there)
    """
    return np.asarray(pairwise_chamfer(s, r, convention=convention, device=device), dtype=np.float64)


def chamfer_self_matrix(x: np.ndarray, convention: str, block: int = 128, device=None) -> np.ndarray:
    """(B, B) symmetric Chamfer matrix from the upper block triangle only (zero diagonal)."""
    n = len(x)
    out = np.zeros((n, n))
    for i in range(0, n, block):
        for j in range(i, n, block):
            m = chamfer_matrix(x[i:i + block], x[j:j + block], convention, device)
            out[i:i + block, j:j + block] = m
            out[j:j + block, i:i + block] = m.T
    np.fill_diagonal(out, 0.0)
    return out


EMD_METHODS = ("exact", "approx", "approx_f32")


def emd_approx_f32_pair(a: np.ndarray, b: np.ndarray) -> float:
    """a : (N, 3), b : (M, 3) → Fan et al.'s approximate EMD with float32 weights (``metrics.emd_f32``), mean per
    point: within ``emd_f32.F32_EMD_RTOL`` relative of ``emd_approx_pair`` and about 1.6x faster (issue #24)."""
    return float(pairwise_emd(a[None], b[None], method="approx", precision="float32")[0, 0])


def emd_pair_function(method: str):
    """Pair function (x (N,3), y (N,3)) → float for "exact", "approx" or "approx_f32", and its backend name."""
    if method == "exact":
        return (lambda a, b: float(emd_exact_pair(a, b))), "metrics.emd.emd_exact_pair"
    if method == "approx":
        return (lambda a, b: float(emd_approx_pair(a, b))), "metrics.emd.emd_approx_pair"
    if method == "approx_f32":
        return emd_approx_f32_pair, "metrics.generative.emd_approx_f32_pair (float32 weights)"
    raise ValueError(f"emd must be 'exact', 'approx', 'approx_f32' or None, got {method!r}")


# --- exact nearest neighbours under EMD -------------------------------------------------------

def _fibonacci_directions(k: int) -> np.ndarray:
    i = np.arange(k) + 0.5
    z = 1.0 - i / k  # upper hemisphere: ±u give the same 1-D bound
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


class _BoundsViolated(Exception):
    pass


@dataclass
class EMDSearchStats:
    pairs_total: int = 0
    pairs_solved: int = 0
    pairs_mid_bound: int = 0
    seconds: float = 0.0

    @property
    def fraction_solved(self) -> float:
        return self.pairs_solved / self.pairs_total if self.pairs_total else 0.0

    def as_dict(self) -> dict:
        return {"pairs_total": self.pairs_total, "pairs_solved": self.pairs_solved,
                "fraction_solved": self.fraction_solved, "pairs_nn_bound": self.pairs_mid_bound,
                "seconds_search": self.seconds}


class EMDNearestNeighbours:
    """Exact nearest-neighbour queries under an EMD pair function with lower-bound pruning.

    clouds : (n, N, 3) float64 (samples then references, any grouping)
    pair_fn : (x (N,3), y (N,3)) → float, >= the bounds (checked on every solve)
    symmetric : pair_fn(x, y) == pair_fn(y, x): each unordered pair is solved once, as
        ``pair_fn(lower index, higher index)``; else every ordered pair on its own
    """

    def __init__(self, clouds: np.ndarray, pair_fn, *, directions: int = 16, blocks: int = 64,
                 check_bounds: bool = True, symmetric: bool = True) -> None:
        self.x = clouds
        self.pair_fn = pair_fn
        self.check_bounds = check_bounds
        self.symmetric = symmetric
        n, npts, _ = clouds.shape
        self.centroid = clouds.mean(axis=1)
        u = _fibonacci_directions(directions)
        proj = np.sort(np.einsum("bnd,kd->bkn", clouds, u), axis=2)  # (n, K, N)
        edges = np.linspace(0, npts, min(blocks, npts) + 1).round().astype(np.int64)
        sizes = np.diff(edges).astype(np.float64)
        sums = np.add.reduceat(proj, edges[:-1], axis=2)
        self.qblocks = sums / sizes  # block means of equal rank ranges, (n, K, M)
        self.qweights = sizes / npts  # (M,)
        self._trees: dict[int, cKDTree] = {}
        self.exact: dict[tuple[int, int], float] = {}
        self.mid: dict[tuple[int, int], float] = {}

    def cheap_bounds(self, i: int, cands: np.ndarray) -> np.ndarray:
        c = np.linalg.norm(self.centroid[cands] - self.centroid[i], axis=1)
        p = (np.abs(self.qblocks[cands] - self.qblocks[i]) @ self.qweights).max(axis=1)
        return np.maximum(c, p)

    def _tree(self, i: int) -> cKDTree:
        t = self._trees.get(i)
        if t is None:
            t = self._trees[i] = cKDTree(self.x[i])
        return t

    def nn_bound(self, i: int, j: int) -> float:
        key = (i, j) if i < j else (j, i)
        v = self.mid.get(key)
        if v is None:
            a = self._tree(j).query(self.x[i])[0].mean()
            b = self._tree(i).query(self.x[j])[0].mean()
            v = self.mid[key] = float(max(a, b))
        return v

    def key(self, i: int, j: int, query_first: bool) -> tuple[int, int]:
        """The (first, second) arguments of pair_fn for query ``i`` and candidate ``j``."""
        if self.symmetric:
            return (i, j) if i < j else (j, i)
        return (i, j) if query_first else (j, i)

    def solve(self, i: int, j: int, bound: float, query_first: bool = True) -> float:
        key = self.key(i, j, query_first)
        v = self.exact.get(key)
        if v is None:
            v = self.exact[key] = float(self.pair_fn(self.x[key[0]], self.x[key[1]]))
            if self.check_bounds and v < bound - 1e-9 * max(1.0, bound):
                raise _BoundsViolated(f"pair ({i}, {j}): value {v!r} below its lower bound {bound!r}")
        return v

    def search(self, i: int, cands: np.ndarray, limit: float = np.inf, stop_below: bool = False,
               query_first: bool = True) -> tuple[float, int]:
        """min over ``cands`` of d(i, ·) and its lowest argmin, exactly.

        d(i, j) is ``pair_fn(x_i, x_j)`` with ``query_first``, else ``pair_fn(x_j, x_i)`` (the same
        for a symmetric pair function). With ``stop_below``, returns as soon as a value < ``limit`` is found (the
        value then only certifies min < limit), and returns (inf, -1) when
        min > limit. Ties are found: every candidate whose bound is <= the best is examined.
        """
        if len(cands) == 0:
            return np.inf, -1
        lb = self.cheap_bounds(i, cands)
        order = np.argsort(lb, kind="stable")
        best, best_j = np.inf, -1
        for j in cands:  # pairs solved by earlier queries give a tight starting best for free
            v = self.exact.get(self.key(i, int(j), query_first))
            if v is not None and (v < best or (v == best and j < best_j)):
                best, best_j = v, int(j)
        heap: list[tuple[float, int]] = []
        p = 0
        while True:
            cap = min(best, limit)
            thr = cap + 1e-9 * max(1.0, cap) if np.isfinite(cap) else np.inf
            nc = lb[order[p]] if p < len(order) else np.inf
            nm = heap[0][0] if heap else np.inf
            if p >= len(order) and not heap:
                break
            if min(nc, nm) > thr:
                break
            if nc <= nm:
                j = int(cands[order[p]])
                b = float(nc)
                p += 1
                key = self.key(i, j, query_first)
                if key in self.exact:
                    v = self.exact[key]
                else:
                    heapq.heappush(heap, (max(self.nn_bound(i, j), b), j))
                    continue
            else:
                b, j = heapq.heappop(heap)
                v = self.solve(i, j, b, query_first)
            if v < best or (v == best and j < best_j):
                best, best_j = v, j
            if stop_below and best < limit:
                break
        if stop_below and best > limit:
            return np.inf, -1
        return best, best_j


def _check_order(order: str) -> None:
    if order not in EMD_ORDERS:
        raise ValueError(f"emd_order must be one of {', '.join(EMD_ORDERS)}, got {order!r}")


def emd_set_minima(s: np.ndarray, r: np.ndarray, pair_fn, *, with_1nna: bool = True, order: str = "pointflow",
                   symmetric: bool | None = None) -> tuple[dict, EMDSearchStats]:
    """Nearest-neighbour quantities under EMD for MMD / COV / 1-NNA, by pruned search.

    s : (|S|, N, 3) float64, r : (|R|, N, 3) float64
    order : argument order of ``pair_fn`` (module docstring); symmetric : the pair function is
        symmetric (default: only for ``"sample_ref_triangle"``, which evaluates one order of every pair)

    Returns ({"sr_row_min" (|S|,), "nearest_ref" (|S|,) int64, "rs_min" (|R|,),
    "ss_min" (|S|,), "rr_min" (|R|,)}, stats). ``ss_min``/``rr_min`` only decide 1-NNA:
    a value below the other set's minimum is not necessarily the own-set minimum.
    """
    _check_order(order)
    if symmetric is None:
        symmetric = order == "sample_ref_triangle"
    t0 = time.perf_counter()
    ns, nr = len(s), len(r)
    nn = EMDNearestNeighbours(np.concatenate([s, r]), pair_fn, symmetric=symmetric)
    # pointflow: every cross pair is match(ref, sample); own-set pairs are match(other, query)
    pf = order == "pointflow"
    s_idx = np.arange(ns)
    r_idx = np.arange(ns, ns + nr)
    sr_row_min = np.empty(ns)
    nearest = np.empty(ns, dtype=np.int64)
    for i in range(ns):
        sr_row_min[i], j = nn.search(i, r_idx, query_first=not pf)
        nearest[i] = j - ns
    rs_min = np.array([nn.search(int(j), s_idx, query_first=True)[0] for j in r_idx])
    out = {"sr_row_min": sr_row_min, "nearest_ref": nearest, "rs_min": rs_min}
    total = ns * nr
    if with_1nna:
        out["ss_min"] = np.array([nn.search(i, np.delete(s_idx, i), sr_row_min[i], True, query_first=not pf)[0]
                                  for i in range(ns)])
        out["rr_min"] = np.array([nn.search(int(j), np.delete(r_idx, k), rs_min[k], True, query_first=not pf)[0]
                                  for k, j in enumerate(r_idx)])
        total += (ns * (ns - 1) + nr * (nr - 1)) // (2 if symmetric else 1)
    stats = EMDSearchStats(total, len(nn.exact), len(nn.mid), time.perf_counter() - t0)
    return out, stats


def emd_full_matrices(s: np.ndarray, r: np.ndarray, pair_fn, *, with_1nna: bool = True, order: str = "pointflow",
                      symmetric: bool | None = None) -> dict:
    """Brute-force EMD matrices {"sr", "ss", "rr"} (the reference the pruned search must equal).

    Oriented for :mod:`gem3d_bench.metrics.sets` (rows are the queries: samples in ``sr``; a row's
    minimum is that point's nearest neighbour). ``"pointflow"``: ``sr[i, j] = match(r_j, s_i)``,
    ``ss[q, p] = match(s_p, s_q)`` for every p != q; ``"sample_ref_triangle"`` (or ``symmetric``):
    ``sr[i, j] = match(s_i, r_j)``, the self matrices one triangle mirrored.
    """
    _check_order(order)
    if symmetric is None:
        symmetric = order == "sample_ref_triangle"
    pf = order == "pointflow"

    def mat(a, b, own):
        m = np.zeros((len(a), len(b)))
        for i in range(len(a)):
            for j in range(len(b)):
                if own and (j == i or (symmetric and j < i)):
                    continue
                m[i, j] = pair_fn(b[j], a[i]) if pf and not symmetric else pair_fn(a[i], b[j])
                if own and symmetric:
                    m[j, i] = m[i, j]
        return m

    out = {"sr": mat(s, r, False)}
    if with_1nna:
        out["ss"] = mat(s, s, True)
        out["rr"] = mat(r, r, True)
    return out


# --- the public entry point --------------------------------------------------------------------

@dataclass
class GenPointResult:
    """metrics : {name: float}; details : JSON-able details; matrices : with ``keep_matrices``,
    {"cd": {"sr", "ss", "rr"}, "emd": {...}} (float64 arrays; "emd" only when full EMD matrices were computed,
    "ss"/"rr" only with 1-NNA) for bootstrap intervals, else empty."""

    metrics: dict[str, float]
    details: dict = field(default_factory=dict)
    matrices: dict = field(default_factory=dict)


def generative_point_metrics_detailed(samples, refs, *, chamfer: str | None = "pointflow",
                                      emd: str | None = "approx", with_1nna: bool = True,
                                      emd_search: str = "pruned", device=None, emd_order: str = "pointflow",
                                      keep_matrices: bool = False) -> GenPointResult:
    """As :func:`generative_point_metrics`, plus details (1-NNA sides, EMD search stats, timing, backends).

    device : torch device for the Chamfer matrices (None: CPU kernels); EMD always runs on the CPU
    emd_order : "pointflow" (default: PointFlow's argument order and full self matrices) or
        "sample_ref_triangle" (the earlier variant); see the module docstring
    keep_matrices : keep the distance matrices in ``result.matrices`` (the pruned EMD search keeps none)
    """
    s = _check_clouds("samples", samples)
    r = _check_clouds("refs", refs)
    if chamfer is not None and chamfer not in CHAMFER_CONVENTIONS:
        raise ValueError(f"chamfer must be one of {CHAMFER_CONVENTIONS} or None, got {chamfer!r}")
    if emd is not None and emd not in EMD_METHODS:
        raise ValueError(f"emd must be 'exact', 'approx', 'approx_f32' or None, got {emd!r}")
    if emd_search not in ("pruned", "brute"):
        raise ValueError(f"emd_search must be 'pruned' or 'brute', got {emd_search!r}")
    _check_order(emd_order)
    if emd is not None and s.shape[1] != r.shape[1]:
        raise ValueError(f"EMD needs equal point counts: samples have {s.shape[1]} points per cloud, "
                         f"refs have {r.shape[1]}; resample both to one count or use emd=None")
    metrics: dict[str, float] = {}
    matrices: dict = {}
    details: dict = {"timing": {}, "counts": {"samples": len(s), "references": len(r), "points": s.shape[1]}}
    if chamfer is not None:
        t0 = time.perf_counter()
        d_sr = chamfer_matrix(s, r, chamfer, device)
        metrics["mmd_cd"] = mmd(d_sr)
        metrics["cov_cd"] = coverage(d_sr)
        cd = {"sr": d_sr}
        if with_1nna:
            cd["ss"] = chamfer_self_matrix(s, chamfer, device=device)
            cd["rr"] = chamfer_self_matrix(r, chamfer, device=device)
            res = one_nna(cd["ss"], cd["rr"], d_sr)
            metrics["1nna_cd"] = res.accuracy
            details["1nna_cd_sides"] = {"samples": res.accuracy_samples, "refs": res.accuracy_refs}
        if keep_matrices:
            matrices["cd"] = cd
        details["chamfer"] = {"convention": chamfer,
                              "backend": "metrics.pairwise", "device": str(device or "cpu")}
        details["timing"]["seconds_chamfer"] = time.perf_counter() - t0
    if emd is not None:
        t0 = time.perf_counter()
        pair_fn, backend = emd_pair_function(emd)
        # the exact W1 is symmetric: one solve per pair whatever the order
        sym = emd == "exact" or emd_order == "sample_ref_triangle"
        info = {"method": emd, "backend": backend, "search": emd_search, "order": emd_order}
        mins = None
        if emd_search == "pruned":
            try:
                mins, stats = emd_set_minima(s, r, pair_fn, with_1nna=with_1nna, order=emd_order, symmetric=sym)
                info.update(stats.as_dict())
            except _BoundsViolated as e:
                warnings.warn(f"EMD ({emd}) values violate W1 lower bounds ({e}); computing full matrices",
                              RuntimeWarning, stacklevel=2)
                info["search"] = "brute (bounds violated)"
        if mins is None:
            m = emd_full_matrices(s, r, pair_fn, with_1nna=with_1nna, order=emd_order, symmetric=sym)
            own = len(s) * (len(s) - 1) + len(r) * (len(r) - 1)
            npairs = m["sr"].size + ((own // 2 if sym else own) if with_1nna else 0)
            info.update({"pairs_total": npairs, "pairs_solved": npairs, "fraction_solved": 1.0})
            metrics["mmd_emd"] = mmd(m["sr"])
            metrics["cov_emd"] = coverage(m["sr"])
            if keep_matrices:
                matrices["emd"] = {k: v for k, v in m.items() if k in ("sr", "ss", "rr") and v is not None}
            if with_1nna:
                res = one_nna(m["ss"], m["rr"], m["sr"])
        else:
            metrics["mmd_emd"] = float(mins["rs_min"].mean())
            metrics["cov_emd"] = float(np.unique(mins["nearest_ref"]).size / len(r))
            if with_1nna:
                res = one_nna_from_minima(mins["ss_min"], mins["sr_row_min"], mins["rs_min"], mins["rr_min"])
        if with_1nna:
            metrics["1nna_emd"] = res.accuracy
            details["1nna_emd_sides"] = {"samples": res.accuracy_samples, "refs": res.accuracy_refs}
        details["emd"] = info
        details["timing"]["seconds_emd"] = time.perf_counter() - t0
    return GenPointResult(metrics, details, matrices)


def generative_point_metrics(samples, refs, *, chamfer: str | None = "pointflow", emd: str | None = "approx",
                             with_1nna: bool = True, device=None, emd_order: str = "pointflow") -> dict[str, float]:
    """MMD, COV and 1-NNA of generated clouds against references, under Chamfer and EMD.

    samples : (|S|, N, 3) float, refs : (|R|, M, 3) float, |S|, |R| >= 2 (M == N for EMD)
    chamfer : Chamfer convention ("pointflow", "onet_l1", "3ds2vs") or None to skip
    emd : "approx" (Fan et al. matcher), "exact" (optimal bijection) or None to skip
    device : torch device for the Chamfer matrices (None: CPU kernels)
    emd_order : "pointflow" (PointFlow's argument order, full self matrices) or "sample_ref_triangle"

    Returns {"mmd_cd", "cov_cd", "1nna_cd", "mmd_emd", "cov_emd", "1nna_emd"} (floats; the
    1-NNA entries only with ``with_1nna``). MMD is the mean over references of the
    distance to the closest sample; COV the share of references that are some sample's
    nearest; 1-NNA the leave-one-out 1-NN accuracy (ideal 0.5).
    """
    return generative_point_metrics_detailed(samples, refs, chamfer=chamfer, emd=emd,
                                             with_1nna=with_1nna, device=device, emd_order=emd_order).metrics


__all__ = ["CHAMFER_CONVENTIONS", "EMD_ORDERS", "EMDNearestNeighbours", "EMDSearchStats", "GenPointResult",
           "chamfer_matrix", "chamfer_self_matrix", "emd_full_matrices", "emd_set_minima",
           "generative_point_metrics", "generative_point_metrics_detailed", "nearest_reference"]
