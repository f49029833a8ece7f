"""Named evaluation protocols: ``score recon --protocol gem3d|3ds2vs|onet``, ``score gen --protocol
pointflow|gem3d|lion``.

A protocol is a set of settings of :class:`~gem3d_bench.scoring.config.ReconConfig` /
:class:`~gem3d_bench.scoring.config.GenConfig` (frame / normalisation, number and sampling of points, IoU grid,
F-score threshold, Chamfer convention, EMD variant, reference split). Applying one fills every setting the
user did not give on the command line; a setting given explicitly wins and is recorded as an override, so a
result file always says which preset it started from and every value it ran with
(:func:`resolved_recon` / :func:`resolved_gen`). The source of each setting is in docs/PROTOCOLS.md; the
``sources`` strings here are the short form that goes into the result files.

Kept free of heavy imports (the CLI imports it to build its options).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import UserError


@dataclass(frozen=True)
class Protocol:
    """name : preset name; kind : "recon" or "gen"; settings : config field → value;
    reported : the Chamfer column / convention the source's tables report; sources : setting → source."""

    name: str
    kind: str
    settings: dict
    reported: str
    sources: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()


_GEM3D_SEC = "GEM3D.tex, Sec. 'Surface reconstruction from point clouds' (evaluation paragraph)"
_GEM3D_SUPP = "GEM3D.tex, supplement 'Surface reconstruction from point clouds' and Table ShapeNet_detailed_ae_orig"

RECON_PROTOCOLS: dict[str, Protocol] = {
    "gem3d": Protocol(
        "gem3d", "recon",
        {"eval_frame": "sym_unit_cube", "points": 100_000, "sampling": "fps", "iou_resolution": 256,
         "fscore_threshold": 0.02, "emd": "none"},
        reported="chamfer_3ds2vs",
        sources={"eval_frame": "GEM3D Tables 2-3 follow 3DShape2VecSet's [-1, 1]^3 frame (" + _GEM3D_SEC + ")",
                 "sampling": "farthest point sampling instead of random sampling (" + _GEM3D_SEC + ", change ii; "
                             "supplement: 'more uniform point-based surface sampling')",
                 "iou_resolution": "256^3 instead of 128^3 (" + _GEM3D_SEC + ", change i)",
                 "fscore_threshold": "0.02 in [-1, 1]^3, as 3DShape2VecSet (" + _GEM3D_SEC + ": 'Following 3DS2VS')",
                 "points": "not stated in the paper: the toolkit's 100k per side",
                 "chamfer": "CD of Tables 2-3 = chamfer_3ds2vs (unsquared, summed)"},
        notes=("FPS of each side from a uniform sample of 2x the points",)),
    "3ds2vs": Protocol(
        "3ds2vs", "recon",
        {"eval_frame": "sym_unit_cube", "points": 100_000, "sampling": "uniform", "iou_resolution": 128,
         "fscore_threshold": 0.02, "emd": "none"},
        reported="chamfer_3ds2vs",
        sources={"eval_frame": "3DShape2VecSet's [-1, 1]^3 frame (" + _GEM3D_SUPP + ")",
                 "sampling": "random (uniform area-weighted) surface sampling (" + _GEM3D_SUPP + ")",
                 "iou_resolution": ("the lower-resolution 128^3 grid (" + _GEM3D_SEC + ", change i; "
                                    + _GEM3D_SUPP + ")"),
                 "fscore_threshold": "0.02 in [-1, 1]^3 (3DShape2VecSet, Sec. 6 'Shape auto-encoding')",
                 "points": "not stated in GEM3D's text: the toolkit's 100k per side",
                 "chamfer": "chamfer_3ds2vs (unsquared, summed), 3DShape2VecSet Sec. 6"}),
    "onet": Protocol(
        "onet", "recon",
        {"eval_frame": "unit_cube", "points": 100_000, "sampling": "uniform", "iou_resolution": 256,
         "fscore_threshold": 0.01, "emd": "none"},
        reported="chamfer_onet_l1",
        sources={"eval_frame": "unit cube (Occupancy Networks, Mescheder et al. 2019, Sec. 4 and its "
                               "eval_meshes.py: bounding box normalised to side 1)",
                 "points": "100k surface points per side (Occupancy Networks eval_meshes.py, n_points)",
                 "sampling": "random surface samples (Occupancy Networks eval_meshes.py)",
                 "iou_resolution": "deviation: ONet estimates IoU on 100k random points of the padded box; here the "
                                   "256^3 grid estimate of the same volume IoU",
                 "fscore_threshold": "1% of the unit cube (Convolutional ONet, Peng et al. 2020, Sec. 4)",
                 "chamfer": "chamfer_onet_l1 (CD-L1: halved unsquared, Occupancy Networks Sec. 4)"}),
}

_PF = "PointFlow (Yang et al. 2019) Sec. 5 and its test.py / metrics/evaluation_metrics.py"
GEN_PROTOCOLS: dict[str, Protocol] = {
    "pointflow": Protocol(
        "pointflow", "gen",
        {"normalize": "none", "points": 2048, "sampling": "uniform", "chamfer": "pointflow", "emd": "approx",
         "emd_order": "pointflow", "split": "test"},
        reported="pointflow",
        sources={"normalize": "one normalisation for both sets (the dataset's), none per shape (" + _PF + ")",
                 "points": "2048 points per cloud (" + _PF + ")",
                 "sampling": "random subsets of the dense clouds (" + _PF + ")",
                 "chamfer": "squared, summed (" + _PF + ")",
                 "emd": "Fan et al.'s approximate matcher, match(ref, sample) (" + _PF + ")",
                 "split": "all of the test split as references, as many samples (" + _PF + ")"}),
    "gem3d": Protocol(
        "gem3d", "gen",
        {"normalize": "unit_cube", "points": 2048, "sampling": "fps", "chamfer": "pointflow", "emd": "approx",
         "emd_order": "pointflow", "split": "test"},
        reported="pointflow",
        sources={"normalize": "GEM3D's [-0.5, 0.5]^3 frame: bounding box centred, longest side 1 (GEM3D.tex, "
                              "frame of the preprocessed data)",
                 "points": "2048 points (the medial/latent count of GEM3D.tex; MMD/COV as Achlioptas et al.)",
                 "sampling": "FPS of a dense surface sample (the toolkit's GEM3D convention)",
                 "chamfer": "Achlioptas et al.'s squared Chamfer (GEM3D.tex, Sec. 'Shape generation': 'we refer "
                            "readers to Achlioptas et al.')",
                 "emd": "approximate EMD as PointFlow's tables",
                 "split": "the test split of each of the 10 largest categories, 3x as many samples (GEM3D.tex, "
                          "Sec. 'Shape generation')",
                 "features": "PointBert-FID/KID and PRD on Point-BERT features (GEM3D.tex, Sec. 'Shape generation'): "
                             "--features pointbert --pointbert-ckpt PATH"}),
    "lion": Protocol(
        "lion", "gen",
        {"normalize": "sym_unit_cube", "points": 2048, "sampling": "uniform", "chamfer": "pointflow",
         "emd": "approx", "emd_order": "pointflow", "split": "test"},
        reported="pointflow",
        sources={"normalize": "both sets per shape into the [-1, 1]^3 bounding box (LION, Zeng et al. 2022, "
                              "App. on evaluation metrics, following PVD)",
                 "points": "2048 points (LION / PVD evaluation)",
                 "sampling": "random 2048 of the test clouds (LION / PVD)",
                 "chamfer": "squared, summed (PointFlow's evaluation_metrics.py, reused by PVD and LION)",
                 "emd": "PointFlow's approximate EMD (reused by PVD and LION)",
                 "split": "test split; 1-NNA is LION's primary metric"}),
}


def get_protocol(name: str | None, kind: str) -> Protocol | None:
    """The preset ``name`` of ``kind`` ("recon" / "gen"), None for no preset; UserError naming the choices."""
    if name is None:
        return None
    table = RECON_PROTOCOLS if kind == "recon" else GEN_PROTOCOLS
    if name not in table:
        raise UserError(f"--protocol must be one of {', '.join(table)} for score {kind}, got {name!r}")
    return table[name]


def apply_protocol(cfg, explicit: set[str] | frozenset = frozenset()) -> list[str]:
    """Fill ``cfg``'s settings from its ``protocol`` (in place); fields in ``explicit`` keep their value.

    Returns the overridden field names (explicit values that differ from the preset), which go into the
    result as ``protocol.overrides``.
    """
    kind = "recon" if hasattr(cfg, "pred") else "gen"
    proto = get_protocol(getattr(cfg, "protocol", None), kind)
    if proto is None:
        return []
    overrides = []
    for k, v in proto.settings.items():
        if k in explicit:
            if getattr(cfg, k) != v:
                overrides.append(k)
            continue
        setattr(cfg, k, v)
    return sorted(overrides)


def resolved_settings(cfg, keys) -> dict:
    return {k: getattr(cfg, k) for k in keys}


RECON_KEYS = ("eval_frame", "pred_frame", "points", "sampling", "iou_resolution", "fscore_threshold", "emd",
              "seed", "splits", "categories")
GEN_KEYS = ("normalize", "points", "sampling", "chamfer", "emd", "emd_order", "split", "features", "seed",
            "kid_subsets", "kid_subset_size")


def protocol_record(cfg, overrides: list[str], keys) -> dict:
    """The ``protocol`` entry of a result file: preset (or "custom"), every resolved setting, overrides,
    and the preset's sources."""
    kind = "recon" if hasattr(cfg, "pred") else "gen"
    proto = get_protocol(getattr(cfg, "protocol", None), kind)
    return {"name": proto.name if proto else "custom", "overrides": list(overrides),
            "settings": resolved_settings(cfg, keys),
            "reported_chamfer": proto.reported if proto else None,
            "sources": dict(proto.sources) if proto else {}, "notes": list(proto.notes) if proto else []}


def protocol_label(meta: dict) -> str:
    """A short label of a result's protocol ("gem3d", "gem3d+overrides", "custom", "unrecorded")."""
    p = meta.get("protocol") if isinstance(meta, dict) else None
    if not isinstance(p, dict):
        return "unrecorded"
    name = str(p.get("name") or "custom")
    return name + ("+" + ",".join(p["overrides"]) if p.get("overrides") else "")
