"""Bytes per shape of the shapes table with every column PLAIN (the writer before issue #24) and with the
writer's encodings now (``store.writer.column_encodings``), both zstd, on one preprocessed dataset, in the
same run; and a check that the values read back are the same, bit for bit (so the model's targets are too).

Run: .venv/bin/python bench/storage.py --data DATASET [--json]
(without --data: preprocesses the 7 ShapeNet mug fixtures into a temporary folder first, about a minute).
"""
from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gem3d_bench.pipelines.stages.raycast import RaycastConfig, columns as raycast_columns  # noqa: E402
from gem3d_bench.store.reader import open_dataset  # noqa: E402
from gem3d_bench.store.writer import ROW_GROUP_SIZE, column_encodings  # noqa: E402

SHARED = ROOT.parent / "shared" / "data" / "shapenet"


def with_current_fields(table: pa.Table) -> pa.Table:
    """``table`` with the raycast columns' fields as the stage declares them now (their encoding metadata)."""
    if "ray_distances" not in table.column_names:
        return table
    shape = json.loads(table.schema.field("ray_distances").metadata[b"gem3d.shape"])
    cfg = RaycastConfig(num_points=shape[0], num_directions=shape[1])
    for col in raycast_columns(cfg):
        i = table.schema.get_field_index(col.name)
        table = table.set_column(i, col.arrow_field(), table.column(i))
    return table


def column_bytes(table: pa.Table, encodings: bool) -> tuple[dict[str, int], pa.Table]:
    """Compressed bytes of each column written alone (zstd, the writer's row groups), and the table read back."""
    out, back = {}, []
    for name in table.column_names:
        one = table.select([name])
        buf = io.BytesIO()
        enc = column_encodings(one.schema) if encodings else {}
        pq.write_table(one, buf, compression="zstd", row_group_size=ROW_GROUP_SIZE, use_dictionary=False,
                       column_encoding=enc or None)
        out[name] = len(buf.getvalue())
        back.append(pq.read_table(io.BytesIO(buf.getvalue())).column(0))
    return out, pa.table(back, names=table.column_names)


def bit_equal(x: pa.ChunkedArray, y: pa.ChunkedArray) -> bool:
    """The same values bit for bit (NaN included, which ``equals`` counts as different), nulls and offsets."""
    if x.equals(y):
        return True
    x, y = x.combine_chunks(), y.combine_chunks()
    if x.type != y.type or x.null_count != y.null_count or not x.is_null().equals(y.is_null()):
        return False
    if pa.types.is_list(x.type) or pa.types.is_fixed_size_list(x.type):
        if pa.types.is_list(x.type) and not x.offsets.equals(y.offsets):
            return False
        x, y = x.flatten(), y.flatten()
    xv, yv = x.to_numpy(zero_copy_only=False), y.to_numpy(zero_copy_only=False)
    return xv.dtype == yv.dtype and xv.dtype.kind in "fiub" and np.array_equal(xv.view(np.uint8), yv.view(np.uint8))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="a preprocessed dataset (all stages)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = str(Path(tmp) / "ds")
            subprocess.run([sys.executable, "-m", "gem3d_bench", "preprocess", "--dataset", "shapenet",
                            "--root", str(SHARED / "ShapeNetCore.v2"), "--splits", str(SHARED / "splits"),
                            "--categories", "mug", "--out", data, "--workers", "1"], check=True, cwd=ROOT,
                           stdout=subprocess.DEVNULL)
        table = with_current_fields(open_dataset(data).table())
    n = table.num_rows
    before, back_b = column_bytes(table, encodings=False)
    after, back_a = column_bytes(table, encodings=True)
    same = all(bit_equal(back_a.column(c), back_b.column(c)) for c in table.column_names)
    tb, ta = sum(before.values()) / n / 1024, sum(after.values()) / n / 1024
    if args.json:
        print(json.dumps({"bench": "storage", "shapes": n, "kib_per_shape_before": tb, "kib_per_shape_after": ta,
                          "columns_before": before, "columns_after": after, "values_identical": same,
                          "encodings": column_encodings(table.schema)}))
        return
    print(f"{n} shapes of {data}; KiB a shape (zstd), before = every column PLAIN, after = the writer's encodings")
    print(f"{'column':28s} {'before':>9s} {'after':>9s} {'ratio':>6s}")
    for c in sorted(before, key=lambda c: -before[c]):
        if before[c] / n >= 1024:
            print(f"{c:28s} {before[c] / n / 1024:9.1f} {after[c] / n / 1024:9.1f} {after[c] / before[c]:6.2f}")
    print(f"{'total (all columns)':28s} {tb:9.1f} {ta:9.1f} {ta / tb:6.2f}   ({tb * 1024 / 1e6:.2f} MB -> "
          f"{ta * 1024 / 1e6:.2f} MB a shape)")
    print(f"encodings: {column_encodings(table.schema)}; values read back identical: {same}")


if __name__ == "__main__":
    main()
