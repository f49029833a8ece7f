"""Input validation shared by the point-set metrics (reconstruction and generation).

Every public metric accepts numpy arrays or torch tensors in one of two layouts:

* batched ``(B, N, 3)``, optionally padded, with ``lengths (B,)`` giving the number
  of valid leading points of each cloud (padding values are ignored, may be NaN);
* unbatched ``(N, 3)``; the metric then returns a 0-d result.

The helpers here turn both into ``(B, N, 3) float64`` numpy arrays plus
``lengths (B,) int64`` and raise ``ValueError`` naming the argument and what was
received, so every metric reports bad input the same way.
"""
from __future__ import annotations

from typing import Any

import numpy as np


def is_torch(x: Any) -> bool:
    """True when ``x`` is a torch tensor (without importing torch when it is not loaded)."""
    mod = type(x).__module__
    return mod.startswith("torch")


def to_numpy(x: Any, name: str) -> np.ndarray:
    """Any array-like or torch tensor → numpy array (no dtype change, no copy when possible)."""
    if is_torch(x):
        return x.detach().cpu().numpy()
    try:
        a = np.asarray(x)
    except Exception as e:  # ragged lists and the like
        raise ValueError(f"{name} must be an array of points, got {type(x).__name__} ({e})") from None
    return a


def describe(a: Any) -> str:
    """'shape (2, 5), dtype float32' for messages."""
    shape = tuple(getattr(a, "shape", ()))
    dtype = getattr(a, "dtype", type(a).__name__)
    return f"shape {shape}, dtype {dtype}"


def as_batched_points(x: Any, name: str, lengths: Any = None, lengths_name: str | None = None, *,
                      dim: int = 3, allow_empty: bool = False) -> tuple[np.ndarray, np.ndarray, bool]:
    """Validate a point set and return it batched.

    x : (B, N, dim) or (N, dim) array or tensor of real numbers
    lengths : optional (B,) integers in [1, N] (in [0, N] with ``allow_empty``); only for batched x
    dim : required size of the last axis (3 for points; other sizes for feature sets)

    Returns points (B, N, dim) float64 (C-contiguous, padding rows zeroed), lengths (B,) int64,
    was_batched bool. Raises ValueError naming ``name`` (or ``lengths_name``) and the received
    shape/dtype for wrong rank, wrong last axis, non-real dtype, empty clouds, NaN/inf in valid
    points or bad lengths.
    """
    lname = lengths_name or f"{name} lengths"
    a = to_numpy(x, name)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{name} must hold real numbers, got {describe(a)}")
    if a.ndim not in (2, 3):
        raise ValueError(f"{name} must have shape (B, N, {dim}) or (N, {dim}), got {describe(a)}")
    if a.shape[-1] != dim:
        raise ValueError(f"{name} must have last dimension {dim}, got {describe(a)}")
    was_batched = a.ndim == 3
    if not was_batched:
        if lengths is not None:
            raise ValueError(f"{lname} given for an unbatched {name} of {describe(a)}; use (B, N, {dim})")
        a = a[None]
    b, n = a.shape[0], a.shape[1]
    if b == 0:
        raise ValueError(f"{name} has an empty batch, got {describe(a)}")
    if lengths is None:
        lens = np.full(b, n, dtype=np.int64)
    else:
        la = to_numpy(lengths, lname)
        if la.shape != (b,) or not np.issubdtype(la.dtype, np.integer):
            if la.shape == (b,) and np.issubdtype(la.dtype, np.floating) and np.all(la == np.round(la)):
                la = la.astype(np.int64)
            else:
                raise ValueError(f"{lname} must be integers of shape ({b},), got {describe(la)}")
        lens = la.astype(np.int64)
        lo = 0 if allow_empty else 1
        if lens.size and (lens.min() < lo or lens.max() > n):
            raise ValueError(f"{lname} must lie in [{lo}, {n}] for {name} of {describe(a)}, "
                             f"got min {lens.min()}, max {lens.max()}")
    if n == 0 and not allow_empty:
        raise ValueError(f"{name} is an empty point cloud, got {describe(a)}")
    pts = np.array(a, dtype=np.float64, order="C", copy=True)
    if lengths is not None:
        valid = np.arange(n)[None, :] < lens[:, None]
        pts[~valid] = 0.0  # padding never reaches a kernel, but keep it finite
    if not np.isfinite(pts).all():
        bad = ~np.isfinite(pts).all(axis=-1)
        bi, pi = np.argwhere(bad)[0]
        where = f"point {pi}" + (f" of cloud {bi}" if was_batched else "")
        raise ValueError(f"{name} contains NaN or inf (first at {where}); got {describe(a)}")
    return pts, lens, was_batched


def as_point_pair(x: Any, y: Any, x_lengths: Any = None, y_lengths: Any = None, *,
                  x_name: str = "x", y_name: str = "y"
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """Validate two point sets compared element-wise (same batch size, both batched or both not).

    Returns x (B, N, 3) float64, y (B, M, 3) float64, x_lengths (B,) int64, y_lengths (B,) int64,
    was_batched.
    """
    xa, xl, xb = as_batched_points(x, x_name, x_lengths, f"{x_name}_lengths")
    ya, yl, yb = as_batched_points(y, y_name, y_lengths, f"{y_name}_lengths")
    if xb != yb:
        raise ValueError(f"{x_name} and {y_name} must both be batched (B, N, 3) or both unbatched (N, 3), "
                         f"got {x_name} {describe(to_numpy(x, x_name))} and {y_name} {describe(to_numpy(y, y_name))}")
    if xa.shape[0] != ya.shape[0]:
        raise ValueError(f"{x_name} and {y_name} must have the same batch size, got {x_name} "
                         f"{describe(xa)} and {y_name} {describe(ya)}")
    return xa, ya, xl, yl, xb


def finish(values: np.ndarray, was_batched: bool) -> np.ndarray:
    """(B,) float64 → (B,) or 0-d float64 array."""
    out = np.asarray(values, dtype=np.float64)
    return out if was_batched else out.reshape(())


def check_positive(value: Any, name: str) -> float:
    """A finite positive float, else ValueError naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def check_choice(value: Any, name: str, choices: tuple[str, ...] | list[str]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    return value
