"""ShapeNetCore v1/v2 reader with 3DILG/3DShape2VecSet split lists.

Layouts (detected per model): v2 ``<root>/<synset>/<model_id>/models/model_normalized.obj``,
v1 ``<root>/<synset>/<model_id>/model.obj``. Split lists: ``<splits>/<synset>/{train,val,test}.lst``
with one ``<model_id>.npz`` per line. ``shape_id`` is ``<synset>/<model_id>``.
"""
from __future__ import annotations

from pathlib import Path

from .base import ShapeSource
from .base import DatasetError, DatasetListing
from .synsets import SYNSETS, resolve_category

SPLITS = ("train", "val", "test")


def read_split_lists(splits_root: Path, synset: str) -> dict[str, str]:
    """model_id -> split for one synset (empty when that synset has no lists)."""
    out: dict[str, str] = {}
    for split in SPLITS:
        f = splits_root / synset / f"{split}.lst"
        if not f.is_file():
            continue
        for line in f.read_text().splitlines():
            line = line.strip()
            if not line:
                continue
            mid = line[:-4] if line.endswith(".npz") else line
            out.setdefault(mid, split)
    return out


def _model_file(model_dir: Path) -> Path | None:
    v2 = model_dir / "models" / "model_normalized.obj"
    if v2.is_file():
        return v2
    v1 = model_dir / "model.obj"
    if v1.is_file():
        return v1
    return None


def list_shapenet(root: Path, *, splits: str | None = None, categories: list[str] | None = None,
                  split: list[str] | None = None, **_ignored) -> DatasetListing:
    if categories:
        try:
            wanted = [resolve_category(c)[0] for c in categories]
        except ValueError as e:
            raise DatasetError(str(e)) from None
    else:
        wanted = sorted(d.name for d in root.iterdir() if d.is_dir() and d.name in SYNSETS)
    if split:
        bad = [s for s in split if s not in SPLITS]
        if bad:
            raise DatasetError(f"unknown split(s) {bad}; expected a subset of {list(SPLITS)}")
        if not splits:
            raise DatasetError("--split needs --splits (the folder of split lists)")
    splits_root = Path(splits) if splits else None
    if splits_root is not None and not splits_root.is_dir():
        raise DatasetError(f"split lists folder does not exist: {splits}")
    listing = DatasetListing(dataset="shapenet", root=str(root), sources=[])
    versions = set()
    for syn in wanted:
        name = SYNSETS[syn]
        assignment = read_split_lists(splits_root, syn) if splits_root else {}
        syn_dir = root / syn
        on_disk: set[str] = set()
        if syn_dir.is_dir():
            for model_dir in sorted(p for p in syn_dir.iterdir() if p.is_dir()):
                f = _model_file(model_dir)
                if f is None:
                    continue
                versions.add("v2" if f.name == "model_normalized.obj" else "v1")
                on_disk.add(model_dir.name)
                sp = assignment.get(model_dir.name)
                if split and sp not in split:
                    continue
                listing.sources.append(ShapeSource(
                    shape_id=f"{syn}/{model_dir.name}", dataset="shapenet", source_path=str(f),
                    category=name, synset=syn, split=sp))
        for mid, sp in assignment.items():
            if mid not in on_disk and (not split or sp in split):
                listing.missing_from_disk[sp] = listing.missing_from_disk.get(sp, 0) + 1
                if len(listing.missing_examples) < 5:
                    listing.missing_examples.append(f"{syn}/{mid} ({sp})")
    if categories and not listing.sources:
        listing.notes.append(f"categories {','.join(categories)} have no models on disk"
                             + (f" in split(s) {','.join(split)}" if split else ""))
    if versions:
        listing.notes.append("layout: ShapeNetCore " + "+".join(sorted(versions)))
    return listing
