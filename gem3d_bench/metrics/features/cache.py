"""On-disk cache of extracted features.

Key = SHA-256 of (extractor name, version, parameter hash, cloud array shape and
little-endian float32 bytes). A hit needs the exact same clouds and extractor; any
change of either misses. Files are written to a temporary name in the same folder
and renamed into place (``os.replace`` is atomic), so a crash or a concurrent
writer never leaves a half-written entry.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np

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


def _atomic_save(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.save(f, arr, allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
        _atomic_save(self.path_for(key), feats)
        return feats
