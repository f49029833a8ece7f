"""Per-shape metrics of ``score recon``: every number comes from the metrics package.

Column names: ``chamfer_3ds2vs``, ``chamfer_onet_l1``, ``chamfer_pointflow`` (the three conventions of
:mod:`gem3d_bench.metrics.chamfer`), ``fscore``/``precision``/``recall`` (``@<threshold>`` when not the
paper's), ``iou`` (``@<resolution>`` when not 256), ``normal_consistency``, ``normal_fscore`` (same suffix as
``fscore``; :mod:`gem3d_bench.metrics.normals`), ``dcd`` (density-aware Chamfer, :mod:`gem3d_bench.metrics.dcd`
with its default α and n_lambda), ``emd_approx``/``emd_exact``.

``cfg.sampling``: ``uniform`` (area-weighted random samples) or ``fps`` (FPS of ``points`` from a uniform
sample of :data:`~gem3d_bench.scoring.config.FPS_OVERSAMPLE` x as many; GEM3D's protocol). ``cfg.device``: the
nearest neighbours run in torch on that device (float64 brute force; the numbers of the CPU kernels).
``precision`` is the share of predicted points near the reference, ``recall`` the share of reference points
near the prediction: 3DShape2VecSet's evaluation code names them the other way round (F1 is the same), see
:data:`gem3d_bench.metrics.fscore.NAMING_NOTE`, which the result metadata carries.
"""
from __future__ import annotations

import numpy as np

from ..metrics.chamfer import CONVENTIONS, combine, nearest_neighbor
from ..metrics.dcd import dcd_direction
from ..metrics.fscore import fscore_from_sqdist
from ..metrics.normals import normal_consistency_from_nn, normal_fscore_from_nn
from ..metrics.occupancy import DEFAULT_RESOLUTION
from .config import EMD_POINTS, FPS_OVERSAMPLE, ReconConfig
from .predictions import Prediction
from .surfaces import sample_points


def metric_names(cfg: ReconConfig) -> dict[str, str]:
    """Internal key → result column (``name@suffix`` for non-default thresholds/resolutions)."""
    # F-score is scale invariant: the paper's threshold scaled to the eval frame keeps the plain name
    sfx = "" if abs(cfg.threshold - cfg.paper_threshold) < 1e-12 else f"@{cfg.threshold:g}"
    names = {f"chamfer_{c}": f"chamfer_{c}" for c in ("3ds2vs", "onet_l1", "pointflow")}
    names.update({k: k + sfx for k in ("fscore", "precision", "recall", "normal_fscore")})
    names["iou"] = "iou" if cfg.iou_resolution == DEFAULT_RESOLUTION else f"iou@{cfg.iou_resolution}"
    names["normal_consistency"] = "normal_consistency"
    names["dcd"] = "dcd"
    if cfg.emd != "none":
        names[f"emd_{cfg.emd}"] = f"emd_{cfg.emd}"
    return names


def _iou(ref: Prediction, pred: Prediction, cfg: ReconConfig, notes: list[str]) -> float:
    from ..metrics.occupancy import frame_bounds, volume_iou

    if not (ref.is_mesh and pred.is_mesh):
        notes.append("iou n/a: prediction is a point cloud")
        return np.nan
    try:
        return volume_iou((pred.vertices, pred.faces), (ref.vertices, ref.faces),
                          resolution=cfg.iou_resolution, bounds=frame_bounds(cfg.eval_half_extent))
    except ValueError as e:  # volume_iou's documented refusals of meshes without a volume
        msg = str(e)
        if "watertight" not in msg and "degenerate" not in msg:
            raise
        who = "prediction" if "mesh_a" in msg else "reference"
        notes.append(f"iou n/a: {who} mesh is not watertight" if "watertight" in msg
                     else f"iou n/a: {who} mesh has only degenerate faces")
        return np.nan


def _sample(surface: Prediction, cfg: ReconConfig, rng: np.random.Generator):
    """Points (n, 3) float64 and normals (n, 3) or None of one side, by ``cfg.sampling``."""
    if cfg.sampling == "uniform" or not surface.is_mesh:
        return sample_points(surface, cfg.points, rng)
    from ..geometry.sampling import farthest_point_sample

    pts, nrm = sample_points(surface, FPS_OVERSAMPLE * cfg.points, rng)
    idx = farthest_point_sample(pts, cfg.points, start=int(rng.integers(len(pts))))
    return pts[idx], nrm[idx]


def score_pair(ref: Prediction, pred: Prediction, cfg: ReconConfig, rng: np.random.Generator
               ) -> tuple[dict[str, float], list[str]]:
    """Metrics of one prediction against its reference, both already in the evaluation frame.

    ref : a mesh; pred : a mesh or point cloud; rng : draws the reference samples, then the prediction's
    Returns ({internal key: float}, notes explaining NaN entries).
    """
    notes: list[str] = []
    rp, rn = _sample(ref, cfg, rng)
    pp, pn = _sample(pred, cfg, rng)
    kw = {} if cfg.device is None else {"backend": "torch", "device": cfg.device}
    d_pr, i_pr = nearest_neighbor(pp, rp, **kw)
    d_rp, i_rp = nearest_neighbor(rp, pp, **kw)
    sums = (d_pr.sum(), np.sqrt(d_pr).sum(), d_rp.sum(), np.sqrt(d_rp).sum())
    out = {f"chamfer_{c}": combine(*sums, len(pp), len(rp), c) for c in CONVENTIONS}
    out["fscore"], out["precision"], out["recall"] = fscore_from_sqdist(d_pr, d_rp, cfg.threshold)
    out["dcd"] = 0.5 * (dcd_direction(d_pr, i_pr, len(rp)) + dcd_direction(d_rp, i_rp, len(pp)))
    if pn is not None and rn is not None:
        out["normal_consistency"] = normal_consistency_from_nn(i_pr, i_rp, pn, rn)
        out["normal_fscore"] = normal_fscore_from_nn(d_pr, i_pr, d_rp, i_rp, pn, rn, cfg.threshold)[0]
    else:
        out["normal_consistency"] = out["normal_fscore"] = np.nan
        notes.append("normal consistency n/a: prediction has no normals")
    out["iou"] = _iou(ref, pred, cfg, notes)
    if cfg.emd != "none":
        from ..geometry.sampling import farthest_point_sample
        from ..metrics.generative import emd_pair_function

        k = min(EMD_POINTS, len(pp), len(rp))
        a = pp[farthest_point_sample(pp, k, start=int(rng.integers(len(pp))))]
        b = rp[farthest_point_sample(rp, k, start=int(rng.integers(len(rp))))]
        out[f"emd_{cfg.emd}"] = emd_pair_function(cfg.emd)[0](a, b)
    return {k: float(v) for k, v in out.items()}, notes
