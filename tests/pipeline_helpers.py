"""Shared helpers for pipeline tests (small, fast configs)."""
import sys

import pyarrow as pa
import pyarrow.parquet as pq

CHEAP_STAGES = {"load": {}, "normalize": {}, "surface": {"num_points": 128, "dense_points": 4000}}


def cli(*args):
    return [sys.executable, "-m", "gem3d_bench", *map(str, args)]


def read_all(out, sub="shapes", drop_timing=True) -> pa.Table:
    files = sorted((out / sub).glob("part-*.parquet"))
    t = pa.concat_tables([pq.read_table(f) for f in files])
    if drop_timing:
        t = t.drop([c for c in t.column_names if c.startswith("seconds")])
    return t.replace_schema_metadata(None)
