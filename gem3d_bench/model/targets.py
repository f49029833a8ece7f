"""Ray targets of the autoencoder items: the clamp rules, the sampling weights, the ray pairs.

Pure numpy on one shape's stored rows; :class:`~.data.ShapeDataset` calls these. Two rule sets, each a
named option of ``AutoencoderData`` (docs/MODEL.md, "Training targets: released rules and the rules before"):

* clamp (``ray_clamp``): ``patch`` (released, the default) takes each medial point's clamp from the stored
  ``ray_clamp`` column (the ``raypairs`` stage, see ``gem3d_bench/pipelines/stages/rayclamp.py``); medial points
  without one (in no patch) are not used. ``own`` (the rule before): the 0.99-quantile of the point's own
  finite hits over its stored directions (:func:`own_clamps`). Either way a ray's target is
  ``min(hit, clamp)``, a miss becomes the clamp, and targets are clipped into ``[TARGET_EPS, 1 − TARGET_EPS]``.
* on-surface mask (``ray_surface``): the released code marks a ray when its end point ``s + target · d`` lies
  on the mesh (``|sdf| < 1e-5``). Without the mesh here: a hit whose length is at most the clamp
  + ``surface_tol`` (the end point lies within ``surface_tol`` along the ray of the first hit, so its
  ``|sdf|`` is below ``surface_tol`` too) and whose target is not clipped. An end point that comes within
  1e-5 of the mesh sideways is not detected (a clamped ray's end lies at least ``hit − clamp`` before its
  hit along the ray but may pass closer to other parts of the surface). The ``patch`` rule uses
  ``surface_tol = 1e-5``, the ``own`` rule 0 (as before).
* sampling weights (``ray_weights``): ``released`` weight 1 for on-surface rays, 0.1 for clamped hits and
  misses (``collate_reprs_skelrays`` in the released ``utils/data.py``: ``non_surface_weight``); ``hits``
  (the rule before) weight 1 for every hit, 0.1 for misses.
* pairs (``pair_draw``): ``replacement`` (released ``remap_inds``: 1000 draws with replacement among the
  stored pairs whose two medial points are both chosen) or ``distinct`` (the rule before: without
  replacement, padded repeats marked invalid).
"""
from __future__ import annotations

import numpy as np

from ..errors import UserError

# Targets are clipped into [TARGET_EPS, 1 - TARGET_EPS]: the sigmoid decoder can only approach 0 and 1,
# and 1e-4 is below float16's storage step near 1 (≈ 5e-4), so clipping changes no stored distance by more
# than its own rounding except ones really outside (0, 1).
TARGET_EPS = 1e-4
MISS_WEIGHT = 0.1  # sampling weight of the rays outside the weight-1 class (released non_surface_weight)
MIN_PAIR_LENGTH = 1e-6  # a pair ray shorter than this has no direction: such pairs are not used
SURFACE_TOLERANCE = 1e-5  # released: an end point with |sdf| below this lies on the surface

CLAMP_RULES = ("patch", "own")
WEIGHT_RULES = ("released", "hits")
PAIR_DRAWS = ("replacement", "distinct")
ENCODER_INPUTS = ("fresh", "stored")


def _check_rows(distances, hit) -> tuple[np.ndarray, np.ndarray]:
    d, h = np.asarray(distances), np.asarray(hit)
    if d.ndim != 2 or h.shape != d.shape:
        raise ValueError(f"distances must be (N, D) and hit the same shape, got {d.shape} and {h.shape}")
    if h.dtype != bool:
        raise ValueError(f"hit must be bool, got dtype {h.dtype}")
    return d, h


def _check_frame(frame_half_extent: float) -> None:
    if frame_half_extent != 0.5:
        raise UserError(f"ray targets need the GEM3D frame [-0.5, 0.5]^3 (half extent 0.5), got half extent "
                        f"{frame_half_extent}: preprocess with --set stages.normalize.frame=unit_cube")


def own_ray_targets(distances, hit, quantile: float = 0.99, *, fallback=None, frame_half_extent: float = 0.5,
                    eps: float = TARGET_EPS):
    """The ``own`` clamp rule (the rule before the released one) on whole rows.

    distances : (N, D) float (float16 as stored; ``inf`` on misses)
    hit : (N, D) bool
    quantile : in (0, 1]; the clamp of point n is this quantile (numpy's "linear" rule) of its finite hit
        distances
    fallback : clamp of a point with no finite hit at all: a float, an (N,) float array (e.g. the points'
        medial radii), or None = the median clamp of the shape's other points
    frame_half_extent : the dataset frame's half side; only the GEM3D frame (0.5, [−0.5, 0.5]³) keeps
        distances in the sigmoid's range

    Returns target (N, D) float32 in [eps, 1 − eps] (distances above the clamp and misses set to the clamp,
    then clipped into the range) and surface_mask (N, D) bool: hits whose target is their own distance
    (not clamped, not clipped).
    """
    d, h = _check_rows(distances, hit)
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must be in (0, 1], got {quantile}")
    _check_frame(frame_half_extent)
    d32 = d.astype(np.float32)
    clamp = own_clamps(d32, h, quantile, fallback)
    return apply_clamp(d32, h, clamp[:, None], eps)


def patch_ray_targets(distances, hit, clamp, *, frame_half_extent: float = 0.5, eps: float = TARGET_EPS,
                      surface_tol: float = SURFACE_TOLERANCE):
    """The released ``patch`` clamp rule on whole rows of points that have a clamp.

    distances : (N, D) float (``inf`` on misses); hit : (N, D) bool; clamp : (N,) float, finite and > 0
    (the stored ``ray_clamp`` of these points: points in no patch are left out by the caller)

    Returns target (N, D) float32 in [eps, 1 − eps] (``min(hit, clamp)``, misses the clamp) and the
    on-surface mask (N, D) bool (module docstring).
    """
    d, h = _check_rows(distances, hit)
    c = np.asarray(clamp, dtype=np.float64)
    if c.shape != (len(d),):
        raise ValueError(f"clamp must be ({len(d)},) for distances {d.shape}, got shape {c.shape}")
    if not (np.isfinite(c) & (c > 0)).all():
        raise ValueError("clamp must be finite and > 0 (medial points in no patch have no clamp: leave them out)")
    _check_frame(frame_half_extent)
    return apply_clamp(d.astype(np.float32), h, c[:, None], eps, surface_tol)


def own_clamps(distances, hit, quantile: float, fallback=None) -> np.ndarray:
    """The ``own`` clamp of each medial point: the ``quantile`` of its finite hit distances (numpy "linear").

    distances : (N, D) float32; hit : (N, D) bool; fallback : as in :func:`own_ray_targets`

    Returns (N,) float64.
    """
    finite = hit & np.isfinite(distances)
    srt = np.sort(np.where(finite, distances, np.inf), axis=1)  # finite values first, in order
    k = finite.sum(axis=1)
    pos = quantile * (k - 1).astype(np.float64)
    lo = np.maximum(np.floor(pos).astype(np.int64), 0)
    hi = np.minimum(lo + 1, np.maximum(k - 1, 0))
    rows = np.arange(len(srt))
    a, b = srt[rows, lo].astype(np.float64), srt[rows, hi].astype(np.float64)
    with np.errstate(invalid="ignore"):  # rows without finite values give inf - inf; replaced below
        clamp = a + (b - a) * (pos - lo)
    empty = k == 0
    if empty.any():
        if fallback is None:
            if empty.all():
                raise ValueError("no medial point has a finite hit distance: pass fallback")
            fb = np.full(len(srt), np.median(clamp[~empty]))
        else:
            fb = np.broadcast_to(np.asarray(fallback, dtype=np.float64), (len(srt),))
        clamp = np.where(empty, fb, clamp)
    return clamp


def apply_clamp(distances, hit, clamp, eps: float = TARGET_EPS, surface_tol: float = 0.0):
    """A clamp on any set of rays: (target float32 in [eps, 1 − eps], surface_mask bool).

    distances : float32 array; hit : bool, same shape; clamp : float64, broadcastable to it; surface_tol : a
    hit at most this much longer than its clamp still ends on the surface (module docstring)
    """
    finite = hit & np.isfinite(distances)
    keep = finite & (distances <= clamp)
    target = np.where(keep, distances, clamp)
    inside = (target >= eps) & (target <= 1.0 - eps)
    surface = (finite & (distances <= clamp + surface_tol)) if surface_tol > 0 else keep
    return np.clip(target, eps, 1.0 - eps).astype(np.float32), surface & inside


def sample_rays(weight_one: np.ndarray, r: int, rng: np.random.Generator) -> np.ndarray:
    """r flat indices into weight_one (N, D) bool, drawn i.i.d. ∝ 1 where True and MISS_WEIGHT elsewhere.

    With only two weights this is: the number of weight-1 draws ~ Binomial(r, W_1 / W), each draw uniform
    within its class, then a random order — the same distribution as r weighted draws, without a cumulative
    sum and a search over all N·D rays.
    """
    flat = weight_one.reshape(-1)
    ones, rest = np.flatnonzero(flat), np.flatnonzero(~flat)
    w_one, w_rest = float(len(ones)), MISS_WEIGHT * len(rest)
    assert w_one + w_rest > 0
    k = int(rng.binomial(r, w_one / (w_one + w_rest)))
    parts = [cls[rng.integers(len(cls), size=n)] for cls, n in ((ones, k), (rest, r - k)) if n]
    return rng.permutation(np.concatenate(parts)).astype(np.int64)


def unpack_rows(bits: np.ndarray, rows: np.ndarray, d: int) -> np.ndarray:
    """Rows of a packed-bit column: bits (N, ceil(D/8)) uint8 (or (N, D) bool) → (len(rows), D) bool."""
    if bits.dtype == bool:
        return bits[rows]
    return np.unpackbits(bits[rows], axis=-1, count=d).view(bool)


def pair_rays(row, sel, vpos, p: int, rng: np.random.Generator, *, draw: str = "distinct", l1: bool = False):
    """The 2p pair rays of one autoencoder item, or None when no stored pair is usable.

    A pair (i, j, x) is usable when medial points i and j are both chosen (``sel[vpos]``); its rays start
    at s_i and s_j with directions (x − s)/‖x − s‖ and targets ‖x − s‖ (clipped like all targets).
    draw : ``replacement`` (released: p draws with replacement, all valid) or ``distinct`` (without
        replacement; with fewer usable pairs than p they repeat, marked invalid)
    l1 : the pair rays enter the L1 term too (``ray_l1`` = their pair's validity)

    Returns (ray dict of 2p entries, pair_valid (p,) bool).
    """
    count = int(row["ray_pair_count"])
    pm = row["ray_pair_medial"][:count].astype(np.int64)
    px = row["ray_pair_points"][:count].astype(np.float64)
    mp = row["medial_points"].astype(np.float64)
    pos_of = np.full(len(mp), -1, np.int64)
    pos_of[sel[vpos]] = vpos
    pi, pj = pos_of[pm[:, 0]], pos_of[pm[:, 1]]
    vi, vj = px - mp[pm[:, 0]], px - mp[pm[:, 1]]
    li, lj = np.linalg.norm(vi, axis=1), np.linalg.norm(vj, axis=1)
    usable = np.flatnonzero((pi >= 0) & (pj >= 0) & (pi != pj) & (li > MIN_PAIR_LENGTH) & (lj > MIN_PAIR_LENGTH))
    if len(usable) == 0:
        return None
    if draw == "replacement":
        pick, valid = usable[rng.integers(len(usable), size=p)], np.ones(p, bool)
    elif len(usable) >= p:
        pick, valid = rng.choice(usable, p, replace=False), np.ones(p, bool)
    else:
        pick, valid = np.resize(rng.permutation(usable), p), np.arange(p) < len(usable)
    index = np.stack([pi[pick], pj[pick]], 1).reshape(-1)
    dirs = np.stack([vi[pick] / li[pick, None], vj[pick] / lj[pick, None]], 1).reshape(-1, 3)
    length = np.stack([li[pick], lj[pick]], 1).reshape(-1)
    inside = (length >= TARGET_EPS) & (length <= 1.0 - TARGET_EPS)
    rays = {"ray_index": index, "ray_dirs": dirs.astype(np.float32),
            "ray_target": np.clip(length, TARGET_EPS, 1.0 - TARGET_EPS).astype(np.float32),
            "ray_hit": np.ones(2 * p, bool), "ray_surface": inside,
            "ray_l1": np.repeat(valid, 2) if l1 else np.zeros(2 * p, bool)}
    return rays, valid
