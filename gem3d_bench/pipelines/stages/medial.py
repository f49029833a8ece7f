"""Stage ``medial``: GEM3D medial points (Algorithm 1) of the watertight mesh.

Writes ``medial_points`` (``num_points`` of the converged set, float32), ``medial_radii``
(exact distance of each to the surface) and ``medial_num_full`` (size of the
converged set inside the mesh). Points never leave the solid (``keep_inside``), so thin
walls keep their share. The stored points are chosen for visibility coverage
(``selection="coverage"``: an FPS core — the first half, in FPS order, so any prefix up to
that (1024 of 2048) is an FPS — then points where surface samples were not visible from their 8 nearest,
then an FPS fill that keeps those samples visible; ``"fps"``: a plain FPS order). Where a thick part's face
has its 8 nearest medial points in a thin part across a gap, the selection may add inside points at
half the 8th-nearest distance under the face (``coverage_shallow``; counted in ``medial_num_shallow``: on
the 41 ShapeNet fixtures 0-146 per shape, the most on a mug whose filled inside faces its wall). When the converged set is smaller than
``num_points`` (tiny shapes) it is padded by repeating random points of it
(``medial_num_full`` tells); below ``min_points`` the shape fails.

Cap (``max_points`` > ``num_points``, issue #21; 0 = off, the default): ``medial_points`` then has ``max_points``
rows. The first ``num_points`` are the selection above, unchanged; after them come up to ``max_points −
num_points`` points only where the selection's samples are still unseen from their 8 nearest, then where the
decoder's 3-candidate rule loses them (``geometry.medial.extract_medial(max_points=...)``); the remaining rows repeat the
last real point, and ``medial_num_full`` is then the number of real rows (the model's loaders read ``min(medial_num_full,
rows)`` real points and mark the repeats invalid). ``raycast.num_points`` must equal ``max_points``.

Leaves ``ctx.data['medial_points']`` (float64) and ``ctx.data['raycaster']`` for the
``raycast`` stage. See ``geometry/medial.py`` for the algorithm and its step size.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry.extent import longest_side
from ...geometry.medial import GRAD_SCALE_RELEASED, extract_medial
from ...geometry.medial_envelope import envelope_gap, true_bound_radii
from ...geometry.raycast import make_raycaster
from ...geometry.sampling import sample_surface
from ...store.schema import Column
from ..stage import ShapeContext, StageError, StageSpec, register_stage


@dataclass(frozen=True)
class MedialConfig:
    num_points: int = 2048  # FPS size of the stored set
    max_points: int = 0  # cap on stored rows (0 = num_points): more points only where samples are unseen or lost
    num_samples: int = 6000  # surface samples = initial medial points
    min_points: int = 64  # fewer converged points than this: the shape fails
    num_rays: int = 50  # shape-diameter rays per sample
    cone_deg: float = 30.0
    k: int = 20
    sigma2: float = 0.002
    lam: float = 0.1
    grad_scale: float = GRAD_SCALE_RELEASED  # λ_eff = lam · grad_scale (see geometry/medial.py)
    tau: float = 0.6
    iterations: int = 50
    step_control: bool = True
    growth: float = 1.5
    max_mult: float = 16.0
    tol: float = 1e-5
    keep_inside: bool = True  # steps never cross the surface (geometry/medial.py, step 4b)
    selection: str = "coverage"  # coverage | fps (geometry/medial.py, step 6)
    coverage_samples: int = 0  # surface samples the coverage selection checks (its own); 0 = 50 per point
    coverage_budget: float = 0.5  # share of num_points outside the FPS core (used only where needed)
    coverage_shallow: bool = True  # may add non-medial inside points under faces no medial point covers
    backend: str = "auto"  # ray casting backend: auto | embree | open3d
    envelope_repair: bool = False  # swap fill points for ones the decoder's 3-candidate rule needs (geometry/medial.py)
    envelope_budget: float = 0.1  # at most this share of num_points is swapped
    # surface samples of the envelope-miss estimate (0 = not measured: NaN). 5,000: the exact 3-candidate search
    # costs ~0.13 CPU s a shape (20,000: 0.5-0.7 s, shares within 0.7 points of it on 3 airplanes; the
    # share's standard error at 5 % is 0.3 points)
    quality_samples: int = 5_000
    quality_resolution: int = 128  # the miss is "farther than one voxel of this grid" (the meshing's)

    @property
    def rows(self) -> int:
        """Stored rows of ``medial_points``: ``max_points`` when set, else ``num_points``."""
        return max(self.num_points, self.max_points)

    def __post_init__(self):
        if not 1 <= self.min_points <= self.num_points:
            raise ValueError(f"need 1 <= min_points <= num_points, got {self.min_points}, {self.num_points}")
        if self.max_points and (self.max_points < self.num_points or self.selection != "coverage"):
            raise ValueError(f"max_points must be 0 or >= num_points = {self.num_points} (coverage selection only), "
                             f"got {self.max_points} with selection {self.selection!r}")
        if self.num_samples <= self.k:
            raise ValueError(f"num_samples must be > k = {self.k}, got {self.num_samples}")
        if self.selection not in ("coverage", "fps"):
            raise ValueError(f"selection must be 'coverage' or 'fps', got {self.selection!r}")
        if not 0.0 <= self.coverage_budget < 1.0:
            raise ValueError(f"coverage_budget must be in [0, 1), got {self.coverage_budget}")
        if self.coverage_samples < 0:
            raise ValueError(f"coverage_samples must be >= 0 (0 = 50 per point), got {self.coverage_samples}")
        if not 0.0 <= self.envelope_budget <= 1.0:
            raise ValueError(f"envelope_budget must be in [0, 1], got {self.envelope_budget}")
        if self.quality_samples < 0 or self.quality_resolution < 2:
            raise ValueError(f"need quality_samples >= 0 and quality_resolution >= 2, got {self.quality_samples}, "
                             f"{self.quality_resolution}")
        if self.backend not in ("auto", "embree", "open3d"):
            raise ValueError(f"backend must be auto, embree or open3d, got {self.backend!r}")
        for name in ("num_rays", "k", "iterations"):
            if getattr(self, name) < 1 and not (name == "iterations" and self.iterations == 0):
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def run(ctx: ShapeContext, cfg: MedialConfig) -> None:
    mesh = ctx.mesh
    if mesh is None or len(getattr(mesh, "faces", ())) == 0:
        raise StageError("medial needs a mesh with faces")
    rng = ctx.rng("medial")
    try:
        rc = make_raycaster(mesh, cfg.backend)
        res = extract_medial(
            mesh, num_samples=cfg.num_samples, num_points=cfg.num_points, rng=rng, raycaster=rc,
            num_rays=cfg.num_rays, cone_deg=cfg.cone_deg, k=cfg.k, sigma2=cfg.sigma2, lam=cfg.lam,
            grad_scale=cfg.grad_scale, tau=cfg.tau, iterations=cfg.iterations, step_control=cfg.step_control,
            growth=cfg.growth, max_mult=cfg.max_mult, tol=cfg.tol,
            keep_inside=cfg.keep_inside, selection=cfg.selection, coverage_samples=cfg.coverage_samples or None,
            coverage_budget=cfg.coverage_budget, coverage_shallow=cfg.coverage_shallow,
            envelope_repair=cfg.envelope_repair, envelope_budget=cfg.envelope_budget,
            envelope_resolution=cfg.quality_resolution,
            max_points=cfg.max_points if cfg.max_points > cfg.num_points else None)
    except ValueError as e:
        raise StageError(f"medial extraction failed: {e}") from None
    pts, radii = res.points, res.radii
    if res.num_full < cfg.min_points:
        raise StageError(f"only {res.num_full} medial points ended inside the mesh (min_points={cfg.min_points})")
    real = len(pts)
    if len(pts) < cfg.rows:
        # capped: copies of the last real point (identical consecutive rows, here and in the raycast stage's
        # distance table, compress to almost nothing); otherwise random repeats, as before
        extra = (np.full(cfg.rows - len(pts), len(pts) - 1) if cfg.max_points > cfg.num_points
                 else rng.integers(len(pts), size=cfg.rows - len(pts)))
        pts, radii = np.concatenate([pts, pts[extra]]), np.concatenate([radii, radii[extra]])
    # the stored float32 values: an incremental re-run reads them back from the column
    ctx.data["medial_points"] = pts.astype(np.float32).astype(np.float64)
    ctx.data["raycaster"] = (mesh, rc)
    ctx.row["medial_points"] = pts.astype(np.float32)
    ctx.row["medial_radii"] = radii.astype(np.float32)
    # with a cap: how many of the stored rows are real (the first ones; the rest repeat them)
    ctx.row["medial_num_full"] = int(real if cfg.max_points > cfg.num_points else res.num_full)
    ctx.row["medial_num_shallow"] = int(res.info.get("selection_added_shallow", 0))
    ctx.row["medial_envelope_miss"] = envelope_miss(mesh, res.points, rc, cfg.quality_samples,
                                                    cfg.quality_resolution, ctx.rng("medial_quality"))


def envelope_miss(mesh, medial, raycaster, samples: int, resolution: int, rng: np.random.Generator) -> float:
    """Cheap ceiling estimate: share of ``samples`` fresh surface samples whose perfect-decoder envelope gap
    (``geometry.medial_envelope.envelope_gap``: no medial point among the meshing's 3 candidates, the 3 smallest
    bounds searched over every point since stage version 2, sees them)
    exceeds one voxel of a ``resolution``³ grid over the longest side. medial : (M, 3) float. NaN when
    ``samples`` is 0."""
    if samples == 0:
        return float("nan")
    x = sample_surface(mesh, samples, rng)[0]
    voxel = longest_side(mesh) / resolution
    gap = envelope_gap(x, medial, true_bound_radii(medial, raycaster), raycaster)
    return float(np.mean(gap > voxel, dtype=np.float64))


def columns(cfg: MedialConfig) -> list[Column]:
    n = cfg.rows
    return [
        Column("medial_points", "float32", (n, 3), doc="GEM3D medial points (Algorithm 1) chosen from the converged "
               f"set ({cfg.selection} selection)"),
        Column("medial_radii", "float32", (n,), doc="distance of each medial point to the surface"),
        Column("medial_num_full", "int64", doc="size of the converged medial set (< num_points: padded by repeats)"
               if n == cfg.num_points else f"real rows of medial_points (the first ones; up to {n}, the cap "
               "max_points; the rest repeat them)"),
        Column("medial_envelope_miss", "float64", doc=f"ceiling estimate: share of {cfg.quality_samples} surface "
               "samples that no medial point among the meshing's 3 candidates sees (perfect-decoder envelope more "
               f"than one {cfg.quality_resolution}^3 voxel inside; NaN: not measured)"),
        Column("medial_num_shallow", "int64", doc="stored points that are not medial: inside points under faces "
               "whose 8 nearest medial points cannot see them (coverage selection, geometry/medial_coverage.py)"),
    ]


register_stage(StageSpec("medial", MedialConfig, run, columns, doc="medial points (GEM3D Algorithm 1)"))
