"""Metrics: reconstruction (per shape) and generation (per set).

Batching convention everywhere: padded ``(B, N, 3)`` point sets with optional
``lengths (B,)``, or unbatched ``(N, 3)``; results are float64 numpy arrays.
Metric names, directions and display scales: :mod:`.registry`.
"""
from .registry import MetricInfo, all_metrics, lookup  # noqa: F401

# reconstruction (issue #4)
from .chamfer import CONVENTIONS as CHAMFER_CONVENTIONS  # noqa: F401
from .chamfer import chamfer_distance, nearest_neighbor  # noqa: F401
from .emd import earth_movers_distance, emd_approx_pair, emd_exact_pair  # noqa: F401
from .fscore import FScore, fscore  # noqa: F401
from .normals import normal_consistency  # noqa: F401
from .occupancy import occupancy_grid, volume_iou  # noqa: F401
from .pairwise import pairwise_chamfer, pairwise_emd  # noqa: F401

# generation (issue #5)
from .fid import KID, fid, kid  # noqa: F401
from .generative import generative_point_metrics, generative_point_metrics_detailed  # noqa: F401
from .prd import IPR, PRD, improved_precision_recall, prd  # noqa: F401
from .sets import OneNNA, coverage, mmd, one_nna  # noqa: F401
