"""Preprocessing throughput on the ShapeNet fixtures: 1 vs 2 workers, seconds per stage, peak memory.

Usage: python bench/preprocess.py [--stages load,normalize,surface] [--thingi]
Prints shapes/s for each worker count, their ratio, per-stage medians, the full-pipeline median per
shape and the peak resident memory of a worker.
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem3d_bench import open_dataset  # noqa: E402
from gem3d_bench.pipelines import run_preprocess  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--stages", default=None, help="comma list (default: all stages)")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    root = SHARED / "shapenet/ShapeNetCore.v2"
    if not root.is_dir():
        print(f"no ShapeNet fixtures at {root}; nothing to measure")
        return
    results = {}
    tmp = Path(tempfile.mkdtemp(prefix="bench_pre_"))
    try:
        for w in [int(x) for x in args.workers.split(",")]:
            cfg = {"dataset": {"kind": "shapenet", "root": str(root), "splits": str(SHARED / "shapenet/splits")},
                   "runner": {"workers": w, "progress": False}, "shard_size": 8}
            if args.stages:
                cfg["stages"] = args.stages.split(",")
            s = run_preprocess(cfg, tmp / f"w{w}")
            ds = open_dataset(tmp / f"w{w}")
            per_shape = ds.shapes(columns=["seconds_total"]).seconds_total.tolist()
            results[w] = {"shapes": s.ok + s.failed, "ok": s.ok, "failed": s.failed,
                          "failed_by_stage": s.failed_by_stage, "wall_s": s.wall_seconds,
                          "shapes_per_s": s.shapes_per_second,
                          "median_s_per_shape": statistics.median(per_shape) if per_shape else None,
                          "max_s_per_shape": max(per_shape) if per_shape else None,
                          "stage_median_s": {k: v["median"] for k, v in s.seconds_by_stage.items()},
                          "peak_worker_rss_mb": s.peak_worker_rss_mb}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps(results, indent=1))
        return
    print(f"ShapeNet fixtures: {next(iter(results.values()))['shapes']} shapes, stages: {args.stages or 'all'}")
    for w, r in results.items():
        print(f"  workers={w}: {r['shapes_per_s']:.3f} shapes/s (wall {r['wall_s']:.1f} s incl. worker start-up), "
              f"ok {r['ok']}, failed {r['failed']} {r['failed_by_stage'] or ''}")
        print(f"    median {r['median_s_per_shape']:.2f} s/shape (max {r['max_s_per_shape']:.2f}), "
              f"peak worker RSS {r['peak_worker_rss_mb']:.0f} MB")
        print("    stage medians (s): " + ", ".join(f"{k} {v:.3f}" for k, v in r["stage_median_s"].items()))
    ws = sorted(results)
    if len(ws) > 1:
        print(f"  speed-up {ws[-1]} vs {ws[0]} workers: "
              f"{results[ws[-1]]['shapes_per_s'] / results[ws[0]]['shapes_per_s']:.2f}x")


if __name__ == "__main__":
    main()
