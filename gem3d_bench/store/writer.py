"""Shard assembly: per-shape work files → ``shapes/part-SSSSS-of-NNNNN.parquet`` (+ failures), atomically.

Also the way back, for resume: :func:`check_shard` tells whether a finished shard still opens (and holds
its shapes), :func:`reopen_shard` turns a finished shard back into per-shape work files (``--retry-failed``).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.ipc as ipc
import pyarrow.parquet as pq

from ..common.atomic import atomic_file
from .failures import is_retryable
from .schema import Column, decode_array_column

ROW_GROUP_SIZE = 8  # shapes per row group: iterating a shard never holds more than this many in memory
# Parquet encodings of array columns by their gem3d dtype (the rest PLAIN unless the Column names one, as
# ray_distances does: BYTE_STREAM_SPLIT), all then zstd-compressed. Measured by bench/storage.py on 15 ShapeNet
# fixtures: int32 mesh faces 945 -> 514 KiB a shape with delta packing, float16 ray distances 3399 -> 2938
# KiB with the byte split. The byte split is not the rule for every float column: it made mesh_vertices and
# the normals larger. Readers need nothing: these are standard Parquet encodings, the values are the same.
# Since schema version 3 the byte split of ray_distances applies to the uint16 codes of its tour_delta layout
# (store/tour_delta.py; 2960 -> 2123 KiB a shape on the 41 fixtures), which readers decode (store/schema.py).
# Since schema version 4 the store's STORED_FORMATS (store/schema.py) name the byte split for mesh_faces (its
# row_delta codes), mesh_vertices and dense_points (planar, store/array_delta.py) and ray_pair_points.
ARRAY_ENCODINGS = {"int32": "DELTA_BINARY_PACKED"}


def column_encodings(schema: pa.Schema) -> dict[str, str]:
    """Parquet leaf path → encoding for the array columns of ``schema`` (field metadata, then ARRAY_ENCODINGS)."""
    out = {}
    for f in schema:
        meta = f.metadata or {}
        if not (pa.types.is_list(f.type) or pa.types.is_fixed_size_list(f.type)) or b"gem3d.dtype" not in meta:
            continue
        enc = meta.get(b"gem3d.encoding", b"").decode() or ARRAY_ENCODINGS.get(meta[b"gem3d.dtype"].decode())
        if enc and enc != "PLAIN":
            out[f"{f.name}.list.element"] = enc
    return out


def shard_name(i: int, n: int) -> str:
    return f"part-{i:05d}-of-{n:05d}.parquet"


def work_file(out: Path, shard: int, index: int, ok: bool) -> Path:
    """The per-shape work file of shape ``index`` of shard ``shard`` (a row or a failure row)."""
    return out / ".work" / f"part-{shard:05d}" / f"{index:06d}.{'ok' if ok else 'fail'}.arrow"


def write_ipc_atomic(table: pa.Table, path: Path) -> None:
    """One table as an Arrow IPC file, atomically (a work file of one shape)."""
    with atomic_file(path) as tmp:
        with pa.OSFile(str(tmp), "wb") as sink, ipc.new_file(sink, table.schema) as w:
            w.write_table(table)


def write_parquet_atomic(table: pa.Table, path: Path) -> None:
    # fixed writer settings (and no timestamps) so the same rows give the same bytes
    with atomic_file(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", row_group_size=ROW_GROUP_SIZE, use_dictionary=False,
                       column_encoding=column_encodings(table.schema) or None,
                       write_statistics=["shape_id", "category", "split", "dataset"], store_schema=True)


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
        tables = [with_retryable(t) if "retryable" in schema.names else recode_layouts(t, schema) for t in tables]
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


def _layout(field: pa.Field) -> str:
    return (field.metadata or {}).get(b"gem3d.layout", b"").decode()


def recode_layouts(t: pa.Table, schema: pa.Schema) -> pa.Table:
    """``t`` with every array column whose stored layout (``gem3d.layout``) differs from ``schema``'s re-coded into
    ``schema``'s: decoded with ``t``'s field, encoded with ``schema``'s, the same values.

    A per-shape work file left by a run of an older schema version (a resumed run) or a shard reopened by
    ``--retry-failed`` may store a column in another layout; a cast to ``schema`` would keep the codes and relabel
    them (``planar`` keeps the Arrow type: read back, the values would be wrong, silently).
    """
    for f in schema:
        if f.name not in t.column_names or b"gem3d.shape" not in (f.metadata or {}):
            continue
        g = t.schema.field(f.name)
        if b"gem3d.shape" not in (g.metadata or {}) or _layout(g) == _layout(f):
            continue
        values = decode_array_column(t.column(f.name), g)
        col = Column.from_field(f).encode(list(values))
        t = t.set_column(t.column_names.index(f.name), f, col)
    return t


def with_retryable(t: pa.Table) -> pa.Table:
    """A failures table with the ``retryable`` column (derived from ``error_type`` where it predates it)."""
    if "retryable" in t.column_names:
        return t
    flags = [is_retryable(e) for e in t.column("error_type").to_pylist()]
    return t.append_column(pa.field("retryable", pa.bool_()), pa.array(flags, pa.bool_()))


def check_shard(out: Path, i: int, n: int, expected_rows: int) -> str | None:
    """None when shard ``i``'s shapes and failures files open and hold ``expected_rows`` rows, else why not."""
    rows = 0
    for sub in ("shapes", "failures"):
        f = out / sub / shard_name(i, n)
        if not f.is_file():
            return f"{f} is missing"
        try:
            rows += pq.ParquetFile(f).metadata.num_rows
        except (OSError, pa.ArrowException) as e:  # truncated, overwritten, not Parquet
            return f"{f} cannot be read ({type(e).__name__}: {e})"
    if rows != expected_rows:
        return f"shard {i} holds {rows} rows, its plan {expected_rows} shapes"
    return None


def reopen_shard(out: Path, i: int, n: int, index_of: dict[str, int], drop_failure) -> list[str]:
    """Turn finished shard ``i`` back into per-shape work files, leaving out failures ``drop_failure(row)`` picks.

    index_of : shape_id → position in the shard's plan (the work file's index)
    Work files are written first and the shapes file (the "done" mark) removed after them, so a kill at
    any point leaves either the finished shard or work files that a resume completes. Returns the
    shape ids left out (to be re-run).
    """
    shapes = pq.read_table(out / "shapes" / shard_name(i, n))
    failures = with_retryable(pq.read_table(out / "failures" / shard_name(i, n)))
    for t, ok in ((shapes.replace_schema_metadata(None), True), (failures.replace_schema_metadata(None), False)):
        for k, sid in enumerate(t.column("shape_id").to_pylist()):
            row = t.slice(k, 1)
            if not ok and drop_failure(row.to_pylist()[0]):
                continue
            write_ipc_atomic(row, work_file(out, i, index_of[sid], ok))
    (out / "shapes" / shard_name(i, n)).unlink()
    (out / "failures" / shard_name(i, n)).unlink(missing_ok=True)
    return [r["shape_id"] for r in failures.to_pylist() if drop_failure(r)]
