"""Dataset readers: each turns a root folder into a sorted list of ShapeSource records.

Readers only look at the file system and metadata; they never parse meshes (that is
the ``load`` stage, per shape, in a worker), so listing 52k ShapeNet models is fast.
"""
from __future__ import annotations

from .base import DatasetListing, list_dataset  # noqa: F401
from .synsets import LARGEST_10, SYNSETS, resolve_category  # noqa: F401
