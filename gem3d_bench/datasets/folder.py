"""Any folder of meshes: every mesh file below the root.

``shape_id`` is the path relative to the root without its suffix (POSIX separators). Where that
id is not unique, every file of the clash keeps its full name instead, and this is repeated until
the ids are unique: ``a.obj`` + ``a.ply`` → ``a.obj``, ``a.ply``; with a third file ``a.obj.ply``
(whose plain id ``a.obj`` now clashes with the first file's) → ``a.obj``, ``a.ply``, ``a.obj.ply``.
Full relative paths are unique on disk, so the rule always ends with unique ids.

The category is the first folder level (files directly in the root get the root's name), or the
one given. An optional ``metadata.csv`` in the root (columns ``shape_id`` and any of ``genus``,
``category``, ``split``, ``license``) adds what a folder cannot say by itself — the procedural
demo uses it to record the known genus of each shape.

Folders that cannot be read (permissions, I/O errors) are not skipped silently: each is listed in
``DatasetListing.unreadable`` with its reason, and the run summary counts them.
"""
from __future__ import annotations

import csv
import os
from pathlib import Path

from ..geometry.io import MESH_SUFFIXES
from .base import ShapeSource
from .base import DatasetError, DatasetListing


def read_metadata_csv(path: Path) -> dict[str, dict]:
    """``metadata.csv`` → {shape_id: row}; DatasetError naming the file (and line) on a bad file."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            cols = reader.fieldnames or []
            if "shape_id" not in cols:
                raise DatasetError(f"{path}: metadata needs a 'shape_id' column; found columns {cols}")
            meta: dict[str, dict] = {}
            for row in reader:
                g = (row.get("genus") or "").strip()
                if g:
                    try:
                        row["genus"] = int(g)
                    except ValueError:
                        raise DatasetError(f"{path}:{reader.line_num}: genus must be an integer, got {g!r}") from None
                meta[row["shape_id"]] = row
            return meta
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: metadata is not UTF-8 text ({e})") from None
    except csv.Error as e:
        raise DatasetError(f"{path}: malformed CSV ({e})") from None


def walk_mesh_files(root: Path) -> tuple[list[Path], list[tuple[str, str]]]:
    """Mesh files below ``root`` (sorted) and the folders that could not be read as (path, reason)."""
    unreadable: list[tuple[str, str]] = []

    def on_error(e: OSError) -> None:
        unreadable.append((str(e.filename), e.strerror or type(e).__name__))

    files = []
    for d, subdirs, names in os.walk(root, onerror=on_error):
        subdirs.sort()
        files += [Path(d) / n for n in names if Path(n).suffix.lower() in MESH_SUFFIXES
                  and (Path(d) / n).is_file()]
    return sorted(files), sorted(unreadable)


def unique_ids(rels: list[Path]) -> list[str]:
    """Shape ids for relative paths by the module's rule (suffix kept where plain ids clash)."""
    full = [r.as_posix() for r in rels]
    ids = [r.with_suffix("").as_posix() for r in rels]
    while True:
        seen: dict[str, int] = {}
        for s in ids:
            seen[s] = seen.get(s, 0) + 1
        clash = [i for i, s in enumerate(ids) if seen[s] > 1]
        if not clash:
            return ids
        for i in clash:  # full paths are unique, so every round makes progress
            ids[i] = full[i]


def list_folder(root: Path, *, category: str | None = None, metadata: str | None = None,
                **_ignored) -> DatasetListing:
    meta_file = Path(metadata) if metadata else root / "metadata.csv"
    if metadata and not meta_file.is_file():
        raise DatasetError(f"metadata file does not exist: {metadata}")
    meta = read_metadata_csv(meta_file) if meta_file.is_file() else {}
    listing = DatasetListing(dataset="folder", root=str(root), sources=[])
    files, listing.unreadable = walk_mesh_files(root)
    if listing.unreadable:
        listing.notes.append(f"{len(listing.unreadable)} folder(s) could not be read: "
                             + "; ".join(f"{p} ({why})" for p, why in listing.unreadable[:5]))
    rels = [p.relative_to(root) for p in files]
    for p, rel, sid in zip(files, rels, unique_ids(rels)):
        m = meta.get(sid, {})
        cat = category or m.get("category") or (rel.parts[0] if len(rel.parts) > 1 else root.name)
        g = m.get("genus")
        listing.sources.append(ShapeSource(
            shape_id=sid, dataset="folder", source_path=str(p), category=cat,
            split=m.get("split") or None, source_genus=g if isinstance(g, int) else -1,
            license=m.get("license") or None))
    return listing
