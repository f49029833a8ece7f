"""``score gen``: generated shapes of a category against a preprocessed dataset's references.

References are the dataset's ``surface_points`` (FPS of a dense surface sample) of one category and
split. Samples are found by the naming rules of :mod:`gem3d_bench.scoring.predictions` and loaded by its
:func:`~gem3d_bench.scoring.predictions.load_prediction`: meshes are sampled the same way as the
references (a dense uniform surface sample, then FPS to the references' point count); point clouds
(.npy / .npz / .xyz / .ply without faces) are reduced by FPS when larger.

Frames: ``normalize="unit_cube"`` (default) puts every cloud of both sides into the unit cube
(bounding box centred, longest side 1), so generators that work in [-1, 1]³ (GEM3D's outputs) and
datasets in [-0.5, 0.5]³ are compared in one frame; ``unit_sphere`` centres at the centroid with max
radius 1; ``none`` keeps both as they are (the samples must already be in the dataset's frame).

``device`` (``auto | cpu | cuda | cuda:I``, :mod:`gem3d_bench.common.device`) moves the pairwise Chamfer
matrices there (float64 brute force; None, the default, keeps the CPU kernels); EMD always runs on the CPU
kernels. Settings: :class:`~gem3d_bench.scoring.config.GenConfig`.

Points: ``points`` per cloud (None: the references' count); references with more points are reduced to it
(``sampling``: ``fps`` from a seeded start, or ``uniform``: a seeded random subset), meshes are sampled to it
(``fps``: FPS of a dense uniform sample; ``uniform``: that many uniform samples). ``sym_unit_cube`` normalises
each cloud into [-1, 1]³ (bounding box centred, longest side 2; LION's protocol).

Trust (docs/PROTOCOLS.md): ``protocol`` records the preset and every resolved setting; every metric has a
percentile bootstrap 95% interval (``intervals["<key>_ci95"]``, ``bootstrap`` replicates; samples and
references resampled independently, see :mod:`gem3d_bench.metrics.bootstrap`); EMD intervals need full matrices
(``emd_search="brute"``), PRD has none (ten k-means runs per replicate). 1-NNA is reported with its distance
from 50% (``details.1nna_*_from_50``, percentage points) and a warning when its interval lies below 50%
(an evaluation artefact, not a better-than-perfect model). ``reference_floor`` scores a second split of the
references against the first with the same settings (``reference_floor`` entry). The reference clouds are
fingerprinted (``reference_fingerprint``: SHA-256 of the float64 little-endian point array and its shape).

Result: the ``gen_results`` JSON of docs/CONTRACTS.md (``schema_version`` :data:`GEN_SCHEMA_VERSION`).
"""
from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..metrics.features import get_extractor
from ..metrics.features.cache import FeatureCache
from ..metrics.fid import fid, kid
from ..metrics.generative import generative_point_metrics_detailed
from ..metrics.prd import improved_precision_recall, prd
from .config import GenConfig
from .predictions import PredictionError, find_gen_samples, load_prediction, prediction_rng
from .protocols import GEN_KEYS, protocol_record

GEN_SCHEMA_VERSION = 2  # 2: timing keys named seconds_<what>, normalize spelled unit_cube / unit_sphere


# --- categories and files ----------------------------------------------------------------------

def resolve(cat: str) -> tuple[str | None, str]:
    """(synset or None, name) for a ShapeNet name/synset, else (None, cat) for other datasets."""
    from ..datasets.synsets import resolve_category

    try:
        return resolve_category(cat)
    except ValueError:  # not a ShapeNet category: a folder/Thingi10K category name
        return None, cat


def load_sample(path: Path, n_points: int, dense: int, seed: int, sampling: str = "fps") -> np.ndarray:
    """One generated shape → (n_points, 3) float64 (or fewer points for a small point cloud).

    sampling : "fps" (FPS of a ``dense``-point uniform surface sample; clouds by FPS) or "uniform"
    (``n_points`` uniform surface samples; clouds by a random subset).

    Raises UserError naming the file when it cannot be used (set metrics need every sample).
    """

    try:
        pred = load_prediction(path)
    except PredictionError as e:
        raise UserError(f"sample {path}: {e.reason}") from None
    rng = prediction_rng(seed, path.name, "score_gen")
    if pred.is_mesh:
        import trimesh

        from ..geometry.sampling import fps_surface, sample_surface

        mesh = trimesh.Trimesh(pred.vertices, pred.faces, process=False)
        if sampling == "uniform":
            return np.asarray(sample_surface(mesh, n_points, rng)[0], dtype=np.float64)
        p, _, _, _ = fps_surface(mesh, n_points, max(dense, n_points), rng)
        return np.asarray(p, dtype=np.float64)
    return reduce_cloud(pred.points, n_points, rng, sampling)


def reduce_cloud(pts: np.ndarray, n_points: int, rng: np.random.Generator, sampling: str) -> np.ndarray:
    """pts : (N, 3) float64 → (min(N, n_points), 3): FPS from a random start, or a random subset."""
    from ..geometry.sampling import farthest_point_sample

    if len(pts) <= n_points:
        return pts
    if sampling == "uniform":
        return pts[np.sort(rng.choice(len(pts), n_points, replace=False))]
    return pts[farthest_point_sample(pts, n_points, start=int(rng.integers(len(pts))))]


def fingerprint(clouds: np.ndarray) -> dict:
    """{"sha256": hex, "shape": [m, N, 3]} of a reference set (float64 little-endian, C order)."""
    import hashlib

    a = np.ascontiguousarray(clouds, dtype="<f8")
    h = hashlib.sha256(str(list(a.shape)).encode())
    h.update(a.tobytes())
    return {"sha256": h.hexdigest(), "shape": list(a.shape), "dtype": "float64 little-endian"}


def normalize_clouds(clouds: np.ndarray, mode: str) -> np.ndarray:
    """clouds : (B, N, 3) float64 → the same, each cloud put into ``mode`` ("none", "unit_cube", "unit_sphere")."""
    if mode == "none":
        return clouds
    if mode == "unit_cube":
        lo, hi = clouds.min(axis=1, keepdims=True), clouds.max(axis=1, keepdims=True)
        ext = (hi - lo).max(axis=2, keepdims=True)
        return (clouds - (lo + hi) / 2) / np.where(ext > 0, ext, 1.0)
    if mode == "sym_unit_cube":  # [-1, 1]^3: the unit cube scaled by 2
        return 2.0 * normalize_clouds(clouds, "unit_cube")
    if mode == "unit_sphere":
        c = clouds - clouds.mean(axis=1, keepdims=True)
        r = np.sqrt((c * c).sum(axis=2)).max(axis=1)[:, None, None]
        return c / np.where(r > 0, r, 1.0)
    raise AssertionError(mode)  # GenConfig.validate admits only the modes above


# --- references ---------------------------------------------------------------------------------

def load_references(ds, synset: str | None, name: str, split: str | None) -> tuple[np.ndarray, list[str]]:
    """(clouds (m, N, 3) float64, shape ids) of one category (``name == "all"``: every shape)."""
    cols = ds.columns
    if "surface_points" not in cols:
        raise UserError(f"dataset {ds.path} has no surface_points column (run the surface stage)")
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
            raise UserError(f"no references for category {name!r} (split {split!r}) in {ds.path}; "
                             f"the dataset has {have or 'no shapes in that split'}")
    df = ds.shapes(columns=["shape_id", "surface_points"], categories=cats, splits=splits)
    if len(df) == 0:
        raise UserError(f"no references for category {name!r} (split {split!r}) in {ds.path}")
    clouds = np.stack([np.asarray(p, dtype=np.float64) for p in df["surface_points"]])
    return clouds, [str(s) for s in df["shape_id"]]


# --- scoring -------------------------------------------------------------------------------------

def _versions() -> dict:
    import scipy
    import sklearn

    from ..common.version import __version__

    return {"gem3d_bench": __version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "scikit_learn": sklearn.__version__, "python": sys.version.split()[0]}


def _feature_metrics(fs: np.ndarray, fr: np.ndarray, cfg: GenConfig) -> tuple[dict, dict, list[str]]:
    """FID, KID, PRD, improved P&R → (metrics, details, notes for the result's warnings)."""
    with warnings.catch_warnings():
        # FID's n <= d is reported in details; KID's and PRD's size warnings are their results' notes,
        # which go to the result's warnings below
        warnings.simplefilter("ignore", RuntimeWarning)
        m = {"fid": fid(fs, fr)}
        # fid validated the features: a ValueError below is the size refusal the user asked for
        try:
            k = kid(fs, fr, subsets=cfg.kid_subsets, subset_size=cfg.kid_subset_size, seed=cfg.seed,
                    strict=cfg.kid_strict)
        except ValueError as e:
            raise UserError(f"--kid-strict: {e}") from None
        try:
            p = prd(fs, fr, seed=cfg.seed, enforce_balance=cfg.prd_enforce_balance)
        except ValueError as e:
            raise UserError(f"--prd-enforce-balance: {e}") from None
    m["kid"], m["kid_std"] = k.mean, k.std
    m["prd_precision"], m["prd_recall"] = p.precision, p.recall
    knn = int(min(3, len(fs) - 1, len(fr) - 1))
    ipr = improved_precision_recall(fs, fr, k=knn)
    m["ipr_precision"], m["ipr_recall"] = ipr.precision, ipr.recall
    det = {"kid_subset_size": k.subset_size, "kid_subset_size_requested": k.subset_size_requested,
           "kid_subsets": k.subsets, "kid_note": k.note,
           "prd_clusters": p.num_clusters, "prd_runs": p.num_runs, "prd_clustering": p.clustering,
           "prd_note": p.note, "ipr_k": knn,
           "fid_rank_deficient": bool(min(len(fs), len(fr)) <= fs.shape[1])}
    return m, det, [n for n in (k.note, p.note) if n]


def _reduce_refs(refs: np.ndarray, ids: list[str], npts: int, cfg: GenConfig, what: str) -> np.ndarray:
    """(m, N, 3) references → (m, npts, 3) by ``cfg.sampling`` (seeded per shape id); UserError when N < npts."""
    if refs.shape[1] == npts:
        return refs
    if refs.shape[1] < npts:
        raise UserError(f"--points {npts}: the {what} have only {refs.shape[1]} points per cloud (surface_points "
                        f"of the dataset); use --points {refs.shape[1]} or re-run the surface stage with more")
    return np.stack([reduce_cloud(c, npts, prediction_rng(cfg.seed, sid, "score_gen_reference"), cfg.sampling)
                     for c, sid in zip(refs, ids)])


def _kid_boot_subsets(cfg: GenConfig) -> int:
    """KID subsets per bootstrap replicate: a tenth of --kid-subsets (the replicates average the rest)."""
    return max(1, cfg.kid_subsets // 10)


def _features(extractor, cache, clouds: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(features (n, d) float64, class probabilities (n, C) float64 or None) of one set."""
    if hasattr(extractor, "extract_with_probabilities"):
        return extractor.extract_with_probabilities(clouds)
    return (cache.extract(extractor, clouds) if cache else extractor.extract(clouds)), None


def _intervals(res, fs: np.ndarray, fr: np.ndarray, probs: np.ndarray | None, cfg: GenConfig, name: str
               ) -> dict:
    """{"<metric>_ci95": [lo, hi] or None} of one category (module docstring)."""
    from ..common.seeds import derive_seed
    from ..metrics.bootstrap import bootstrap_statistic, set_metric_cis, two_sample_cis
    from ..metrics.fid import fid_gram, inception_score

    out: dict = {}
    if cfg.bootstrap < 1:
        return out
    n = cfg.bootstrap
    for key, mats in res.matrices.items():
        out.update(set_metric_cis(mats["sr"], mats.get("ss"), mats.get("rr"), suffix=key, n_boot=n,
                                  seed=derive_seed(cfg.seed, f"{name}/{key}", "bootstrap")))
    sub = _kid_boot_subsets(cfg)
    kseed = derive_seed(cfg.seed, f"{name}/kid", "bootstrap")

    def kid_mean(a, b):
        return kid(a, b, subsets=sub, subset_size=cfg.kid_subset_size, seed=kseed).mean

    def ipr(a, b):
        r = improved_precision_recall(a, b, k=int(min(3, len(a) - 1, len(b) - 1)))
        return {"ipr_precision": r.precision, "ipr_recall": r.recall}

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out.update(two_sample_cis(fs, fr, {"fid": fid_gram, "kid": kid_mean, "ipr": ipr}, n_boot=n,
                                  seed=derive_seed(cfg.seed, f"{name}/features", "bootstrap")))
    if probs is not None:
        out["pis_ci95"] = bootstrap_statistic(lambda idx: inception_score(probs[idx]), len(probs), n_boot=n,
                                              seed=derive_seed(cfg.seed, f"{name}/pis", "bootstrap"))
    return out


def _set_scores(S: np.ndarray, R: np.ndarray, cfg: GenConfig, name: str, executor: str, ray_address,
                extractor, cache, warn) -> dict:
    """Every set metric of samples S (n, N, 3) against references R (m, N, 3), with intervals."""
    emd = None if cfg.emd == "none" else cfg.emd
    if executor == "ray":
        from .ray_pairwise import ray_generative_point_metrics

        res = ray_generative_point_metrics(S, R, chamfer=cfg.chamfer, emd=emd, with_1nna=cfg.with_1nna,
                                           address=ray_address, emd_order=cfg.emd_order)
    else:
        res = generative_point_metrics_detailed(S, R, chamfer=cfg.chamfer, emd=emd, with_1nna=cfg.with_1nna,
                                                device=cfg.device, emd_order=cfg.emd_order,
                                                emd_search=cfg.emd_search, keep_matrices=cfg.bootstrap > 0)
    t1 = time.perf_counter()
    fs, ps = _features(extractor, cache, S)
    fr, _ = _features(extractor, cache, R)
    t_feat = time.perf_counter() - t1
    t2 = time.perf_counter()
    fm, fdet, notes = _feature_metrics(fs, fr, cfg)
    if ps is not None:
        from ..metrics.fid import inception_score

        fm["pis"] = inception_score(ps)
    for n in notes:
        warn(f"{name}: {n}")
    metrics = {k: float(v) for k, v in {**res.metrics, **fm}.items()}
    bad = [k for k, v in metrics.items() if not np.isfinite(v)]
    if bad:
        warn(f"{name}: non-finite metric(s) {bad}")
    found = _intervals(res, fs, fr, ps, cfg, name)
    intervals = {f"{k}_ci95": found.get(f"{k}_ci95") for k in metrics if k != "kid_std"}
    details = {**{k: v for k, v in res.details.items() if k not in ("timing", "counts")}, **fdet}
    if cfg.bootstrap > 0 and emd is not None and "emd" not in res.matrices:
        details["emd_ci_note"] = "EMD intervals need full matrices: --emd-search brute"
    for key in ("1nna_cd", "1nna_emd"):
        if key not in metrics:
            continue
        v, ci = metrics[key], intervals.get(f"{key}_ci95")
        details[f"{key}_from_50"] = (v - 0.5) * 100.0  # percentage points; 0 is the ideal
        if ci is not None and np.isfinite(ci[1]) and ci[1] < 0.5:
            warn(f"{name}: {key} = {v * 100:.1f}% is below 50% beyond its 95% interval [{ci[0] * 100:.1f}, "
                 f"{ci[1] * 100:.1f}]: an evaluation artefact (duplicated or near-identical shapes, samples taken "
                 f"from the reference set, or unequal normalisation), not a better-than-perfect model")
    return {"metrics": metrics, "intervals": intervals, "details": details,
            "timing": {**res.details["timing"], "seconds_features": t_feat,
                       "seconds_feature_metrics": time.perf_counter() - t2}}


def _floor(dataset, synset, name: str, R: np.ndarray, npts: int, cfg: GenConfig, executor, ray_address,
           extractor, cache, warn, log) -> dict:
    """The ``reference_floor`` entry: split ``cfg.reference_floor`` scored as samples against R."""
    F, ids = load_references(dataset, synset, name, cfg.reference_floor)
    if len(F) < 2:
        raise UserError(f"--reference-floor {cfg.reference_floor!r}: category {name!r} has {len(F)} shape(s) "
                        f"in that split; at least 2 are needed")
    F = _reduce_refs(F, ids, npts, cfg, f"{cfg.reference_floor} references")
    fp = fingerprint(F)
    F = normalize_clouds(F, cfg.normalize)
    log(f"{name}: reference floor: {len(F)} {cfg.reference_floor} shapes against {len(R)} references")
    sc = _set_scores(F, R, cfg, f"{name} (reference floor {cfg.reference_floor})", executor, ray_address,
                     extractor, cache, warn)
    return {"split": cfg.reference_floor, "metrics": sc["metrics"], "intervals": sc["intervals"],
            "counts": {"samples": int(len(F)), "references": int(len(R)), "points": int(npts)},
            "details": sc["details"], "reference_ids": ids, "fingerprint": fp, "timing": sc["timing"]}


def score_generation(cfg: GenConfig, dataset=None, *, executor: str = "local", ray_address: str | None = None) -> dict:
    """Score every category of ``cfg``; ``dataset`` overrides opening ``cfg.ref`` (tests).

    executor : "local" (this machine) or "ray" (the pairwise CD/EMD matrices as tiles of Ray tasks on the
        cluster at ``ray_address``, see :mod:`.ray_pairwise`; the metrics equal the local run's)

    Returns the ``gen_results`` dict. Raises UserError for user mistakes.
    """
    cfg.validate()
    if executor not in ("local", "ray"):
        raise UserError(f"--executor must be one of local, ray, got {executor!r}")
    if executor == "ray" and cfg.device not in (None, "cpu"):
        raise UserError(f"--executor ray runs the matrices on the cluster's CPUs; drop --device {cfg.device}")
    if ray_address is not None and executor != "ray":
        raise UserError("--ray-address needs --executor ray")
    if executor == "ray":
        from ..pipelines.ray_backend import ray_module

        ray_module()  # UserError naming the install command, before any work
    log = cfg.log or (lambda msg: print(msg, file=sys.stderr))
    t_all = time.perf_counter()
    if dataset is None:
        from ..store.reader import open_dataset

        if cfg.ref is None:
            raise UserError("--ref DATASET_DIR is required")
        dataset = open_dataset(cfg.ref)
    ext_kw = {"checkpoint": cfg.pointbert_ckpt} if cfg.features == "pointbert" else {}
    if cfg.features == "pointe":
        ext_kw = {"checkpoint": cfg.pointe_ckpt}
    try:
        extractor = get_extractor(cfg.features, **ext_kw)
    except ValueError as e:  # a missing / unreadable / wrongly laid-out checkpoint: the user's file
        raise UserError(str(e)) from None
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
            raise UserError(f"category {name!r} has {len(refs)} reference(s); at least 2 are needed")
        npts = cfg.points or refs.shape[1]
        refs = _reduce_refs(refs, ref_ids, npts, cfg, "references")
        files = find_gen_samples(cfg.samples, synset, name, several=several)
        samples = [load_sample(p, npts, dense, cfg.seed, cfg.sampling) for p in files]
        counts = sorted({len(s) for s in samples})
        if len(counts) > 1 or counts[0] != npts:
            bad = [f"{p.name} ({len(s)})" for p, s in zip(files, samples) if len(s) != npts][:3]
            if emd is not None:
                raise UserError(f"EMD needs every cloud to have the references' {npts} points; samples with "
                                 f"other counts: {', '.join(bad)} (use --emd none or resample them)")
            if len(counts) > 1:
                raise UserError(f"samples have different point counts {counts}: {', '.join(bad)}")
        S = np.stack(samples)
        if len(S) < 2:
            raise UserError(f"category {name!r}: {len(S)} sample(s) in {cfg.samples}; at least 2 are needed")
        if len(S) != 3 * len(refs):
            warn(f"{name}: {len(S)} samples for {len(refs)} references; the paper's protocol generates "
                 f"3x the references ({3 * len(refs)})")
        if cfg.normalize == "none":
            ratio = np.median(np.ptp(S, axis=1).max(axis=1)) / max(np.median(np.ptp(refs, axis=1).max(axis=1)), 1e-12)
            if not 0.67 < ratio < 1.5:
                warn(f"{name}: samples are {ratio:.2f}x the references' size with --normalize none; "
                     "are they in the dataset's frame?")
        print_fp = fingerprint(refs)
        S = normalize_clouds(S, cfg.normalize)
        R = normalize_clouds(refs, cfg.normalize)
        t_load = time.perf_counter() - t0
        log(f"{name}: {len(S)} samples, {len(R)} references, {npts} points")
        sc = _set_scores(S, R, cfg, name, executor, ray_address, extractor, cache, warn)
        entry = {
            "synset": synset,
            "metrics": sc["metrics"],
            "intervals": sc["intervals"],
            "counts": {"samples": int(len(S)), "references": int(len(R)), "points": int(npts)},
            "details": sc["details"],
            "sample_files": [str(p.relative_to(cfg.samples)) for p in files],
            "reference_ids": ref_ids,
            "reference_fingerprint": print_fp,
            "timing": {"seconds_load": t_load, **sc["timing"]},
        }
        if cfg.reference_floor is not None:
            entry["reference_floor"] = _floor(dataset, synset, name, R, npts, cfg, executor, ray_address, extractor,
                                              cache, warn, log)
        out_cats[name] = entry
    return {
        "kind": "gen_results",
        "schema_version": GEN_SCHEMA_VERSION,
        "method": cfg.method or cfg.samples.name,
        "samples": str(cfg.samples),
        "ref": str(getattr(dataset, "path", cfg.ref)),
        "split": cfg.split,
        "protocol": protocol_record(cfg, cfg.protocol_overrides, GEN_KEYS),
        "bootstrap": {"replicates": cfg.bootstrap, "level": 0.95,
                      "kind": "percentile; samples and references resampled independently",
                      "seed": "derive_seed(seed, '<category>/<group>', 'bootstrap')",
                      "kid_subsets_per_replicate": _kid_boot_subsets(cfg),
                      "not_bootstrapped": ["prd_precision", "prd_recall"]},
        "categories": out_cats,
        "conventions": {
            "rows": "generated samples", "columns": "references",
            "mmd": "mean over references of the distance to the closest sample",
            "cov": "share of references that are the nearest reference of some sample",
            "1nna": "leave-one-out 1-NN accuracy on samples + references; exact cross-set ties count 1/2",
            "chamfer": cfg.chamfer, "emd": cfg.emd, "emd_order": cfg.emd_order,
            "emd_definition": "mean unsquared distance of the optimal (exact) or approximate bijection",
            "normalize": cfg.normalize, "frame": getattr(dataset, "frame", None),
            "sampling": (f"meshes: FPS of a {dense}-point uniform surface sample to {cfg.points or 'the references'} "
                         f"points" if cfg.sampling == "fps" else
                         "meshes: uniform surface samples; clouds: a random subset"),
            "points": cfg.points,
            "features": extractor.input_normalization,
        },
        "features": extractor.info(),
        "seeds": {"seed": cfg.seed, "sampling": "default_rng(derive_seed(seed, file name, 'score_gen'))",
                  "kid": cfg.seed,
                  "prd": cfg.seed},
        "device": cfg.device or "cpu",
        "timing": {"seconds_total": time.perf_counter() - t_all},
        "warnings": warn_list,
        "versions": _versions(),
        "config": cfg.as_dict(),
    }
