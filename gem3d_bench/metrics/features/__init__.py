"""Shape feature extractors for FID / KID / precision-recall, behind one registry.

An extractor has a ``name``, a ``version``, an input spec (``input_points``: the
points per cloud it expects, ``input_normalization``: what it does to each cloud
before embedding) and ``extract(clouds) -> (n, d) float64``. ``params_hash`` is a
SHA-256 over name, version and every parameter (including weights for learned
extractors); it goes into every result so numbers from different extractors are
never compared by accident.

Registered: ``default`` (training-free numpy features, always available),
``pointbert`` (the Point-BERT encoder; needs torch and a local checkpoint) and ``pointe``
(Point-E's PointNet++ SSG classifier for P-FID / P-IS; torch and a local checkpoint).
"""
from __future__ import annotations

import hashlib
import json
from typing import Callable

import numpy as np


class FeatureExtractor:
    """Base class. Subclasses set name/version/dim and implement ``_extract``."""

    name: str = ""
    version: str = ""
    dim: int = 0
    input_points: int | None = 2048  # None: any count
    input_normalization: str = ""

    def params(self) -> dict:
        """JSON-serialisable parameters that determine the features."""
        return {}

    def _hash_extra(self, h) -> None:
        """Feed array parameters (weights) into the hash."""

    @property
    def params_hash(self) -> str:
        h = hashlib.sha256()
        h.update(json.dumps({"name": self.name, "version": self.version, "params": self.params()},
                            sort_keys=True).encode())
        self._hash_extra(h)
        return h.hexdigest()[:16]

    def info(self) -> dict:
        return {"name": self.name, "version": self.version, "hash": self.params_hash, "dim": self.dim,
                "input_points": self.input_points, "input_normalization": self.input_normalization}

    def extract(self, clouds) -> np.ndarray:
        """clouds : (n, N, 3) float (or a list of (N_i, 3)) → (n, dim) float64."""
        arr = validate_clouds(clouds, self.input_points)
        out = np.asarray(self._extract(arr), dtype=np.float64)
        assert out.shape == (len(arr), self.dim), (out.shape, self.dim)
        return out

    def _extract(self, clouds: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


def validate_clouds(clouds, points: int | None = None, name: str = "clouds") -> np.ndarray:
    """(n, N, 3) finite real array with n >= 1 (and N == points when given) → float64."""
    if isinstance(clouds, (list, tuple)):
        shapes = {np.shape(c) for c in clouds}
        if len(shapes) > 1:
            raise ValueError(f"{name} have different shapes {sorted(shapes)[:4]}; resample to one point count")
        clouds = np.stack([np.asarray(c) for c in clouds]) if clouds else np.zeros((0, 0, 3))
    a = np.asarray(clouds)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name} must have shape (n, N, 3), got {a.shape}")
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{name} is empty, shape {a.shape}")
    if points is not None and a.shape[1] != points:
        raise ValueError(f"{name} have {a.shape[1]} points per cloud, the extractor expects {points}")
    if not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name} must be numeric, got dtype {a.dtype}")
    a = a.astype(np.float64, copy=False)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contain NaN or inf")
    return a


_REGISTRY: dict[str, tuple[Callable[..., FeatureExtractor], Callable[[], str | None]]] = {}


def register_extractor(name: str, factory: Callable[..., FeatureExtractor],
                       unavailable: Callable[[], str | None] = lambda: None) -> None:
    """Register a factory; ``unavailable()`` returns None or why it cannot run here."""
    _REGISTRY[name] = (factory, unavailable)


def available_extractors() -> dict[str, str | None]:
    """name → None when usable, else the reason it is not."""
    return {n: u() for n, (_, u) in sorted(_REGISTRY.items())}


def get_extractor(name: str, **kwargs) -> FeatureExtractor:
    """Build an extractor by name (kwargs go to its factory, e.g. ``checkpoint=`` for pointbert)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown feature extractor {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    factory, unavailable = _REGISTRY[name]
    why = unavailable()
    if why:
        raise ValueError(f"feature extractor {name!r} is not available: {why}")
    return factory(**kwargs)


def _pointbert_factory(**kw):
    from .pointbert import PointBertExtractor

    return PointBertExtractor(**kw)


def _torch_missing() -> str | None:
    try:
        import torch  # noqa: F401
    except ImportError:
        return "torch is not installed"
    return None


def _default_factory(**kw):
    from .default import DefaultExtractor

    return DefaultExtractor(**kw)


register_extractor("default", _default_factory)
register_extractor("pointbert", _pointbert_factory, _torch_missing)


def _pointe_factory(**kw):
    from .pointe import PointEExtractor

    return PointEExtractor(**kw)


register_extractor("pointe", _pointe_factory, _torch_missing)

__all__ = ["FeatureExtractor", "available_extractors", "get_extractor", "register_extractor", "validate_clouds"]
