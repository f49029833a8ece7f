"""Dataset listing: dispatch to a reader, return sorted sources plus what was noticed on the way."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..errors import UserError


@dataclass
class ShapeSource:
    """One input shape as a dataset reader found it (before any processing)."""

    shape_id: str
    dataset: str
    source_path: str
    category: str | None = None
    synset: str | None = None
    split: str | None = None
    source_genus: int = -1
    license: str | None = None


class DatasetError(UserError):
    """The dataset cannot be listed (missing root, unknown category, nothing found): a user error."""


@dataclass
class DatasetListing:
    dataset: str
    root: str
    sources: list[ShapeSource]
    # split entries with no model on disk, per split: {"train": 12, ...}; examples kept short
    missing_from_disk: dict[str, int] = field(default_factory=dict)
    missing_examples: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    # folders the reader could not read: [(path, reason)] (counted in the run summary, never skipped silently)
    unreadable: list[tuple[str, str]] = field(default_factory=list)


def list_dataset(kind: str, root: str, **opts) -> DatasetListing:
    """List the shapes of a dataset.

    kind : "shapenet" | "thingi10k" | "folder"
    root : the dataset's root folder
    opts : reader options (shapenet: splits, categories, split; thingi10k: metadata; folder: category, metadata)

    Sources are sorted by shape_id; raises DatasetError for user mistakes.
    """
    rootp = Path(root)
    if not rootp.is_dir():
        raise DatasetError(f"dataset root does not exist or is not a folder: {root}")
    if kind == "shapenet":
        from .shapenet import list_shapenet as fn
    elif kind == "thingi10k":
        from .thingi10k import list_thingi10k as fn
    elif kind == "folder":
        from .folder import list_folder as fn
    else:
        raise DatasetError(f"unknown dataset kind {kind!r}; expected shapenet, thingi10k or folder")
    listing = fn(rootp, **opts)
    if not listing.sources:
        raise DatasetError(f"no shapes found for dataset {kind!r} under {root}" +
                           (f" ({'; '.join(listing.notes)})" if listing.notes else ""))
    listing.sources.sort(key=lambda s: s.shape_id)
    ids = [s.shape_id for s in listing.sources]
    assert len(set(ids)) == len(ids), "duplicate shape ids"
    return listing
