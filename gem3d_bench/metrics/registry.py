"""Names, directions and display scales of every metric the toolkit reports.

This is the contract between ``score recon`` / ``score gen`` (which write these
names as columns or keys) and ``reports`` (which formats them). A result column
is either exactly a registered name or ``<name>@<suffix>`` (e.g. an F-score at a
non-default threshold, ``fscore@0.01``); :func:`lookup` resolves both.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MetricInfo:
    name: str
    higher_is_better: bool
    display_scale: float  # multiply the raw value by this for tables (paper style)
    label: str  # short column label for tables
    description: str
    kind: str  # "recon" (per-shape) or "gen" (per-set)

    @property
    def arrow(self) -> str:
        return "↑" if self.higher_is_better else "↓"


_METRICS: dict[str, MetricInfo] = {}


def register(info: MetricInfo) -> MetricInfo:
    if info.name in _METRICS and _METRICS[info.name] != info:
        raise ValueError(f"metric {info.name!r} registered twice with different info")
    _METRICS[info.name] = info
    return info


def lookup(column: str) -> MetricInfo:
    """Resolve a result column name (``name`` or ``name@suffix``) to its info.

    Raises ``ValueError`` naming the column for unknown metrics.
    """
    base = column.split("@", 1)[0]
    if base not in _METRICS:
        known = ", ".join(sorted(_METRICS))
        raise ValueError(f"unknown metric {column!r}; known metrics: {known}")
    return _METRICS[base]


def is_metric(column: str) -> bool:
    return column.split("@", 1)[0] in _METRICS


def all_metrics() -> dict[str, MetricInfo]:
    return dict(_METRICS)


_R = "recon"
_G = "gen"
for _info in [
    # --- reconstruction, per shape -------------------------------------------------
    MetricInfo("chamfer_3ds2vs", False, 1e2, "CD (3DS2VS) ×10²",
               "mean min |x-y| + mean min |y-x|, unsquared, summed (3DILG/3DShape2VecSet/GEM3D Tables 2-3)", _R),
    MetricInfo("chamfer_onet_l1", False, 1e2, "CD-L1 ×10²",
               "1/2 (mean min |x-y| + mean min |y-x|), unsquared, halved (Occupancy Networks)", _R),
    MetricInfo("chamfer_pointflow", False, 1e3, "CD (PF) ×10³",
               "mean min |x-y|^2 + mean min |y-x|^2, squared, summed (Achlioptas/PointFlow)", _R),
    MetricInfo("fscore", True, 1e2, "F1 ×10²", "F-score at the threshold in the suffix (default 0.02 in [-1,1]^3)", _R),
    MetricInfo("precision", True, 1e2, "Prec. ×10²", "share of predicted points within threshold of the reference", _R),
    MetricInfo("recall", True, 1e2, "Rec. ×10²", "share of reference points within threshold of the prediction", _R),
    MetricInfo("iou", True, 1e2, "IoU ×10²", "volume IoU on a resolution^3 grid (suffix: resolution)", _R),
    MetricInfo("emd_exact", False, 1e2, "EMD ×10²", "exact optimal bijection, mean unsquared matched distance", _R),
    MetricInfo("emd_approx", False, 1e2, "EMD~ ×10²", "Fan et al. 2017 approximate matcher, mean unsquared distance", _R),
    MetricInfo("emd_approx_f32", False, 1e2, "EMD~(f32) ×10²",
               "emd_approx with float32 weights (metrics.emd_f32: within 5e-6 relative of emd_approx)", _R),
    MetricInfo("normal_consistency", True, 1e2, "NC ×10²", "Occupancy Networks normal consistency", _R),
    MetricInfo("normal_fscore", True, 1e2, "NF1 ×10²",
               "normal-aware F-score: F1 counting a point only when its nearest neighbour is within the threshold "
               "and the unoriented normals agree within 30 degrees (metrics.normals)", _R),
    MetricInfo("dcd", False, 1e2, "DCD ×10²",
               "density-aware Chamfer distance (Wu et al. 2021), alpha and n_lambda in the metadata", _R),
    # --- generation, per set --------------------------------------------------------
    MetricInfo("mmd_cd", False, 1e3, "MMD-CD ×10³", "minimum matching distance, Chamfer (convention in metadata)", _G),
    MetricInfo("cov_cd", True, 1e2, "COV-CD %", "coverage, Chamfer", _G),
    MetricInfo("1nna_cd", False, 1e2, "1-NNA-CD %", "1-NN two-sample accuracy, Chamfer (ideal 50%)", _G),
    MetricInfo("mmd_emd", False, 1e2, "MMD-EMD ×10²", "minimum matching distance, EMD", _G),
    MetricInfo("cov_emd", True, 1e2, "COV-EMD %", "coverage, EMD", _G),
    MetricInfo("1nna_emd", False, 1e2, "1-NNA-EMD %", "1-NN two-sample accuracy, EMD (ideal 50%)", _G),
    MetricInfo("fid", False, 1.0, "FID", "Frechet distance of features", _G),
    MetricInfo("kid", False, 1e3, "KID ×10³", "kernel distance of features (unbiased MMD^2, cubic kernel)", _G),
    MetricInfo("kid_std", False, 1e3, "KID std ×10³", "std of KID over subsets", _G),
    MetricInfo("prd_precision", True, 1e2, "Precision", "PRD F_{1/8} (precision-like), Sajjadi et al. 2018", _G),
    MetricInfo("prd_recall", True, 1e2, "Recall", "PRD F_8 (recall-like), Sajjadi et al. 2018", _G),
    MetricInfo("ipr_precision", True, 1e2, "kNN-Prec.", "improved precision, Kynkaanniemi et al. 2019", _G),
    MetricInfo("ipr_recall", True, 1e2, "kNN-Rec.", "improved recall, Kynkaanniemi et al. 2019", _G),
    MetricInfo("pis", True, 1.0, "P-IS", "inception score of the feature extractor's class probabilities "
               "(Point-E's P-IS with --features pointe)", _G),
]:
    register(_info)
