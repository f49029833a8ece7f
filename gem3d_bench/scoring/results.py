"""Writing ``score recon`` results: Parquet with key-value metadata, or CSV plus ``<out>.meta.json``.

The metadata (``gem3d_bench.meta``) records the protocol: method, paths, frames, Chamfer/F-score/EMD
conventions, thresholds, IoU grid, points, seed, the failure policy, status counts and versions, and
``naming_note`` / ``columns``: what ``precision`` and ``recall`` mean (3DShape2VecSet swaps the names).
"""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .config import EMD_POINTS, ReconConfig

RESULTS_KIND = "recon_results"


def metadata(cfg: ReconConfig, summary: dict) -> dict[str, Any]:
    """The JSON-able metadata of one ``score recon`` run (``summary`` from ``score_recon``)."""
    import numba
    import scipy

    from ..common.version import __version__
    from ..metrics.fscore import NAMING_NOTE
    from ..metrics.occupancy import DEFAULT_PADDING
    from .recon_metrics import metric_names

    names = metric_names(cfg)  # precision@<threshold> etc. when the threshold is not the paper's
    half = cfg.eval_half_extent
    emd = None if cfg.emd == "none" else f"{cfg.emd}, FPS-{EMD_POINTS}, mean per point"
    return {
        "method": summary["method"], "pred": str(cfg.pred), "ref": str(cfg.ref),
        "eval_frame": cfg.eval_frame, "eval_half_extent": half, "pred_frame": cfg.pred_frame,
        "conventions": {"chamfer_3ds2vs": "mean min|x-y| + mean min|y-x| (unsquared, summed)",
                        "chamfer_onet_l1": "half of chamfer_3ds2vs", "chamfer_pointflow": "squared, summed means",
                        "fscore": "strict d < threshold, x = prediction", "emd": emd,
                        "normal_consistency": "unit normals, mean |cos| of both directions"},
        "thresholds": {"fscore": cfg.threshold},
        # copy columns into a table under these names only: 3DShape2VecSet swaps precision and recall
        "naming_note": NAMING_NOTE,
        "columns": {names["precision"]: "share of predicted points closer than the threshold to the reference "
                                        "(3DShape2VecSet's code calls this 'recall')",
                    names["recall"]: "share of reference points closer than the threshold to the prediction "
                                     "(3DShape2VecSet's code calls this 'precision')",
                    names["fscore"]: "2 precision recall / (precision + recall), the same under both namings"},
        "iou": {"resolution": cfg.iou_resolution, "bounds_half_extent": half * (1 + DEFAULT_PADDING)},
        "points": cfg.points, "seed": cfg.seed,
        "failure_policy": "non-ok rows excluded from means, counted",
        "counts": summary["counts"], "config": asdict(cfg),
        "versions": {"gem3d_bench": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
                     "numba": numba.__version__, "pandas": pd.__version__},
    }


def write_results(df: pd.DataFrame, out: str | Path, meta: dict) -> Path:
    """Write the per-shape frame; ``.csv`` writes CSV plus ``<out>.meta.json``, anything else Parquet."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".csv":
        df.to_csv(out, index=False)
        out.with_suffix(out.suffix + ".meta.json").write_text(json.dumps(meta, indent=1, default=str))
        return out
    table = pa.Table.from_pandas(df, preserve_index=False)
    md = dict(table.schema.metadata or {})
    md[b"gem3d_bench.kind"] = RESULTS_KIND.encode()
    md[b"gem3d_bench.meta"] = json.dumps(meta, default=str).encode()
    table = table.replace_schema_metadata(md)
    tmp = out.with_name(out.name + ".tmp")  # readers never see a half-written file
    pq.write_table(table, tmp)
    tmp.replace(out)
    return out
