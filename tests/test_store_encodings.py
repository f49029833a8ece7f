"""Parquet encodings of the array columns (store.writer.column_encodings): chosen per column, values unchanged."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gem3d_bench.pipelines.stages.raycast import RaycastConfig, columns as raycast_columns
from gem3d_bench.store.schema import Column, arrow_schema, decode_array_column
from gem3d_bench.store.writer import column_encodings, write_parquet_atomic

COLS = [Column("shape_id", "string"), Column("faces", "int32", (-1, 3)), Column("pts", "float32", (4, 3)),
        Column("dist", "float16", (5, 7), encoding="BYTE_STREAM_SPLIT"), Column("hit", "bits", (5, 7)),
        Column("plain_int", "int32", (2,), encoding="PLAIN")]


def _table(rows: int = 3) -> pa.Table:
    rng = np.random.default_rng(0)
    dist = rng.uniform(0, 1.2, (rows, 5, 7)).astype(np.float16)
    dist[0, 0, :3] = np.inf  # misses
    vals = {"shape_id": [f"s{i}" for i in range(rows)],
            "faces": [rng.integers(0, 1000, (10 + i, 3)).astype(np.int32) for i in range(rows)],
            "pts": [rng.normal(size=(4, 3)).astype(np.float32) for _ in range(rows)],
            "dist": list(dist), "hit": [d < 1 for d in dist],
            "plain_int": [np.array([i, -i], np.int32) for i in range(rows)]}
    return pa.table([c.encode(vals[c.name]) for c in COLS], schema=arrow_schema(COLS))


def test_encodings_per_column():
    enc = column_encodings(arrow_schema(COLS))
    # int32 arrays: delta packing by the dtype rule; a Column's own encoding wins (PLAIN = none named)
    assert enc == {"faces.list.element": "DELTA_BINARY_PACKED", "dist.list.element": "BYTE_STREAM_SPLIT"}
    # the raycast stage's distances are entropy-coded bytes since schema 5 (tour_entropy: no Parquet encoding of
    # values), its packed hits get none either
    cols = raycast_columns(RaycastConfig(num_points=8, num_directions=4))
    assert [c.layout for c in cols if c.name == "ray_distances"] == ["tour_entropy"]
    assert column_encodings(arrow_schema(cols)) == {}
    with pytest.raises(AssertionError):
        Column("x", "float32", (3,), encoding="RLE_DICTIONARY")


def test_written_with_the_encodings_and_read_back_bit_for_bit(tmp_path):
    t = _table()
    write_parquet_atomic(t, tmp_path / "a.parquet")
    md = pq.ParquetFile(tmp_path / "a.parquet").metadata.row_group(0)
    encs = {md.column(i).path_in_schema: md.column(i).encodings for i in range(md.num_columns)}
    assert "BYTE_STREAM_SPLIT" in encs["dist.list.element"]
    assert "DELTA_BINARY_PACKED" in encs["faces.list.element"]
    assert "BYTE_STREAM_SPLIT" not in encs["pts.list.element"] and "PLAIN" in encs["plain_int.list.element"]
    back = pq.read_table(tmp_path / "a.parquet")
    for c in COLS:
        assert back.column(c.name).equals(t.column(c.name)), c.name
    d = decode_array_column(back.column("dist"), back.schema.field("dist"))
    want = decode_array_column(t.column("dist"), t.schema.field("dist"))
    assert d.dtype == np.float16 and np.array_equal(d.view(np.uint16), want.view(np.uint16))
    assert np.isinf(d[0, 0, :3]).all()


def test_empty_table_and_old_files_without_the_metadata(tmp_path):
    empty = arrow_schema(COLS).empty_table()
    write_parquet_atomic(empty, tmp_path / "e.parquet")
    assert pq.read_table(tmp_path / "e.parquet").num_rows == 0
    # a field without gem3d.encoding (written before) gets the dtype rule only
    old = pa.schema([pa.field("dist", pa.list_(pa.float16(), 35), metadata={b"gem3d.shape": b"[5, 7]",
                                                                           b"gem3d.dtype": b"float16"})])
    assert column_encodings(old) == {}
