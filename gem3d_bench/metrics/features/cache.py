"""On-disk cache of extracted features.

Key = SHA-256 of (extractor name, version, parameter hash, cloud array shape and
little-endian float32 bytes). A hit needs the exact same clouds and extractor; any
change of either misses. Entries are written by the toolkit's one atomic writer
(:func:`gem3d_bench.common.atomic.write_npy_atomic`: a temporary name in the same folder,
renamed into place, removed on any error), so a crash, a full disk or a concurrent
writer never leaves a half-written entry; a full disk or an unwritable cache folder is a
one-line :class:`~gem3d_bench.common.errors.MachineError` naming the entry.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from ...common.atomic import write_npy_atomic
from ...common.machine import machine_errors
from . import FeatureExtractor, validate_clouds


def clouds_hash(clouds) -> str:
    """clouds : (n, N, 3) float → hex SHA-256 of the shape and float32 little-endian bytes."""
    a = np.ascontiguousarray(validate_clouds(clouds), dtype="<f4")
    h = hashlib.sha256()
    h.update(repr(a.shape).encode())
    h.update(a.tobytes())
    return h.hexdigest()


def cache_key(extractor: FeatureExtractor, clouds) -> str:
    h = hashlib.sha256()
    h.update(f"{extractor.name}\0{extractor.version}\0{extractor.params_hash}\0".encode())
    h.update(clouds_hash(clouds).encode())
    return h.hexdigest()[:32]


class FeatureCache:
    """Directory of ``<key>.npy`` feature arrays; ``hits``/``misses`` count lookups."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.hits = 0
        self.misses = 0

    def path_for(self, key: str) -> Path:
        return self.root / f"{key}.npy"

    def get(self, key: str) -> np.ndarray | None:
        p = self.path_for(key)
        if not p.is_file():
            return None
        try:
            return np.load(p, allow_pickle=False)
        except (OSError, ValueError):  # a corrupt entry is a miss, recomputed and overwritten
            return None

    def extract(self, extractor: FeatureExtractor, clouds) -> np.ndarray:
        """Features of ``clouds`` from the cache, computing and storing them on a miss."""
        key = cache_key(extractor, clouds)
        got = self.get(key)
        if got is not None and got.shape == (len(clouds), extractor.dim):
            self.hits += 1
            return got
        self.misses += 1
        feats = extractor.extract(clouds)
        self.put(key, feats)
        return feats

    def put(self, key: str, feats: np.ndarray) -> Path:
        """Store one entry atomically; returns its path."""
        p = self.path_for(key)
        with machine_errors(f"writing the feature cache entry {p}"):
            return write_npy_atomic(p, feats)
