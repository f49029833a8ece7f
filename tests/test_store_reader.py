"""The dataset reader: dataset-level arrays, old schema versions shown as the current one, user errors."""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gem3d_bench import open_dataset
from gem3d_bench.errors import UserError
from gem3d_bench.store.manifest import encode_array
from gem3d_bench.store.schema import FAILURE_COLUMNS, SCHEMA_VERSION


def write_dataset(root, version, shape_cols, failure_cols, arrays=None):
    """A hand-made dataset folder of schema ``version`` (what an older gem3d-bench wrote)."""
    (root / "shapes").mkdir(parents=True)
    (root / "failures").mkdir()
    pq.write_table(pa.table(shape_cols), root / "shapes" / "part-00000.parquet")
    pq.write_table(pa.table(failure_cols), root / "failures" / "part-00000.parquet")
    manifest = {"schema_version": version, "status": "complete", "num_shards": 1,
                "config": {"stages": {"normalize": {"frame": "sym_unit_cube"}}},
                "columns": [{"name": n} for n in shape_cols],
                "dataset_arrays": {k: encode_array(v) for k, v in (arrays or {}).items()}}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def test_dataset_array_round_trip(tmp_path):
    dirs = np.random.default_rng(0).normal(size=(7, 3)).astype(np.float32)
    root = write_dataset(tmp_path / "d", SCHEMA_VERSION, {"shape_id": ["a"], "genus": [0]},
                         {c.name: pa.array([], pa.string()) for c in FAILURE_COLUMNS},
                         {"ray_directions": dirs})
    ds = open_dataset(root)
    got = ds.dataset_array("ray_directions")
    assert got.dtype == np.float32 and got.shape == (7, 3)
    np.testing.assert_array_equal(got, dirs)
    with pytest.raises(KeyError, match=r"no dataset array 'nope'; have \['ray_directions'\]"):
        ds.dataset_array("nope")
    assert ds.frame == "sym_unit_cube" and ds.frame_half_extent == 1.0


def test_version_1_dataset_reads_as_the_current_schema(tmp_path):
    root = write_dataset(tmp_path / "v1", 1,
                         {"shape_id": ["a", "b"], "genus": [1, 2], "watertight_genus": [1, 2],
                          "watertight_seconds": [0.5, 0.7], "seconds_watertight": [0.6, 0.8]},
                         {"shape_id": ["c"], "stage": ["load"], "error_type": ["StageError"], "message": ["x"],
                          "seconds": [1.25]})
    ds = open_dataset(root)
    assert ds.schema_version == 1
    assert ds.columns == ["shape_id", "genus", "seconds_watertight"]  # the retired duplicates are hidden
    df = ds.shapes()
    assert list(df.columns) == ["shape_id", "genus", "seconds_watertight"] and df["genus"].tolist() == [1, 2]
    assert [r["shape_id"] for r in ds.iter_shapes()] == ["a", "b"]
    assert set(next(ds.iter_shapes())) == {"shape_id", "genus", "seconds_watertight"}
    with pytest.raises(UserError, match=r"unknown column\(s\) \['watertight_genus'\]"):
        ds.shapes(columns=["watertight_genus"])
    f = ds.failures()
    assert "seconds" not in f.columns and f["seconds_total"].tolist() == [1.25]


def test_newer_schema_and_bad_paths_are_user_errors(tmp_path):
    root = write_dataset(tmp_path / "v9", SCHEMA_VERSION + 7, {"shape_id": ["a"]}, {"shape_id": ["c"]})
    with pytest.raises(UserError, match=f"dataset schema version {SCHEMA_VERSION + 7} is newer"):
        open_dataset(root)
    with pytest.raises(UserError, match=r"dataset folder does not exist: .*nope"):
        open_dataset(tmp_path / "nope")
    with pytest.raises(UserError, match=r"not a gem3d-bench dataset \(no manifest.json\)"):
        open_dataset(tmp_path)


def test_filters_that_empty_a_batch_give_no_phantom_rows(tmp_path):
    # a row group the filters empty once decoded as one row with shape_id NaN (score recon then
    # paired it with the wrong reference)
    import pyarrow as pa

    from gem3d_bench.store.reader import table_to_frame
    from gem3d_bench.store.schema import Column, arrow_schema

    schema = arrow_schema([Column("shape_id", "string"), Column("points", "float32", (4, 3)),
                           Column("mesh_vertices", "float32", (-1, 3))])
    empty = schema.empty_table()
    df = table_to_frame(empty)
    assert len(df) == 0 and list(df.columns) == ["shape_id", "points", "mesh_vertices"]
    assert isinstance(empty, pa.Table)
