"""``score gen``: generated shapes of a category against a preprocessed dataset's references.

References are the dataset's ``surface_points`` (FPS of a dense surface sample) of
one category and split. Samples are meshes (sampled the same way: a dense uniform
surface sample, then FPS to the references' point count) or point clouds
(.npy / .npz / .ply without faces; larger clouds are reduced by FPS).

Frames: ``normalize="unit-cube"`` (default) puts every cloud of both sides into the
unit cube (bounding box centred, longest side 1), so generators that work in
[-1, 1]³ (GEM3D's outputs) and datasets in [-0.5, 0.5]³ are compared in one frame;
``unit-sphere`` centres at the centroid with max radius 1; ``none`` keeps both as
they are (the samples must already be in the dataset's frame).

Result: the ``gen_results`` JSON of docs/CONTRACTS.md.
"""
from __future__ import annotations

import re
import sys
import time
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..metrics.features import get_extractor
from ..metrics.features.cache import FeatureCache
from ..metrics.fid import fid, kid
from ..metrics.generative import generative_point_metrics_detailed
from ..metrics.prd import improved_precision_recall, prd

MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")
CLOUD_SUFFIXES = (".npy", ".npz", ".ply", ".xyz")
NORMALIZE_MODES = ("none", "unit-cube", "unit-sphere")
EMD_MODES = ("approx", "exact", "none")
_SYNSET_PREFIX = re.compile(r"^(\d{8})[-_]")


@dataclass
class GenConfig:
    samples: Path
    ref: Path | None
    categories: list[str]
    split: str | None = "test"
    chamfer: str = "pointflow"
    emd: str = "approx"
    features: str = "default"
    pointbert_ckpt: str | None = None
    normalize: str = "unit-cube"
    method: str | None = None
    seed: int = 0
    dense_points: int | None = None  # None: the dataset's surface stage setting, else 100k
    feature_cache: Path | None = None
    with_1nna: bool = True
    kid_subsets: int = 100
    kid_subset_size: int = 1000
    log: object = field(default=None, repr=False)


# --- categories and files ----------------------------------------------------------------------

def resolve(cat: str) -> tuple[str | None, str]:
    """(synset or None, name) for a ShapeNet name/synset, else (None, cat) for other datasets."""
    from ..datasets.synsets import resolve_category

    try:
        return resolve_category(cat)
    except ValueError:
        return None, cat


def _is_sample_file(p: Path) -> bool:
    return p.is_file() and p.suffix.lower() in set(MESH_SUFFIXES) | set(CLOUD_SUFFIXES) and not p.name.startswith(".")


def find_sample_files(root: Path, synset: str | None, name: str, *, several: bool) -> list[Path]:
    """Sample files of one category: ``root/<name or synset>/`` if present, else files of ``root``
    whose name starts with ``<synset>-``/``<name>-`` (GEM3D's ``<synset>-<seed>-<k>.ply``), else
    (one category only) every sample file of ``root``. Skeleton arrays (``*_skel*``) are ignored."""
    if not root.is_dir():
        raise ValueError(f"--samples folder does not exist: {root}")
    keys = [k for k in (name, name.replace(" ", "_"), synset) if k]
    for k in keys:
        sub = root / k
        if sub.is_dir():
            files = sorted(p for p in sub.rglob("*") if _is_sample_file(p) and "_skel" not in p.name)
            if not files:
                raise ValueError(f"no sample files in {sub}")
            return files
    files = sorted(p for p in root.iterdir() if _is_sample_file(p) and "_skel" not in p.name)
    prefixed = [p for p in files if _SYNSET_PREFIX.match(p.name)
                or any(p.name.lower().startswith(f"{k.lower()}-") or p.name.lower().startswith(f"{k.lower()}_")
                       for k in keys)]
    if prefixed:
        mine = [p for p in prefixed if any(p.name.lower().startswith(f"{k.lower()}{sep}")
                                           for k in keys for sep in "-_")]
        if not mine:
            raise ValueError(f"no sample files for category {name!r} in {root} (expected a subfolder "
                             f"{name!r}/{synset!r} or files named '{synset or name}-*')")
        return mine
    if several:
        raise ValueError(f"several categories requested but {root} has neither per-category subfolders nor "
                         f"category-prefixed file names")
    if not files:
        raise ValueError(f"no sample files (meshes or point clouds) in {root}")
    return files


def _rng_for(path: Path, seed: int) -> np.random.Generator:
    # per-file stream: a sample's points depend only on the seed and its file name, not on the order
    return np.random.default_rng([int(seed), zlib.crc32(path.name.encode())])


def _fps_to(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    from ..geometry.sampling import farthest_point_sample

    if len(points) == k:
        return points
    return points[farthest_point_sample(points, k, start=int(rng.integers(len(points))))]


def load_sample(path: Path, n_points: int, dense: int, seed: int) -> np.ndarray:
    """One generated shape → (n_points, 3) float64 (or fewer points for a small point cloud)."""
    suffix = path.suffix.lower()
    rng = _rng_for(path, seed)
    pts = None
    if suffix == ".npy":
        pts = np.load(path, allow_pickle=False)
    elif suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            key = "points" if "points" in z.files else next((k for k in z.files if z[k].ndim == 2
                                                             and z[k].shape[1] >= 3), None)
            if key is None:
                raise ValueError(f"{path}: no (N, 3) array in the .npz (keys {z.files})")
            pts = z[key]
    elif suffix == ".xyz":
        pts = np.loadtxt(path, ndmin=2)
    else:
        from ..geometry.io import MeshLoadError, load_mesh
        from ..geometry.sampling import fps_surface

        try:
            mesh = load_mesh(path)
        except MeshLoadError as e:
            if suffix == ".ply" and "no faces" in str(e):
                import trimesh

                pts = np.asarray(trimesh.load(str(path), process=False).vertices)
            else:
                raise ValueError(f"sample {path}: {e}") from None
        if pts is None:
            p, _, _, _ = fps_surface(mesh, n_points, max(dense, n_points), rng)
            return np.asarray(p, dtype=np.float64)
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] < 3 or len(pts) == 0:
        raise ValueError(f"sample {path}: expected an (N, 3) point array, got shape {pts.shape}")
    pts = np.asarray(pts[:, :3], dtype=np.float64)
    if not np.isfinite(pts).all():
        raise ValueError(f"sample {path}: contains NaN or inf")
    return _fps_to(pts, n_points, rng) if len(pts) > n_points else pts


def normalize_clouds(clouds: np.ndarray, mode: str) -> np.ndarray:
    """(B, N, 3) → the same per cloud in ``mode`` ("none", "unit-cube", "unit-sphere")."""
    if mode == "none":
        return clouds
    if mode == "unit-cube":
        lo, hi = clouds.min(axis=1, keepdims=True), clouds.max(axis=1, keepdims=True)
        ext = (hi - lo).max(axis=2, keepdims=True)
        return (clouds - (lo + hi) / 2) / np.where(ext > 0, ext, 1.0)
    if mode == "unit-sphere":
        c = clouds - clouds.mean(axis=1, keepdims=True)
        r = np.sqrt((c * c).sum(axis=2)).max(axis=1)[:, None, None]
        return c / np.where(r > 0, r, 1.0)
    raise ValueError(f"normalize must be one of {NORMALIZE_MODES}, got {mode!r}")


# --- references ---------------------------------------------------------------------------------

def load_references(ds, synset: str | None, name: str, split: str | None) -> tuple[np.ndarray, list[str]]:
    """(clouds (m, N, 3) float64, shape ids) of one category (``name == "all"``: every shape)."""
    cols = ds.columns
    if "surface_points" not in cols:
        raise ValueError(f"dataset {ds.path} has no surface_points column (run the surface stage)")
    meta_cols = [c for c in ("shape_id", "category", "synset", "split") if c in cols]
    splits = None if split in (None, "all") else [split]
    meta = ds.shapes(columns=meta_cols, splits=splits)
    if name == "all":
        cats = None
    else:
        hit = meta["category"].astype(str).str.lower() == name.lower()
        if synset is not None and "synset" in meta:
            hit |= meta["synset"].astype(str) == synset
        cats = sorted(set(meta.loc[hit, "category"].astype(str)))
        if not cats:
            have = sorted(set(meta["category"].astype(str)))
            raise ValueError(f"no references for category {name!r} (split {split!r}) in {ds.path}; "
                             f"the dataset has {have or 'no shapes in that split'}")
    df = ds.shapes(columns=["shape_id", "surface_points"], categories=cats, splits=splits)
    if len(df) == 0:
        raise ValueError(f"no references for category {name!r} (split {split!r}) in {ds.path}")
    clouds = np.stack([np.asarray(p, dtype=np.float64) for p in df["surface_points"]])
    return clouds, [str(s) for s in df["shape_id"]]


# --- scoring -------------------------------------------------------------------------------------

def _versions() -> dict:
    import scipy

    from .. import __version__

    return {"gem3d_bench": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "python": sys.version.split()[0]}


def _feature_metrics(fs: np.ndarray, fr: np.ndarray, cfg: GenConfig) -> tuple[dict, dict]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # n <= d is reported in details instead
        m = {"fid": fid(fs, fr)}
    k = kid(fs, fr, subsets=cfg.kid_subsets, subset_size=cfg.kid_subset_size, seed=cfg.seed)
    m["kid"], m["kid_std"] = k.mean, k.std
    p = prd(fs, fr, seed=cfg.seed)
    m["prd_precision"], m["prd_recall"] = p.precision, p.recall
    knn = int(min(3, len(fs) - 1, len(fr) - 1))
    ipr = improved_precision_recall(fs, fr, k=knn)
    m["ipr_precision"], m["ipr_recall"] = ipr.precision, ipr.recall
    det = {"kid_subset_size": k.subset_size, "kid_subsets": k.subsets, "prd_clusters": p.num_clusters,
           "prd_runs": p.num_runs, "ipr_k": knn,
           "fid_rank_deficient": bool(min(len(fs), len(fr)) <= fs.shape[1])}
    return m, det


def score_generation(cfg: GenConfig, dataset=None) -> dict:
    """Score every category of ``cfg``; ``dataset`` overrides opening ``cfg.ref`` (tests).

    Returns the ``gen_results`` dict. Raises ValueError for user mistakes.
    """
    log = cfg.log or (lambda msg: print(msg, file=sys.stderr))
    t_all = time.perf_counter()
    if cfg.normalize not in NORMALIZE_MODES:
        raise ValueError(f"--normalize must be one of {NORMALIZE_MODES}, got {cfg.normalize!r}")
    if cfg.emd not in EMD_MODES:
        raise ValueError(f"--emd must be one of {EMD_MODES}, got {cfg.emd!r}")
    if not cfg.categories:
        raise ValueError("no category given (--category chair[,table] or 'all')")
    if dataset is None:
        from .. import open_dataset

        if cfg.ref is None:
            raise ValueError("--ref DATASET_DIR is required")
        dataset = open_dataset(cfg.ref)
    ext_kw = {"checkpoint": cfg.pointbert_ckpt} if cfg.features == "pointbert" else {}
    extractor = get_extractor(cfg.features, **ext_kw)
    cache = FeatureCache(cfg.feature_cache) if cfg.feature_cache else None
    dense = cfg.dense_points
    if dense is None:
        dense = int(getattr(dataset, "config", {}).get("stages", {}).get("surface", {}).get("dense_points", 100_000))
    emd = None if cfg.emd == "none" else cfg.emd
    several = len(cfg.categories) > 1
    out_cats: dict = {}
    warn_list: list[str] = []

    def warn(msg: str) -> None:
        warn_list.append(msg)
        log(f"warning: {msg}")

    for cat in cfg.categories:
        t0 = time.perf_counter()
        synset, name = (None, "all") if cat == "all" else resolve(cat)
        refs, ref_ids = load_references(dataset, synset, name, cfg.split)
        if len(refs) < 2:
            raise ValueError(f"category {name!r} has {len(refs)} reference(s); at least 2 are needed")
        files = (sorted(p for p in cfg.samples.iterdir() if _is_sample_file(p) and "_skel" not in p.name)
                 if name == "all" else find_sample_files(cfg.samples, synset, name, several=several))
        npts = refs.shape[1]
        samples = [load_sample(p, npts, dense, cfg.seed) for p in files]
        counts = sorted({len(s) for s in samples})
        if len(counts) > 1 or counts[0] != npts:
            bad = [f"{p.name} ({len(s)})" for p, s in zip(files, samples) if len(s) != npts][:3]
            if emd is not None:
                raise ValueError(f"EMD needs every cloud to have the references' {npts} points; samples with "
                                 f"other counts: {', '.join(bad)} (use --emd none or resample them)")
            if len(counts) > 1:
                raise ValueError(f"samples have different point counts {counts}: {', '.join(bad)}")
        S = np.stack(samples)
        if len(S) < 2:
            raise ValueError(f"category {name!r}: {len(S)} sample(s) in {cfg.samples}; at least 2 are needed")
        if len(S) != 3 * len(refs):
            warn(f"{name}: {len(S)} samples for {len(refs)} references; the paper's protocol generates "
                 f"3x the references ({3 * len(refs)})")
        if cfg.normalize == "none":
            ratio = np.median(np.ptp(S, axis=1).max(axis=1)) / max(np.median(np.ptp(refs, axis=1).max(axis=1)), 1e-12)
            if not 0.67 < ratio < 1.5:
                warn(f"{name}: samples are {ratio:.2f}x the references' size with --normalize none; "
                     "are they in the dataset's frame?")
        S = normalize_clouds(S, cfg.normalize)
        R = normalize_clouds(refs, cfg.normalize)
        t_load = time.perf_counter() - t0
        log(f"{name}: {len(S)} samples, {len(R)} references, {npts} points")
        res = generative_point_metrics_detailed(S, R, chamfer=cfg.chamfer, emd=emd, with_1nna=cfg.with_1nna)
        t1 = time.perf_counter()
        fs = cache.extract(extractor, S) if cache else extractor.extract(S)
        fr = cache.extract(extractor, R) if cache else extractor.extract(R)
        t_feat = time.perf_counter() - t1
        t2 = time.perf_counter()
        fm, fdet = _feature_metrics(fs, fr, cfg)
        metrics = {**res.metrics, **fm}
        bad = [k for k, v in metrics.items() if not np.isfinite(v)]
        if bad:
            warn(f"{name}: non-finite metric(s) {bad}")
        out_cats[name] = {
            "synset": synset,
            "metrics": {k: float(v) for k, v in metrics.items()},
            "counts": {"samples": int(len(S)), "references": int(len(R)), "points": int(npts)},
            "details": {**{k: v for k, v in res.details.items() if k not in ("timing", "counts")}, **fdet},
            "sample_files": [str(p.relative_to(cfg.samples)) for p in files],
            "reference_ids": ref_ids,
            "timing": {"load_s": t_load, **res.details["timing"], "features_s": t_feat,
                       "feature_metrics_s": time.perf_counter() - t2},
        }
    return {
        "kind": "gen_results",
        "schema_version": 1,
        "method": cfg.method or cfg.samples.name,
        "samples": str(cfg.samples),
        "ref": str(getattr(dataset, "path", cfg.ref)),
        "split": cfg.split,
        "categories": out_cats,
        "conventions": {
            "rows": "generated samples", "columns": "references",
            "mmd": "mean over references of the distance to the closest sample",
            "cov": "share of references that are the nearest reference of some sample",
            "1nna": "leave-one-out 1-NN accuracy on samples + references; exact cross-set ties count 1/2",
            "chamfer": cfg.chamfer, "emd": cfg.emd,
            "emd_definition": "mean unsquared distance of the optimal (exact) or approximate bijection",
            "normalize": cfg.normalize, "frame": getattr(dataset, "frame", None),
            "sampling": f"meshes: FPS of a {dense}-point uniform surface sample to the references' count",
            "features": extractor.input_normalization,
        },
        "features": extractor.info(),
        "seeds": {"seed": cfg.seed, "sampling": "default_rng([seed, crc32(file name)])", "kid": cfg.seed,
                  "prd": cfg.seed},
        "timing": {"total_s": time.perf_counter() - t_all},
        "warnings": warn_list,
        "versions": _versions(),
    }
