"""Thingi10K reader: ``<root>/raw_meshes/<file_id>.{stl,obj,ply,off}`` plus the official metadata.

The source genus comes from ``geometry_data.csv``: (2 − χ)/2 where the file has one connected
component, no boundary edges, is vertex-manifold and χ is even; otherwise −1 (undefined).
The license comes from ``input_summary.csv``.
"""
from __future__ import annotations

import csv
from pathlib import Path

from .base import ShapeSource
from .base import DatasetError, DatasetListing

SUFFIXES = (".stl", ".obj", ".ply", ".off")


def genus_from_metadata(row: dict) -> int:
    try:
        chi = int(float(row["euler_characteristic"]))
        ok = (int(float(row["num_connected_components"])) == 1 and int(float(row["num_boundary_edges"])) == 0
              and int(float(row["vertex_manifold"])) == 1 and chi % 2 == 0)
    except (KeyError, ValueError):
        return -1
    return (2 - chi) // 2 if ok else -1


def read_metadata(meta_dir: Path) -> tuple[dict[str, int], dict[str, str]]:
    genus: dict[str, int] = {}
    license_: dict[str, str] = {}
    g = meta_dir / "geometry_data.csv"
    if g.is_file():
        with open(g, newline="") as f:
            for row in csv.DictReader(f):
                genus[row["file_id"].strip()] = genus_from_metadata(row)
    s = meta_dir / "input_summary.csv"
    if s.is_file():
        with open(s, newline="") as f:
            for row in csv.DictReader(f):
                license_[row["ID"].strip()] = row.get("License", "").strip() or None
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
