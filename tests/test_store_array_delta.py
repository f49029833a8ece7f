"""store.array_delta (issue #24, schema version 4): the order-keeping layouts of mesh_faces (row_delta),
mesh_vertices and dense_points (planar), and that every reader gets the same arrays back.

Hand-computed codes pin each layout; the vectorised coders equal their per-entry references and survive every
special float32 bit pattern; the store picks the layouts by column name (STORED_FORMATS) and an explicit layout
wins; through Parquet the values come back bit for bit (null and empty rows included); ``score recon``'s
reference samples (the seeded sampling of the stored mesh) are the same from a dataset written before and after;
shards that mix layouts fail in one line naming the stage; a layout this version does not know is one line.
"""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gem3d_bench.errors import UserError
from gem3d_bench.scoring.surfaces import reference_surface, sample_points
from gem3d_bench.store import array_delta as A
from gem3d_bench.store.reader import open_dataset
from gem3d_bench.store.schema import (BASE_COLUMNS, SCHEMA_VERSION, STORED_FORMATS, Column, arrow_schema,
                                      decode_array_column)
from gem3d_bench.store.schema import FAILURE_COLUMNS
from gem3d_bench.store.writer import assemble_shard, column_encodings, work_file, write_ipc_atomic, write_parquet_atomic


def raw(a):
    return np.ascontiguousarray(a).view(np.uint8)


def same(a, b) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(raw(a), raw(b))


def test_hand_computed_codes():
    faces = np.array([[2, 1, 0], [4, 3, 0], [4, 0, 1]], np.int32)
    # differences to the previous face: [2 1 0] [2 2 0] [0 -3 1]; zigzag 0,-1,1,-2.. -> 0,1,2,3..
    assert A.encode(A.ROW_DELTA, faces).tolist() == [4, 2, 0, 4, 4, 0, 0, 5, 2]
    # wrapping: -2^31 after 2^31 - 1 is a difference of 1 modulo 2^32; 0 after -2^31 is -2^31 (code 2^32 - 1)
    wrap = np.array([[2 ** 31 - 1, 0], [-2 ** 31, -2 ** 31], [-2 ** 31, 0]], np.int32)
    assert A.encode(A.ROW_DELTA, wrap).tolist() == [2 ** 32 - 2, 0, 2, 2 ** 32 - 1, 0, 2 ** 32 - 1]
    assert A.encode(A.PLANAR, np.array([[1, 2], [3, 4], [5, 6]], np.int32)).tolist() == [1, 3, 5, 2, 4, 6]
    assert A.zigzag(np.array([0, 1, 0xFFFFFFFF, 0x80000000], np.uint32)).tolist() == [0, 2, 1, 0xFFFFFFFF]


def test_coders_match_references_and_every_bit_pattern_survives():
    rng = np.random.default_rng(3)
    special = np.array([0x00000000, 0x80000000, 0x7F800000, 0xFF800000, 0x7FC00001, 0xFFFFFFFF, 0x00000001,
                        0x807FFFFF, 0x3F800000, 0xBF800000, 0x7F7FFFFF, 0xFF7FFFFF], np.uint32)
    bits = np.concatenate([special, rng.integers(0, 2 ** 32, 60, dtype=np.uint64).astype(np.uint32)])
    cases = [(A.ROW_DELTA, bits.view(np.int32).reshape(-1, 3)),
             (A.ROW_DELTA, np.array([[2 ** 31 - 1, -2 ** 31, 0], [-2 ** 31, 2 ** 31 - 1, -1]], np.int32)),
             (A.PLANAR, bits.view(np.float32).reshape(-1, 3)),
             (A.PLANAR, rng.normal(size=(9, 3)).astype(np.float16)),
             (A.ROW_DELTA, np.zeros((0, 3), np.int32))]
    for layout, a in cases:
        codes = A.encode(layout, a)
        assert same(codes, A.encode_reference(layout, a)), layout
        assert same(A.decode(layout, codes, a.shape, a.dtype), a), layout
        assert same(A.decode_reference(layout, codes, a.shape, a.dtype), a), layout


def test_bad_inputs_name_what_they_got():
    with pytest.raises(ValueError, match=r"row_delta layout stores \(n, k\) int32, got shape \(4, 3\) dtype int64"):
        A.encode(A.ROW_DELTA, np.zeros((4, 3), np.int64))
    with pytest.raises(ValueError, match=r"planar layout stores \(n, k\) arrays, got shape \(12,\) dtype float32"):
        A.encode(A.PLANAR, np.zeros(12, np.float32))
    with pytest.raises(ValueError, match=r"unknown array layout 'zigzag'"):
        A.encode("zigzag", np.zeros((1, 1), np.int32))
    with pytest.raises(ValueError, match=r"codes of a \(2, 3\) array must be \(6,\), got shape \(5,\)"):
        A.decode(A.ROW_DELTA, np.zeros(5, np.uint32), (2, 3), np.int32)
    with pytest.raises(ValueError, match=r"codes must be uint32, got int64"):
        A.decode(A.ROW_DELTA, np.zeros(6, np.int64), (2, 3), np.int32)


MESH_COLUMNS = [Column("mesh_vertices", "float32", (-1, 3)), Column("mesh_faces", "int32", (-1, 3))]
DENSE = Column("dense_points", "float16", (50, 3))


def test_the_store_chooses_the_layouts_by_name_and_an_explicit_layout_wins():
    v, f = MESH_COLUMNS
    assert (f.layout, f.encoding) == ("row_delta", "BYTE_STREAM_SPLIT") == STORED_FORMATS["mesh_faces"]
    assert (v.layout, DENSE.layout) == ("planar", "planar")
    assert Column("ray_pair_points", "float32", (8, 3)).encoding == "BYTE_STREAM_SPLIT"
    pairs = Column("ray_pair_medial", "int32", (8, 2))  # an encoding only: not delta-packed as int32 arrays are
    assert (pairs.layout, column_encodings(arrow_schema([pairs]))) == ("", {"ray_pair_medial.list.element":
                                                                         "BYTE_STREAM_SPLIT"})
    assert Column("mesh_faces", "int32", (-1, 3), layout="").layout == ""  # plain on request
    assert Column("mesh_faces", "int64", (-1, 3)).layout == ""  # a dtype the layout does not store: plain
    assert Column("other", "int32", (-1, 3)).layout == ""
    fields = arrow_schema(MESH_COLUMNS + [DENSE])
    assert fields.field("mesh_faces").type == pa.list_(pa.uint32())
    assert fields.field("mesh_faces").metadata[b"gem3d.layout"] == b"row_delta"
    assert fields.field("dense_points").type == pa.list_(pa.float16(), 150)
    assert column_encodings(fields) == {f"{c}.list.element": "BYTE_STREAM_SPLIT"
                                        for c in ("mesh_vertices", "mesh_faces", "dense_points")}
    assert SCHEMA_VERSION >= 4  # 5: ray_distances in tour_entropy (test_store_tour_entropy.py)


def _mesh(rng, n_verts):
    v = rng.normal(size=(n_verts, 3)).astype(np.float32)
    v[0] = [np.nan, -0.0, np.inf]
    f = rng.integers(0, n_verts, (2 * n_verts, 3)).astype(np.int32)
    return v, f


def test_through_parquet_bit_for_bit_with_null_and_empty_rows(tmp_path):
    rng = np.random.default_rng(0)
    meshes = [_mesh(rng, 30), None, (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)), _mesh(rng, 7)]
    dense = [rng.normal(size=(50, 3)).astype(np.float16), None, rng.normal(size=(50, 3)).astype(np.float16),
             rng.normal(size=(50, 3)).astype(np.float16)]
    cols = MESH_COLUMNS + [DENSE]
    vals = {"mesh_vertices": [m and m[0] for m in meshes], "mesh_faces": [m and m[1] for m in meshes],
            "dense_points": dense}
    t = pa.table([c.encode(vals[c.name]) for c in cols], schema=arrow_schema(cols))
    write_parquet_atomic(t, tmp_path / "x.parquet")
    md = pq.ParquetFile(tmp_path / "x.parquet").metadata.row_group(0)
    assert all("BYTE_STREAM_SPLIT" in md.column(i).encodings for i in range(md.num_columns))
    back = pq.read_table(tmp_path / "x.parquet")
    for c in cols:
        got = decode_array_column(back.column(c.name), back.schema.field(c.name))
        for g, w in zip(got, vals[c.name]):
            assert (g is None) == (w is None), c.name
            if w is not None:
                assert same(g, w), c.name
    # a plain Parquet reader sees the codes, not the indices
    assert back.column("mesh_faces")[0].values.type == pa.uint32()
    assert back.column("mesh_faces")[0].values.to_numpy().tolist() != meshes[0][1].reshape(-1).tolist()


def _dataset(path, shards):
    """A dataset folder whose shards store the mesh and dense_points with the given columns each."""
    (path / "shapes").mkdir(parents=True)
    for s, (cols, rows) in enumerate(shards):
        cols = BASE_COLUMNS + cols
        t = pa.Table.from_arrays([c.encode([r.get(c.name) for r in rows]) for c in cols], schema=arrow_schema(cols))
        pq.write_table(t, path / "shapes" / f"part-{s:05d}-of-{len(shards):05d}.parquet")
    manifest = {"schema_version": SCHEMA_VERSION,
                "config": {"dataset": {"kind": "folder"}, "stages": {"normalize": {"frame": "unit_cube"}}},
                "columns": [{"name": c.name} for c in BASE_COLUMNS + MESH_COLUMNS + [DENSE]],
                "num_shards": len(shards), "status": "complete"}
    (path / "manifest.json").write_text(json.dumps(manifest))
    return path


PLAIN = [Column(c.name, c.dtype, c.shape, layout="") for c in MESH_COLUMNS + [DENSE]]
CODED = MESH_COLUMNS + [DENSE]


def _rows(n=3):
    import trimesh

    out = []
    for i in range(n):
        m = trimesh.creation.icosphere(subdivisions=2 + i % 2)
        rng = np.random.default_rng(i)
        out.append({"shape_id": f"s{i}", "dataset": "folder", "category": "c", "source_path": f"/x/s{i}.obj",
                    "mesh_vertices": np.asarray(m.vertices, np.float32) * 0.4,
                    "mesh_faces": np.asarray(m.faces, np.int32),
                    "dense_points": rng.uniform(-0.5, 0.5, (50, 3)).astype(np.float16)})
    return out


def test_score_recon_reference_samples_are_the_same_in_either_layout(tmp_path):
    rows = _rows()
    a = open_dataset(_dataset(tmp_path / "plain", [(PLAIN, rows)]))
    b = open_dataset(_dataset(tmp_path / "coded", [(CODED, rows)]))
    ra = list(a.iter_shapes(columns=["shape_id", "mesh_vertices", "mesh_faces", "dense_points"], batch_size=1))
    rb = list(b.iter_shapes(columns=["shape_id", "mesh_vertices", "mesh_faces", "dense_points"], batch_size=1))
    for x, y, r in zip(ra, rb, rows):
        for c in ("mesh_vertices", "mesh_faces", "dense_points"):
            assert same(x[c], r[c]) and same(y[c], r[c]), c
        sx, _ = reference_surface(x, 0.5, 0.5)
        sy, _ = reference_surface(y, 0.5, 0.5)
        px, nx = sample_points(sx, 500, np.random.default_rng(7))
        py, ny = sample_points(sy, 500, np.random.default_rng(7))
        assert same(px, py) and same(nx, ny)
    assert same(b.array("dense_points"), np.stack([r["dense_points"] for r in rows]))


def test_shards_in_two_layouts_fail_in_one_line_naming_the_stage(tmp_path):
    rows = _rows(4)
    for name, stage, cols in (("dense_points", "dense", CODED[:2] + PLAIN[2:]),
                              ("mesh_faces", "watertight", [MESH_COLUMNS[0], PLAIN[1], DENSE])):
        mixed = open_dataset(_dataset(tmp_path / name, [(CODED, rows[:2]), (cols, rows[2:])]))
        with pytest.raises(UserError) as e:
            mixed.shapes(columns=[name])
        msg = str(e.value)
        assert "\n" not in msg and f"column {name} in two layouts" in msg and f"recompute stage {stage}" in msg
        # shard by shard (each with its own field metadata) the values are right
        got = [r[name] for r in mixed.iter_shapes(columns=[name])]
        assert all(same(g, r[name]) for g, r in zip(got, rows))


def test_a_layout_this_version_does_not_know_is_one_line():
    col = MESH_COLUMNS[1]
    arr = col.encode([np.zeros((2, 3), np.int32)])
    field = col.arrow_field()
    bad = field.with_metadata({**field.metadata, b"gem3d.layout": b"row_delta_v9"})
    with pytest.raises(ValueError, match=r"column mesh_faces: stored layout 'row_delta_v9' .* upgrade gem3d-bench"):
        decode_array_column(arr, bad)


def test_marching_cubes_mesh_is_smaller_in_the_layouts(tmp_path):
    """The point of row_delta: a marching-cubes mesh's faces (in the order skimage writes them) store in fewer
    bytes than delta-packed (schema version 3). The vertices of this small mesh (5,648, on a 48³ grid) are not
    smaller planar (29.4 KB against 23.1 plain: zstd finds its repeated 4-byte grid values across the rows); on
    the 41 ShapeNet fixtures (36k to 100k vertices) planar is 0.78 of plain at the median, 1.06 at worst
    (bench/storage.py, docs/SCALING.md), so only the round trip is asserted for them."""
    from skimage.measure import marching_cubes

    g = np.linspace(-1, 1, 48)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    vol = (np.sqrt(x ** 2 + y ** 2) - 0.6) ** 2 + z ** 2 - 0.09  # a torus
    v, f, _, _ = marching_cubes(vol, 0.0)
    v, f = (v / 47 - 0.5).astype(np.float32), f.astype(np.int32)
    sizes = {}
    for tag, cols in (("old", [Column("mesh_vertices", "float32", (-1, 3), layout=""),
                               Column("mesh_faces", "int32", (-1, 3), layout="")]), ("new", MESH_COLUMNS)):
        for c, val in zip(cols, (v, f)):
            t = pa.table([c.encode([val])], schema=arrow_schema([c]))
            write_parquet_atomic(t, tmp_path / f"{tag}_{c.name}.parquet")
            sizes[tag, c.name] = (tmp_path / f"{tag}_{c.name}.parquet").stat().st_size
            back = pq.read_table(tmp_path / f"{tag}_{c.name}.parquet")
            assert same(decode_array_column(back.column(c.name), back.schema.field(c.name))[0], val)
    assert sizes["new", "mesh_faces"] < 0.8 * sizes["old", "mesh_faces"], sizes


def test_work_files_of_an_older_layout_are_recoded_when_a_shard_is_assembled(tmp_path):
    """A run resumed across schema versions (or --retry-failed reopening an older shard) leaves per-shape work
    files whose columns are stored plain; the shard is written in the current layouts with the same values (a
    cast would relabel the plain values as codes: planar keeps the Arrow type)."""
    rows = _rows(3)
    for i, (cols, row) in enumerate(((PLAIN, rows[0]), (CODED, rows[1]), (PLAIN, rows[2]))):
        cols = BASE_COLUMNS + cols
        write_ipc_atomic(pa.Table.from_arrays([c.encode([row.get(c.name)]) for c in cols], schema=arrow_schema(cols)),
                         work_file(tmp_path, 0, i, ok=True))
    assert assemble_shard(tmp_path, 0, 1, arrow_schema(BASE_COLUMNS + CODED), arrow_schema(FAILURE_COLUMNS),
                          {}) == (3, 0)
    back = pq.read_table(tmp_path / "shapes" / "part-00000-of-00001.parquet")
    for c in CODED:
        f = back.schema.field(c.name)
        assert f.metadata[b"gem3d.layout"] == c.layout.encode() and Column.from_field(f) == c
        got = decode_array_column(back.column(c.name), f)
        assert all(same(g, r[c.name]) for g, r in zip(got, rows)), c.name
    with pytest.raises(ValueError, match=r"field shape_id \(string\) has no gem3d.shape"):
        Column.from_field(back.schema.field("shape_id"))
