"""Dataset listing: dispatch to a reader, return sorted sources plus what was noticed on the way."""
from __future__ import annotations

import codecs
import csv
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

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
    license: str | None = None  # SPDX-like (datasets/licenses.py)
    # attribution (Objaverse metadata or a glTF's asset.extras); None where the dataset does not say
    source_title: str | None = None
    source_author: str | None = None
    source_url: str | None = None

    # fields added after datasets were first written: left out of the listing hash while None, so
    # existing datasets keep their hash
    HASH_OPTIONAL = ("source_title", "source_author", "source_url")

    def hash_dict(self) -> dict:
        """The fields the runner's listing hash covers."""
        from dataclasses import asdict

        d = asdict(self)
        for k in self.HASH_OPTIONAL:
            if d.get(k) is None:
                d.pop(k, None)
        return d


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
    # symlinks that lead nowhere (dangling, a loop, a folder above themselves): [(path, reason)], counted like
    # ``unreadable``
    broken_links: list[tuple[str, str]] = field(default_factory=list)
    # shapenet: models on disk listed in more than one split list, per pair ("train+test": 3); a model in all
    # three lists counts in each pair, ``split_overlap_models`` counts it once
    split_overlaps: dict[str, int] = field(default_factory=dict)
    split_overlap_models: int = 0
    split_overlap_examples: list[str] = field(default_factory=list)


class CsvFile:
    """A metadata CSV read whole, so every problem can name the file and the line (``path:line: ...``).

    Invalid UTF-8, malformed CSV and (with ``complete``) rows with fewer or more fields than the header
    raise DatasetError; a leading BOM is dropped (spreadsheets write one).
    """

    def __init__(self, path: Path, what: str = "metadata"):
        self.path = path
        self.what = what
        try:
            data = path.read_bytes()
        except OSError as e:
            raise DatasetError(f"{path}: cannot read {what} ({e.strerror or type(e).__name__})") from None
        if data.startswith(codecs.BOM_UTF8):
            data = data[len(codecs.BOM_UTF8):]
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as e:
            # everything before the bad byte decoded, so its newlines give the line number
            line = data[:e.start].decode("utf-8").count("\n") + 1
            raise DatasetError(f"{path}:{line}: {what} is not UTF-8 text (byte 0x{data[e.start]:02x}: "
                               f"{e.reason})") from None
        self.reader = csv.DictReader(io.StringIO(text, newline=""))
        try:
            self.columns = list(self.reader.fieldnames or [])
        except csv.Error as e:
            raise self.error(f"malformed CSV ({e})") from None

    def error(self, msg: str, line: int | None = None) -> DatasetError:
        line = self.reader.line_num if line is None else line
        return DatasetError(f"{self.path}:{line}: {msg}")

    def require(self, *columns: str) -> None:
        missing = [c for c in columns if c not in self.columns]
        if missing:
            raise DatasetError(f"{self.path}: {self.what} needs column(s) {missing}; found columns {self.columns}")

    def rows(self, *, complete: bool = True) -> Iterator[tuple[int, dict]]:
        """(line number, row) per record; ``complete`` refuses truncated or overlong rows."""
        n = len(self.columns)
        while True:
            try:
                row = next(self.reader)
            except StopIteration:
                return
            except csv.Error as e:
                raise self.error(f"malformed CSV ({e})") from None
            if complete and (None in row or any(v is None for v in row.values())):
                got = n - sum(v is None for v in row.values()) + len(row.get(None) or [])
                raise self.error(f"row has {got} field(s), the header has {n} (truncated or malformed row)")
            yield self.reader.line_num, row


def list_dataset(kind: str, root: str, **opts) -> DatasetListing:
    """List the shapes of a dataset.

    kind : "shapenet" | "thingi10k" | "folder" | "objaverse"
    root : the dataset's root folder
    opts : reader options (shapenet: splits, categories, split, strict_splits; thingi10k: metadata;
           folder: category, metadata; objaverse: uids, metadata (an Objaverse-XL annotation table));
           every reader: ``licenses`` (a ``--licenses`` rule, datasets/licenses.py)

    Sources are sorted by shape_id; raises DatasetError for user mistakes.
    """
    from .licenses import LicenseFilter, license_counts

    try:
        lic_rule = LicenseFilter.parse(opts.pop("licenses", None))
    except ValueError as e:
        raise DatasetError(str(e)) from None
    rootp = Path(root)
    if not rootp.is_dir():
        raise DatasetError(f"dataset root does not exist or is not a folder: {root}")
    if kind == "shapenet":
        from .shapenet import list_shapenet as fn
    elif kind == "thingi10k":
        from .thingi10k import list_thingi10k as fn
    elif kind == "folder":
        from .folder import list_folder as fn
    elif kind == "objaverse":
        from .objaverse import list_objaverse as fn
    else:
        raise DatasetError(f"unknown dataset kind {kind!r}; expected shapenet, thingi10k, folder or objaverse")
    listing = fn(rootp, **opts)
    if lic_rule is not None:
        kept = [s for s in listing.sources if lic_rule.allows(s.license)]
        left = license_counts(s.license for s in listing.sources if not lic_rule.allows(s.license))
        if left:
            listing.notes.append(f"--licenses left out {sum(left.values())} shape(s): "
                                 + ", ".join(f"{k} {v}" for k, v in left.items()))
        listing.sources = kept
    if not listing.sources:
        raise DatasetError(f"no shapes found for dataset {kind!r} under {root}" +
                           (f" ({'; '.join(listing.notes)})" if listing.notes else ""))
    listing.sources.sort(key=lambda s: s.shape_id)
    ids = [s.shape_id for s in listing.sources]
    assert len(set(ids)) == len(ids), "duplicate shape ids"
    return listing
