"""Stage ``raypairs``: pairs of medial points whose rays reach the same surface point, and the ray clamps.

For the autoencoder's ray-pair consistency term (the released loss's second part). Per shape, sample
``num_samples`` surface points x (from the ``surface`` stage's dense sample when it has that many, else from
the mesh; seeded by ``ctx.rng("raypairs")``). Only the first ``min(medial_num_full, n)`` stored medial points
take part (the distinct ones: the rest are the medial stage's padding). Two pair rules (``rule``):

* ``released`` (default; ``get_reg_pairs`` in ``utils/spatial.py`` of the released code): the 2 nearest
  medial points of x each cast a ray towards x; the pair counts when both rays hit and their first-hit
  points agree within ``agree_tolerance`` (1e-7, absolute). The stored point is the mean of the two hits.
  Defaults 100,000 samples (the released code draws 500,000 fresh ones; each sample gives at most one pair)
  and 40,000 stored pairs (``reg_sample`` of ``bash_scripts/preprocess_data.sh``; the released code draws
  them with replacement, here distinct pairs are kept and rows past the count repeat them).
* ``visible`` (the rule before): the ``k`` nearest medial points of x; s is *visible* from x when its first
  hit lies within ``tolerance`` of x; every two distinct visible points of one x make a pair (i, j, x).
  Defaults 2048 samples, 16,384 stored pairs.

Up to ``num_pairs`` pairs are kept (a seeded random subset when there are more), sorted by sample, then
medial indices.

Columns: ``ray_pair_medial (P, 2) int32`` (indices into ``medial_points``), ``ray_pair_points (P, 3)
float32`` (the shared point), ``ray_pair_count`` (distinct pairs; rows past it repeat the first ones, or are
zeros when there is none), ``visibility_coverage`` float64 and, with ``clamps`` (default), ``ray_clamp (n,)
float32``: the released per-medial-point clamp of the ray targets (see :mod:`.rayclamp`: the
``clamp_quantile`` of the first-hit lengths towards the dense samples whose ``clamp_k`` nearest medial
points include the point; NaN for points in no patch and for the padded repeats). P = ``num_pairs`` for
every shape, so the pair columns have a fixed shape.

``visibility_coverage`` is what the envelope decoder needs: the share of dense surface samples visible
(first ray hit within ``tolerance``, one voxel = 1/256 of the longest side) from at least one of their
``k = 8`` nearest distinct medial points. It is measured on the ``surface`` stage's dense sample (its
first ``coverage_samples`` points, 100k by default: all of it), else on as many fresh samples of the mesh
(seeded by ``ctx.rng("raypairs_coverage")``); never on the medial stage's own selection samples. The
clamps use the same dense sample (its first ``clamp_samples``, else fresh ones seeded by
``ctx.rng("raypairs_clamp")``).

The training data layer turns a pair into two rays from s_i and s_j with directions (x − s)/‖x − s‖ and
targets ‖x − s‖ (see ``gem3d_bench/model/targets.py``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry.extent import longest_side
from ...geometry.medial_coverage import visibility_coverage, visible_candidates
from ...geometry.raycast import make_raycaster
from ...store.schema import Column
from ..stage import ShapeContext, StageError, StageSpec, register_stage
from .rayclamp import agreeing_kernel, grouped_quantile, grouped_quantile_reference, patch_casts, patch_clamps

RULES = ("released", "visible")
# per rule: (num_samples, num_pairs) when the config leaves them None
RULE_DEFAULTS = {"released": (100_000, 40_000), "visible": (2048, 16384)}
RELEASED_PAIR_K = 2  # the released rule pairs the 2 nearest medial points of a sample
# one cast of the patch rays for the clamps, the coverage and the pairs (shared_released); False: the three
# separate computations, kept as the reference (tests and bench/profile_stages.py compare both)
SHARE_RAYS = True
# issue #24: shared_released builds and traces its rays in the samples' Morton order in compiled passes
# (rayclamp.patch_casts) and takes the clamps' quantiles with a counting sort (rayclamp.grouped_quantile); False:
# the numpy path before (nearest_rays, the lexsort quantile), kept as the reference: the same rows bit for bit
FAST_PATCH_RAYS = True
# issue #24 (fourth round): with FAST_PATCH_RAYS, the cast rays stay in trace order (the clamps' quantiles and the
# coverage do not depend on the order) and the released pairs come from one compiled pass over them
# (rayclamp.agreeing_kernel: the numpy expressions of _agreeing, operation by operation), put back in sample order;
# False: input order and _agreeing on the (S, 2, 3) arrays, kept as the reference (the same pairs, points, clamps
# and coverage bit for bit, tested)
FUSED_AGREE = True


@dataclass(frozen=True)
class RaypairsConfig:
    rule: str = "released"  # released (2 nearest, hits agree within agree_tolerance) | visible (the rule before)
    num_samples: int | None = None  # surface points x; None: the rule's default (100,000 | 2048)
    k: int = 8  # nearest medial points tried per x (visible rule) and of the coverage
    num_pairs: int | None = None  # stored pairs P (fixed per config); None: the rule's default (40,000 | 16,384)
    # visibility tolerance as a fraction of the mesh's longest side: 1/256 = one voxel of a 256³ grid over
    # the shape, whatever the frame (visible rule and visibility_coverage)
    tolerance: float = 1.0 / 256
    agree_tolerance: float = 1e-7  # released rule: largest distance of the two first-hit points (absolute)
    coverage_samples: int = 100_000  # dense surface samples visibility_coverage is measured on
    clamps: bool = True  # store ray_clamp (the released per-medial-point clamp of the ray targets)
    clamp_k: int = 8  # a dense sample joins the patch of its clamp_k nearest medial points
    clamp_quantile: float = 0.99
    clamp_samples: int = 100_000  # dense surface samples the patches are made of
    backend: str = "auto"  # ray casting backend (reuses the medial stage's when it matches)

    def __post_init__(self):
        if self.rule not in RULES:
            raise ValueError(f"rule must be one of {list(RULES)}, got {self.rule!r}")
        samples, pairs = RULE_DEFAULTS[self.rule]
        if self.num_samples is None:  # frozen: resolve the rule's defaults once, so the manifest records numbers
            object.__setattr__(self, "num_samples", samples)
        if self.num_pairs is None:
            object.__setattr__(self, "num_pairs", pairs)
        if self.num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {self.num_samples}")
        if self.k < 2:
            raise ValueError(f"k must be >= 2 (a pair needs two medial points), got {self.k}")
        if self.coverage_samples < 1 or self.clamp_samples < 1:
            raise ValueError(f"coverage_samples and clamp_samples must be >= 1, got {self.coverage_samples}, "
                             f"{self.clamp_samples}")
        if self.num_pairs < 1:
            raise ValueError(f"num_pairs must be >= 1, got {self.num_pairs}")
        if not self.tolerance > 0:
            raise ValueError(f"tolerance must be > 0, got {self.tolerance}")
        if not self.agree_tolerance > 0:
            raise ValueError(f"agree_tolerance must be > 0, got {self.agree_tolerance}")
        if self.clamp_k < 1:
            raise ValueError(f"clamp_k must be >= 1, got {self.clamp_k}")
        if not 0.0 < self.clamp_quantile <= 1.0:
            raise ValueError(f"clamp_quantile must be in (0, 1], got {self.clamp_quantile}")
        if self.backend not in ("auto", "embree", "open3d"):
            raise ValueError(f"backend must be auto, embree or open3d, got {self.backend!r}")


def agreeing_pairs(points, medial, raycaster, tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The released pair rule: the 2 nearest medial points of each point whose first hits agree.

    points : (S, 3) float surface points x; medial : (n, 3) float distinct medial points, n >= 2
    tol : largest distance between the two first-hit points (absolute)

    Returns pairs (Q, 2) int64 (medial indices, nearest first), hit (Q, 3) float64 (the mean of the two
    first-hit points) and sample (Q,) int64 (the point each pair comes from), in sample order.
    """
    x = np.ascontiguousarray(points, dtype=np.float64)
    s = np.ascontiguousarray(medial, dtype=np.float64)
    if len(s) < RELEASED_PAIR_K:
        return np.zeros((0, 2), np.int64), np.zeros((0, 3)), np.zeros(0, np.int64)
    return _agreeing(*nearest_rays(x, s, raycaster, RELEASED_PAIR_K), tol)


def nearest_rays(x, s, raycaster, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rays from each point's k nearest medial points towards it, cast once.

    x : (S, 3) float64 points; s : (n, 3) float64 medial points, n >= 1

    Returns idx (S, k') int64 (nearest first, k' = min(k, n)), origins (S, k', 3) float64, vectors
    (S, k', 3) float64 (x − s, not normalised) and t (S, k') float64: the first-hit distance (``inf`` on a
    miss and on a zero-length ray).
    """
    from pykdtree.kdtree import KDTree

    kk = min(int(k), len(s))
    _, idx = KDTree(s).query(x, k=kk)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(x), kk)
    o = s[idx].reshape(-1, 3)
    v = np.repeat(x, kk, axis=0) - o
    ok = np.linalg.norm(v, axis=1) > 0
    t = np.full(len(o), np.inf)
    if ok.any():
        t[ok], _ = raycaster.first_hit(o[ok], v[ok])
    return idx, o.reshape(len(x), kk, 3), v.reshape(len(x), kk, 3), t.reshape(len(x), kk)


def _agreeing(idx, o, v, t, tol: float):
    """:func:`agreeing_pairs` from the cast rays of :func:`nearest_rays` (their first two ranks)."""
    idx, o, v, t = idx[:, :RELEASED_PAIR_K], o[:, :RELEASED_PAIR_K], v[:, :RELEASED_PAIR_K], t[:, :RELEASED_PAIR_K]
    length = np.linalg.norm(v, axis=2)
    ok = length > 0
    unit = np.divide(v, length[..., None], out=np.zeros_like(v), where=ok[..., None])
    with np.errstate(invalid="ignore"):  # inf * 0 on misses; those rows are dropped below
        ends = o + t[..., None] * unit
    hit = np.isfinite(t).all(axis=1)
    with np.errstate(invalid="ignore"):
        agree = hit & (np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1) < tol)
    sample = np.flatnonzero(agree)
    return idx[sample], ends[sample].mean(axis=1), sample.astype(np.int64)


def shared_released(x, medial, raycaster, *, k: int, tol: float, agree_tol: float, quantile: float,
                    pairs: bool) -> tuple[np.ndarray, float, tuple | None]:
    """The patch clamps, the visibility coverage and (``pairs``) the released pairs from one cast of rays.

    x : (S, 3) float64 dense samples (the same for all three); medial : (n, 3) float64 distinct, n >= 2;
    k : nearest medial points of the clamps and the coverage; tol : the coverage's visibility tolerance
    (absolute); agree_tol : the pair rule's.

    Returns (clamp (n,) float64 as :func:`.rayclamp.patch_clamps`, coverage as
    :func:`~gem3d_bench.geometry.medial_coverage.visibility_coverage`, pairs as :func:`agreeing_pairs` or
    None). The separate computations cast the released pairs' 2·S rays, the coverage's S and more, and the
    patches' k·S: the pairs' 2 nearest are the patches' first two and the coverage's rays are the patches'
    (a ray seen within tol of its target has its first hit before the bounded cast's end, where the bounded
    and the unbounded cast agree). Equal results except where a sample has two exactly equidistant medial
    points, which a k-nearest query may order differently from a 1- or 2-nearest one.
    """
    perm = None
    if FAST_PATCH_RAYS and FUSED_AGREE:
        # rows in trace order: the quantiles and the coverage do not depend on the order of the samples, the pairs
        # are put back in sample order below
        idx, t, length, perm = patch_casts(x, medial, raycaster, k, trace_order=True)
        length = length.reshape(-1)
        quantile_of = grouped_quantile
    elif FAST_PATCH_RAYS:
        idx, t, length = patch_casts(x, medial, raycaster, k)
        length = length.reshape(-1)
        quantile_of = grouped_quantile
    else:
        idx, o, v, t = nearest_rays(x, medial, raycaster, k)
        length = np.linalg.norm(v.reshape(-1, 3), axis=1)
        quantile_of = grouped_quantile_reference
    ok = length > 0
    clamp = quantile_of(idx.reshape(-1)[ok], t.reshape(-1)[ok], len(medial), quantile)
    with np.errstate(invalid="ignore"):
        seen = (ok & np.isfinite(t.reshape(-1)) & (np.abs(t.reshape(-1) - length) <= tol)).reshape(t.shape)
    coverage = float(np.mean(seen.any(axis=1), dtype=np.float64))
    if not pairs:
        return clamp, coverage, None
    if perm is not None:
        pair, points, sample = agreeing_kernel(np.ascontiguousarray(idx[:, :RELEASED_PAIR_K]), medial,
                                               np.ascontiguousarray(np.asarray(x, dtype=np.float64)[perm]),
                                               np.ascontiguousarray(t[:, :RELEASED_PAIR_K]), float(agree_tol))
        sample = perm[sample]
        back = np.argsort(sample, kind="stable")  # sample order (each sample gives at most one pair)
        return clamp, coverage, (pair[back], points[back], sample[back])
    if FAST_PATCH_RAYS:  # the first two ranks' origins and vectors, as nearest_rays makes them
        r2 = idx[:, :RELEASED_PAIR_K]
        o = medial[r2]
        v = np.asarray(x, dtype=np.float64)[:, None, :] - o
    return clamp, coverage, _agreeing(idx, o, v, t, agree_tol)


def visible_pairs(idx: np.ndarray, visible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs of two distinct visible candidates of the same point.

    idx, visible : (S, k) from :func:`visible_candidates`

    Returns pairs (Q, 2) int64 (medial indices, first < second column order as in idx) and sample (Q,) int64,
    ordered by sample then candidate rank.
    """
    kk = idx.shape[1]
    a, b = np.triu_indices(kk, 1)
    both = visible[:, a] & visible[:, b]  # (S, k(k-1)/2)
    sample, combo = np.nonzero(both)
    pairs = np.stack([idx[sample, a[combo]], idx[sample, b[combo]]], axis=1)
    return pairs, sample.astype(np.int64)


def run(ctx: ShapeContext, cfg: RaypairsConfig) -> None:
    pts = ctx.data.get("medial_points")
    if pts is None or "medial_num_full" not in ctx.row:
        raise StageError("raypairs needs the medial stage's points (enable stage 'medial')")
    if ctx.mesh is None or len(getattr(ctx.mesh, "faces", ())) == 0:
        raise StageError("raypairs needs a mesh with faces")
    n_valid = int(min(ctx.row["medial_num_full"], len(pts)))
    rng = ctx.rng("raypairs")
    dense = ctx.data.get("dense_sample")
    if dense is not None and len(dense[0]) >= cfg.num_samples:
        x = np.asarray(dense[0], dtype=np.float64)[np.sort(rng.choice(len(dense[0]), cfg.num_samples,
                                                                      replace=False))]
    else:
        x = _sample(ctx, cfg.num_samples, rng)
    cached = ctx.data.get("raycaster")
    if cached is not None and cached[0] is ctx.mesh and cfg.backend in ("auto", cached[1].backend):
        rc = cached[1]
    else:
        rc = make_raycaster(ctx.mesh, cfg.backend)
    extent = longest_side(ctx.mesh)
    medial = np.asarray(pts, dtype=np.float64)[:n_valid]
    clamp_valid = None
    if _can_share(cfg, dense, n_valid):  # the default: one cast of the patch rays serves all three
        share_pairs = cfg.num_samples == cfg.clamp_samples == len(dense[0])  # then x is the dense sample itself
        clamp_valid, coverage, found = shared_released(
            np.asarray(dense[0][:cfg.clamp_samples], dtype=np.float64), medial, rc, k=cfg.k,
            tol=cfg.tolerance * extent, agree_tol=cfg.agree_tolerance, quantile=cfg.clamp_quantile,
            pairs=share_pairs)
        pairs, points, _ = found if share_pairs else agreeing_pairs(x, medial, rc, cfg.agree_tolerance)
    else:
        if n_valid < 2:  # a single medial point cannot form a pair
            pairs, points = np.zeros((0, 2), np.int64), np.zeros((0, 3))
        elif cfg.rule == "released":
            pairs, points, _ = agreeing_pairs(x, medial, rc, cfg.agree_tolerance)
        else:
            idx, vis = visible_candidates(x, medial, cfg.k, rc, cfg.tolerance * extent)
            pairs, sample = visible_pairs(idx, vis)
            points = x[sample]
        coverage = visibility_coverage(_dense_points(ctx, dense, cfg.coverage_samples, "raypairs_coverage"),
                                       medial, rc, cfg.tolerance * extent, k=cfg.k)
    if len(pairs) > cfg.num_pairs:
        keep = np.sort(rng.choice(len(pairs), cfg.num_pairs, replace=False))  # sorted: keeps sample order
        pairs, points = pairs[keep], points[keep]
    count = len(pairs)
    out_pairs = np.zeros((cfg.num_pairs, 2), np.int32)
    out_points = np.zeros((cfg.num_pairs, 3), np.float32)
    if count:
        rep = np.resize(np.arange(count), cfg.num_pairs)  # pad by repeating the first pairs
        out_pairs[:] = pairs[rep]
        out_points[:] = points[rep]
    ctx.row["ray_pair_medial"] = out_pairs
    ctx.row["ray_pair_points"] = out_points
    ctx.row["ray_pair_count"] = int(count)
    ctx.row["visibility_coverage"] = coverage
    if cfg.clamps:
        clamp = np.full(len(pts), np.nan, dtype=np.float32)
        clamp[:n_valid] = clamp_valid if clamp_valid is not None else patch_clamps(
            _dense_points(ctx, dense, cfg.clamp_samples, "raypairs_clamp"), medial, rc, k=cfg.clamp_k,
            quantile=cfg.clamp_quantile)
        ctx.row["ray_clamp"] = clamp


def _can_share(cfg: RaypairsConfig, dense, n_valid: int) -> bool:
    """Whether :func:`shared_released` computes this shape's clamps and coverage: the released rule with
    clamps, the same samples (the stored dense sample's first ``clamp_samples`` = ``coverage_samples``) and
    the same k for both, and at least 2 medial points."""
    return (cfg.rule == "released" and cfg.clamps and cfg.clamp_k == cfg.k
            and cfg.clamp_samples == cfg.coverage_samples and dense is not None
            and len(dense[0]) >= cfg.clamp_samples and n_valid >= 2 and SHARE_RAYS)


def _sample(ctx: ShapeContext, n: int, rng) -> np.ndarray:
    from ...geometry.sampling import sample_surface

    try:
        return sample_surface(ctx.mesh, n, rng)[0].astype(np.float64)
    except ValueError as e:
        raise StageError(f"cannot sample surface: {e}") from None


def _dense_points(ctx: ShapeContext, dense, n: int, stream: str) -> np.ndarray:
    """(n, 3) float64 dense surface samples: the stored dense sample's first n, else fresh (``ctx.rng(stream)``)."""
    if dense is not None and len(dense[0]) >= n:
        return np.asarray(dense[0][:n], dtype=np.float64)  # uniform i.i.d. samples: any n of them are uniform
    return _sample(ctx, n, ctx.rng(stream))


def columns(cfg: RaypairsConfig) -> list[Column]:
    p = cfg.num_pairs
    return [
        Column("ray_pair_medial", "int32", (p, 2), doc="pairs of medial_points indices whose rays reach the same "
               "surface point (rows past ray_pair_count repeat)"),
        Column("ray_pair_points", "float32", (p, 3), doc="the surface point each pair's rays reach "
               f"({'mean of the two first hits, released rule' if cfg.rule == 'released' else 'visible rule'})"),
        Column("ray_pair_count", "int64", doc="number of distinct ray pairs stored"),
        Column("visibility_coverage", "float64", doc=f"share of {cfg.coverage_samples} dense surface samples "
               f"visible from at least one of their {cfg.k} nearest medial points: the first ray hit lies within "
               f"{cfg.tolerance:.6g} x the longest side (1/256 = one voxel) of the sample"),
    ] + ([Column("ray_clamp", "float32", (-1,), doc=f"released clamp of each medial point's ray targets: the "
                 f"{cfg.clamp_quantile:g}-quantile of the first-hit lengths towards the {cfg.clamp_samples} dense "
                 f"samples whose {cfg.clamp_k} nearest medial points include it (NaN: in no patch, or padding)")]
         if cfg.clamps else [])


register_stage(StageSpec("raypairs", RaypairsConfig, run, columns,
                         doc="medial-point pairs whose rays reach the same surface point (ray-pair term), ray clamps"))
