"""store.tour_delta (issue #24): the lossless stored layout of ray_distances, and that readers get every value back.

The kernels are checked against their plain references; a hand-made table pins the stored array; every float16
bit pattern survives; the model's items (model/data.py) are the same, bit for bit, whether a dataset stores
ray_distances plain (schema version 2) or in the layout; a dataset whose shards mix the two reads (since schema
version 5 the reader re-codes ray_distances when its shards mix layouts: test_store_tour_entropy.py).
"""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from gem3d_bench.common.errors import UserError
from gem3d_bench.model import data as D
from gem3d_bench.pipelines.fingerprint import STAGE_VERSIONS
from gem3d_bench.pipelines.stages.raycast import RaycastConfig, columns as raycast_columns
from gem3d_bench.store import tour_delta as T
from gem3d_bench.store.manifest import encode_array
from gem3d_bench.store.reader import open_dataset
from gem3d_bench.store.schema import BASE_COLUMNS, SCHEMA_VERSION, Column, arrow_schema, decode_array_column
from gem3d_bench.store.writer import column_encodings, write_parquet_atomic

from test_model_data import AE, ARRAY_COLUMNS, DIRS, N_DIRS, N_STORED, make_row

torch.set_num_threads(1)


def bits(a):
    return np.ascontiguousarray(a).view(np.uint16)


def test_hand_made_table_is_stored_as_computed():
    # bits 1.0 = 0x3C00, 3.0 = 0x4200, inf = 0x7C00; column signatures (both rows): c0 = (0x3C00, 0x4200),
    # c1 = (0x4200, 0x3C00), c2 = (0x3C00, 0x7C00). Tour from c0 (L1): c1 costs 0x600 + 0x600 = 3072, c2 costs
    # 0 + 0x3A00 = 14848 -> c1, then c2; rows: 0, 1. Codes q - (left + up - upleft) modulo 2^16:
    # row 0: 0x3C00, 0x4200 - 0x3C00 = 0x0600, 0x3C00 - 0x4200 = 0xFA00 (wrapped);
    # row 1: 0x4200 - 0x3C00 = 0x0600, 0x3C00 - (0x4200 + 0x4200 - 0x3C00) = 0xF400, 0x7C00 - (0x3C00 + 0x3C00 -
    # 0x4200) = 0x4600
    t = np.array([[1.0, 3.0, 1.0], [3.0, 1.0, np.inf]], np.float16)
    stored = T.encode_table(t)
    want = [0, 1, 2, 0, 1, 0x3C00, 0x0600, 0xFA00, 0x0600, 0xF400, 0x4600]
    assert stored.dtype == np.uint16 and stored.tolist() == want
    back = T.decode_tables(stored[None], t.shape)
    assert np.array_equal(bits(back[0]), bits(t))
    # equal columns are neighbours: 1.0 | 5.0 | 1.0 | 5.0 tours 0, 2, 1, 3
    u = np.array([[1.0, 5.0, 1.0, 5.0]], np.float16)
    assert T.encode_table(u)[:5].tolist() == [0, 2, 1, 3, 0]
    # and rows: 1 1 | 5 5 | 1 1 (equal columns: 0, 1) tours rows 0, 2, 1
    w = np.array([[1.0, 1.0], [5.0, 5.0], [1.0, 1.0]], np.float16)
    assert T.encode_table(w)[:5].tolist() == [0, 1, 0, 2, 1]


def test_every_float16_bit_pattern_round_trips():
    every = np.arange(65536, dtype=np.uint16).view(np.float16).reshape(64, 1024)  # NaNs, infs, -0, subnormals
    rng = np.random.default_rng(1)
    shuffled = every.reshape(-1)[rng.permutation(65536)].reshape(128, 512)
    for t in (every, shuffled, every[:1, :7], every[:5, :1]):
        stored = T.encode_table(t)
        assert stored.shape == (T.stored_size(t.shape),)
        assert np.array_equal(bits(T.decode_tables(stored[None], t.shape)[0]), bits(t))


def test_kernels_match_their_references():
    rng = np.random.default_rng(2)
    tables = [rng.uniform(0, 1, (40, 33)).astype(np.float16),
              np.where(rng.random((70, 20)) < 0.2, np.inf, rng.uniform(0, 0.3, (70, 20))).astype(np.float16),
              np.zeros((3, 9), np.float16),  # all ties: the lowest index first
              rng.integers(0, 3, (50, 25)).astype(np.float16)]
    for t in tables:
        b = bits(t)
        order = T.column_tour(b)
        assert np.array_equal(order, T.tour_reference(b))
        assert sorted(order.tolist()) == list(range(t.shape[1]))
        assert np.array_equal(T.row_tour(b), T.tour_reference(np.ascontiguousarray(b.T)))
        assert np.array_equal(T.encode_table(t), T.encode_table_reference(t))
    assert T.column_tour(bits(tables[2])).tolist() == list(range(9))
    assert T.row_tour(bits(tables[2])).tolist() == list(range(3))
    stored = np.stack([T.encode_table(tables[0]), T.encode_table(tables[0][::-1].copy())])
    fast, ref = T.decode_tables(stored, (40, 33)), T.decode_tables_reference(stored, (40, 33))
    assert np.array_equal(bits(fast), bits(ref))
    assert np.array_equal(bits(fast[1]), bits(tables[0][::-1]))
    # rows that are not encodings (a null row's zeros, order entries past D or M) decode to something of the shape
    junk = np.stack([np.zeros(T.stored_size((4, 5)), np.uint16), np.full(T.stored_size((4, 5)), 60000, np.uint16),
                     np.r_[np.arange(5), [0, 1, 2, 4], np.zeros(20)].astype(np.uint16)])
    assert T.decode_tables(junk, (4, 5)).shape == (3, 4, 5)


def test_bad_inputs_name_what_they_got():
    with pytest.raises(ValueError, match="stores float16 tables, got dtype float32"):
        T.encode_table(np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match=r"got shape \(6,\)"):
        T.encode_table(np.zeros(6, np.float16))
    with pytest.raises(ValueError, match=r"must be \(n, 11\) uint16, got \(1, 8\) uint16"):
        T.decode_tables(np.zeros((1, 8), np.uint16), (2, 3))
    with pytest.raises(ValueError, match=r"1 <= M, D <= 65535, got shape \(1, 70000\)"):
        T.decode_tables(np.zeros((1, 10), np.uint16), (1, 70000))
    field = pa.field("d", pa.list_(pa.uint16(), 9), metadata={b"gem3d.shape": b"[2, 3]", b"gem3d.dtype": b"float16",
                                                                b"gem3d.layout": b"tour_delta_v9"})
    arr = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(9, np.uint16)), 9)
    # a dataset written by a newer gem3d-bench: a user error (one line from the commands), not a crash
    with pytest.raises(UserError, match="column d: stored layout 'tour_delta_v9'.*upgrade gem3d-bench"):
        decode_array_column(arr, field)
    # a shard a filter left without rows decodes to an empty block of the table's shape
    ok = field.with_metadata({**field.metadata, b"gem3d.layout": b"tour_delta"})
    empty = decode_array_column(pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(0, np.uint16)), 11), ok)
    assert empty.shape == (0, 2, 3) and empty.dtype == np.float16


def test_the_raycast_column_is_stored_in_the_layout_through_parquet(tmp_path):
    cfg = RaycastConfig(num_points=6, num_directions=10)
    col = next(c for c in raycast_columns(cfg) if c.name == "ray_distances")
    assert col.layout == "tour_entropy" and col.dtype == "float16" and col.shape == (6, 10)  # the store's choice
    field = col.arrow_field()
    assert field.type == pa.large_binary() and field.metadata[b"gem3d.layout"] == b"tour_entropy"
    assert column_encodings(pa.schema([field])) == {}  # entropy-coded bytes: no Parquet encoding of values
    assert STAGE_VERSIONS["raycast"] >= 2 and SCHEMA_VERSION >= 5  # the stored column changed
    rng = np.random.default_rng(3)
    vals = [np.where(rng.random((6, 10)) < 0.1, np.inf, rng.uniform(0, 1, (6, 10))).astype(np.float16)
            for _ in range(3)]
    cols = [Column("shape_id", "string"), col]
    t = pa.table([cols[0].encode(["a", "b", "c"]), col.encode([vals[0], None, vals[2]])], schema=arrow_schema(cols))
    write_parquet_atomic(t, tmp_path / "x.parquet")
    back = pq.read_table(tmp_path / "x.parquet")
    dec = decode_array_column(back.column("ray_distances"), back.schema.field("ray_distances"))
    assert dec[1] is None and dec[0].dtype == np.float16 and dec[0].shape == (6, 10)
    assert np.array_equal(bits(dec[0]), bits(vals[0])) and np.array_equal(bits(dec[2]), bits(vals[2]))
    full = decode_array_column(col.encode(vals), field)  # no nulls: one (n, M, D) block
    assert full.shape == (3, 6, 10) and np.array_equal(bits(full), bits(np.stack(vals)))


LAYOUT_COLUMNS = [Column(c.name, c.dtype, c.shape, layout="tour_delta", encoding="BYTE_STREAM_SPLIT")
                  if c.name == "ray_distances" else c for c in ARRAY_COLUMNS]
# ray_distances plain (schema version 2; ARRAY_COLUMNS leave the layout to the store: tour_entropy since version 5)
PLAIN_COLUMNS = [Column(c.name, c.dtype, c.shape, layout="") if c.name == "ray_distances" else c
                 for c in ARRAY_COLUMNS]


def write(path, rows, array_columns, *, shard_size=3, group_size=2):
    """A dataset folder (manifest + shards), ray_distances stored per ``array_columns``; shards may differ."""
    rows = sorted(rows, key=lambda r: r["shape_id"])
    shards = [rows[i:i + shard_size] for i in range(0, len(rows), shard_size)]
    (path / "shapes").mkdir(parents=True)
    for s, part in enumerate(shards):
        cols = BASE_COLUMNS + (array_columns[s] if isinstance(array_columns, tuple) else array_columns)
        t = pa.Table.from_arrays([c.encode([r.get(c.name) for r in part]) for c in cols], schema=arrow_schema(cols))
        pq.write_table(t, path / "shapes" / f"part-{s:05d}-of-{len(shards):05d}.parquet", row_group_size=group_size)
    cols = BASE_COLUMNS + ARRAY_COLUMNS
    manifest = {"config": {"dataset": {"kind": "folder"}, "stages": {"normalize": {"frame": "unit_cube"}}},
                "columns": [{"name": c.name, "dtype": c.dtype, "shape": list(c.shape) if c.shape else None}
                            for c in cols],
                "dataset_arrays": {"ray_directions": encode_array(DIRS)}, "num_shards": len(shards),
                "status": "complete"}
    (path / "manifest.json").write_text(json.dumps(manifest))
    return path


@pytest.fixture(scope="module")
def rows():
    rng = np.random.default_rng(0)
    out = [make_row(rng, f"chair/s{i:02d}", "chair", "train", [20, 40, 1000][i % 3], miss_dirs=range(5))
           for i in range(5)]
    out[1]["ray_distances"][3, :4] = np.array([0.0, -0.0, 6e-8, 65504.0], np.float16)  # -0, subnormal, max
    return out


def test_model_items_are_bit_identical_in_either_layout(tmp_path, rows):
    plain = write(tmp_path / "plain", rows, PLAIN_COLUMNS)
    coded = write(tmp_path / "coded", rows, LAYOUT_COLUMNS)
    fp = pq.ParquetFile(next((coded / "shapes").glob("*.parquet")))
    assert fp.schema_arrow.field("ray_distances").type == pa.list_(pa.uint16(), N_DIRS + N_STORED + N_STORED * N_DIRS)
    # every (medial point, direction) distance, as the readers return it
    a = open_dataset(plain).shapes(columns=["shape_id", "ray_distances"])
    b = open_dataset(coded).shapes(columns=["shape_id", "ray_distances"])
    assert a.shape_id.tolist() == b.shape_id.tolist()
    for x, y in zip(a.ray_distances, b.ray_distances):
        assert y.shape == (N_STORED, N_DIRS) and np.array_equal(bits(x), bits(y))
    assert np.array_equal(bits(open_dataset(coded).array("ray_distances")),
                          bits(np.stack([r["ray_distances"] for r in rows])))
    # the model's training items (targets, hits, directions, surface flags, pairs), two epochs, bit for bit
    da, db = D.ShapeDataset(plain, "autoencoder", seed=5, **AE), D.ShapeDataset(coded, "autoencoder", seed=5, **AE)
    for epoch in (0, 1):
        da.set_epoch(epoch)
        db.set_epoch(epoch)
        for i in range(len(da)):
            ia, ib = da[i], db[i]
            assert sorted(ia) == sorted(ib)
            for k in ia:
                va, vb = ia[k], ib[k]
                if isinstance(va, torch.Tensor):
                    assert va.dtype == vb.dtype and torch.equal(va, vb), (i, k)
                else:
                    assert va == vb, (i, k)
    assert db[0]["ray_target"].numel() > 0


def test_shards_in_two_layouts_read(tmp_path, rows):
    # before schema version 5 this failed in one line naming the raycast stage; now the reader re-codes the column
    mixed = write(tmp_path / "mixed", rows, (PLAIN_COLUMNS, LAYOUT_COLUMNS))
    got = open_dataset(mixed).shapes(columns=["ray_distances"]).ray_distances
    assert all(np.array_equal(bits(g), bits(r["ray_distances"])) for g, r in zip(got, rows))
    assert len(open_dataset(mixed).shapes(columns=["shape_id"])) == 5
    got = [r["ray_distances"] for r in open_dataset(mixed).iter_shapes(columns=["ray_distances"])]
    assert all(np.array_equal(bits(g), bits(r["ray_distances"])) for g, r in zip(got, rows))
