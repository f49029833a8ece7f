"""Column specs of the shapes table and their Arrow encoding.

Array columns are stored flat so that readers get numpy arrays back without a
Python loop per row:

* fixed shape, e.g. ``surface_points (2048, 3) float32`` → ``fixed_size_list<float32>[6144]``;
  decoding is one ``reshape`` of the child buffer to ``(n_rows, 2048, 3)``.
* variable leading dimension, e.g. ``mesh_vertices (V, 3) float32`` (shape ``(-1, 3)``)
  → ``list<float32>``; decoding splits one flat buffer at the list offsets (views).

The logical shape and dtype of each array column live in the Arrow field
metadata (``gem3d.shape``, ``gem3d.dtype``), so any reader can restore them.
Packed-bit columns (``dtype="bits"``) are stored as uint8 from ``np.packbits``
along the last axis; ``shape`` is the unpacked shape.
A column with a ``layout`` (field metadata ``gem3d.layout``) stores its rows transformed, losslessly:
``tour_delta`` (:mod:`.tour_delta`, ``ray_distances`` since schema version 3) stores an (M, D) float16 table
as ``fixed_size_list<uint16>[D + M + M·D]`` (column and row orders, then the coded bit patterns);
``row_delta`` / ``planar`` (:mod:`.array_delta`, since schema version 4: ``mesh_faces``; ``mesh_vertices``,
``dense_points``) store an (n, k) array in its order as uint32 differences along the rows (``list<uint32>``), or
transposed (the same dtype); ``tour_entropy`` (:mod:`.tour_entropy`, ``ray_distances`` since schema version 5)
stores the same tours and residuals as ``tour_delta``, Huffman-coded per context, one ``large_binary`` value a row.
:func:`decode_array_column` gives the arrays back, bit for
bit. Plain Parquet readers see the codes. Which columns get a layout is the store's choice
(:data:`STORED_FORMATS`, by column name), unless a stage names one.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from ..common.errors import UserError
from . import array_delta, tour_entropy
from .tour_delta import LAYOUT, MAX_SIDE, decode_tables, encode_table, stored_size

# 2: durations named seconds_<what> (failures.seconds → seconds_total); watertight_genus and
#    watertight_seconds dropped (duplicates of genus and seconds_watertight). Readers of version 1: reader.py.
# 3: ray_distances stored in the tour_delta layout (issue #24; the same float16 values). The layout is named in
#    each shard's field metadata, so version 2 shards (plain float16) read as before.
# 4: mesh_faces, mesh_vertices and dense_points stored in the layouts of store/array_delta.py (issue #24; the
#    same values, in the same order), chosen by STORED_FORMATS; ray_pair_points and ray_pair_medial with the
#    byte-stream split (an encoding: any Parquet reader reads them as before).
#    Version 3 shards read as before (the layouts are named per shard).
# 5: ray_distances stored in the tour_entropy layout (issue #24; the tour_delta residuals Huffman-coded per
#    context, one large_binary value a row; the same float16 values), the store's choice (STORED_FORMATS) where
#    the stage leaves the layout unset. Shards of versions 3 and 4 read as before; a dataset whose shards mix
#    tour_delta and tour_entropy (a run resumed across versions) reads too (reader.py re-codes the column).
SCHEMA_VERSION = 5

_SCALARS = {
    "string": pa.string(),
    "int64": pa.int64(),
    "int32": pa.int32(),
    "float64": pa.float64(),
    "float32": pa.float32(),
    "bool": pa.bool_(),
}
_ARRAY_DTYPES = {
    "float16": pa.float16(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "uint8": pa.uint8(),
    "bits": pa.uint8(),
}
_LAYOUT_CHILD = {LAYOUT: pa.uint16(), array_delta.ROW_DELTA: pa.uint32()}

# The store's stored format of array columns by name (layout, Parquet encoding), used where a stage's Column
# leaves ``layout`` unset (None) and the dtype fits; measured by bench/storage.py (docs/SCALING.md, issue #24).
STORED_FORMATS = {
    "ray_distances": (tour_entropy.LAYOUT, ""),  # an entropy-coded byte string: no Parquet encoding applies
    "mesh_faces": (array_delta.ROW_DELTA, "BYTE_STREAM_SPLIT"),
    "mesh_vertices": (array_delta.PLANAR, "BYTE_STREAM_SPLIT"),
    "dense_points": (array_delta.PLANAR, "BYTE_STREAM_SPLIT"),
    "ray_pair_points": ("", "BYTE_STREAM_SPLIT"),
    "ray_pair_medial": ("", "BYTE_STREAM_SPLIT"),  # int32 indices < 2^16: two zero byte streams (was delta-packed)
}


def _format_fits(layout: str, dtype: str, shape: tuple[int, ...]) -> bool:
    if layout in (LAYOUT, tour_entropy.LAYOUT):
        return dtype == "float16" and len(shape) == 2 and shape[0] > 0 and max(shape) <= MAX_SIDE
    if layout == array_delta.ROW_DELTA:
        return len(shape) == 2 and dtype == "int32"
    if layout == array_delta.PLANAR:
        return len(shape) == 2 and dtype in ("float16", "float32", "float64", "int32", "int64")
    return layout == ""


@dataclass(frozen=True)
class Column:
    """One column of the shapes table.

    name : column name (the contract readers rely on)
    dtype : a scalar type (``string``, ``int64``, ``float64``, ``bool``, …) when ``shape`` is
        None, else the element dtype of an array column (``float32``, ``float16``, ``int32``, ``bits``)
    shape : None for scalars; a tuple for arrays, ``-1`` allowed only as the first entry
    doc : one line for ``inspect`` and the docs
    encoding : Parquet encoding of an array column's values ("" = the writer's rule for its dtype,
        ``store.writer.ARRAY_ENCODINGS``); kept in the field metadata (``gem3d.encoding``) for the writer
    layout : None (the default: the store's choice, :data:`STORED_FORMATS`, which also sets an unset
        ``encoding``), "" (values as they are), ``tour_delta`` (float16 (M, D) tables, :mod:`.tour_delta`),
        ``tour_entropy`` (the same tables, :mod:`.tour_entropy`; stored as ``large_binary``, ``encoding`` ignored)
        or a layout of :mod:`.array_delta`; readers decode it from the field metadata (``gem3d.layout``)
    """

    name: str
    dtype: str
    shape: tuple[int, ...] | None = None
    doc: str = ""
    encoding: str = ""
    layout: str | None = None

    def __post_init__(self):
        if self.layout is None:  # the store's choice for this name, where it fits the dtype and shape
            lay, enc = STORED_FORMATS.get(self.name, ("", ""))
            fits = self.shape is not None and _format_fits(lay, self.dtype, self.shape)
            object.__setattr__(self, "layout", lay if fits else "")
            if fits and not self.encoding:
                object.__setattr__(self, "encoding", enc)
        if self.layout == tour_entropy.LAYOUT:  # byte strings: no Parquet encoding of values applies
            object.__setattr__(self, "encoding", "")
        if self.shape is None:
            assert self.dtype in _SCALARS, (self.name, self.dtype)
        else:
            assert self.dtype in _ARRAY_DTYPES, (self.name, self.dtype)
            assert self.encoding in ("", "PLAIN", "BYTE_STREAM_SPLIT", "DELTA_BINARY_PACKED"), self.encoding
            assert all(s > 0 for s in self.shape[1:]), self.shape
            assert self.shape[0] == -1 or self.shape[0] > 0, self.shape
        if self.layout:
            assert self.shape is not None and _format_fits(self.layout, self.dtype, self.shape), \
                (self.name, self.layout, self.dtype, self.shape)

    @property
    def fixed(self) -> bool:
        return self.shape is not None and self.shape[0] != -1

    def stored_inner(self) -> int:
        """Number of stored elements per unit of the leading dimension (fixed: per row)."""
        assert self.shape is not None
        if self.layout == LAYOUT:
            return stored_size(self.shape)
        dims = list(self.shape)
        if self.dtype == "bits":
            dims[-1] = (dims[-1] + 7) // 8
        return int(np.prod(dims[1:] if not self.fixed else dims))

    def arrow_field(self) -> pa.Field:
        if self.shape is None:
            return pa.field(self.name, _SCALARS[self.dtype], nullable=True)
        meta = {b"gem3d.shape": json.dumps(list(self.shape)).encode(), b"gem3d.dtype": self.dtype.encode()}
        if self.layout == tour_entropy.LAYOUT:  # one byte string a row; no Parquet encoding of values
            meta[b"gem3d.layout"] = self.layout.encode()
            return pa.field(self.name, pa.large_binary(), nullable=True, metadata=meta)
        child = self._child()
        typ = pa.list_(child, self.stored_inner()) if self.fixed else pa.list_(child)
        if self.encoding:
            meta[b"gem3d.encoding"] = self.encoding.encode()
        if self.layout:
            meta[b"gem3d.layout"] = self.layout.encode()
        return pa.field(self.name, typ, nullable=True, metadata=meta)

    def _child(self) -> pa.DataType:
        """The Arrow type of the stored values (a layout's codes, else the dtype's)."""
        return _LAYOUT_CHILD.get(self.layout, _ARRAY_DTYPES[self.dtype])

    # -- encoding ---------------------------------------------------------------------
    def encode(self, values: list) -> pa.Array:
        """values : list of per-row values (scalars or numpy arrays of ``shape``; None = null)."""
        field = self.arrow_field()
        if self.shape is None:
            return pa.array(values, type=field.type)
        if self.layout == tour_entropy.LAYOUT:
            rows = []
            for v in values:
                if v is not None:
                    v = np.asarray(v)
                    self.check(v)
                    v = tour_entropy.encode_table(v.astype(np.float16, copy=False))
                rows.append(v)
            return pa.array(rows, type=pa.large_binary())
        child = self._child()
        np_dtype = np.uint8 if self.dtype == "bits" else child.to_pandas_dtype()
        flat_parts, lengths, valid = [], [], []
        for v in values:
            if v is None:
                lengths.append(0)
                valid.append(False)
                continue
            a = np.asarray(v)
            self.check(a)
            if self.dtype == "bits":
                a = np.packbits(a.astype(bool), axis=-1)
            elif self.layout == LAYOUT:
                a = encode_table(a.astype(np.float16, copy=False))
            elif self.layout:
                a = array_delta.encode(self.layout, a.astype(self.dtype, copy=False))
            a = np.ascontiguousarray(a, dtype=np_dtype).reshape(-1)
            flat_parts.append(a)
            lengths.append(a.size)
            valid.append(True)
        flat = np.concatenate(flat_parts) if flat_parts else np.zeros(0, np_dtype)
        values_arr = pa.array(flat, type=child)
        mask = pa.array([not x for x in valid], type=pa.bool_())
        if self.fixed:
            n_inner = self.stored_inner()
            # nulls still need storage in a fixed-size list: pad with zeros
            if not all(valid):
                full = np.zeros(len(values) * n_inner, np_dtype)
                pos = 0
                for i, ok in enumerate(valid):
                    if ok:
                        full[i * n_inner:(i + 1) * n_inner] = flat[pos:pos + n_inner]
                        pos += n_inner
                values_arr = pa.array(full, type=child)
            arr = pa.FixedSizeListArray.from_arrays(values_arr, n_inner, mask=mask)
        else:
            offsets = np.zeros(len(values) + 1, np.int32)
            np.cumsum(lengths, out=offsets[1:])
            arr = pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), values_arr, mask=mask)
        return arr

    @classmethod
    def from_field(cls, field: pa.Field) -> "Column":
        """The array Column that wrote ``field`` (shape, dtype, encoding and layout from its metadata; no layout
        named = none, not the store's choice). ValueError naming the field when it is not a gem3d array column."""
        meta = field.metadata or {}
        if b"gem3d.shape" not in meta or b"gem3d.dtype" not in meta:
            raise ValueError(f"field {field.name} ({field.type}) has no gem3d.shape / gem3d.dtype metadata")
        return cls(field.name, meta[b"gem3d.dtype"].decode(), tuple(json.loads(meta[b"gem3d.shape"])),
                   encoding=meta.get(b"gem3d.encoding", b"").decode(), layout=meta.get(b"gem3d.layout", b"").decode())

    def check(self, a: np.ndarray) -> None:
        assert self.shape is not None
        want = self.shape
        ok = a.ndim == len(want) and all(w == -1 or w == s for w, s in zip(want, a.shape))
        assert ok, f"column {self.name}: array of shape {a.shape}, expected {want}"


def decode_array_column(arr: pa.ChunkedArray | pa.Array, field: pa.Field) -> list | np.ndarray:
    """Decode a stored array column to numpy without a per-row copy.

    Returns ``(n_rows, *shape)`` ndarray for fixed columns without nulls, else a list of
    per-row arrays (views into one buffer; ``None`` for null rows).
    """
    meta = field.metadata or {}
    shape = json.loads(meta[b"gem3d.shape"])
    dtype = meta[b"gem3d.dtype"].decode()
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks() if arr.num_chunks != 1 else arr.chunk(0)
    n = len(arr)
    null_mask = arr.is_null().to_numpy(zero_copy_only=False) if arr.null_count else None
    layout = meta.get(b"gem3d.layout", b"").decode()
    if layout and not _layout_readable(layout, arr.type, shape):
        raise UserError(f"column {field.name}: stored layout {layout!r} of type {arr.type} is not one this "
                        f"gem3d-bench reads ({LAYOUT!r} in fixed-size lists, {tour_entropy.LAYOUT!r} in binary, "
                        f"{', '.join(array_delta.LAYOUTS)} of 2-D arrays); upgrade gem3d-bench")
    if layout == tour_entropy.LAYOUT:  # one byte string a row: decoded from the Arrow buffers, no copy
        if n == 0:
            return np.zeros((0, *shape), np.float16)
        wide = pa.types.is_large_binary(arr.type)
        offsets = np.frombuffer(arr.buffers()[1], np.int64 if wide else np.int32)[arr.offset:arr.offset + n + 1]
        data = arr.buffers()[2]
        out = tour_entropy.decode_rows(np.frombuffer(data, np.uint8) if data is not None else np.zeros(0, np.uint8),
                                       offsets.astype(np.int64), tuple(shape), null=null_mask)
        return _with_nulls(out, null_mask)
    if layout == LAYOUT:
        if n == 0:  # (a filter may leave a shard no row)
            return np.zeros((0, *shape), np.float16)
        flat = arr.flatten() if arr.null_count == 0 else arr.values[arr.offset * arr.type.list_size:
                                                                    (arr.offset + n) * arr.type.list_size]
        if flat.null_count:  # a null row read back from Parquet has null children: its zero padding
            flat = flat.fill_null(0)
        out = decode_tables(flat.to_numpy(zero_copy_only=False).reshape(n, -1), tuple(shape))
        return _with_nulls(out, null_mask)
    if pa.types.is_fixed_size_list(arr.type):
        flat = arr.flatten() if arr.null_count == 0 else arr.values[arr.offset * arr.type.list_size:
                                                                    (arr.offset + n) * arr.type.list_size]
        values = flat.to_numpy(zero_copy_only=False)
        stored = list(shape)
        if dtype == "bits":
            stored[-1] = (stored[-1] + 7) // 8
        if layout == array_delta.PLANAR:  # (n, k, N) → (n, N, k), one transpose of the block
            out = np.ascontiguousarray(values.reshape(n, stored[1], stored[0]).transpose(0, 2, 1))
        else:
            out = values.reshape(n, *stored)
        if dtype == "bits":
            out = np.unpackbits(out, axis=-1, count=shape[-1]).astype(bool)
        return _with_nulls(out, null_mask)
    # variable leading dimension
    offsets = arr.offsets.to_numpy()
    values = arr.values.to_numpy(zero_copy_only=False)
    inner = list(shape[1:])
    if dtype == "bits":
        inner[-1] = (inner[-1] + 7) // 8
    k = int(np.prod(inner)) if inner else 1
    parts = np.split(values[offsets[0]:offsets[-1]], offsets[1:-1] - offsets[0])
    res: list = []
    for i, p in enumerate(parts):
        if null_mask is not None and null_mask[i]:
            res.append(None)
            continue
        if layout:  # one row's codes → its (m, k) array, in its order
            a = array_delta.decode(layout, p, (len(p) // k, k), np.dtype(dtype))
        else:
            a = p.reshape(-1, *inner) if inner else p
        if dtype == "bits":
            a = np.unpackbits(a, axis=-1, count=shape[-1]).astype(bool)
        res.append(a)
    assert k > 0
    return res


def _with_nulls(out: np.ndarray, null_mask: np.ndarray | None):
    """A fixed-shape block (n, ...) as it is, or with null rows: a list of its rows with None where null."""
    if null_mask is None:
        return out
    return [None if null_mask[i] else out[i] for i in range(len(out))]


def _layout_readable(layout: str, typ: pa.DataType, shape: list) -> bool:
    """Whether this gem3d-bench decodes ``layout`` stored as Arrow type ``typ`` for the logical ``shape``."""
    if layout == LAYOUT:
        return pa.types.is_fixed_size_list(typ)
    if layout == tour_entropy.LAYOUT:
        return (pa.types.is_large_binary(typ) or pa.types.is_binary(typ)) and len(shape) == 2
    if layout not in array_delta.LAYOUTS or len(shape) != 2:
        return False
    if layout == array_delta.PLANAR:
        return pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ)
    return pa.types.is_list(typ) and typ.value_type == pa.uint32()


# Columns every shapes table has, whatever stages ran (the #2 contract).
BASE_COLUMNS = [
    Column("shape_id", "string", doc="dataset-unique id (ShapeNet: <synset>/<model_id>)"),
    Column("dataset", "string", doc="shapenet | thingi10k | folder"),
    Column("category", "string", doc="category name (ShapeNet name, folder level, …)"),
    Column("synset", "string", doc="ShapeNet synset id, else null"),
    Column("split", "string", doc="train | val | test | null"),
    Column("source_path", "string", doc="input file, as given"),
    Column("source_sha256", "string", doc="sha256 of the input file's bytes"),
    Column("source_genus", "int64", doc="genus from dataset metadata, -1 where undefined"),
    Column("license", "string", doc="licence, SPDX-like (metadata: Thingi10K, Objaverse; else a glTF's "
                                    "asset.extras), else null"),
    # attribution (Objaverse metadata or a glTF's asset.extras), null where the dataset does not say
    Column("source_title", "string", doc="title of the source object (attribution), else null"),
    Column("source_author", "string", doc="author of the source object (attribution), else null"),
    Column("source_url", "string", doc="where the source object is published (attribution), else null"),
]

FAILURE_COLUMNS = [
    Column("shape_id", "string"),
    Column("dataset", "string"),
    Column("category", "string"),
    Column("split", "string"),
    Column("source_path", "string"),
    Column("stage", "string", doc="stage that failed (load, normalize, …, timeout, memory, worker)"),
    Column("error_type", "string"),
    Column("message", "string"),
    Column("seconds_total", "float64", doc="wall time until the failure"),
    Column("retryable", "bool", doc="the run's fault, not the shape's (timeout, memory cap, crashed worker): "
                                    "--retry-failed re-runs it; false = a property of the shape (permanent)"),
]


def arrow_schema(columns: list[Column], metadata: dict[str, str] | None = None) -> pa.Schema:
    fields = [c.arrow_field() for c in columns]
    md = {k.encode(): v.encode() for k, v in (metadata or {}).items()}
    return pa.schema(fields, metadata=md or None)
