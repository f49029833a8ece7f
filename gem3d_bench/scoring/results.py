"""Writing ``score recon`` results: Parquet with key-value metadata, or CSV plus ``<out>.meta.json``.

The metadata (``gem3d_bench.meta``) records the protocol: method, paths, frames, Chamfer/F-score/EMD
conventions, thresholds, IoU grid, points, seed, the failure policy, status counts and versions, and
``naming_note`` / ``columns``: what ``precision`` and ``recall`` mean (3DShape2VecSet swaps the names).

``schema_version`` (:data:`RECON_SCHEMA_VERSION`) is the version of this layout; files written before it was
recorded are version 1 (``reports.load`` reads the versions it knows and refuses newer ones).

Both files are written atomically (:mod:`gem3d_bench.common.atomic`): a reader, or a run stopped by a full
disk, sees the previous file or the new one, never half of one, and no temp file stays behind.
"""
from __future__ import annotations

import os
import secrets
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..common.atomic import atomic_file, dumps_json
from ..common.errors import UserError
from ..common.machine import machine_errors
from ..common.runfolder import check_not_input
from .config import EMD_POINTS, ReconConfig

RESULTS_KIND = "recon_results"
RECON_SCHEMA_VERSION = 1  # 1: the layout of docs/CONTRACTS.md (files without the key are version 1 too)


def sidecars(out: str | Path) -> list[Path]:
    """The files :func:`write_results` writes for ``out`` (a CSV has its ``.meta.json``)."""
    out = Path(out)
    return [out, out.with_name(out.name + ".meta.json")] if out.suffix.lower() == ".csv" else [out]


def check_output_file(out: str | Path, inputs, *, also=(), what: str = "--out") -> Path:
    """Check a results file can be written at ``out`` before any scoring (hours, for a large split).

    A UserError (one line) when ``out`` (or one of ``also``) is an existing folder, or is, contains or lies
    inside one of ``inputs``; a MachineError when its folder (or, while that does not exist yet, the nearest
    existing folder above it) cannot be written (read-only, no permission). Leaves nothing behind.
    """
    out = Path(out)
    for p in (out, *also):
        if p.is_dir():
            raise UserError(f"{what} {p} is an existing folder, not a results file: give a file path "
                            f"such as {p / 'results.parquet'}")
    check_not_input(out, inputs, what)
    parent = out.parent
    while not parent.exists() and parent != parent.parent:  # folders the writer will create: not yet
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"{what} {out}: {parent} exists and is not a folder")
    with machine_errors(f"preparing {what} {out}"):
        # an empty probe file, named like the atomic writer's temp files (cleared the same way)
        probe = parent / f".{out.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644))
        probe.unlink()
    return out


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
    from ..metrics.dcd import DCD_ALPHA, DCD_N_LAMBDA
    from ..metrics.normals import NORMAL_FSCORE_ANGLE_DEG
    from .protocols import RECON_KEYS, protocol_record

    emd = None if cfg.emd == "none" else f"{cfg.emd}, FPS-{EMD_POINTS}, mean per point"
    return {
        "schema_version": RECON_SCHEMA_VERSION,
        "protocol": protocol_record(cfg, cfg.protocol_overrides, RECON_KEYS),
        "sampling": cfg.sampling, "device": cfg.device or "cpu (CPU kernels)",
        "scope_note": summary.get("scope_note"),
        "intervals": summary.get("intervals"), "bootstrap": summary.get("bootstrap"),
        "method": summary["method"], "pred": str(cfg.pred), "ref": str(cfg.ref),
        "eval_frame": cfg.eval_frame, "eval_half_extent": half, "pred_frame": cfg.pred_frame,
        "conventions": {"chamfer_3ds2vs": "mean min|x-y| + mean min|y-x| (unsquared, summed)",
                        "chamfer_onet_l1": "half of chamfer_3ds2vs", "chamfer_pointflow": "squared, summed means",
                        "fscore": "strict d < threshold, x = prediction", "emd": emd,
                        "normal_consistency": "unit normals, mean |cos| of both directions",
                        "dcd": {"alpha": DCD_ALPHA, "n_lambda": DCD_N_LAMBDA, "distance": "squared",
                                "non_reg": False, "source": "Wu et al. 2021, calc_dcd defaults"},
                        "normal_fscore": f"F1 at the F-score threshold with unoriented normals within "
                                         f"{NORMAL_FSCORE_ANGLE_DEG:g} degrees"},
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


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_results(df: pd.DataFrame, out: str | Path, meta: dict) -> Path:
    """Write the per-shape frame; ``.csv`` writes CSV plus ``<out>.meta.json``, anything else Parquet.

    Every file is written atomically; OSErrors (disk full, read-only, ``ulimit -f``) propagate naming the
    file, for the caller's :func:`~gem3d_bench.common.machine.machine_errors`.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    if out.suffix.lower() == ".csv":
        # both written to temp files before either is renamed: a failed write leaves the previous pair
        # (or nothing), never a CSV without its metadata
        with atomic_file(sidecars(out)[1]) as tmp_meta, atomic_file(out) as tmp_csv:
            _write_synced(tmp_csv, df.to_csv(index=False).encode("utf-8"))
            _write_synced(tmp_meta, dumps_json(meta).encode("utf-8"))
        return out
    table = pa.Table.from_pandas(df, preserve_index=False)
    md = dict(table.schema.metadata or {})
    md[b"gem3d_bench.kind"] = RESULTS_KIND.encode()
    md[b"gem3d_bench.meta"] = dumps_json(meta).encode()
    table = table.replace_schema_metadata(md)
    buf = pa.BufferOutputStream()  # one row per shape: small; written and fsync'ed like every other file
    pq.write_table(table, buf)
    with atomic_file(out) as tmp:
        _write_synced(tmp, buf.getvalue().to_pybytes())
    return out
