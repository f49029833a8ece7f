"""Reading a preprocessed dataset: ``open_dataset(path)``.

Array columns come back as numpy arrays of their documented shapes, decoded from
the flat Arrow buffers in one go (see :mod:`gem3d_bench.store.schema`): a
DataFrame column holds one view per row into a single contiguous block, and
:meth:`Dataset.array` returns the block itself, ``(n, *shape)``.

Only complete shards are visible, so a dataset can be read while a run is still
going. The files are plain Parquet: pyarrow, pandas and DuckDB read them directly.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import UserError
from ..common.frames import FRAMES
from .manifest import MANIFEST, CorruptDatasetError, decode_array, read_manifest
from .schema import SCHEMA_VERSION, decode_array_column

# What a dataset of an older schema version stores differently; the reader shows every version as the
# current one. shapes_dropped: duplicate columns no longer written; failures_renamed: old → new name.
LEGACY = {1: {"shapes_dropped": ("watertight_genus", "watertight_seconds"),
              "failures_renamed": {"seconds": "seconds_total"}}}


class Dataset:
    """A preprocessed dataset folder (``manifest.json``, ``shapes/``, ``failures/``)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_dir():
            raise UserError(f"dataset folder does not exist: {self.path}")
        m = read_manifest(self.path)
        if m is None:
            raise UserError(f"not a gem3d-bench dataset (no {MANIFEST}): {self.path}")
        self.manifest: dict = m
        self.schema_version = int(m.get("schema_version", 1))
        if self.schema_version > SCHEMA_VERSION:
            raise UserError(f"{self.path}: dataset schema version {self.schema_version} is newer than this "
                            f"gem3d-bench reads ({SCHEMA_VERSION}); upgrade gem3d-bench")
        self._legacy = LEGACY.get(self.schema_version, {})
        self._shape_files = sorted((self.path / "shapes").glob("part-*.parquet"))
        self._failure_files = sorted((self.path / "failures").glob("part-*.parquet"))

    # -- metadata --------------------------------------------------------------------------
    def _parquet(self, f: Path) -> pq.ParquetFile:
        """Open one shard, naming it (and the way out) when it cannot be read."""
        try:
            return pq.ParquetFile(f)
        except (OSError, pa.ArrowException) as e:
            raise CorruptDatasetError(f"{f} cannot be read ({type(e).__name__}: {e}); re-run the preprocess "
                                      "command on this folder to rebuild the shard") from None

    def _read(self, f: Path, **kw) -> pa.Table:
        self._parquet(f)  # a footer that does not open: one line naming the file
        try:
            return pq.read_table(f, **kw)
        except (OSError, pa.ArrowException) as e:
            raise CorruptDatasetError(f"{f} cannot be read ({type(e).__name__}: {e}); re-run the preprocess "
                                      "command on this folder to rebuild the shard") from None

    def __len__(self) -> int:
        return sum(self._parquet(f).metadata.num_rows for f in self._shape_files)

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, shapes={len(self)}, frame={self.frame!r})"

    @property
    def config(self) -> dict:
        return self.manifest["config"]

    @property
    def frame(self) -> str:
        return self.config.get("stages", {}).get("normalize", {}).get("frame", "unit_cube")

    @property
    def frame_half_extent(self) -> float:
        return FRAMES[self.frame]

    @property
    def columns(self) -> list[str]:
        dropped = self._legacy.get("shapes_dropped", ())
        return [c["name"] for c in self.manifest["columns"] if c["name"] not in dropped]

    @property
    def complete(self) -> bool:
        return self.manifest.get("status") == "complete" and len(self._shape_files) == self.manifest["num_shards"]

    def dataset_array(self, name: str) -> np.ndarray:
        """A dataset-level array from the manifest, e.g. ``ray_directions`` (D, 3) float32."""
        arrays = self.manifest.get("dataset_arrays", {})
        if name not in arrays:
            raise KeyError(f"no dataset array {name!r}; have {sorted(arrays)}")
        return decode_array(arrays[name])

    # -- reading ---------------------------------------------------------------------------
    def _filters(self, categories, splits):
        f = []
        if categories is not None:
            cats = [categories] if isinstance(categories, str) else list(categories)
            f.append(("category", "in", cats))
        if splits is not None:
            sp = [splits] if isinstance(splits, str) else list(splits)
            f.append(("split", "in", sp))
        return f or None

    def _check_columns(self, columns):
        if columns is None:
            return None
        columns = list(columns)
        unknown = [c for c in columns if c not in self.columns]
        if unknown:
            raise UserError(f"unknown column(s) {unknown}; this dataset has {self.columns}")
        return columns

    def table(self, columns=None, categories=None, splits=None) -> pa.Table:
        """The shapes table as Arrow (array columns still encoded)."""
        columns = self._check_columns(columns)
        if not self._shape_files:
            raise UserError(f"dataset {self.path} has no finished shards yet")
        if columns is None:
            columns = self.columns  # (for old datasets: without the retired columns)
        tables = [self._read(f, columns=columns, filters=self._filters(categories, splits))
                  for f in self._shape_files]
        tables = _plain_where_mixed(tables)
        _check_same_layouts(self.path, tables)
        return pa.concat_tables(tables)

    def shapes(self, columns=None, categories=None, splits=None) -> pd.DataFrame:
        """Shapes as a DataFrame; array columns hold numpy arrays of their documented shapes.

        columns : list of column names (None = all)
        categories, splits : keep only these (names as stored, e.g. "chair", "test")
        """
        return table_to_frame(self.table(columns, categories, splits))

    def array(self, column: str, categories=None, splits=None) -> np.ndarray:
        """One fixed-shape array column stacked: ``(n, *shape)`` (e.g. (n, 2048, 3) float32)."""
        t = self.table([column], categories, splits)
        out = decode_array_column(t.column(column), t.schema.field(column))
        if isinstance(out, list):
            raise ValueError(f"column {column!r} has variable-size rows or nulls; use shapes()")
        return out

    def iter_shapes(self, columns=None, categories=None, splits=None, batch_size: int = 8) -> Iterator[dict]:
        """Yield one dict per shape, reading a few rows at a time (bounded memory)."""
        columns = self._check_columns(columns)
        filt = self._filters(categories, splits)
        # filter columns are read too (and dropped again) when the caller did not ask for them
        extra = [c for c, _, _ in (filt or []) if columns is not None and c not in columns]
        read_cols = (columns or self.columns) + extra
        for f in self._shape_files:
            pf = self._parquet(f)
            for batch in pf.iter_batches(batch_size=batch_size, columns=read_cols):
                t = pa.Table.from_batches([batch])
                if filt:
                    import pyarrow.compute as pc

                    mask = None
                    for col, _, vals in filt:
                        m = pc.is_in(t.column(col), value_set=pa.array(vals))
                        mask = m if mask is None else pc.and_(mask, m)
                    t = t.filter(mask).drop(extra)
                if t.num_rows == 0:  # a batch the filters emptied: no rows (an empty array column decodes oddly)
                    continue
                df = table_to_frame(t)
                yield from df.to_dict("records")

    def failures(self) -> pd.DataFrame:
        """One row per failed shape (``store.schema.FAILURE_COLUMNS``), whatever the schema version."""
        from .schema import FAILURE_COLUMNS

        if not self._failure_files:
            return pd.DataFrame(columns=[c.name for c in FAILURE_COLUMNS])
        from .writer import with_retryable

        renamed = self._legacy.get("failures_renamed", {})
        tables = []
        for f in self._failure_files:
            t = self._read(f)
            # older files: renamed columns, no retryable column (derived from error_type)
            tables.append(with_retryable(t.rename_columns([renamed.get(c, c) for c in t.column_names])))
        return pa.concat_tables(tables, promote_options="default").to_pandas()

    def provenance(self) -> dict:
        md = self._parquet(self._shape_files[0]).schema_arrow.metadata or {}
        return json.loads(md.get(b"gem3d_bench.provenance", b"{}"))


def _check_same_layouts(path: Path, tables: list[pa.Table]) -> None:
    """One line naming the column and the stage to recompute when shards store an array column in two layouts
    (a run resumed by a gem3d-bench of another schema version: the mesh and ``dense_points`` before and after
    version 4; ``ray_distances`` in two layouts is re-coded by :func:`_plain_where_mixed` first). The layouts are
    compared by name too: ``planar`` keeps the Arrow type, and concatenated shards would be decoded by the first
    one's field metadata."""
    if len(tables) < 2:
        return
    first = tables[0].schema
    for t in tables[1:]:
        for f in t.schema:
            g = first.field(f.name) if f.name in first.names else None
            if g is None:
                continue
            lay = [(x.metadata or {}).get(b"gem3d.layout", b"").decode() or "plain" for x in (g, f)]
            if lay[0] == lay[1]:  # not a layout change (another type: concat_tables says what differs)
                continue
            stage = STAGE_OF_COLUMN.get(f.name, "that writes it")
            raise UserError(f"{path}: the shards store column {f.name} in two layouts ({lay[0]} {g.type} and "
                            f"{lay[1]} {f.type}); recompute stage {stage}: re-run preprocess with --overwrite")


# columns whose shards may mix stored layouts (the tables are re-coded plain when they do; reading shard by shard
# needs nothing): ray_distances, tour_delta (schema 3, 4) and tour_entropy (5), the most expensive stage to rerun
MIXED_LAYOUTS_READ = ("ray_distances",)


def _plain_where_mixed(tables: list[pa.Table]) -> list[pa.Table]:
    """``tables`` with each column of :data:`MIXED_LAYOUTS_READ` whose stored layout differs between them
    decoded and stored plain (layout "", the same values, bit for bit) in every table, so that they concatenate."""
    from .schema import Column

    for name in MIXED_LAYOUTS_READ:
        fields = [t.schema.field(name) for t in tables if name in t.schema.names]
        if len({(f.metadata or {}).get(b"gem3d.layout", b"") for f in fields}) < 2:
            continue
        out = []
        for t in tables:
            if name in t.schema.names:
                f = t.schema.field(name)
                plain = Column.from_field(f)
                plain = Column(name, plain.dtype, plain.shape, layout="")
                dec = decode_array_column(t.column(name), f) if t.num_rows else []  # (filters may empty a shard)
                t = t.set_column(t.schema.get_field_index(name), plain.arrow_field(), plain.encode(list(dec)))
            out.append(t)
        tables = out
    return tables


# the stage to recompute when a column's stored layout is mixed (named in _check_same_layouts' message)
STAGE_OF_COLUMN = {"ray_distances": "raycast", "mesh_vertices": "watertight", "mesh_faces": "watertight",
                   "dense_points": "dense"}


def table_to_frame(t: pa.Table) -> pd.DataFrame:
    data = {}
    for name in t.column_names:
        field = t.schema.field(name)
        col = t.column(name)
        if field.metadata and b"gem3d.shape" in field.metadata:
            if t.num_rows == 0:  # nothing to decode (the decoder would give one empty array)
                data[name] = pd.Series([], dtype=object)
                continue
            dec = decode_array_column(col, field)
            data[name] = pd.Series(list(dec) if isinstance(dec, np.ndarray) else dec, dtype=object)
        else:
            data[name] = col.to_pandas()
    return pd.DataFrame(data)


def open_dataset(path: str | os.PathLike) -> Dataset:
    """Open a preprocessed dataset folder. Raises UserError (a ValueError) naming the path when it is not one."""
    return Dataset(path)
