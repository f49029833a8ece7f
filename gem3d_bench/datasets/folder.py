"""Any folder of meshes: every mesh file below the root.

``shape_id`` is the path relative to the root without its suffix (POSIX separators) — where two
files would share one (``chair.obj`` and ``chair.ply``) both keep their suffix instead; the
category is the first folder level (files directly in the root get the root's name), or the
one given. An optional ``metadata.csv`` in the root (columns ``shape_id`` and any of
``genus``, ``category``, ``split``, ``license``) adds what a folder cannot say by itself —
the procedural demo uses it to record the known genus of each shape.
"""
from __future__ import annotations

import csv
from pathlib import Path

from ..geometry.io import MESH_SUFFIXES
from ..pipelines.stage import ShapeSource
from .base import DatasetError, DatasetListing


def list_folder(root: Path, *, category: str | None = None, metadata: str | None = None,
                **_ignored) -> DatasetListing:
    meta: dict[str, dict] = {}
    meta_file = Path(metadata) if metadata else root / "metadata.csv"
    if metadata and not meta_file.is_file():
        raise DatasetError(f"metadata file does not exist: {metadata}")
    if meta_file.is_file():
        with open(meta_file, newline="") as f:
            for row in csv.DictReader(f):
                meta[row["shape_id"]] = row
    listing = DatasetListing(dataset="folder", root=str(root), sources=[])
    files = [p for p in sorted(root.rglob("*")) if p.is_file() and p.suffix.lower() in MESH_SUFFIXES]
    stems: dict[str, int] = {}
    for p in files:
        k = p.relative_to(root).with_suffix("").as_posix()
        stems[k] = stems.get(k, 0) + 1
    for p in files:
        rel = p.relative_to(root)
        sid = rel.with_suffix("").as_posix()
        if stems[sid] > 1:
            sid = rel.as_posix()
        m = meta.get(sid, {})
        cat = category or m.get("category") or (rel.parts[0] if len(rel.parts) > 1 else root.name)
        g = m.get("genus")
        listing.sources.append(ShapeSource(
            shape_id=sid, dataset="folder", source_path=str(p), category=cat,
            split=m.get("split") or None, source_genus=int(g) if g not in (None, "") else -1,
            license=m.get("license") or None))
    return listing
