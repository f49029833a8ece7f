"""``score recon``: score a method's reconstructions against a preprocessed reference dataset.

Files are found and matched by the rules of :mod:`gem3d_bench.scoring.predictions`; settings are
:class:`~gem3d_bench.scoring.config.ReconConfig`.

Frames and protocol
-------------------
Metrics are computed in the *evaluation frame*, by default ``sym_unit_cube`` ([-1, 1]^3), where
GEM3D Tables 2-3 (following 3DShape2VecSet) report CD (``chamfer_3ds2vs``), F1 at
``metrics.fscore.PAPER_THRESHOLD`` (0.02 in [-1, 1]^3) and IoU on a 256^3 grid. The reference
(dataset frame) and the prediction (``--pred-frame``: ``unit_cube``, ``sym_unit_cube`` or ``raw`` = the
source mesh's coordinates; default the dataset's frame) are scaled into it
(:mod:`gem3d_bench.scoring.surfaces`). Points: ``points`` uniform area-weighted samples per surface,
drawn from ``prediction_rng(seed, shape_id, "score_recon")`` (reference first, then prediction);
point-cloud predictions are used as given (randomly subsampled to ``points`` when larger). IoU needs
both sides to be watertight meshes (the reference is the dataset's watertight mesh when the dataset
has ``mesh_vertices``/``mesh_faces``, else, for a dataset preprocessed without the watertight stage, its normalised
source mesh, which is rarely watertight; a dataset whose watertight stage ran without storing its mesh,
``stages.watertight.store_mesh=false``, is refused: :func:`check_reference_mesh`);
otherwise IoU is NaN with the reason in the ``reason`` column, as the paper does for Thingi10K. EMD
(optional) runs on farthest-point samples of 2048 points of each side. Every number comes from the
metrics package (:mod:`gem3d_bench.scoring.recon_metrics`).

Scope: without ``splits`` / ``categories``, the ones the predictions were made for are taken from the
prediction folder's ``reconstruct.json`` (written by ``gem3d-bench reconstruct``) when it names them, and the
summary's ``scope_note`` says so (:func:`scope_from_reconstruct_json`); given ones always win.

Uncertainty: every mean of the summary has a percentile bootstrap 95% interval over the ok shapes
(``intervals["<metric>_ci95"] = [low, high]``, ``cfg.bootstrap`` replicates, seeded by
``derive_seed(seed, "<category or all>/<metric>", "bootstrap")``; :mod:`gem3d_bench.metrics.bootstrap`).

Memory: the references' metadata is read at once (for matching), their meshes one shape at a time through
the dataset's ``iter_shapes``, so peak memory does not grow with the number of references. Results do not
depend on it: every shape's samples come from its own seeded generator.

Failure policy
--------------
A shape without a prediction (``missing``), with a prediction that cannot be read or holds non-finite
values (``unreadable``), with an empty prediction (``empty``), or whose *reference* cannot be loaded
(``ref_unreadable``) becomes a row with that ``status``, a ``reason`` and NaN metrics. Such rows are
*excluded* from the means and *counted* in the summary (``counts`` and ``coverage`` = ok / reference
shapes), so a method that skips hard shapes shows a lower coverage instead of better means. Any other
exception is a bug and propagates. Before any scoring, fewer than ``min_coverage`` (default 0.5) of the
selected references (after ``categories``/``splits``) having a matched file is a user mistake
(:func:`check_coverage`: UserError naming unmatched examples), since it means the naming is wrong.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import UserError
from .config import ReconConfig
from .predictions import (PredictionError, list_prediction_files, load_prediction, match_recon_predictions,
                          prediction_rng)
from .recon_metrics import metric_names, score_pair
from .surfaces import ReferenceUnusable, dataset_half_extent, prediction_to_eval, reference_surface

BASE = ["shape_id", "dataset", "category", "synset", "split", "genus", "source_genus", "status", "reason"]
STATUSES = ("ok", "missing", "unreadable", "empty", "ref_unreadable")
_MESH_COLUMNS = ["mesh_vertices", "mesh_faces"]
_REF_COLUMNS = ["shape_id", "dataset", "category", "synset", "split", "genus", "source_genus", "source_path",
                "center", "scale"]  # everything of a reference but its mesh: small, held for all references


def _ref_rows(dataset, cfg: ReconConfig) -> pd.DataFrame:
    """The selected references without their meshes (matching and coverage need only these)."""
    have = [c for c in _REF_COLUMNS if c in dataset.columns]
    df = dataset.shapes(columns=have, categories=cfg.categories, splits=cfg.splits)
    for c in _REF_COLUMNS:
        if c not in df.columns:
            df[c] = None
    return df


def check_reference_mesh(dataset) -> None:
    """Refuse (UserError) a dataset whose watertight stage ran but stored no mesh (a training store,
    ``stages.watertight.store_mesh=false``): the source-mesh fallback would score against another surface."""
    config = getattr(dataset, "config", None)
    stages = config.get("stages", {}) if isinstance(config, dict) else {}
    if not isinstance(stages, dict) or "watertight" not in stages:
        return  # no watertight stage: the normalised source mesh is the reference (module docstring)
    missing = [c for c in _MESH_COLUMNS if c not in dataset.columns]
    if missing:
        from ..pipelines.process import unstored_columns

        why = ("stages.watertight.store_mesh=false" if "mesh_faces" in unstored_columns(stages)
               else "its watertight stage stored no mesh")
        raise UserError(f"reference dataset {getattr(dataset, 'path', '')} has no {' / '.join(missing)} ({why}: a "
                        "training store); score recon needs the watertight mesh as the reference: preprocess the "
                        "references with stages.watertight.store_mesh=true (the default; an update of this dataset "
                        "recomputes only the watertight stage)")


def _iter_references(dataset, refs: pd.DataFrame, cfg: ReconConfig):
    """Yield the rows of ``refs`` in order, each with its ``mesh_vertices``/``mesh_faces`` (None when the
    dataset has none), read one shape at a time: a reference mesh is alive only while it is scored, so
    memory does not grow with the number of references (200k-face ShapeNet meshes are ~20 MB each)."""
    mesh_cols = [c for c in _MESH_COLUMNS if c in dataset.columns]
    records = refs.to_dict("records")
    if not mesh_cols:
        for r in records:
            yield {**r, "mesh_vertices": None, "mesh_faces": None}
        return
    cols = ["shape_id", *mesh_cols]
    if hasattr(dataset, "iter_shapes"):
        meshes = dataset.iter_shapes(columns=cols, categories=cfg.categories, splits=cfg.splits, batch_size=1)
    else:  # a dataset-like object without streaming holds its meshes in memory anyway
        meshes = iter(dataset.shapes(columns=cols, categories=cfg.categories, splits=cfg.splits).to_dict("records"))
    for r, m in zip(records, meshes, strict=True):  # both read the shards in order with the same filters
        assert str(m["shape_id"]) == str(r["shape_id"]), (m["shape_id"], r["shape_id"])
        # a new dict: ``records`` must not keep the meshes alive after their shape is scored
        yield {**r, "mesh_vertices": m.get("mesh_vertices"), "mesh_faces": m.get("mesh_faces")}


def _int_or(v, default: int) -> int:
    try:
        return default if v is None or pd.isna(v) else int(v)
    except (TypeError, ValueError):
        return default


def _score_one(r: dict, path: Path, cfg: ReconConfig, pred_frame: str, ds_half: float
               ) -> tuple[dict[str, float], str | None]:
    """Metrics and reason of one matched shape; raises PredictionError / ReferenceUnusable."""
    eval_half = cfg.eval_half_extent
    pred = prediction_to_eval(load_prediction(path), pred_frame, ds_half, eval_half, r["center"], r["scale"])
    ref, note = reference_surface(r, ds_half, eval_half)
    rng = prediction_rng(cfg.seed, str(r["shape_id"]), "score_recon")
    vals, notes = score_pair(ref, pred, cfg, rng)
    if note:
        notes.insert(0, note)
    return vals, "; ".join(notes) or None


def score_recon(cfg: ReconConfig, dataset=None, log=None) -> tuple[pd.DataFrame, dict]:
    """Score every reference shape of ``cfg`` (``dataset`` overrides opening ``cfg.ref``).

    Returns (per-shape DataFrame, summary dict). Per-shape failures become status rows (module
    docstring); a user mistake raises UserError; anything else is a bug and raises.
    """
    cfg.validate()
    scope_from_reconstruct_json(cfg)
    if dataset is None:
        from ..store.reader import open_dataset

        dataset = open_dataset(cfg.ref)
    check_reference_mesh(dataset)
    log = log or (lambda msg: None)
    refs = _ref_rows(dataset, cfg)
    files = list_prediction_files(cfg.pred)
    match = match_recon_predictions(files, cfg.pred, refs, cfg.match)
    check_coverage(match, refs, cfg)
    ds_half = dataset_half_extent(dataset)
    pred_frame = cfg.pred_frame or dataset.frame
    names = metric_names(cfg)
    rows = []
    t_all = time.monotonic()
    for r in _iter_references(dataset, refs, cfg):
        t0 = time.monotonic()
        sid = str(r["shape_id"])
        row = {"shape_id": sid, "dataset": r.get("dataset"), "category": r.get("category"),
               "synset": r.get("synset"), "split": r.get("split"), "genus": _int_or(r.get("genus"), -1),
               "source_genus": _int_or(r.get("source_genus"), -1), "status": "ok", "reason": None}
        metrics = {k: np.nan for k in names}
        path = match.matched.get(sid)
        row["pred_file"] = None if path is None else Path(path).relative_to(cfg.pred).as_posix()
        if path is None:
            row["status"], row["reason"] = "missing", "no prediction file matches this shape"
        else:
            try:
                vals, row["reason"] = _score_one(r, Path(path), cfg, pred_frame, ds_half)
                metrics.update(vals)
            except PredictionError as e:
                row["status"], row["reason"] = e.status, e.reason
            except ReferenceUnusable as e:
                row["status"], row["reason"] = "ref_unreadable", str(e)
        row.update({names[k]: v for k, v in metrics.items()})
        row["seconds_total"] = time.monotonic() - t0
        rows.append(row)
        log(f"{sid}: {row['status']}" + (f" ({row['reason']})" if row["status"] != "ok" else ""))
        del r  # drop this reference's mesh before the next one is read
    df = pd.DataFrame(rows, columns=BASE + list(names.values()) + ["pred_file", "seconds_total"])
    summary = summarize(df, list(names.values()), cfg, match, len(files), time.monotonic() - t_all)
    return df, summary


def scope_from_reconstruct_json(cfg: ReconConfig) -> str | None:
    """Take ``splits`` / ``categories`` not given in ``cfg`` from ``<pred>/reconstruct.json`` (in place).

    Returns (and stores as ``cfg.scope_note``) a sentence saying what was taken, or None. A file that is
    not valid JSON or holds no split / categories changes nothing.
    """
    import json

    path = Path(cfg.pred) / "reconstruct.json"
    if not path.is_file() or (cfg.splits is not None and cfg.categories is not None):
        return None
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(info, dict):
        return None
    taken = []
    split = info.get("split")
    if cfg.splits is None and isinstance(split, str) and split.strip() and split != "all":
        cfg.splits = [split]
        taken.append(f"split {split!r}")
    cats = info.get("categories")
    if cfg.categories is None and isinstance(cats, list) and cats and all(isinstance(c, str) for c in cats):
        cfg.categories = list(cats)
        taken.append(f"categories {', '.join(cats)}")
    if not taken:
        return None
    cfg.scope_note = (f"{' and '.join(taken)} taken from {path} (the reconstructions' own scope; "
                      f"--split / --category override)")
    return cfg.scope_note


def check_coverage(match, refs: pd.DataFrame, cfg: ReconConfig, examples: int = 5) -> None:
    """Raise UserError when fewer than ``cfg.min_coverage`` of the selected references have a file.

    Checked before scoring (a wrongly named folder fails in seconds); the message names a few
    unmatched files and references without a file, on one line.
    """
    n = len(refs)
    if n == 0 or len(match.matched) >= cfg.min_coverage * n:
        return
    missing = [str(s) for s in refs["shape_id"] if str(s) not in match.matched]
    u = match.unmatched
    files = (", ".join(u[:examples]) + (f" (+{len(u) - examples} more)" if len(u) > examples else "")) or "none"
    refs_txt = ", ".join(missing[:examples]) + (f" (+{len(missing) - examples} more)" if len(missing) > examples
                                                else "")
    how = f"--match {cfg.match!r}" if cfg.match else "the naming rules of gem3d_bench.scoring.predictions"
    raise UserError(f"only {len(match.matched)} of {n} reference shapes ({len(match.matched) / n:.1%}) have a "
                    f"prediction file under {cfg.pred} by {how}, below --min-coverage {cfg.min_coverage:g}; "
                    f"unmatched files: {files}; references without a file: {refs_txt} "
                    f"(name files by shape_id or pass --match with a named group 'id'; "
                    f"--min-coverage 0 scores anyway)")


def _mean(s: pd.Series) -> float | None:
    v = pd.to_numeric(s, errors="coerce").dropna().to_numpy(np.float64)
    return float(v.mean()) if len(v) else None


def mean_intervals(frame: pd.DataFrame, metric_cols: list[str], n_boot: int, seed: int, group: str) -> dict:
    """{"<metric>_ci95": [low, high] or None} of the means over ``frame``'s rows (bootstrap over shapes)."""
    from ..common.seeds import derive_seed
    from ..metrics.bootstrap import bootstrap_mean_ci

    out = {}
    for m in metric_cols:
        v = pd.to_numeric(frame[m], errors="coerce").to_numpy(np.float64)
        if n_boot < 1 or not np.isfinite(v).any():
            out[f"{m}_ci95"] = None
            continue
        out[f"{m}_ci95"] = bootstrap_mean_ci(v, n_boot=n_boot, seed=derive_seed(seed, f"{group}/{m}", "bootstrap"))
    return out


def summarize(df: pd.DataFrame, metric_cols: list[str], cfg: ReconConfig, match, n_files: int,
              seconds: float) -> dict:
    """Means over ok rows (overall and per category) with bootstrap intervals, status counts, coverage,
    unmatched files."""
    ok = df[df["status"] == "ok"]
    counts = {s: int(n) for s, n in df["status"].value_counts().items()}
    per_cat = {}
    for cat, g in ok.groupby(ok["category"].fillna("(none)")):
        per_cat[str(cat)] = {"n": int(len(g)), **{m: _mean(g[m]) for m in metric_cols},
                             "intervals": mean_intervals(g, metric_cols, cfg.bootstrap, cfg.seed, str(cat))}
    return {
        "kind": "recon_summary", "method": cfg.method or Path(cfg.pred).name,
        "references": int(len(df)), "prediction_files": n_files, "counts": counts,
        "coverage": float(len(ok) / len(df)) if len(df) else 0.0,
        "means": {m: _mean(ok[m]) for m in metric_cols}, "categories": per_cat,
        "intervals": mean_intervals(ok, metric_cols, cfg.bootstrap, cfg.seed, "all"),
        "bootstrap": {"replicates": cfg.bootstrap, "level": 0.95, "kind": "percentile, over ok shapes"},
        "scope_note": cfg.scope_note,
        "unmatched_predictions": match.unmatched, "duplicate_predictions": match.duplicates,
        "not_ok": [{"shape_id": r.shape_id, "status": r.status, "reason": r.reason}
                   for r in df[df["status"] != "ok"].itertuples()],
        "seconds_total": seconds,
    }
