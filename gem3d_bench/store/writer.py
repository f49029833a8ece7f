"""Shard assembly: per-shape work files → ``shapes/part-SSSSS-of-NNNNN.parquet`` (+ failures), atomically."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.ipc as ipc
import pyarrow.parquet as pq

ROW_GROUP_SIZE = 8  # shapes per row group: iterating a shard never holds more than this many in memory


def shard_name(i: int, n: int) -> str:
    return f"part-{i:05d}-of-{n:05d}.parquet"


def write_parquet_atomic(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    # fixed writer settings (and no timestamps) so the same rows give the same bytes
    pq.write_table(table, tmp, compression="zstd", row_group_size=ROW_GROUP_SIZE, use_dictionary=False,
                   write_statistics=["shape_id", "category", "split", "dataset"], store_schema=True)
    os.replace(tmp, path)


def read_work_files(work_dir: Path, suffix: str, skip: set[str] = frozenset()) -> list[pa.Table]:
    tables = []
    for f in sorted(work_dir.glob(f"*.{suffix}.arrow")):
        if f.name.split(".")[0] in skip:
            continue
        with pa.memory_map(str(f)) as src:
            tables.append(ipc.open_file(src).read_all())
    return tables


def assemble_shard(out: Path, i: int, n: int, shapes_schema: pa.Schema, failures_schema: pa.Schema,
                   metadata: dict[str, str]) -> tuple[int, int]:
    """Merge a complete shard's work files into its shapes and failures Parquet files.

    Rows are sorted by shape_id, so the files do not depend on completion order.
    The failures file is written first and the shapes file last: the shapes file's
    presence marks the shard as done. Returns (n_shapes, n_failures).
    """
    work_dir = out / ".work" / f"part-{i:05d}"
    ok = read_work_files(work_dir, "ok")
    # a shape killed by the parent (timeout) just after its worker wrote a result has both: keep the result
    done = {f.name.split(".")[0] for f in work_dir.glob("*.ok.arrow")}
    bad = read_work_files(work_dir, "fail", skip=done)
    md = {k.encode(): v.encode() for k, v in metadata.items()}

    def _concat(tables, schema):
        t = pa.concat_tables(tables) if tables else schema.empty_table()
        t = t.cast(schema) if t.schema != schema else t
        if t.num_rows:
            t = t.take(pc.sort_indices(t, sort_keys=[("shape_id", "ascending")]))
        return t.replace_schema_metadata({**(schema.metadata or {}), **md})

    shapes = _concat(ok, shapes_schema)
    failures = _concat(bad, failures_schema)
    write_parquet_atomic(failures, out / "failures" / shard_name(i, n))
    write_parquet_atomic(shapes, out / "shapes" / shard_name(i, n))
    shutil.rmtree(work_dir, ignore_errors=True)
    return shapes.num_rows, failures.num_rows
