"""store.tour_entropy (issue #24, schema version 5): ray_distances' tour_delta residuals Huffman-coded per context.

Hand-made tables pin the stored bytes; every float16 bit pattern survives (NaN payloads, inf, -0, subnormals);
the kernels equal their plain references; the worst case stays bounded; corrupt and truncated rows fail in one
line or decode to garbage of the right shape; the store picks the layout for ray_distances and the real writer and
readers give the values back; a dataset whose shards mix plain, tour_delta and tour_entropy reads, and work files
of another layout are re-coded when a shard is assembled.
"""
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from gem3d_bench.model import data as D
from gem3d_bench.store import tour_delta as TD
from gem3d_bench.store import tour_entropy as T
from gem3d_bench.store.reader import open_dataset
from gem3d_bench.store.schema import (BASE_COLUMNS, FAILURE_COLUMNS, STORED_FORMATS, Column, arrow_schema,
                                      decode_array_column)
from gem3d_bench.store.writer import (assemble_shard, column_encodings, work_file, write_ipc_atomic,
                                      write_parquet_atomic)

from test_model_data import AE, ARRAY_COLUMNS
from test_ray_layout import rows, write  # noqa: F401 (rows: a fixture)

torch.set_num_threads(1)


def bits(a):
    return np.ascontiguousarray(a).view(np.uint16)


def roundtrip(t):
    s = T.encode_table(t)
    back = T.decode_tables([s], t.shape)
    assert back.shape == (1, *t.shape) and back.dtype == np.float16
    return s, bits(back[0])


def stream(s, shape):
    return np.frombuffer(s, np.uint8)[T.header_size(shape):]


def test_hand_made_tables_are_stored_as_computed():
    # zeros (2, 3): residuals 0, context 0, one token (0) of length 1; D = 3 -> streams of 1, 1, 1, 0 columns,
    # 2 values = 2 bits each -> one zero byte each
    s = T.encode_table(np.zeros((2, 3), np.float16))
    h = T.header_size((2, 3))
    assert h == 1 + 6 + 4 + 512 + 16 and len(s) == h + 3
    b = np.frombuffer(s, np.uint8)
    assert b[0] == T.FORMAT and b[1:7].view("<u2").tolist() == [0, 1, 2] and b[7:11].view("<u2").tolist() == [0, 1]
    assert b[11] == 0x01 and not b[12:11 + 512].any()  # context 0, token 0: length 1 (low nibble)
    assert b[523:539].view("<u4").tolist() == [1, 1, 1, 0] and b[539:].tolist() == [0, 0, 0]
    # 1.0 = 0x3C00: residual 15360, zigzag z = 30720 = 0b111_1000_0000_0000 (15 bits): token 16 + 4·10 + 0b11 = 59,
    # then the 12 raw bits 0x800; one token: length 1, code 0 -> bits 0|1000_0000_0000 -> 0x40 0x00; the length
    # nibble of token 59 is byte 29's high one
    s = T.encode_table(np.array([[1.0]], np.float16))
    b = np.frombuffer(s, np.uint8)
    assert b[5 + 29] == 0x10 and stream(s, (1, 1)).tolist() == [0x40, 0]
    # bit pattern 19: z = 38 = 0b100110 -> token 16 + 4·1 + 0b00 = 20, raw 0b110: bits 0|110 -> 0x60
    s = T.encode_table(np.array([[19]], np.uint16).view(np.float16))
    assert np.frombuffer(s, np.uint8)[5 + 10] == 0x01 and stream(s, (1, 1)).tolist() == [0x60]
    for t in (np.zeros((2, 3), np.float16), np.array([[1.0]], np.float16)):
        assert np.array_equal(roundtrip(t)[1], bits(t))


def test_code_lengths_and_words_are_canonical_and_limited():
    assert T.code_lengths([5, 1, 1]) == [1, 2, 2]
    assert T.code_lengths([0, 7, 0]) == [0, 1, 0] and T.code_lengths([0, 0]) == [0, 0]
    assert T.code_lengths([1, 1, 1, 1]) == [2, 2, 2, 2]  # ties: the lowest node id first, a balanced tree
    words = T.canonical_words(np.array([[1, 2, 2] + [0] * (T.TOKENS - 3)] * T.CONTEXTS))
    assert words[0, :3].tolist() == [0, 0b10, 0b11]
    fib = [1, 1]
    while len(fib) < 20:
        fib.append(fib[-1] + fib[-2])
    free = T.code_lengths(fib, limit=99)
    assert max(free) == 19  # a Fibonacci count gives the deepest tree
    lim = T.code_lengths(fib)
    assert max(lim) <= T.MAX_CODE and sum(2.0 ** -x for x in lim) <= 1.0
    assert sum(c * x for c, x in zip(fib, lim)) >= sum(c * x for c, x in zip(fib, free))


def test_every_float16_bit_pattern_round_trips_and_the_worst_case_is_bounded():
    every = np.arange(65536, dtype=np.uint16).view(np.float16).reshape(64, 1024)  # NaNs, infs, -0, subnormals
    rng = np.random.default_rng(1)
    shuffled = every.reshape(-1)[rng.permutation(65536)].reshape(128, 512)
    for t in (every, shuffled, every[:1, :7], every[:5, :1], every[7:8, 3:4]):
        s, back = roundtrip(t)
        assert np.array_equal(back, bits(t))
        assert len(s) <= T.max_stored_size(t.shape)
    # random bit patterns: no structure to use, about 16 bits a value, far under the 24-bit bound
    s, _ = roundtrip(shuffled)
    assert len(s) < T.header_size(shuffled.shape) + 1.03 * 2 * shuffled.size, len(s)
    assert len(s) == len(T.encode_table(shuffled))  # deterministic


def test_kernels_match_their_references():
    rng = np.random.default_rng(2)
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 6e-8, 65504.0], np.float16)
    nan_payload = np.array([0x7E01, 0xFD00], np.uint16).view(np.float16)
    tables = [rng.uniform(0, 1, (40, 33)).astype(np.float16),
              np.where(rng.random((30, 21)) < 0.2, np.inf, rng.uniform(0, 0.3, (30, 21))).astype(np.float16),
              np.zeros((3, 9), np.float16), np.full((4, 5), 0.25, np.float16),
              rng.integers(0, 3, (25, 13)).astype(np.float16),
              rng.choice(np.r_[special, nan_payload], (9, 11)),
              rng.integers(0, 65536, (6, 7), dtype=np.uint16).view(np.float16),
              np.ones((1, 1), np.float16), rng.uniform(0, 1, (1, 17)).astype(np.float16),
              rng.uniform(0, 1, (13, 1)).astype(np.float16), rng.uniform(0, 1, (5, 2)).astype(np.float16)]
    for t in tables:
        s = T.encode_table(t)
        assert s == T.encode_table_reference(t), t.shape
        ref = T.decode_table_reference(s, t.shape)
        assert np.array_equal(bits(ref), bits(t)) and np.array_equal(roundtrip(t)[1], bits(t)), t.shape
        # the same tours and residuals as tour_delta
        td = TD.encode_table(t)
        m, d = t.shape
        b = np.frombuffer(s, np.uint8)
        assert b[1:1 + 2 * d].view("<u2").tolist() == td[:d].tolist()
        assert b[1 + 2 * d:1 + 2 * d + 2 * m].view("<u2").tolist() == td[d:d + m].tolist()
    # non-contiguous input: the same bytes as its contiguous copy
    t = tables[0][:, ::2]
    assert T.encode_table(t) == T.encode_table(np.ascontiguousarray(t))
    # several rows, a null among them, decoded in one call
    many = T.decode_tables([T.encode_table(tables[0]), None, T.encode_table(tables[0][::-1].copy())], (40, 33))
    assert np.array_equal(bits(many[0]), bits(tables[0])) and not bits(many[1]).any()
    assert np.array_equal(bits(many[2]), bits(tables[0][::-1]))
    assert [len(c) for c in T.stream_columns(10)] == [3, 3, 3, 1]
    assert [len(c) for c in T.stream_columns(2)] == [1, 1, 0, 0]


def test_corrupt_and_truncated_rows_fail_in_one_line_or_decode_to_garbage_in_bounds():
    t = np.random.default_rng(3).uniform(0, 1, (20, 30)).astype(np.float16)
    s = bytearray(T.encode_table(t))
    h = T.header_size(t.shape)

    def dec(row):
        return T.decode_tables([bytes(row)], t.shape)

    with pytest.raises(ValueError, match=r"row 0 of a \(20, 30\) table is \d+ bytes, its header says"):
        dec(s[:-1])  # truncated
    with pytest.raises(ValueError, match=rf"is 100 bytes, shorter than its {h}-byte header"):
        dec(s[:100])
    bad = bytearray(s)
    bad[0] = 7
    with pytest.raises(ValueError, match="format byte 7, not 1; upgrade gem3d-bench"):
        dec(bad)
    bad = bytearray(s)
    bad[1:3] = bad[3:5]  # two equal column entries
    with pytest.raises(ValueError, match="column tour is not a permutation of 0..29"):
        dec(bad)
    bad = bytearray(s)
    bad[1 + 60 + 40] = 0xFF  # a code length of 15
    with pytest.raises(ValueError, match=f"a code length 15 over {T.MAX_CODE}"):
        dec(bad)
    bad = bytearray(s)
    bad[1 + 60 + 40:1 + 60 + 40 + 4] = b"\x11\x11\x11\x11"  # eight codes of length 1: not a prefix code
    with pytest.raises(ValueError, match="code lengths are not a prefix code"):
        dec(bad)
    with pytest.raises(ValueError, match=r"flat uint8 data and \(n \+ 1,\) offsets, got data \(3,\) int64"):
        T.decode_rows(np.zeros(3, np.int64), np.array([0, 3]), t.shape)
    with pytest.raises(ValueError, match="offsets 0..9 are not increasing within the 3 bytes"):
        T.decode_rows(np.zeros(3, np.uint8), np.array([0, 9]), t.shape)
    # a bit stream of random bytes, or streams whose sizes are swapped: the right shape, no crash
    rng = np.random.default_rng(4)
    for _ in range(5):
        bad = bytearray(s)
        bad[h:] = rng.integers(0, 256, len(s) - h, dtype=np.uint8).tobytes()
        assert dec(bad).shape == (1, 20, 30)
    sizes = np.frombuffer(bytes(s[h - 16:h]), "<u4").copy()
    bad = bytearray(s)
    bad[h - 16:h] = np.array([sizes.sum(), 0, 0, 0], "<u4").tobytes()
    assert dec(bad).shape == (1, 20, 30)
    zeros = bytearray(s)
    zeros[h:] = bytes(len(s) - h)  # all-zero streams read on past their ends as zeros
    assert dec(zeros).shape == (1, 20, 30)


def test_bad_inputs_name_what_they_got():
    with pytest.raises(ValueError, match="tour_entropy layout stores float16 tables, got dtype float32"):
        T.encode_table(np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match=r"got shape \(6,\)"):
        T.encode_table(np.zeros(6, np.float16))
    with pytest.raises(ValueError, match=r"1 <= M, D <= 65535, got shape \(1, 70000\)"):
        T.decode_tables([b""], (1, 70000))
    field = pa.field("d", pa.list_(pa.uint16(), 9), metadata={b"gem3d.shape": b"[2, 3]", b"gem3d.dtype": b"float16",
                                                                b"gem3d.layout": b"tour_entropy"})
    arr = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(9, np.uint16)), 9)
    with pytest.raises(ValueError, match="column d: stored layout 'tour_entropy' of type fixed_size_list"):
        decode_array_column(arr, field)


def test_the_store_picks_the_layout_and_the_writer_and_readers_give_the_values_back(tmp_path):
    col = Column("ray_distances", "float16", (6, 10))  # no layout named: the store's choice
    assert col.layout == T.LAYOUT == STORED_FORMATS["ray_distances"][0]
    assert Column("ray_distances", "float16", (6, 10), layout="tour_delta").layout == "tour_delta"  # named wins
    assert Column("ray_distances", "float32", (6, 10)).layout == ""  # a dtype the layout does not store
    assert Column("ray_distances", "float16", (6, 10), encoding="BYTE_STREAM_SPLIT") == col  # (as raycast names)
    field = col.arrow_field()
    assert field.type == pa.large_binary() and field.metadata[b"gem3d.layout"] == b"tour_entropy"
    assert column_encodings(pa.schema([field])) == {}  # bytes: no value encoding, zstd only
    rng = np.random.default_rng(5)
    vals = [np.where(rng.random((6, 10)) < 0.1, np.inf, rng.uniform(0, 1, (6, 10))).astype(np.float16)
            for _ in range(4)]
    cols = [Column("shape_id", "string"), col]
    t = pa.table([cols[0].encode(list("abcd")), col.encode([vals[0], None, vals[2], vals[3]])],
                 schema=arrow_schema(cols))
    write_parquet_atomic(t, tmp_path / "x.parquet")
    back = pq.read_table(tmp_path / "x.parquet")
    f = back.schema.field("ray_distances")
    assert f.type == pa.large_binary() and Column.from_field(f) == col
    dec = decode_array_column(back.column("ray_distances"), f)
    assert dec[1] is None and all(np.array_equal(bits(dec[i]), bits(vals[i])) for i in (0, 2, 3))
    one = decode_array_column(back.column("ray_distances").slice(2, 2), f)  # a slice (ShapeDataset reads one row)
    assert np.array_equal(bits(one[0]), bits(vals[2])) and np.array_equal(bits(one[1]), bits(vals[3]))
    plain_bin = decode_array_column(pa.array(back.column("ray_distances").to_pylist(), pa.binary()), f)
    assert np.array_equal(bits(plain_bin[3]), bits(vals[3]))  # binary (no stored schema) reads too
    assert decode_array_column(col.encode([]), field).shape == (0, 6, 10)
    assert decode_array_column(back.column("ray_distances").slice(4, 0), f).shape == (0, 6, 10)
    full = decode_array_column(col.encode(vals), field)  # no nulls: one (n, M, D) block
    assert full.shape == (4, 6, 10) and np.array_equal(bits(full), bits(np.stack(vals)))


TOUR_DELTA = [Column(c.name, c.dtype, c.shape, layout="tour_delta", encoding="BYTE_STREAM_SPLIT")
              if c.name == "ray_distances" else c for c in ARRAY_COLUMNS]
PLAIN = [Column(c.name, c.dtype, c.shape, layout="") if c.name == "ray_distances" else c for c in ARRAY_COLUMNS]


def test_a_dataset_whose_shards_mix_the_layouts_reads_the_same_values_and_items(tmp_path, rows):  # noqa: F811
    assert dict((c.name, c.layout) for c in ARRAY_COLUMNS)["ray_distances"] == T.LAYOUT
    one = write(tmp_path / "one", rows, ARRAY_COLUMNS, shard_size=2)  # tour_entropy throughout
    mixed = write(tmp_path / "mixed", rows, (TOUR_DELTA, ARRAY_COLUMNS, PLAIN), shard_size=2)
    lays = [pq.ParquetFile(f).schema_arrow.field("ray_distances").metadata.get(b"gem3d.layout", b"")
            for f in sorted((mixed / "shapes").glob("*.parquet"))]
    assert lays == [b"tour_delta", b"tour_entropy", b""]
    want = np.stack([r["ray_distances"] for r in sorted(rows, key=lambda r: r["shape_id"])])
    for ds in (one, mixed):
        assert np.array_equal(bits(open_dataset(ds).array("ray_distances")), bits(want))
        got = open_dataset(ds).shapes(columns=["shape_id", "ray_distances"])
        assert all(np.array_equal(bits(g), bits(w)) for g, w in zip(got.ray_distances, want))
        it = [r["ray_distances"] for r in open_dataset(ds).iter_shapes(columns=["ray_distances"])]
        assert all(np.array_equal(bits(g), bits(w)) for g, w in zip(it, want))
    assert len(open_dataset(mixed).shapes(columns=["ray_distances"], categories=["lamp"])) == 0  # empty shards
    da, db = D.ShapeDataset(one, "autoencoder", seed=5, **AE), D.ShapeDataset(mixed, "autoencoder", seed=5, **AE)
    assert len(da) == len(db) == len(rows)
    for i in range(len(da)):
        ia, ib = da[i], db[i]
        assert sorted(ia) == sorted(ib)
        for k in ia:
            va, vb = ia[k], ib[k]
            assert (va.dtype == vb.dtype and torch.equal(va, vb)) if isinstance(va, torch.Tensor) else va == vb, k


def test_work_files_of_another_layout_are_recoded_when_a_shard_is_assembled(tmp_path, rows):  # noqa: F811
    """A run resumed across schema versions, --retry-failed reopening a schema 4 shard, or an update copying
    ray_distances from one: work files in tour_delta are written in tour_entropy with the same values."""
    for i, cols in enumerate((TOUR_DELTA, ARRAY_COLUMNS, TOUR_DELTA)):
        cols = BASE_COLUMNS + cols
        write_ipc_atomic(pa.Table.from_arrays([c.encode([rows[i].get(c.name)]) for c in cols],
                                              schema=arrow_schema(cols)), work_file(tmp_path, 0, i, ok=True))
    assert assemble_shard(tmp_path, 0, 1, arrow_schema(BASE_COLUMNS + ARRAY_COLUMNS), arrow_schema(FAILURE_COLUMNS),
                          {}) == (3, 0)
    back = pq.read_table(tmp_path / "shapes" / "part-00000-of-00001.parquet")
    f = back.schema.field("ray_distances")
    assert f.metadata[b"gem3d.layout"] == b"tour_entropy" and f.type == pa.large_binary()
    got = decode_array_column(back.column("ray_distances"), f)
    by_id = {r["shape_id"]: r["ray_distances"] for r in rows}
    assert all(np.array_equal(bits(g), bits(by_id[s])) for g, s in zip(got, back.column("shape_id").to_pylist()))


def test_reading_the_store_without_the_layout_loads_no_kernels():
    import subprocess
    import sys

    code = ("import sys; import gem3d_bench.store.schema, gem3d_bench.store.reader, gem3d_bench.store.tour_entropy; "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
