"""``score recon``: score a method's reconstructions against a preprocessed reference dataset.

Matching prediction files to reference shapes
---------------------------------------------
Every file under ``pred`` (recursively) with a mesh suffix (ply, obj, off, stl, glb, gltf) or a
point-cloud suffix (npy, npz; a ply without faces is a point cloud too) is a candidate. A file
matches the reference shape ``shape_id`` by the first rule that applies:

1. its path relative to ``pred`` without the suffix equals ``shape_id``
   (``02691156/1a2b.ply`` ↔ ``02691156/1a2b``; ``chairs/a.obj`` ↔ ``chairs/a`` for folder datasets);
2. its stem equals ``shape_id`` with ``/`` replaced by ``_`` (GEM3D: ``<synset>_<model_id>.ply``);
3. its stem is ``<dataset>_<split>_<id>`` with ``<id>`` the shape_id (``/`` → ``_``) or the
   model id (GEM3D's ``<dataset>_<split>_<id>.ply``);
4. its stem equals the model id (the last ``/`` component of ``shape_id``), when that model id is
   unique in the reference.

A file matching no reference shape is listed as an unmatched prediction (the run goes on). When
several files match one shape, the first in sorted path order is used and the others are listed
as duplicates.

Frames and protocol
-------------------
Metrics are computed in the *evaluation frame*, by default ``sym_unit_cube`` ([-1, 1]^3), where
GEM3D Tables 2-3 (following 3DShape2VecSet) report CD (``chamfer_3ds2vs``), F1 at 0.02 and IoU on
a 256^3 grid. The reference (dataset frame, ``x_norm = (x_raw - center) * scale``) and the
prediction (``--pred-frame``: ``unit_cube``, ``sym_unit_cube`` or ``raw`` = the source mesh's
coordinates; default the dataset's frame) are scaled into it. The F-score threshold is given in
the evaluation frame (default 0.02 · half extent). Points: ``points`` uniform area-weighted
samples per surface, drawn from a generator seeded with
``derive_seed(seed, shape_id, "score_recon")`` (reference first, then prediction); point-cloud
predictions are used as given (randomly subsampled to ``points`` when larger). IoU needs both
sides to be watertight meshes (the reference is the dataset's watertight mesh when the dataset
has ``mesh_vertices``/``mesh_faces``, else its normalised source mesh, which is rarely
watertight); otherwise IoU is NaN with the reason in the ``reason`` column, as the paper does
for Thingi10K. EMD (optional) runs on farthest-point samples of 2048 points of each side.

Failure policy
--------------
A shape without a prediction (``missing``), with a prediction that cannot be read or holds
non-finite values (``unreadable``), or with an empty prediction (``empty``) becomes a row with
that ``status``, a ``reason`` and NaN metrics. Such rows are *excluded* from the means and
*counted* in the summary (``counts`` and ``coverage`` = ok / reference shapes), so a method that
skips hard shapes shows a lower coverage instead of better means.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..metrics.chamfer import nearest_neighbor
from ..metrics.fscore import fscore_from_sqdist

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".glb", ".gltf")
CLOUD_SUFFIXES = (".npy", ".npz")
FRAMES = {"unit_cube": 0.5, "sym_unit_cube": 1.0}
PRED_FRAMES = ("unit_cube", "sym_unit_cube", "raw")
BASE = ["shape_id", "dataset", "category", "synset", "split", "genus", "source_genus", "status", "reason"]
EMD_POINTS = 2048


@dataclass
class ReconConfig:
    pred: str
    ref: str
    points: int = 100_000
    eval_frame: str = "sym_unit_cube"
    pred_frame: str | None = None  # None = the dataset's frame
    fscore_threshold: float | None = None  # None = 0.02 * eval half extent
    iou_resolution: int = 256
    emd: str | None = None  # None | "approx" | "exact"
    seed: int = 0
    method: str | None = None
    categories: list[str] | None = None
    splits: list[str] | None = None

    def validate(self) -> None:
        if self.eval_frame not in FRAMES:
            raise ValueError(f"eval frame must be one of {sorted(FRAMES)}, got {self.eval_frame!r}")
        if self.pred_frame is not None and self.pred_frame not in PRED_FRAMES:
            raise ValueError(f"--pred-frame must be one of {', '.join(PRED_FRAMES)}, got {self.pred_frame!r}")
        if not isinstance(self.points, int) or self.points < 1:
            raise ValueError(f"--points must be a positive integer, got {self.points!r}")
        if self.emd not in (None, "approx", "exact"):
            raise ValueError(f"emd must be None, 'approx' or 'exact', got {self.emd!r}")
        if self.fscore_threshold is not None and not self.fscore_threshold > 0:
            raise ValueError(f"F-score threshold must be positive, got {self.fscore_threshold!r}")
        if not 1 <= int(self.iou_resolution) <= 1024:
            raise ValueError(f"IoU resolution must be in [1, 1024], got {self.iou_resolution!r}")

    @property
    def threshold(self) -> float:
        return self.fscore_threshold if self.fscore_threshold is not None else 0.02 * FRAMES[self.eval_frame]


class PredError(Exception):
    """A prediction that cannot be scored: ``status`` is 'unreadable' or 'empty'."""

    def __init__(self, status: str, reason: str):
        super().__init__(reason)
        self.status = status
        self.reason = reason


# ----------------------------------------------------------------------------------------
# matching
# ----------------------------------------------------------------------------------------
def list_predictions(pred_dir: str | Path) -> list[Path]:
    root = Path(pred_dir)
    if not root.is_dir():
        raise ValueError(f"--pred must be a folder of predictions, got {str(root)!r} (not a directory)")
    ok = MESH_SUFFIXES + CLOUD_SUFFIXES
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in ok)


def match_predictions(files: list[Path], root: str | Path, refs: pd.DataFrame
                      ) -> tuple[dict[str, Path], list[str], list[str]]:
    """Assign prediction files to reference shape_ids (rules in the module docstring).

    Returns ({shape_id: path}, unmatched relative paths, duplicate relative paths).
    """
    root = Path(root)
    by_rule: list[dict[str, str]] = [{}, {}, {}, {}]
    model_count: dict[str, int] = {}
    for sid in refs["shape_id"]:
        model_count[str(sid).rsplit("/", 1)[-1]] = model_count.get(str(sid).rsplit("/", 1)[-1], 0) + 1
    for _, r in refs.iterrows():
        sid = str(r["shape_id"])
        flat = sid.replace("/", "_")
        model = sid.rsplit("/", 1)[-1]
        by_rule[0][sid] = sid
        by_rule[1][flat] = sid
        ds, sp = r.get("dataset"), r.get("split")
        if isinstance(ds, str) and isinstance(sp, str):
            for tail in (flat, model):
                by_rule[2].setdefault(f"{ds}_{sp}_{tail}", sid)
        if model_count[model] == 1:
            by_rule[3][model] = sid
    matched: dict[str, Path] = {}
    unmatched, dups = [], []
    for p in files:
        rel = p.relative_to(root)
        rel_noext = rel.with_suffix("").as_posix()
        stem = p.stem
        sid = by_rule[0].get(rel_noext) or by_rule[1].get(stem) or by_rule[2].get(stem) or by_rule[3].get(stem)
        if sid is None:
            unmatched.append(rel.as_posix())
        elif sid in matched:
            dups.append(rel.as_posix())
        else:
            matched[sid] = p
    return matched, unmatched, dups


# ----------------------------------------------------------------------------------------
# loading predictions and references
# ----------------------------------------------------------------------------------------
@dataclass
class Surface:
    """A shape in the evaluation frame: a mesh (vertices, faces) or a point cloud (points, normals)."""

    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    points: np.ndarray | None = None
    normals: np.ndarray | None = None

    @property
    def is_mesh(self) -> bool:
        return self.faces is not None


def _load_cloud(p: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        if p.suffix.lower() == ".npy":
            a = np.load(p, allow_pickle=False)
            normals = None
        else:
            with np.load(p, allow_pickle=False) as z:
                keys = list(z.keys())
                key = next((k for k in ("points", "pointcloud", "pc", "xyz", "surface_points") if k in keys), None)
                if key is None:
                    key = next((k for k in keys if z[k].ndim == 2 and z[k].shape[-1] in (3, 6)), None)
                if key is None:
                    raise PredError("unreadable", f"npz has no (N, 3) point array (keys: {', '.join(keys)})")
                a = z[key]
                nk = next((k for k in ("normals", "normal") if k in keys), None)
                normals = z[nk] if nk else None
    except PredError:
        raise
    except Exception as e:
        raise PredError("unreadable", f"could not read {p.suffix} file: {type(e).__name__}: {e}") from None
    if a.ndim != 2 or a.shape[-1] not in (3, 6) or not np.issubdtype(a.dtype, np.number):
        raise PredError("unreadable", f"point array has shape {a.shape}, dtype {a.dtype}; expected (N, 3) or (N, 6)")
    if a.shape[-1] == 6:
        a, normals = a[:, :3], a[:, 3:]
    if len(a) == 0:
        raise PredError("empty", "point cloud has no points")
    if normals is not None and normals.shape != a.shape:
        normals = None
    return np.asarray(a, np.float64), None if normals is None else np.asarray(normals, np.float64)


def load_prediction(p: Path) -> Surface:
    """A prediction file in its own frame. Raises PredError(status, reason)."""
    if p.suffix.lower() in CLOUD_SUFFIXES:
        pts, nrm = _load_cloud(p)
        s = Surface(points=pts, normals=nrm)
    else:
        from ..geometry.io import MeshLoadError, load_mesh

        try:
            m = load_mesh(p)
            s = Surface(vertices=np.asarray(m.vertices, np.float64), faces=np.asarray(m.faces, np.int64))
        except MeshLoadError as e:
            msg = str(e)
            if "point cloud" in msg and p.suffix.lower() == ".ply":
                s = Surface(points=_ply_points(p))
            elif "empty" in msg or "no vertices" in msg:
                raise PredError("empty", msg) from None
            else:
                raise PredError("unreadable", msg) from None
    arr = s.vertices if s.is_mesh else s.points
    if not np.isfinite(arr).all():
        raise PredError("unreadable", "coordinates contain NaN or inf")
    if s.is_mesh and _area(s.vertices, s.faces) <= 0:
        raise PredError("empty", "mesh has zero surface area")
    return s


def _ply_points(p: Path) -> np.ndarray:
    import trimesh

    try:
        pc = trimesh.load(str(p), process=False)
        pts = np.asarray(pc.vertices, np.float64)
    except Exception as e:
        raise PredError("unreadable", f"could not read ply points: {type(e).__name__}: {e}") from None
    if len(pts) == 0:
        raise PredError("empty", "ply has no vertices")
    return pts


def _area(v: np.ndarray, f: np.ndarray) -> float:
    t = v[f]
    return float(np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())


def _to_frame(s: Surface, factor: float, center=None, scale=None) -> Surface:
    def tr(x):
        if x is None:
            return None
        if center is not None:
            x = (x - np.asarray(center, np.float64)) * float(scale)
        return x * factor

    return Surface(vertices=tr(s.vertices), faces=s.faces, points=tr(s.points), normals=s.normals)


def reference_surface(row: dict, ds_half: float, eval_half: float) -> tuple[Surface, str | None]:
    """The reference mesh in the evaluation frame and a note (None when it is the watertight mesh)."""
    factor = eval_half / ds_half
    v, f = row.get("mesh_vertices"), row.get("mesh_faces")
    if v is not None and f is not None and len(f):
        return Surface(vertices=np.asarray(v, np.float64) * factor, faces=np.asarray(f, np.int64)), None
    from ..geometry.io import load_mesh

    m = load_mesh(row["source_path"])
    s = Surface(vertices=np.asarray(m.vertices, np.float64), faces=np.asarray(m.faces, np.int64))
    return _to_frame(s, factor, row["center"], row["scale"]), "reference is the normalised source mesh"


def _sample(s: Surface, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
    if s.is_mesh:
        import trimesh

        from ..geometry.sampling import sample_surface

        m = trimesh.Trimesh(s.vertices, s.faces, process=False)
        pts, nrm, _ = sample_surface(m, n, rng)
        return pts, nrm
    if len(s.points) > n:
        idx = np.sort(rng.choice(len(s.points), n, replace=False))
        return s.points[idx], None if s.normals is None else s.normals[idx]
    return s.points, s.normals


# ----------------------------------------------------------------------------------------
# per-shape scoring
# ----------------------------------------------------------------------------------------
def metric_names(cfg: ReconConfig) -> dict[str, str]:
    """Internal key → result column (``name@suffix`` for non-default thresholds/resolutions)."""
    half = FRAMES[cfg.eval_frame]
    # 0.02 * half extent is the paper's threshold in any frame (F-score is scale invariant)
    sfx = "" if abs(cfg.threshold - 0.02 * half) < 1e-12 else f"@{cfg.threshold:g}"
    names = {"chamfer_3ds2vs": "chamfer_3ds2vs", "chamfer_onet_l1": "chamfer_onet_l1",
             "chamfer_pointflow": "chamfer_pointflow", "fscore": "fscore" + sfx, "precision": "precision" + sfx,
             "recall": "recall" + sfx, "iou": "iou" if cfg.iou_resolution == 256 else f"iou@{cfg.iou_resolution}",
             "normal_consistency": "normal_consistency"}
    if cfg.emd:
        names[f"emd_{cfg.emd}"] = f"emd_{cfg.emd}"
    return names


def score_pair(ref: Surface, pred: Surface, cfg: ReconConfig, rng: np.random.Generator) -> tuple[dict, list[str]]:
    """Metrics of one prediction against its reference (both in the evaluation frame)."""
    notes: list[str] = []
    rp, rn = _sample(ref, cfg.points, rng)
    pp, pn = _sample(pred, cfg.points, rng)
    d_pr, i_pr = nearest_neighbor(pp, rp)
    d_rp, i_rp = nearest_neighbor(rp, pp)
    s_pr, s_rp = np.sqrt(d_pr), np.sqrt(d_rp)
    out = {"chamfer_3ds2vs": s_pr.mean() + s_rp.mean(),
           "chamfer_onet_l1": 0.5 * (s_pr.mean() + s_rp.mean()),
           "chamfer_pointflow": d_pr.mean() + d_rp.mean()}
    out["fscore"], out["precision"], out["recall"] = fscore_from_sqdist(d_pr, d_rp, cfg.threshold)
    if pn is not None and rn is not None:
        a = np.abs((pn * rn[i_pr]).sum(1)).mean()
        b = np.abs((rn * pn[i_rp]).sum(1)).mean()
        out["normal_consistency"] = 0.5 * (a + b)
    else:
        out["normal_consistency"] = np.nan
        notes.append("normal consistency n/a: prediction has no normals")
    out["iou"] = np.nan
    if ref.is_mesh and pred.is_mesh:
        from ..metrics.occupancy import frame_bounds, volume_iou

        try:
            out["iou"] = volume_iou((pred.vertices, pred.faces), (ref.vertices, ref.faces),
                                    resolution=cfg.iou_resolution, bounds=frame_bounds(FRAMES[cfg.eval_frame]))
        except ValueError as e:
            who = "prediction" if "mesh_a" in str(e) else "reference"
            notes.append(f"iou n/a: {who} mesh is not watertight" if "watertight" in str(e)
                         else f"iou n/a: {e}")
    else:
        notes.append("iou n/a: prediction is a point cloud")
    if cfg.emd:
        from ..geometry.sampling import farthest_point_sample
        from ..metrics.emd import emd_approx_pair, emd_exact_pair

        k = min(EMD_POINTS, len(pp), len(rp))
        a = pp[farthest_point_sample(pp, k, start=int(rng.integers(len(pp))))]
        b = rp[farthest_point_sample(rp, k, start=int(rng.integers(len(rp))))]
        out[f"emd_{cfg.emd}"] = emd_approx_pair(a, b) if cfg.emd == "approx" else emd_exact_pair(a, b)
    return {k: float(v) for k, v in out.items()}, notes


def _ref_rows(dataset, cfg: ReconConfig) -> pd.DataFrame:
    want = ["shape_id", "dataset", "category", "synset", "split", "genus", "source_genus", "source_path",
            "center", "scale", "mesh_vertices", "mesh_faces"]
    have = [c for c in want if c in dataset.columns]
    df = dataset.shapes(columns=have, categories=cfg.categories, splits=cfg.splits)
    for c in want:
        if c not in df.columns:
            df[c] = None
    return df


def score_recon(cfg: ReconConfig, dataset=None, log=None) -> tuple[pd.DataFrame, dict]:
    """Score every reference shape; returns (per-shape DataFrame, summary dict). Never raises per shape."""
    from ..pipelines.stage import derive_seed

    cfg.validate()
    if dataset is None:
        from .. import open_dataset

        dataset = open_dataset(cfg.ref)
    log = log or (lambda msg: None)
    refs = _ref_rows(dataset, cfg)
    files = list_predictions(cfg.pred)
    matched, unmatched, dups = match_predictions(files, cfg.pred, refs)
    ds_half = float(getattr(dataset, "frame_half_extent", FRAMES.get(dataset.frame, 0.5)))
    eval_half = FRAMES[cfg.eval_frame]
    pred_frame = cfg.pred_frame or dataset.frame
    names = metric_names(cfg)
    rows = []
    t_all = time.monotonic()
    for r in refs.to_dict("records"):
        t0 = time.monotonic()
        sid = str(r["shape_id"])
        genus = r.get("genus")
        row = {"shape_id": sid, "dataset": r.get("dataset"), "category": r.get("category"),
               "synset": r.get("synset"), "split": r.get("split"),
               "genus": _int_or(genus, -1),
               "source_genus": _int_or(r.get("source_genus"), -1),
               "status": "ok", "reason": None}
        metrics = {k: np.nan for k in names}
        path = matched.get(sid)
        row["pred_file"] = None if path is None else Path(path).relative_to(cfg.pred).as_posix()
        if path is None:
            row["status"], row["reason"] = "missing", "no prediction file matches this shape"
        else:
            try:
                pred = load_prediction(Path(path))
                if pred_frame == "raw":
                    pred = _to_frame(pred, eval_half / ds_half, r["center"], r["scale"])
                else:
                    pred = _to_frame(pred, eval_half / FRAMES[pred_frame])
                ref, note = reference_surface(r, ds_half, eval_half)
                rng = np.random.default_rng(derive_seed(cfg.seed, sid, "score_recon"))
                vals, notes = score_pair(ref, pred, cfg, rng)
                metrics.update(vals)
                if note:
                    notes.insert(0, note)
                row["reason"] = "; ".join(notes) or None
            except PredError as e:
                row["status"], row["reason"] = e.status, e.reason
            except Exception as e:  # a reference that cannot be loaded, or a bug: record, keep going
                row["status"], row["reason"] = "unreadable", f"{type(e).__name__}: {e}"
        row.update({names[k]: v for k, v in metrics.items()})
        row["seconds"] = time.monotonic() - t0
        rows.append(row)
        log(f"{sid}: {row['status']}" + (f" ({row['reason']})" if row["status"] != "ok" else ""))
    cols = BASE + list(names.values()) + ["pred_file", "seconds"]
    df = pd.DataFrame(rows, columns=cols)
    summary = summarize(df, list(names.values()), cfg, unmatched, dups, len(files), time.monotonic() - t_all)
    return df, summary


def summarize(df: pd.DataFrame, metric_cols: list[str], cfg: ReconConfig, unmatched: list[str],
              dups: list[str], n_files: int, seconds: float) -> dict:
    ok = df[df["status"] == "ok"]
    counts = {s: int(n) for s, n in df["status"].value_counts().items()}
    per_cat = {}
    for cat, g in ok.groupby(ok["category"].fillna("(none)")):
        per_cat[str(cat)] = {"n": int(len(g)), **{m: _mean(g[m]) for m in metric_cols}}
    return {
        "kind": "recon_summary", "method": cfg.method or Path(cfg.pred).name,
        "references": int(len(df)), "prediction_files": n_files, "counts": counts,
        "coverage": float(len(ok) / len(df)) if len(df) else 0.0,
        "means": {m: _mean(ok[m]) for m in metric_cols}, "categories": per_cat,
        "unmatched_predictions": unmatched, "duplicate_predictions": dups,
        "not_ok": [{"shape_id": r.shape_id, "status": r.status, "reason": r.reason}
                   for r in df[df["status"] != "ok"].itertuples()],
        "seconds": seconds,
    }


def _int_or(v, default: int) -> int:
    try:
        return default if v is None or pd.isna(v) else int(v)
    except (TypeError, ValueError):
        return default


def _mean(s: pd.Series) -> float | None:
    v = pd.to_numeric(s, errors="coerce").dropna()
    return float(v.mean()) if len(v) else None


def metadata(cfg: ReconConfig, summary: dict) -> dict[str, Any]:
    import numba
    import scipy

    from .. import __version__

    half = FRAMES[cfg.eval_frame]
    return {
        "method": summary["method"], "pred": str(cfg.pred), "ref": str(cfg.ref),
        "eval_frame": cfg.eval_frame, "eval_half_extent": half, "pred_frame": cfg.pred_frame,
        "conventions": {"chamfer_3ds2vs": "mean min|x-y| + mean min|y-x| (unsquared, summed)",
                        "chamfer_onet_l1": "half of chamfer_3ds2vs", "chamfer_pointflow": "squared, summed means",
                        "fscore": "strict d < threshold, x = prediction", "emd": cfg.emd and
                        f"{cfg.emd}, FPS-{EMD_POINTS}, mean per point"},
        "thresholds": {"fscore": cfg.threshold}, "iou": {"resolution": cfg.iou_resolution,
                                                         "bounds_half_extent": half * 1.05},
        "points": cfg.points, "seed": cfg.seed, "failure_policy": "non-ok rows excluded from means, counted",
        "counts": summary["counts"], "config": asdict(cfg),
        "versions": {"gem3d_bench": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
                     "numba": numba.__version__, "pandas": pd.__version__},
    }


def write_results(df: pd.DataFrame, out: str | Path, meta: dict) -> Path:
    """Parquet with key-value metadata (CONTRACTS.md); ``.csv`` writes CSV plus ``<out>.meta.json``."""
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
    md[b"gem3d_bench.kind"] = b"recon_results"
    md[b"gem3d_bench.meta"] = json.dumps(meta, default=str).encode()
    table = table.replace_schema_metadata(md)
    tmp = out.with_name(out.name + ".tmp")
    pq.write_table(table, tmp)
    tmp.replace(out)
    return out
