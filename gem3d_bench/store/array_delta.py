"""Lossless stored layouts of (n, k) arrays that keep their order: a transpose, or differences along the rows.

Two layouts, each a bijection on the bit patterns (every value comes back bit for bit: NaN payloads, ``inf``
and ``-0`` included):

* ``row_delta`` — a : (n, k) int32 (``mesh_faces``) → codes (n·k,) uint32, row-major: each entry minus the same
  entry of the previous row (the first row minus zero), modulo 2^32, zigzag-coded (0, −1, 1, −2 … → 0, 1, 2, 3 …).
  Consecutive faces of the watertight mesh share or neighbour their vertex indices, so most codes are small.
* ``planar`` — a : (n, k) of any dtype (``mesh_vertices``, ``dense_points``) → (k·n,) the same dtype,
  column-major (all of coordinate 0, then 1 …: a transpose). With the byte-stream split each byte of one
  coordinate is one stream (sign and exponent bytes of one axis repeat; the grid coordinates of marching-cubes
  vertices repeat exactly).

Measured and not adopted (``bench/storage.py``, 41 ShapeNet fixtures): the vertices' bit patterns mapped to
value order and delta-coded along the rows, 342 KiB a shape instead of 329 for ``planar``. The stored codes are
meant for Parquet's byte-stream split and zstd (``bench/storage.py`` gives the bytes). The readers (:func:`gem3d_bench.store.schema.decode_array_column`)
restore the arrays in their order: the mesh's vertex and face order, each face's corner order and every
coordinate are those the stage wrote. Each vectorised function has a plain per-entry reference
(``*_reference``, Python integers), the test baseline.
"""
from __future__ import annotations

import numpy as np

ROW_DELTA = "row_delta"
PLANAR = "planar"
LAYOUTS = (ROW_DELTA, PLANAR)
_DTYPE = {ROW_DELTA: np.dtype(np.int32)}  # planar: any dtype


def check_array(layout: str, a) -> np.ndarray:
    """a : (n, k) array of the layout's dtype → a C-contiguous copy or view; ValueError naming shape and dtype."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown array layout {layout!r}; known: {', '.join(LAYOUTS)}")
    arr = np.asarray(a)
    want = _DTYPE.get(layout)
    if arr.ndim != 2 or (want is not None and arr.dtype != want):
        raise ValueError(f"the {layout} layout stores (n, k) {want or 'arrays'}, got shape {arr.shape} "
                         f"dtype {arr.dtype}")
    return np.ascontiguousarray(arr)


def zigzag(d: np.ndarray) -> np.ndarray:
    """d : uint32 differences modulo 2^32 → uint32 codes, small for differences near zero as int32."""
    s = d.view(np.int32)
    return (d << np.uint32(1)) ^ (s >> np.int32(31)).view(np.uint32)


def unzigzag(z: np.ndarray) -> np.ndarray:
    """z : uint32 codes → the uint32 differences (the inverse of :func:`zigzag`)."""
    return (z >> np.uint32(1)) ^ (np.uint32(0) - (z & np.uint32(1)))


def _row_codes(u: np.ndarray) -> np.ndarray:
    """u : (n, k) uint32 → (n, k) uint32 zigzag codes of the differences to the previous row."""
    d = u.copy()
    d[1:] -= u[:-1]  # wraps modulo 2^32
    return zigzag(d)


def _row_values(z: np.ndarray) -> np.ndarray:
    """z : (n, k) uint32 codes → (n, k) uint32 values (a cumulative sum modulo 2^32 down the rows)."""
    return np.cumsum(unzigzag(z), axis=0, dtype=np.uint32)


def encode(layout: str, a) -> np.ndarray:
    """a : (n, k) array (module docstring) → the stored codes, 1-D: uint32 (``row_delta``) or ``a``'s dtype
    (``planar``)."""
    arr = check_array(layout, a)
    if layout == PLANAR:
        return np.ascontiguousarray(arr.T).reshape(-1)
    return _row_codes(arr.view(np.uint32)).reshape(-1)


def decode(layout: str, codes, shape: tuple[int, ...], dtype) -> np.ndarray:
    """codes : 1-D stored codes of one array → the (n, k) array of ``dtype`` (``shape`` = (n, k); bit for bit)."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown array layout {layout!r}; known: {', '.join(LAYOUTS)}")
    n, k = (int(s) for s in shape)
    c = np.asarray(codes)
    if c.ndim != 1 or c.size != n * k:
        raise ValueError(f"stored {layout} codes of a ({n}, {k}) array must be ({n * k},), got shape {c.shape}")
    if layout == PLANAR:
        return np.ascontiguousarray(c.reshape(k, n).T).astype(dtype, copy=False)
    if c.dtype != np.uint32:
        raise ValueError(f"stored {layout} codes must be uint32, got {c.dtype}")
    return _row_values(c.reshape(n, k)).view(np.int32).astype(dtype, copy=False)


# -- references: one entry at a time, in Python integers (the test baseline) -------------------------------
def _zig_int(d: int) -> int:
    s = d - (1 << 32) if d >= 1 << 31 else d  # as int32
    return (s << 1) % (1 << 32) if s >= 0 else ((-s) << 1) - 1


def _unzig_int(z: int) -> int:
    return (z >> 1) if z % 2 == 0 else (-((z + 1) >> 1)) % (1 << 32)


def encode_reference(layout: str, a) -> np.ndarray:
    """:func:`encode` one entry at a time (the test baseline)."""
    arr = check_array(layout, a)
    n, k = arr.shape
    if layout == PLANAR:
        return np.array([arr[i, j] for j in range(k) for i in range(n)], dtype=arr.dtype).reshape(-1)
    bits = [[int(x) for x in row] for row in arr.view(np.uint32)]
    codes = [_zig_int((bits[i][j] - (bits[i - 1][j] if i else 0)) % (1 << 32)) for i in range(n) for j in range(k)]
    return np.array(codes, dtype=np.uint32)


def decode_reference(layout: str, codes, shape: tuple[int, ...], dtype) -> np.ndarray:
    """:func:`decode` one entry at a time (the test baseline)."""
    n, k = (int(s) for s in shape)
    c = list(np.asarray(codes).reshape(-1))
    if layout == PLANAR:
        return np.array([[c[j * n + i] for j in range(k)] for i in range(n)], dtype=dtype).reshape(n, k)
    out = np.zeros((n, k), np.uint32)
    for j in range(k):
        v = 0
        for i in range(n):
            v = (v + _unzig_int(int(c[i * k + j]))) % (1 << 32)
            out[i, j] = v
    return out.view(np.int32).astype(dtype, copy=False)
