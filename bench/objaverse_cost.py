"""Per-object preprocessing cost of Objaverse GLBs, with ShapeNet fixtures as the same-run baseline (issue #25).

Usage: .venv/bin/python bench/objaverse_cost.py [--baseline N] [--stages load,normalize,...] [--json FILE]

Builds an Objaverse 1.0 layout (``glbs/000-000/<uid>.glb``) in a temporary folder from the shared objects
(copied at run time, never into the repository), then preprocesses it and the first N ShapeNet fixtures
with the inline executor in this process, with the workers' thread settings (THREAD_ENV). It prints, per
set: input bytes and faces per object, CPU seconds per object (``time.process_time`` around the whole run,
divided by the shapes), the stored bytes per shape (the ``shapes/`` Parquet files), the mean wall seconds
per stage from the ``seconds_<stage>`` columns, and the glTF loader alone (best of 5, CPU). Ratios are
Objaverse / ShapeNet from this one run: the machine is shared, absolute seconds are upper bounds.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from gem3d_bench.pipelines.executors import THREAD_ENV  # noqa: E402

os.environ.update(THREAD_ENV)

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

SHARED = Path(os.environ.get("GEM3D_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data"


def _run(kind: str, root: Path, out: Path, stages, extra: dict) -> dict:
    from gem3d_bench.pipelines.runner import run_preprocess
    from gem3d_bench.store.reader import open_dataset

    cfg = {"dataset": {"kind": kind, "root": str(root), **extra}, "runner": {"executor": "inline", "progress": False}}
    if stages:
        cfg["stages"] = stages
    t0 = time.process_time()
    w0 = time.perf_counter()
    summary = run_preprocess(cfg, out, log=lambda m: None)
    cpu = time.process_time() - t0
    wall = time.perf_counter() - w0
    ds = open_dataset(out)
    n = len(ds)
    df = ds.shapes(columns=[c for c in ds.columns if c.startswith("seconds_")] + ["source_path", "input_num_faces"])
    stored = sum(f.stat().st_size for f in (out / "shapes").glob("*.parquet"))
    inputs = [Path(p).stat().st_size for p in df["source_path"]]
    return {"shapes": n, "failed": summary.failed, "cpu_s_per_shape": cpu / max(n + summary.failed, 1),
            "wall_s_per_shape": wall / max(n + summary.failed, 1), "stored_bytes_per_shape": stored / max(n, 1),
            "input_bytes_mean": float(np.mean(inputs)), "input_bytes_max": int(max(inputs)),
            "input_faces_mean": float(df["input_num_faces"].mean()),
            "input_faces_max": int(df["input_num_faces"].max()),
            "seconds_by_stage_mean": {c[8:]: float(df[c].astype(np.float64).mean()) for c in df.columns
                                      if c.startswith("seconds_")}}


def _load_only(paths) -> float:
    from gem3d_bench.geometry.io import load_mesh

    per = []
    for p in paths:
        best = np.inf
        for _ in range(5):
            t = time.process_time()
            load_mesh(p)
            best = min(best, time.process_time() - t)
        per.append(best)
    return float(np.mean(per))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=int, default=5, help="ShapeNet fixtures in the baseline set")
    ap.add_argument("--stages", default=None, help="comma list (default: every default stage)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    src = SHARED / "gltf/objaverse-v1"
    glbs = sorted(src.glob("*.glb"))
    if not glbs:
        sys.exit(f"no Objaverse objects in {src}")
    stages = a.stages.split(",") if a.stages else None
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = tmp / "objaverse"
        (root / "glbs/000-000").mkdir(parents=True)
        for g in glbs:
            shutil.copy(g, root / "glbs/000-000" / g.name)
        sn = tmp / "shapenet"
        models = sorted((SHARED / "shapenet/ShapeNetCore.v2").glob("*/*/models/model_normalized.obj"))[:a.baseline]
        for m in models:
            rel = m.relative_to(SHARED / "shapenet/ShapeNetCore.v2")
            (sn / rel.parent).mkdir(parents=True)
            shutil.copy(m, sn / rel)
        res["objaverse"] = _run("objaverse", root, tmp / "o1", stages, {})
        res["shapenet"] = _run("shapenet", sn, tmp / "o2", stages, {})
        res["objaverse"]["load_only_cpu_s"] = _load_only(sorted((root / "glbs/000-000").glob("*.glb")))
        res["shapenet"]["load_only_cpu_s"] = _load_only(sorted(sn.rglob("*.obj")))
    o, s = res["objaverse"], res["shapenet"]
    res["ratio_objaverse_over_shapenet"] = {k: o[k] / s[k] for k in ("cpu_s_per_shape", "stored_bytes_per_shape",
                                                                     "load_only_cpu_s", "input_bytes_mean")}
    for name, r in res.items():
        print(name, json.dumps(r, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
