"""ShapeNetCore v1/v2 reader with 3DILG/3DShape2VecSet split lists.

Layouts (detected per model): v2 ``<root>/<synset>/<model_id>/models/model_normalized.obj``,
v1 ``<root>/<synset>/<model_id>/model.obj``. Split lists: ``<splits>/<synset>/{train,val,test}.lst``
with one ``<model_id>.npz`` per line. ``shape_id`` is ``<synset>/<model_id>``.

A model listed in more than one split list would leak between training and evaluation. Such a model
gets the most held-out of its splits — test over val over train (:data:`SPLIT_PRECEDENCE`) — so a
test list stays whole and nothing evaluated on is trained on; the models on disk this affects are
counted per pair of splits, with examples, in the listing (and the run summary, manifest and
``inspect``). ``strict_splits`` refuses such lists instead.
"""
from __future__ import annotations

from itertools import combinations
from pathlib import Path

from .base import ShapeSource
from .base import DatasetError, DatasetListing
from .synsets import SYNSETS, resolve_category

SPLITS = ("train", "val", "test")
SPLIT_PRECEDENCE = ("test", "val", "train")  # a model in several lists gets the first of these


def read_split_memberships(splits_root: Path, synset: str) -> dict[str, tuple[str, ...]]:
    """model_id -> the splits whose list names it (in :data:`SPLITS` order); empty without lists."""
    out: dict[str, list[str]] = {}
    for split in SPLITS:
        f = splits_root / synset / f"{split}.lst"
        if not f.is_file():
            continue
        try:
            text = f.read_text(encoding="utf-8")
        except UnicodeDecodeError as e:
            line = f.read_bytes()[:e.start].decode("utf-8").count("\n") + 1
            raise DatasetError(f"{f}:{line}: split list is not UTF-8 text ({e.reason})") from None
        except OSError as e:
            raise DatasetError(f"{f}: cannot read split list ({e.strerror or type(e).__name__})") from None
        for line in text.splitlines():
            line = line.strip()
            if not line:
                continue
            mid = line[:-4] if line.endswith(".npz") else line
            got = out.setdefault(mid, [])
            if split not in got:  # a line repeated within one list is no conflict
                got.append(split)
    return {m: tuple(v) for m, v in out.items()}


def assign_split(splits: tuple[str, ...]) -> str:
    """The split a model listed in ``splits`` gets (the most held-out one)."""
    return next(s for s in SPLIT_PRECEDENCE if s in splits)


def read_split_lists(splits_root: Path, synset: str) -> dict[str, str]:
    """model_id -> split for one synset (empty when that synset has no lists)."""
    return {m: assign_split(v) for m, v in read_split_memberships(splits_root, synset).items()}


def split_overlap_line(n_models: int, per_pair: dict[str, int], examples: list[str], *, kept: bool = True) -> str:
    """One line about models in several split lists (the summary, ``inspect``, ``strict_splits``'s error)."""
    pairs = ", ".join(f"{k} {v}" for k, v in sorted(per_pair.items()))
    what = f"{n_models} model(s) on disk are listed in more than one split ({pairs})"
    how = "; each is kept in the most held-out one (test > val > train)" if kept else ""
    return f"{what}{how}, e.g. {', '.join(examples[:3])}"


def check_strict_splits(listing: DatasetListing, splits: str | None) -> None:
    """DatasetError (one line: the count and examples) when the listing has models in several splits."""
    if listing.split_overlap_models:
        line = split_overlap_line(listing.split_overlap_models, listing.split_overlaps,
                                  listing.split_overlap_examples, kept=False)
        raise DatasetError(f"--strict-splits: {line}; fix the split lists in {splits} or leave out --strict-splits")


def _model_file(model_dir: Path) -> Path | None:
    v2 = model_dir / "models" / "model_normalized.obj"
    if v2.is_file():
        return v2
    v1 = model_dir / "model.obj"
    if v1.is_file():
        return v1
    return None


def list_shapenet(root: Path, *, splits: str | None = None, categories: list[str] | None = None,
                  split: list[str] | None = None, strict_splits: bool = False, **_ignored) -> DatasetListing:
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
        member = read_split_memberships(splits_root, syn) if splits_root else {}
        assignment = {m: assign_split(v) for m, v in member.items()}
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
                lists = member.get(model_dir.name, ())
                if len(lists) > 1:  # counted whatever --split keeps: the lists disagree either way
                    listing.split_overlap_models += 1
                    for a, b in combinations(lists, 2):
                        listing.split_overlaps[f"{a}+{b}"] = listing.split_overlaps.get(f"{a}+{b}", 0) + 1
                    if len(listing.split_overlap_examples) < 5:
                        listing.split_overlap_examples.append(f"{syn}/{model_dir.name} ({', '.join(lists)})")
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
    if listing.split_overlap_models:
        if strict_splits:
            check_strict_splits(listing, splits)
        listing.notes.append(split_overlap_line(listing.split_overlap_models, listing.split_overlaps,
                                                listing.split_overlap_examples))
    if categories and not listing.sources:
        listing.notes.append(f"categories {','.join(categories)} have no models on disk"
                             + (f" in split(s) {','.join(split)}" if split else ""))
    if versions:
        listing.notes.append("layout: ShapeNetCore " + "+".join(sorted(versions)))
    return listing
