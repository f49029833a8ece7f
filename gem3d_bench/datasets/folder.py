"""Any folder of meshes: every mesh file below the root.

``shape_id`` is the path relative to the root without its suffix (POSIX separators). Where that
id is not unique, every file of the clash keeps its full name instead, and this is repeated until
the ids are unique: ``a.obj`` + ``a.ply`` → ``a.obj``, ``a.ply``; with a third file ``a.obj.ply``
(whose plain id ``a.obj`` now clashes with the first file's) → ``a.obj``, ``a.ply``, ``a.obj.ply``.
Full relative paths are unique on disk, so the rule always ends with unique ids.

The category is the first folder level (files directly in the root get the root's name), or the
one given. An optional ``metadata.csv`` in the root (columns ``shape_id`` and any of ``genus``,
``category``, ``split``, ``license``) adds what a folder cannot say by itself — the procedural
demo uses it to record the known genus of each shape. A ``.glb`` / ``.gltf`` file's ``asset.extras``
(Sketchfab: license, title, author, source) fills the licence and attribution where the CSV does not;
only its JSON is read. Licences are normalised to SPDX-like names (:mod:`.licenses`).

Folders that cannot be read (permissions, I/O errors) are not skipped silently: each is listed in
``DatasetListing.unreadable`` with its reason, and the run summary counts them.

Symlinks are followed: a linked folder is walked (after the real folders, so a folder that is both
present and linked is listed under its real path) and a linked mesh file is listed under the link's
name. A folder or file reached twice (by real path) is listed once and the extra links are named in the
notes. Links that lead nowhere — dangling, a loop of links, a folder above themselves (which would list
the tree again, forever) — are listed in ``DatasetListing.broken_links`` with the reason and counted in
the run summary like unreadable folders.
"""
from __future__ import annotations

import errno
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path

from ..geometry.io import GLTF_SUFFIXES, MESH_SUFFIXES
from .base import ShapeSource
from .licenses import gltf_attribution, normalize_license
from .base import CsvFile, DatasetError, DatasetListing


def read_metadata_csv(path: Path) -> dict[str, dict]:
    """``metadata.csv`` → {shape_id: row}; DatasetError naming the file (and line) on a bad file.

    Short rows are allowed (a hand-written file may stop after the columns it fills)."""
    csvf = CsvFile(path)
    if "shape_id" not in csvf.columns:
        raise DatasetError(f"{path}: metadata needs a 'shape_id' column; found columns {csvf.columns}")
    meta: dict[str, dict] = {}
    for line, row in csvf.rows(complete=False):
        g = (row.get("genus") or "").strip()
        if g:
            try:
                row["genus"] = int(g)
            except ValueError:
                raise DatasetError(f"{path}:{line}: genus must be an integer, got {g!r}") from None
        meta[row["shape_id"] or ""] = row
    return meta


@dataclass
class Walk:
    """What :func:`walk_mesh_files` found: each list of problems is ``[(path, reason)]``, sorted."""

    files: list[Path] = field(default_factory=list)
    unreadable: list[tuple[str, str]] = field(default_factory=list)
    broken_links: list[tuple[str, str]] = field(default_factory=list)
    aliases: list[tuple[str, str]] = field(default_factory=list)  # (link, the path already listed it leads to)


def _is_mesh(name: str) -> bool:
    return Path(name).suffix.lower() in MESH_SUFFIXES


def _dangling(p: Path, e: OSError) -> str:
    if e.errno == errno.ELOOP:
        return "symlink loop"
    if e.errno in (errno.ENOENT, errno.ENOTDIR):
        try:
            target = os.readlink(p)
        except OSError:
            target = "?"
        return f"dangling symlink (target {target} does not exist)"
    return f"symlink target cannot be read ({e.strerror or type(e).__name__})"


def walk_mesh_files(root: Path) -> Walk:
    """Mesh files below ``root`` (sorted, symlinks followed; see the module docstring) and what was not listed."""
    w = Walk()
    seen_dirs: dict[str, Path] = {}  # real path -> the path it is listed under
    seen_files: dict[str, Path] = {}
    dir_links: list[Path] = []  # followed after the real tree, so a real path wins over a link to it
    file_links: list[Path] = []

    def walk(top: Path) -> None:
        stack = [top]
        while stack:
            d = stack.pop()
            real = os.path.realpath(d)
            if real in seen_dirs:
                w.aliases.append((str(d), str(seen_dirs[real])))
                continue
            seen_dirs[real] = d
            try:
                with os.scandir(d) as it:
                    entries = sorted(it, key=lambda e: e.name)
            except OSError as e:
                w.unreadable.append((str(d), e.strerror or type(e).__name__))
                continue
            subdirs = []
            for e in entries:
                p = d / e.name
                try:
                    if e.is_symlink():
                        try:
                            st = os.stat(p)
                        except OSError as err:
                            w.broken_links.append((str(p), _dangling(p, err)))
                            continue
                        if stat.S_ISDIR(st.st_mode):
                            dir_links.append(p)
                        elif _is_mesh(e.name) and stat.S_ISREG(st.st_mode):
                            file_links.append(p)
                        elif _is_mesh(e.name):
                            w.broken_links.append((str(p), "symlink to something that is not a file"))
                    elif e.is_dir(follow_symlinks=False):
                        subdirs.append(p)
                    elif _is_mesh(e.name) and e.is_file(follow_symlinks=False):
                        w.files.append(p)
                        seen_files[os.path.join(real, e.name)] = p
                except OSError as err:
                    w.unreadable.append((str(p), err.strerror or type(err).__name__))
            stack.extend(reversed(subdirs))

    walk(root)
    i = 0
    while i < len(dir_links):  # walking a linked folder may queue more links
        p = dir_links[i]
        i += 1
        real = os.path.realpath(p)
        # a cycle: the target is (or holds) a folder on the way here, physically or through links
        above = [os.path.realpath(a) for a in p.parents if a == root or a.is_relative_to(root)]
        if any(a == real or a.startswith(real.rstrip(os.sep) + os.sep) for a in above):
            w.broken_links.append((str(p), f"symlink cycle: leads to {real}, a folder above it"))
            continue
        walk(p)
    for p in file_links:
        real = os.path.realpath(p)
        if real in seen_files:
            w.aliases.append((str(p), str(seen_files[real])))
        else:
            seen_files[real] = p
            w.files.append(p)
    w.files.sort()
    w.unreadable.sort()
    w.broken_links.sort()
    w.aliases.sort()
    return w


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
    w = walk_mesh_files(root)
    files, listing.unreadable, listing.broken_links = w.files, w.unreadable, w.broken_links
    if listing.unreadable:
        listing.notes.append(f"{len(listing.unreadable)} folder(s) could not be read: "
                             + "; ".join(f"{p} ({why})" for p, why in listing.unreadable[:5]))
    if listing.broken_links:
        listing.notes.append(f"{len(listing.broken_links)} symlink(s) lead nowhere, not listed: "
                             + "; ".join(f"{p} ({why})" for p, why in listing.broken_links[:5]))
    if w.aliases:
        listing.notes.append(f"{len(w.aliases)} symlink(s) lead to a folder or file already listed (listed once): "
                             + "; ".join(f"{p} -> {q}" for p, q in w.aliases[:5]))
    rels = [p.relative_to(root) for p in files]
    for p, rel, sid in zip(files, rels, unique_ids(rels)):
        m = meta.get(sid, {})
        cat = category or m.get("category") or (rel.parts[0] if len(rel.parts) > 1 else root.name)
        g = m.get("genus")
        # a glTF names its licence and author in asset.extras (Sketchfab): read its JSON, never its geometry
        extra = gltf_attribution(p) if p.suffix.lower() in GLTF_SUFFIXES else {}
        listing.sources.append(ShapeSource(
            shape_id=sid, dataset="folder", source_path=str(p), category=cat,
            split=m.get("split") or None, source_genus=g if isinstance(g, int) else -1,
            license=normalize_license(m.get("license")) or extra.get("license"),
            source_title=extra.get("source_title"), source_author=extra.get("source_author"),
            source_url=extra.get("source_url")))
    return listing
