"""Local pool (2 workers) vs Ray (2 CPUs) on the 41 ShapeNet fixtures; Ray per-task overhead; driver memory;
bytes per shape of each column; storage options (zstd level, float16) and the time to read a batch.

Usage: python bench/ray.py [--stages load,normalize,surface] [--json FILE]
Prints shapes/s of both executors and their ratio (timed in the same run), the median seconds per stage,
the round-trip overhead of an empty task on the Ray actors vs the local pool in ms, the driver's peak
resident memory during each run, bytes per shape of every column, and the size / batch-read time of the
shapes table re-encoded with other settings.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

# this file is named ray.py: keep its folder off the path so that ``import ray`` finds the package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from gem3d_bench.pipelines import run_preprocess  # noqa: E402
from gem3d_bench.pipelines.executors import LocalProcessExecutor, RayExecutor  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


class PeakRSS:
    """Samples this process's resident memory every 20 ms in a thread (the driver's peak)."""

    def __enter__(self):
        from gem3d_bench.pipelines.ray_backend import rss_mb

        self.peak, self.stop = rss_mb(), False
        self.t = threading.Thread(target=self._loop, args=(rss_mb,), daemon=True)
        self.t.start()
        return self

    def _loop(self, rss_mb):
        while not self.stop:
            self.peak = max(self.peak, rss_mb())
            time.sleep(0.02)

    def __exit__(self, *exc):
        self.stop = True
        self.t.join()


def _noop_init(arg):
    return arg


def _noop(state, task):
    return {"key": task["key"], "ok": True, "seconds": {}}


def task_overhead_ms(n: int = 200) -> dict:
    """Mean wall ms per empty task through each executor (2 workers), start-up excluded (warm-up task)."""
    out = {}
    for name in ("local", "ray"):
        if name == "local":
            ex = LocalProcessExecutor(_noop_init, None, _noop, None, workers=2, timeout=60, max_memory_mb=0)
        else:
            ex = RayExecutor(_noop_init, None, _noop, None, timeout=60, workers=2)
        it = ex.run([{"key": [0, i]} for i in range(n + 2)])
        next(it), next(it)  # both workers started
        t0 = time.perf_counter()
        for _ in it:
            pass
        out[name] = (time.perf_counter() - t0) / n * 1e3 * 2  # per task per worker
        ex.close()
    return out


def column_bytes(out: Path) -> dict[str, float]:
    """Compressed bytes per shape of each column, from the Parquet footers."""
    tot: dict[str, int] = {}
    rows = 0
    for f in sorted((out / "shapes").glob("part-*.parquet")):
        md = pq.ParquetFile(f).metadata
        rows += md.num_rows
        for g in range(md.num_row_groups):
            rg = md.row_group(g)
            for c in range(rg.num_columns):
                col = rg.column(c)
                tot[col.path_in_schema.split(".")[0]] = tot.get(col.path_in_schema.split(".")[0], 0) + \
                    col.total_compressed_size
    return {k: v / max(rows, 1) for k, v in sorted(tot.items(), key=lambda kv: -kv[1])}


def _to_float16(table: pa.Table) -> pa.Table:
    """float32 list columns cast to float16 (what a half-precision option would store)."""
    cols = []
    for name in table.column_names:
        c = table.column(name)
        t = c.type
        while pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_large_list(t):
            t = t.value_type
        cols.append(c.cast(_replace_leaf(c.type, pa.float16())) if t == pa.float32() else c)
    return pa.table(cols, names=table.column_names)


def _replace_leaf(t, leaf):
    if pa.types.is_fixed_size_list(t):
        return pa.list_(_replace_leaf(t.value_type, leaf), t.list_size)
    if pa.types.is_list(t):
        return pa.list_(_replace_leaf(t.value_type, leaf))
    if pa.types.is_large_list(t):
        return pa.large_list(_replace_leaf(t.value_type, leaf))
    return leaf


def storage_options(out: Path, batch: int = 8) -> list[dict]:
    """Size per shape and time to read one batch of ``batch`` shapes (all columns) per encoding."""
    table = pa.concat_tables([pq.read_table(f) for f in sorted((out / "shapes").glob("part-*.parquet"))])
    rows = []
    for label, tab, comp, level in [("zstd (default level)", table, "zstd", None), ("zstd 9", table, "zstd", 9),
                                    ("zstd 19", table, "zstd", 19), ("uncompressed", table, "none", None),
                                    ("float16 + zstd", _to_float16(table), "zstd", None)]:
        buf = io.BytesIO()
        pq.write_table(tab, buf, compression=comp, compression_level=level, row_group_size=batch,
                       use_dictionary=False)
        data = buf.getvalue()
        pq.ParquetFile(pa.BufferReader(data)).read_row_group(0)  # warm-up (first-call costs)
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            pq.ParquetFile(pa.BufferReader(data)).read_row_group(0)
            times.append(time.perf_counter() - t0)
        rows.append({"encoding": label, "bytes_per_shape": len(data) / table.num_rows,
                     "batch_read_ms": float(np.median(times) * 1e3)})
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--stages", default=None, help="comma list (default: all stages)")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args()
    root = SHARED / "shapenet"
    base = {"dataset": {"kind": "shapenet", "root": str(root / "ShapeNetCore.v2"), "splits": str(root / "splits")},
            "shard_size": 8, "runner": {"progress": False, "workers": 2}}
    if args.stages:
        base["stages"] = args.stages.split(",")
    tmp = Path(tempfile.mkdtemp(prefix="g3b"))
    import ray

    ray.init(num_cpus=2, _temp_dir=tempfile.mkdtemp(prefix="g3br", dir="/tmp"), include_dashboard=False,
             log_to_driver=False)
    res: dict = {}
    try:
        for name, runner in (("local", {}), ("ray", {"executor": "ray"})):
            cfg = {**base, "runner": {**base["runner"], **runner}}
            with PeakRSS() as mem:
                s = run_preprocess(cfg, tmp / name)
            res[name] = {"wall_seconds": s.wall_seconds, "shapes_per_second": s.shapes_per_second, "ok": s.ok,
                         "failed": s.failed, "driver_peak_rss_mb": mem.peak,
                         "peak_worker_rss_mb": s.peak_worker_rss_mb,
                         "median_seconds_by_stage": {k: v["median"] for k, v in s.seconds_by_stage.items()},
                         "mean_seconds_by_stage": {k: v["mean"] for k, v in s.seconds_by_stage.items()}}
            print(f"{name}: {s.ok} ok / {s.failed} failed in {s.wall_seconds:.1f} s = {s.shapes_per_second:.3f} "
                  f"shapes/s; driver peak RSS {mem.peak:.0f} MB", flush=True)
        res["ray_over_local_throughput"] = res["ray"]["shapes_per_second"] / res["local"]["shapes_per_second"]
        print(f"throughput ray / local = {res['ray_over_local_throughput']:.3f}")
        res["task_overhead_ms"] = task_overhead_ms()
        print("empty-task overhead (ms per task):", {k: round(v, 2) for k, v in res["task_overhead_ms"].items()})
    finally:
        ray.shutdown()
    print("median seconds per stage (local):")
    for k, v in res["local"]["median_seconds_by_stage"].items():
        print(f"  {k:12s} {v:8.3f}   mean {res['local']['mean_seconds_by_stage'][k]:8.3f}")
    res["column_bytes_per_shape"] = column_bytes(tmp / "local")
    total = sum(res["column_bytes_per_shape"].values())
    print(f"bytes per shape: {total / 1024:.1f} KiB; largest columns:")
    for k, v in list(res["column_bytes_per_shape"].items())[:12]:
        print(f"  {k:28s} {v / 1024:9.1f} KiB  {100 * v / total:5.1f} %")
    res["storage_options"] = storage_options(tmp / "local")
    for r in res["storage_options"]:
        print(f"  {r['encoding']:22s} {r['bytes_per_shape'] / 1024:9.1f} KiB/shape  "
              f"batch of 8 read in {r['batch_read_ms']:.1f} ms")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
