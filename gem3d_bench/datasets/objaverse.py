"""Objaverse 1.0 reader: ``<root>/glbs/<000-XXX>/<uid>.glb`` with its optional annotation files.

* ``object-paths.json.gz`` (uid → ``glbs/000-XXX/<uid>.glb``): where present it is the list of objects
  (an entry without its file on disk is counted as missing, like ShapeNet's split entries); else the
  ``glbs/*/`` folders are walked.
* ``metadata/000-XXX.json.gz`` (uid → annotation: ``name``, ``license`` slug, ``user``, ``viewerUrl``,
  ``faceCount`` …): the licence and attribution. Only the folders of the listed objects are read.
* ``lvis-annotations.json.gz`` (category → [uid]): the category where present, else ``objaverse``
  (or ``--category``).
* ``uids`` (``--uids FILE``): one uid per line (blank lines and ``#`` comments ignored) to keep a subset;
  a uid that is not on disk is counted as missing.
* ``metadata`` (``--metadata TABLE``): Objaverse-XL's annotation table (``.parquet`` or ``.csv``, columns
  ``fileIdentifier, license, source, fileType, sha256, metadata``); a row applies to the file whose name
  is the uid at the end of its ``fileIdentifier`` (Sketchfab objects) or its ``sha256`` (other sources).

``shape_id`` is the uid (the file name without ``.glb``). A missing annotation file is fine: the licence,
title, author and source then come from the GLB's ``asset.extras`` (Sketchfab's exporter writes them; only
the JSON chunk is read). An annotation file that cannot be read or parsed stops the listing with one
line naming it. Licences are SPDX-like names (:mod:`.licenses`).
"""
from __future__ import annotations

import gzip
import json
import os
import re
import zlib
from pathlib import Path

from .base import DatasetError, DatasetListing, ShapeSource
from .licenses import gltf_attribution, normalize_license

XL_COLUMNS = ("fileIdentifier", "license", "source", "fileType", "sha256", "metadata")
_UID_AT_END = re.compile(r"([0-9a-fA-F]{32})/?$")


def read_json_gz(path: Path, what: str) -> object:
    """A gzip'd JSON file → its value; DatasetError naming the file on any problem."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read {what} ({e.strerror or type(e).__name__})") from None
    try:
        text = gzip.decompress(data) if data[:2] == b"\x1f\x8b" else data
        return json.loads(text)
    except (OSError, EOFError, zlib.error, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: {what} is not gzip'd JSON ({type(e).__name__}: {e})") from None


def _json_object(path: Path, what: str) -> dict:
    v = read_json_gz(path, what)
    if not isinstance(v, dict):
        raise DatasetError(f"{path}: {what} is a JSON {type(v).__name__}, expected an object")
    return v


def read_uids_file(path: str | os.PathLike) -> list[str]:
    """``--uids FILE`` → uids in file order (duplicates once); DatasetError naming the file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        why = e.strerror if isinstance(e, OSError) and e.strerror else type(e).__name__
        raise DatasetError(f"{p}: cannot read the uid list ({why})") from None
    out, seen = [], set()
    for line_no, line in enumerate(text.splitlines(), 1):
        uid = line.split("#", 1)[0].strip()
        if not uid:
            continue
        if "/" in uid or "\\" in uid or " " in uid:
            raise DatasetError(f"{p}:{line_no}: not a uid: {uid[:80]!r}")
        if uid not in seen:
            seen.add(uid)
            out.append(uid)
    if not out:
        raise DatasetError(f"{p}: the uid list is empty")
    return out


def read_xl_table(path: str | os.PathLike) -> dict[str, dict]:
    """Objaverse-XL annotations (``.parquet`` / ``.csv``) → {uid or sha256: row}; DatasetError naming the file."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"Objaverse-XL annotation table does not exist: {p}")
    try:
        if p.suffix.lower() == ".parquet":
            import pyarrow.parquet as pq

            t = pq.read_table(p)
            cols = t.column_names
            rows = t.to_pylist() if set(XL_COLUMNS) <= set(cols) else []
        else:
            import csv

            with open(p, newline="", encoding="utf-8") as f:
                r = csv.DictReader(f)
                cols = list(r.fieldnames or [])
                rows = list(r) if set(XL_COLUMNS) <= set(cols) else []
    except DatasetError:
        raise
    except Exception as e:  # pyarrow / csv raise their own types on a damaged file
        raise DatasetError(f"{p}: Objaverse-XL annotation table cannot be read ({type(e).__name__}: {e})") \
            from None
    missing = [c for c in XL_COLUMNS if c not in cols]
    if missing:
        raise DatasetError(f"{p}: Objaverse-XL annotation table needs column(s) {missing}; found {cols}")
    out: dict[str, dict] = {}
    for row in rows:
        m = _UID_AT_END.search(str(row.get("fileIdentifier") or ""))
        if m:
            out[m.group(1).lower()] = row
        if row.get("sha256"):
            out[str(row["sha256"]).lower()] = row
    return out


def _on_disk(root: Path, listing: DatasetListing) -> dict[str, Path]:
    """uid → file, from object-paths.json.gz or by walking glbs/*/."""
    paths_file = root / "object-paths.json.gz"
    found: dict[str, Path] = {}
    if paths_file.is_file():
        paths = _json_object(paths_file, "object paths")
        missing = 0
        for uid, rel in paths.items():
            if not isinstance(rel, str) or rel.startswith("/") or ".." in Path(rel).parts:
                raise DatasetError(f"{paths_file}: entry {str(uid)[:40]!r} has a bad path {str(rel)[:80]!r}")
            p = root / rel
            if p.is_file():
                found[str(uid)] = p
            else:
                missing += 1
                if len(listing.missing_examples) < 5:
                    listing.missing_examples.append(rel)
        if missing:
            listing.missing_from_disk["object-paths"] = missing
        return found
    glbs = root / "glbs"
    if not glbs.is_dir():
        raise DatasetError(f"Objaverse root has no glbs/ folder and no object-paths.json.gz: {root}")
    try:
        groups = sorted(e.path for e in os.scandir(glbs) if e.is_dir())
    except OSError as e:
        raise DatasetError(f"{glbs}: cannot be read ({e.strerror or type(e).__name__})") from None
    for g in groups:
        try:
            names = sorted(e.name for e in os.scandir(g) if e.name.lower().endswith(".glb") and e.is_file())
        except OSError as e:
            listing.unreadable.append((g, e.strerror or type(e).__name__))
            continue
        for n in names:
            found.setdefault(n[:-4], Path(g) / n)
    return found


def list_objaverse(root: Path, *, uids: str | None = None, metadata: str | None = None,
                   category: str | None = None, **_ignored) -> DatasetListing:
    listing = DatasetListing(dataset="objaverse", root=str(root), sources=[])
    found = _on_disk(root, listing)
    if uids:
        wanted = read_uids_file(uids)
        absent = [u for u in wanted if u not in found]
        if absent:
            listing.missing_from_disk["uids"] = len(absent)
            listing.missing_examples += absent[:5]
        found = {u: found[u] for u in wanted if u in found}
    if listing.unreadable:
        listing.notes.append(f"{len(listing.unreadable)} folder(s) could not be read: "
                             + "; ".join(f"{p} ({why})" for p, why in listing.unreadable[:5]))
    xl = read_xl_table(metadata) if metadata else {}
    # annotation files: only those of the folders holding a listed object
    annotations: dict[str, dict] = {}
    meta_dir = root / "metadata"
    read_groups = 0
    for group in sorted({p.parent.name for p in found.values()}):
        f = meta_dir / f"{group}.json.gz"
        if f.is_file():
            annotations.update(_json_object(f, "Objaverse metadata"))
            read_groups += 1
    lvis: dict[str, str] = {}
    lvis_file = root / "lvis-annotations.json.gz"
    if lvis_file.is_file():
        for cat, members in sorted(_json_object(lvis_file, "LVIS annotations").items()):
            if not isinstance(members, list):
                raise DatasetError(f"{lvis_file}: category {str(cat)[:40]!r} is not a list of uids")
            for u in members:
                lvis.setdefault(str(u), str(cat))
    from_extras = 0
    for uid, p in sorted(found.items()):
        ann = annotations.get(uid)
        ann = ann if isinstance(ann, dict) else {}
        row = xl.get(uid.lower()) or {}
        lic = normalize_license(ann.get("license")) or normalize_license(row.get("license"))
        user = ann.get("user") if isinstance(ann.get("user"), dict) else {}
        attrib = {"source_title": ann.get("name"), "source_author": user.get("username") or user.get("displayName"),
                  "source_url": ann.get("viewerUrl") or (row.get("fileIdentifier") or None)}
        if lic is None or not any(attrib.values()):
            extra = gltf_attribution(p)
            if lic is None and extra.get("license"):
                from_extras += 1
            lic = lic or extra.get("license")
            attrib = {k: v or extra.get(k) for k, v in attrib.items()}
        listing.sources.append(ShapeSource(
            shape_id=uid, dataset="objaverse", source_path=str(p), category=lvis.get(uid) or category or "objaverse",
            license=lic, **{k: (str(v) if v is not None else None) for k, v in attrib.items()}))
    if not read_groups and found:
        listing.notes.append(f"no metadata/*.json.gz for the listed objects in {root}: licences from each "
                             f"file's asset.extras ({from_extras} of {len(found)} found)")
    return listing
