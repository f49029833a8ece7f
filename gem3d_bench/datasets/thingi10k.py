"""Thingi10K reader: ``<root>/raw_meshes/<file_id>.{stl,obj,ply,off}`` plus the official metadata.

The source genus comes from ``geometry_data.csv``: (2 − χ)/2 where the file has one connected
component, no boundary edges, is vertex-manifold and χ is even; otherwise −1 (undefined).
The license comes from ``input_summary.csv``.

A damaged metadata file (invalid UTF-8, a truncated row, a missing column, a non-integer in one of the
columns the genus rule reads, an empty id) stops the listing with one line naming the file and the line:
a silently wrong genus would skew every genus-stratified result.
"""
from __future__ import annotations

import math
from pathlib import Path

from .base import ShapeSource
from .base import CsvFile, DatasetError, DatasetListing

SUFFIXES = (".stl", ".obj", ".ply", ".off")
GENUS_COLUMNS = ("euler_characteristic", "num_connected_components", "num_boundary_edges", "vertex_manifold")


def genus_from_metadata(row: dict) -> int:
    try:
        chi = int(float(row["euler_characteristic"]))
        ok = (int(float(row["num_connected_components"])) == 1 and int(float(row["num_boundary_edges"])) == 0
              and int(float(row["vertex_manifold"])) == 1 and chi % 2 == 0)
    except (KeyError, ValueError):
        return -1
    return (2 - chi) // 2 if ok else -1


def _integer(csvf: CsvFile, row: dict, col: str) -> int:
    """``row[col]`` as an integer (``"3"`` or ``"3.0"``), else DatasetError naming file, line and column."""
    v = row[col].strip()
    try:
        f = float(v)
    except ValueError:
        f = math.nan
    if not (math.isfinite(f) and f.is_integer()):
        raise csvf.error(f"{col} must be an integer, got {v!r}")
    return int(f)


def _file_id(csvf: CsvFile, row: dict, col: str) -> str:
    fid = row[col].strip()
    if not fid:
        raise csvf.error(f"empty {col}")
    return fid


def read_metadata(meta_dir: Path) -> tuple[dict[str, int], dict[str, str]]:
    """``meta_dir``'s files → ({file_id: source genus}, {file_id: license}); DatasetError on a damaged file."""
    genus: dict[str, int] = {}
    license_: dict[str, str] = {}
    g = meta_dir / "geometry_data.csv"
    if g.is_file():
        csvf = CsvFile(g)
        csvf.require("file_id", *GENUS_COLUMNS)
        for _, row in csvf.rows():
            fid = _file_id(csvf, row, "file_id")
            vals = {c: _integer(csvf, row, c) for c in GENUS_COLUMNS}  # checked here; the rule stays lenient
            genus[fid] = genus_from_metadata(vals)
    s = meta_dir / "input_summary.csv"
    if s.is_file():
        csvf = CsvFile(s)
        csvf.require("ID")
        for _, row in csvf.rows():
            license_[_file_id(csvf, row, "ID")] = (row.get("License") or "").strip() or None
    return genus, license_


def list_thingi10k(root: Path, *, metadata: str | None = None, **_ignored) -> DatasetListing:
    mesh_dir = root / "raw_meshes"
    if not mesh_dir.is_dir():
        raise DatasetError(f"Thingi10K root has no raw_meshes/ folder: {root}")
    meta_dir = Path(metadata) if metadata else root / "metadata"
    if metadata and not meta_dir.is_dir():
        raise DatasetError(f"metadata folder does not exist: {metadata}")
    genus, license_ = read_metadata(meta_dir)
    listing = DatasetListing(dataset="thingi10k", root=str(root), sources=[])
    if not genus:
        listing.notes.append(f"no geometry_data.csv in {meta_dir}: source genus undefined for all")
    for p in sorted(mesh_dir.iterdir()):
        if p.suffix.lower() not in SUFFIXES or not p.is_file():
            continue
        fid = p.stem
        listing.sources.append(ShapeSource(
            shape_id=fid, dataset="thingi10k", source_path=str(p), category="thingi10k",
            source_genus=genus.get(fid, -1), license=license_.get(fid)))
    return listing
