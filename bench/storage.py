"""Bytes per shape of the shapes table in five stored formats, on one preprocessed dataset, in the same run,
and checks that every format gives the readers the same values, bit for bit, and the model the same items.

Formats (each column written alone, zstd, the writer's row groups):

* ``plain``  — every column PLAIN (the writer before issue #24);
* ``v2``     — the Parquet encodings of schema version 2 (``store.writer.column_encodings``: delta-packed int32
  arrays, ``ray_distances`` float16 with the byte-stream split);
* ``v3``     — schema version 3: as ``v2``, ``ray_distances`` in the ``tour_delta`` layout (``store/tour_delta.py``:
  columns along a tour, bit patterns delta-coded, then the byte split);
* ``v4``     — schema version 4: as ``v3``, and the store's formats (``store.schema.STORED_FORMATS``):
  ``mesh_faces`` / ``mesh_vertices`` / ``dense_points`` in the layouts of ``store/array_delta.py`` (``row_delta``;
  ``planar``), ``ray_pair_points`` and ``ray_pair_medial`` with the byte split;
* ``v5``     — schema version 5, what the store chooses now: as ``v4``, ``ray_distances`` in the ``tour_entropy``
  layout (``store/tour_entropy.py``: the ``tour_delta`` residuals Huffman-coded per context, one byte string a row).

Checks: each column read back and decoded (``store.schema.decode_array_column``) equals the dataset's values in
every format (bit patterns, NaN included); with ``--model-check`` (default) the dataset is written twice, once
``v4`` and once ``v5``, and ``model.data.ShapeDataset`` (autoencoder, its default options) gives identical items
(every tensor, bit for bit) for every shape in two epochs. Also times encoding (``Column.encode``) and decoding
per shape in process CPU seconds of ``ray_distances`` and of the layout columns, and (``ray_timing``) the
``ray_distances`` of ``v4`` (``tour_delta``) against ``v5`` (``tour_entropy``) alternating in the same run:
encoding a shape, and reading (Parquet, the writer's settings, 8 shapes a file) plus decoding, best of 3
rounds. ``--options`` also sizes
lossless alternatives for ``dense_points``, ``dense_normals`` and ``ray_pair_points`` (byte split, planar, zstd
levels 9 and 19) and the columns a training store without ``mesh_*`` / ``dense_normals`` would keep.

``--compare-store`` (the training store, ``preprocess --store training``: no ``mesh_vertices`` / ``mesh_faces`` /
``dense_normals``) instead preprocesses the mug fixtures twice in the same run, with the default store and with
``--store training``, and reports each folder's bytes a shape (all files, and ``shapes/``), the preprocess wall
time of each, that every column the training store keeps is identical (NaN included), and that
``model.data.ShapeDataset`` gives identical items (autoencoder and latent, default options, 2 epochs) from both.

Run: .venv/bin/python bench/storage.py --data DATASET [--json] [--no-model-check] [--options]
(without --data: preprocesses the 7 ShapeNet mug fixtures into a temporary folder first, about a minute);
.venv/bin/python bench/storage.py --compare-store [--json] (about two minutes).
"""
from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gem3d_bench.store.reader import open_dataset  # noqa: E402
from gem3d_bench.store.schema import STORED_FORMATS, Column, decode_array_column  # noqa: E402
from gem3d_bench.store import tour_entropy  # noqa: E402
from gem3d_bench.store.tour_delta import LAYOUT, encode_table  # noqa: E402
from gem3d_bench.store.writer import ROW_GROUP_SIZE, column_encodings  # noqa: E402

SHARED = ROOT.parent / "shared" / "data" / "shapenet"
FORMATS = ("plain", "v2", "v3", "v4", "v5")
CORPUS = {"ShapeNet": 51_209, "Thingi10K": 10_000}  # the 3DILG split lists + Thingi10K: docs/SCALING.md
LAYOUT_COLUMNS = ("ray_distances", *(c for c, (lay, _) in STORED_FORMATS.items() if lay))  # timed per format
NOT_FOR_TRAINING = ("mesh_vertices", "mesh_faces", "dense_normals")  # model.data never reads them


def column_for(field: pa.Field, fmt: str) -> Column | None:
    """The Column that writes ``field``'s values in format ``fmt`` (None: a scalar column, stored as it is)."""
    meta = field.metadata or {}
    if b"gem3d.shape" not in meta:
        return None
    shape = tuple(json.loads(meta[b"gem3d.shape"]))
    dtype = meta[b"gem3d.dtype"].decode()
    enc = meta.get(b"gem3d.encoding", b"").decode()
    if field.name in STORED_FORMATS:  # a v4 dataset's metadata names the v4 encoding: not the older formats'
        enc = ""
    if field.name == "ray_distances":
        enc = "BYTE_STREAM_SPLIT"
    if fmt == "v4":  # the store's choice (layout None), the raycast stage's own layout for its distances
        return Column(field.name, dtype, shape, encoding=enc, layout=LAYOUT if field.name == "ray_distances" else None)
    if fmt == "v5":  # the store's choice for every column (ray_distances: tour_entropy)
        return Column(field.name, dtype, shape, encoding=enc, layout=None)
    layout = LAYOUT if fmt == "v3" and field.name == "ray_distances" else ""
    return Column(field.name, dtype, shape, encoding="" if fmt == "plain" else enc, layout=layout)


def logical(table: pa.Table) -> dict[str, object]:
    """name → decoded values (arrays: an (n, ...) block or a list of rows) or the Arrow column (scalars)."""
    out = {}
    for f in table.schema:
        col = table.column(f.name)
        out[f.name] = decode_array_column(col, f) if b"gem3d.shape" in (f.metadata or {}) else col
    return out


def encoded(table: pa.Table, values: dict, fmt: str) -> tuple[pa.Table, dict]:
    """The table in format ``fmt`` and the CPU seconds of encoding each of :data:`LAYOUT_COLUMNS`."""
    arrays, fields, t_rd = [], [], {}
    for f in table.schema:
        c = column_for(f, fmt)
        if c is None:
            arrays.append(table.column(f.name))
            fields.append(f)
            continue
        rows = list(values[f.name])
        t = time.process_time()
        arrays.append(c.encode(rows))
        if f.name in LAYOUT_COLUMNS:
            t_rd[f.name] = time.process_time() - t
        fields.append(c.arrow_field())
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields)), t_rd


def write(t: pa.Table, fmt: str) -> bytes:
    buf = io.BytesIO()
    enc = column_encodings(t.schema) if fmt != "plain" else {}
    pq.write_table(t, buf, compression="zstd", row_group_size=ROW_GROUP_SIZE, use_dictionary=False,
                   column_encoding=enc or None)
    return buf.getvalue()


def same_values(a, b) -> bool:
    """Decoded values equal bit for bit (arrays by their bytes, so NaN and -0 count; scalars by Arrow)."""
    if isinstance(a, (pa.ChunkedArray, pa.Array)):
        return a.equals(b)
    ra = list(a) if not isinstance(a, np.ndarray) else list(a)
    rb = list(b) if not isinstance(b, np.ndarray) else list(b)
    if len(ra) != len(rb):
        return False
    for x, y in zip(ra, rb):
        if (x is None) != (y is None):
            return False
        if x is not None and not (x.dtype == y.dtype and x.shape == y.shape
                                  and np.array_equal(np.ascontiguousarray(x).view(np.uint8),
                                                     np.ascontiguousarray(y).view(np.uint8))):
            return False
    return True


def column_sizes(table: pa.Table, values: dict, fmt: str) -> dict:
    t, t_enc = encoded(table, values, fmt)
    sizes, same = {}, {}
    t_dec = {}
    for name in t.column_names:
        raw = write(t.select([name]), fmt)
        sizes[name] = len(raw)
        back = pq.read_table(io.BytesIO(raw))
        f = back.schema.field(name)
        tt = time.process_time()
        dec = decode_array_column(back.column(name), f) if b"gem3d.shape" in (f.metadata or {}) else back.column(name)
        if name in LAYOUT_COLUMNS:
            t_dec[name] = time.process_time() - tt
        same[name] = same_values(dec, values[name])
    return {"bytes": sizes, "identical": all(same.values()), "different": sorted(c for c, ok in same.items() if not ok),
            "table": t, "encode_s": t_enc, "decode_s": t_dec}


def option_sizes(values: dict, n: int) -> dict:
    """KiB a shape of lossless alternatives for the large float columns the v4 formats leave (``--options``)."""
    out = {}
    for name in ("dense_points", "dense_normals", "ray_pair_points"):
        if name not in values or not isinstance(values[name], np.ndarray):
            continue
        a = values[name]  # (n, N, 3)
        variants = {"rows": a.reshape(n, -1), "planar": np.ascontiguousarray(a.transpose(0, 2, 1)).reshape(n, -1)}
        res = {}
        for vname, flat in variants.items():
            for enc in ("PLAIN", "BYTE_STREAM_SPLIT"):
                for level in (None, 9, 19):
                    arr = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), flat.shape[1])
                    buf = io.BytesIO()
                    t = time.process_time()
                    pq.write_table(pa.table({"c": arr}), buf, compression="zstd", compression_level=level,
                                   row_group_size=ROW_GROUP_SIZE, use_dictionary=False,
                                   column_encoding={"c.list.element": enc})
                    cpu = time.process_time() - t
                    res[f"{vname} {enc} zstd {level or 'default'}"] = {"kib": len(buf.getvalue()) / n / 1024,
                                                                       "write_ms": cpu / n * 1e3}
        out[name] = res
    return out


def ray_timing(values: dict, rounds: int = 3) -> dict:
    """CPU ms a shape of ``ray_distances`` in ``tour_delta`` (v4) and ``tour_entropy`` (v5), alternating in one
    run: encoding (``Column.encode``, each shape, both layouts in turn) and reading + decoding (Parquet files of 8
    shapes, one row group, written as the writer does; ``pq.read_table`` + ``decode_array_column``), each file in
    both layouts in turn (the order swapped every round), the best of ``rounds`` rounds over all files; also the
    Parquet bytes a shape of the v5 column with and without zstd (``compression="none"``)."""
    rows = list(values["ray_distances"])
    shape = tuple(rows[0].shape)
    cols = {"tour_delta": Column("ray_distances", "float16", shape, encoding="BYTE_STREAM_SPLIT", layout=LAYOUT),
            "tour_entropy": Column("ray_distances", "float16", shape, layout=tour_entropy.LAYOUT)}
    enc = {k: 0.0 for k in cols}
    files = {k: [] for k in cols}
    raw_bytes = 0
    for g in range(0, len(rows), ROW_GROUP_SIZE):
        group = rows[g:g + ROW_GROUP_SIZE]
        arrays = {k: [] for k in cols}
        for r in group:
            for k, c in cols.items():
                t = time.process_time()
                arrays[k].append(c.encode([r]))
                enc[k] += time.process_time() - t
        for k, c in cols.items():
            t = pa.table({"ray_distances": pa.concat_arrays(arrays[k])}, schema=pa.schema([c.arrow_field()]))
            buf = io.BytesIO()
            pq.write_table(t, buf, compression="zstd", row_group_size=ROW_GROUP_SIZE, use_dictionary=False,
                           column_encoding=column_encodings(t.schema) or None)
            files[k].append(buf.getvalue())
            if k == "tour_entropy":
                raw = io.BytesIO()
                pq.write_table(t, raw, compression="none", row_group_size=ROW_GROUP_SIZE, use_dictionary=False)
                raw_bytes += len(raw.getvalue())
    best = {k: float("inf") for k in cols}
    for rnd in range(rounds):
        spent = {k: 0.0 for k in cols}
        for i in range(len(files["tour_delta"])):
            for k in (list(cols) if rnd % 2 == 0 else list(cols)[::-1]):
                t = time.process_time()
                back = pq.read_table(io.BytesIO(files[k][i]))
                dec = decode_array_column(back.column("ray_distances"), back.schema.field("ray_distances"))
                spent[k] += time.process_time() - t
                want = rows[i * ROW_GROUP_SIZE:(i + 1) * ROW_GROUP_SIZE]
                assert all(np.array_equal(np.asarray(d).view(np.uint16), np.asarray(r).view(np.uint16))
                           for d, r in zip(dec, want))
        best = {k: min(best[k], spent[k]) for k in cols}
    n = len(rows)
    return {"encode_ms": {k: v / n * 1e3 for k, v in enc.items()},
            "read_decode_ms": {k: v / n * 1e3 for k, v in best.items()},
            "ratio_encode": enc["tour_entropy"] / enc["tour_delta"],
            "ratio_read_decode": best["tour_entropy"] / best["tour_delta"],
            "tour_entropy_kib_zstd": sum(map(len, files["tour_entropy"])) / n / 1024,
            "tour_entropy_kib_no_zstd": raw_bytes / n / 1024, "load_average": os.getloadavg()}


def model_items_identical(data: Path, tables: dict[str, pa.Table], tmp: Path) -> dict:
    """Write the dataset in formats v4 and v5 and compare ShapeDataset items, every shape, epochs 0 and 1."""
    import torch

    from gem3d_bench.model.data import ShapeDataset

    paths = {}
    for fmt in ("v4", "v5"):
        p = tmp / f"ds_{fmt}"
        (p / "shapes").mkdir(parents=True)
        shutil.copy(data / "manifest.json", p / "manifest.json")
        t = tables[fmt]
        n_shards = -(-t.num_rows // 8)
        for s in range(n_shards):
            pq.write_table(t.slice(s * 8, 8), p / "shapes" / f"part-{s:05d}-of-{n_shards:05d}.parquet",
                           compression="zstd", row_group_size=ROW_GROUP_SIZE, use_dictionary=False,
                           column_encoding=column_encodings(t.schema) or None)
        m = json.loads((p / "manifest.json").read_text())
        m["num_shards"] = n_shards
        (p / "manifest.json").write_text(json.dumps(m))
        paths[fmt] = p
    a, b = ShapeDataset(paths["v4"], "autoencoder", seed=0), ShapeDataset(paths["v5"], "autoencoder", seed=0)
    items = rays = 0
    for epoch in (0, 1):
        a.set_epoch(epoch)
        b.set_epoch(epoch)
        for i in range(len(a)):
            ia, ib = a[i], b[i]
            if sorted(ia) != sorted(ib):
                return {"identical": False, "items": items, "first_difference": [i, "keys"]}
            for k in ia:
                va, vb = ia[k], ib[k]
                ok = (va.dtype == vb.dtype and torch.equal(va, vb)) if isinstance(va, torch.Tensor) else va == vb
                if not ok:
                    return {"identical": False, "items": items, "first_difference": [i, k]}
            items += 1
            rays += int(ia["ray_target"].numel())
    return {"identical": True, "items": items, "ray_targets": rays}


def folder_bytes(path: Path) -> dict:
    """Bytes of every file under ``path`` and of its ``shapes/`` shards."""
    files = [f for f in path.rglob("*") if f.is_file()]
    return {"all": sum(f.stat().st_size for f in files),
            "shapes": sum(f.stat().st_size for f in (path / "shapes").glob("part-*.parquet"))}


def same_tables(a: pa.Table, b: pa.Table, columns: list[str]) -> list[str]:
    """The columns whose decoded values differ (bit patterns, NaN included)."""
    va, vb = logical(a.select(columns)), logical(b.select(columns))
    return [c for c in columns if not same_values(va[c], vb[c])]


def items_identical(a_path: Path, b_path: Path, task: str) -> dict:
    """ShapeDataset items (``task``, default options) of two datasets, every shape, epochs 0 and 1."""
    import torch

    from gem3d_bench.model.data import ShapeDataset

    a, b = ShapeDataset(a_path, task, seed=0), ShapeDataset(b_path, task, seed=0)
    if len(a) != len(b):
        return {"identical": False, "items": 0, "first_difference": "length"}
    items = 0
    for epoch in (0, 1):
        a.set_epoch(epoch)
        b.set_epoch(epoch)
        for i in range(len(a)):
            ia, ib = a[i], b[i]
            for k in set(ia) | set(ib):
                va, vb = ia.get(k), ib.get(k)
                ok = (isinstance(vb, torch.Tensor) and va.dtype == vb.dtype and torch.equal(va, vb)
                      if isinstance(va, torch.Tensor) else va == vb)
                if not ok:
                    return {"identical": False, "items": items, "first_difference": [i, k]}
            items += 1
    return {"identical": True, "items": items}


def compare_store(tmp: Path) -> dict:
    """Preprocess the mug fixtures with the default store and with ``--store training`` (same run) and compare."""
    runs = {}
    for name, extra in (("full", []), ("training", ["--store", "training"])):
        out = tmp / name
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "gem3d_bench", "preprocess", "--dataset", "shapenet",
                        "--root", str(SHARED / "ShapeNetCore.v2"), "--splits", str(SHARED / "splits"),
                        "--categories", "mug", "--out", str(out), "--workers", "1", *extra], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        runs[name] = {"seconds_preprocess": time.perf_counter() - t, **folder_bytes(out)}
    full, train = open_dataset(tmp / "full"), open_dataset(tmp / "training")
    n = len(full)
    ta, tb = full.table(), train.table()
    kept = [c for c in tb.column_names if not c.startswith("seconds_")]
    res = {"shapes": n, "left_out": [c for c in ta.column_names if c not in tb.column_names],
           "kept_columns_different": same_tables(ta, tb, kept),
           "model_items": {task: items_identical(tmp / "full", tmp / "training", task)
                           for task in ("autoencoder", "latent")}}
    for name, r in runs.items():
        res[name] = {**r, "kib_per_shape": r["all"] / n / 1024, "shapes_kib_per_shape": r["shapes"] / n / 1024,
                     "mb_per_shape": r["all"] / n / 1e6}
    res["ratio_training_to_full"] = runs["training"]["all"] / runs["full"]["all"]
    res["corpus_gb"] = {name: res[name]["mb_per_shape"] * sum(CORPUS.values()) / 1e3 for name in runs}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="a preprocessed dataset (all stages)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-model-check", action="store_true", help="skip the ShapeDataset comparison")
    ap.add_argument("--options", action="store_true", help="also size lossless alternatives of the dense columns")
    ap.add_argument("--compare-store", action="store_true",
                    help="instead: preprocess the mug fixtures with and without --store training and compare")
    args = ap.parse_args()
    if args.compare_store:
        with tempfile.TemporaryDirectory() as tmp:
            res = {"bench": "storage --compare-store", **compare_store(Path(tmp))}
        if args.json:
            print(json.dumps(res, indent=1))
            return
        print(f"{res['shapes']} mug fixtures, preprocessed twice in this run; --store training leaves out "
              f"{', '.join(res['left_out'])}")
        for name in ("full", "training"):
            r = res[name]
            print(f"{name:9s} {r['kib_per_shape']:8.1f} KiB a shape (folder; shapes/ {r['shapes_kib_per_shape']:.1f}), "
                  f"{r['mb_per_shape']:.2f} MB, preprocess {r['seconds_preprocess']:.0f} s; corpus "
                  f"{res['corpus_gb'][name]:.0f} GB")
        print(f"training / full: {res['ratio_training_to_full']:.3f}; kept columns different: "
              f"{res['kept_columns_different']}; model items: {res['model_items']}")
        return
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = str(Path(tmp) / "ds")
            subprocess.run([sys.executable, "-m", "gem3d_bench", "preprocess", "--dataset", "shapenet",
                            "--root", str(SHARED / "ShapeNetCore.v2"), "--splits", str(SHARED / "splits"),
                            "--categories", "mug", "--out", data, "--workers", "1"], check=True, cwd=ROOT,
                           stdout=subprocess.DEVNULL)
        ds = open_dataset(data)
        table = ds.table()
        shards = sum(f.stat().st_size for f in (Path(data) / "shapes").glob("part-*.parquet"))
        values = logical(table)
        n = table.num_rows
        encode_table(np.zeros((2, 3), np.float16))  # numba loads (or compiles) the kernels outside the timing
        tour_entropy.decode_tables([tour_entropy.encode_table(np.zeros((2, 3), np.float16))], (2, 3))
        res = {fmt: column_sizes(table, values, fmt) for fmt in FORMATS}
        timing = ray_timing(values) if "ray_distances" in values else None
        model = (model_items_identical(Path(data), {f: res[f]["table"] for f in ("v4", "v5")}, Path(tmp))
                 if not args.no_model_check else None)
        options = option_sizes(values, n) if args.options else None
    kib = {fmt: sum(r["bytes"].values()) / n / 1024 for fmt, r in res.items()}
    training = {fmt: sum(b for c, b in r["bytes"].items() if c not in NOT_FOR_TRAINING) / n / 1024
                for fmt, r in res.items()}
    total = sum(CORPUS.values())
    out = {"bench": "storage", "data": str(data), "shapes": n, "schema_version_of_data": ds.schema_version,
           "shards_as_written_kib_per_shape": shards / n / 1024,
           "kib_per_shape": kib, "mb_per_shape": {f: k * 1024 / 1e6 for f, k in kib.items()},
           "corpus_gb": {f: {**{c: k * 1024 * m / 1e9 for c, m in CORPUS.items()}, "total": k * 1024 * total / 1e9}
                         for f, k in kib.items()},
           "training_columns_kib_per_shape": training,
           "training_columns_mb_per_shape": {f: k * 1024 / 1e6 for f, k in training.items()},
           "columns_kib_per_shape": {f: {c: b / n / 1024 for c, b in r["bytes"].items()} for f, r in res.items()},
           "values_identical": {f: r["identical"] for f, r in res.items()},
           "values_different": {f: r["different"] for f, r in res.items()},
           "encode_ms_per_shape": {f: {c: s / n * 1e3 for c, s in r["encode_s"].items()} for f, r in res.items()},
           "decode_ms_per_shape": {f: {c: s / n * 1e3 for c, s in r["decode_s"].items()} for f, r in res.items()},
           "ray_timing": timing, "model_items": model, "options": options}
    if args.json:
        print(json.dumps(out, indent=1))
        return
    print(f"{n} shapes of {data} (schema version {ds.schema_version}); KiB a shape, each column alone, zstd")
    print(f"{'column':24s}" + "".join(f"{f:>9s}" for f in FORMATS) + "  v5/v4")
    cols = out["columns_kib_per_shape"]
    for c in sorted(cols["plain"], key=lambda c: -cols["plain"][c]):
        if cols["plain"][c] >= 1:
            print(f"{c:24s}" + "".join(f"{cols[f][c]:9.1f}" for f in FORMATS)
                  + f"  {cols['v5'][c] / cols['v4'][c]:5.2f}")
    print(f"{'total':24s}" + "".join(f"{kib[f]:9.1f}" for f in FORMATS) + f"  {kib['v5'] / kib['v4']:5.2f}")
    print(f"{'without mesh_*, dense_normals':24s}" + "".join(f"{training[f]:9.1f}" for f in FORMATS)
          + f"  {training['v5'] / training['v4']:5.2f}")
    print("MB a shape: " + ", ".join(f"{f} {out['mb_per_shape'][f]:.2f}" for f in FORMATS)
          + " (without mesh_*, dense_normals: " + ", ".join(
              f"{f} {out['training_columns_mb_per_shape'][f]:.2f}" for f in FORMATS)
          + f"); shards as written: {shards / n / 1e6:.2f} MB")
    print(f"corpus GB ({' + '.join(f'{c} {m:,}' for c, m in CORPUS.items())} = {total:,} shapes): " + ", ".join(
        f"{f} {g['total']:.0f} ({' + '.join(f'{g[c]:.0f}' for c in CORPUS)})" for f, g in out["corpus_gb"].items()))
    for kind in ("encode", "decode"):
        print(f"CPU ms a shape, {kind}: " + "; ".join(
            f"{f} " + ", ".join(f"{c} {v:.1f}" for c, v in out[f"{kind}_ms_per_shape"][f].items())
            for f in FORMATS if out[f"{kind}_ms_per_shape"][f]))
    if timing:
        print("ray_distances, alternating in this run (CPU ms a shape): encode " + ", ".join(
            f"{k} {v:.1f}" for k, v in timing["encode_ms"].items()) + f" ({timing['ratio_encode']:.2f}x); read + "
              "decode " + ", ".join(f"{k} {v:.1f}" for k, v in timing["read_decode_ms"].items())
              + f" ({timing['ratio_read_decode']:.2f}x); tour_entropy KiB a shape with zstd "
              f"{timing['tour_entropy_kib_zstd']:.1f}, without {timing['tour_entropy_kib_no_zstd']:.1f}; load average "
              f"{timing['load_average'][0]:.1f}")
    print(f"values read back identical: {out['values_identical']} (different: {out['values_different']}); "
          f"model items (v4 vs v5): {model}")
    for name, res_o in (options or {}).items():
        print(f"{name}: " + "; ".join(f"{k} {v['kib']:.1f} KiB ({v['write_ms']:.0f} ms)" for k, v in res_o.items()))


if __name__ == "__main__":
    main()
