"""A lossless stored layout of float16 tables (``ray_distances``): rows and columns along tours, bit patterns
coded by a 2-D prediction.

table : (M, D) float16, e.g. the first-hit distance from each of M medial points along each of D directions.
Neighbouring directions (and neighbouring medial points) see similar distances, but the dataset's directions
and the medial points are in no spatial order, so the raw table has no structure that Parquet's encodings can
use. This layout stores, per table, the ``(D + M + M·D,)`` uint16 array

* ``columns`` (D,): a permutation of the columns, a greedy nearest-neighbour tour over the columns' own
  values (:func:`column_tour`, on a signature of :data:`TOUR_SIGNATURE` evenly spaced rows);
* ``rows`` (M,): a permutation of the rows of the column-permuted table, the same tour over rows
  (:func:`row_tour`, on :data:`TOUR_SIGNATURE` evenly spaced columns of it);
* ``codes`` (M·D,): row by row, the IEEE bit patterns ``q`` of the permuted table (``view(uint16)``) minus the
  prediction ``left + up − up-left`` (zero outside the table), modulo 2^16.

Decoding runs the prediction forward (row by row, left to right) and puts each value back at its row and column:
every value comes back bit for bit (``inf``, NaN payloads and ``-0`` included; bit patterns are only added and
subtracted as integers). The tours are functions of the table only (integer arithmetic, ties to the lowest
index), so the same table gives the same stored bytes on every machine. The writer stores the codes with
Parquet's byte-stream split and zstd (``bench/storage.py`` gives the bytes). The numba kernels are in
:mod:`.tour_delta_kernels`, imported on first use (reading a dataset without this layout never loads numba);
each has a plain reference here (``*_reference``).
"""
from __future__ import annotations

import numpy as np

LAYOUT = "tour_delta"  # the value of a field's ``gem3d.layout`` metadata
TOUR_SIGNATURE = 32  # entries of a column's (row's) signature for its tour: values on evenly spaced rows (columns)
MAX_SIDE = 65535  # orders are stored as uint16


def stored_size(shape: tuple[int, int]) -> int:
    """Elements of the stored (D + M + M·D,) uint16 array of an (M, D) table."""
    m, d = shape
    return d + m + m * d


def _check_shape(shape) -> tuple[int, int]:
    if len(shape) != 2 or not (1 <= shape[0] <= MAX_SIDE and 1 <= shape[1] <= MAX_SIDE):
        raise ValueError(f"the {LAYOUT} layout stores (M, D) tables with 1 <= M, D <= {MAX_SIDE}, "
                         f"got shape {tuple(shape)}")
    return int(shape[0]), int(shape[1])


def signature(bits: np.ndarray) -> np.ndarray:
    """bits : (M, D) uint16 → (D, k) int32, each column's bit patterns on k = min(M, TOUR_SIGNATURE) spaced rows."""
    m = bits.shape[0]
    rows = np.unique(np.linspace(0, m - 1, min(m, TOUR_SIGNATURE)).round().astype(np.int64))
    return np.ascontiguousarray(bits[rows].T, dtype=np.int32)


def column_tour(bits: np.ndarray) -> np.ndarray:
    """The column order: a greedy nearest-neighbour tour from column 0.

    bits : (M, D) uint16. Returns (D,) int64, a permutation: the next column is the unvisited one nearest (L1
    over :func:`signature`) to the current one, ties to the lowest index.
    """
    from .tour_delta_kernels import greedy_tour

    return greedy_tour(signature(bits))


def row_tour(bits: np.ndarray) -> np.ndarray:
    """bits : (M, D) uint16 → (M,) int64, :func:`column_tour` of the transposed table (the rows' tour)."""
    from .tour_delta_kernels import greedy_tour

    d = bits.shape[1]
    cols = np.unique(np.linspace(0, d - 1, min(d, TOUR_SIGNATURE)).round().astype(np.int64))
    return greedy_tour(np.ascontiguousarray(bits[:, cols], dtype=np.int32))  # = signature(bits.T), no transpose


def tour_reference(bits: np.ndarray) -> np.ndarray:
    """:func:`column_tour` in plain numpy, one step at a time (the test baseline of the numba kernel)."""
    sig = signature(bits).astype(np.int64)
    d = sig.shape[0]
    order, left = [0], np.ones(d, bool)
    left[0] = False
    for _ in range(d - 1):
        cost = np.abs(sig - sig[order[-1]]).sum(axis=1)
        cost[~left] = np.iinfo(np.int64).max
        j = int(np.argmin(cost))  # the first of equal costs
        order.append(j)
        left[j] = False
    return np.asarray(order, dtype=np.int64)


def _check_table(table) -> tuple[np.ndarray, int, int]:
    a = np.asarray(table)
    if a.dtype != np.float16:
        raise ValueError(f"the {LAYOUT} layout stores float16 tables, got dtype {a.dtype}")
    m, d = _check_shape(a.shape)
    return np.ascontiguousarray(a).view(np.uint16), m, d


def encode_table(table: np.ndarray) -> np.ndarray:
    """table : (M, D) float16 → the stored (D + M + M·D,) uint16 array (module docstring)."""
    from .tour_delta_kernels import predict_rows

    bits, m, d = _check_table(table)
    cols = column_tour(bits)
    q = np.take(bits, cols, axis=1)
    rows = row_tour(q)
    out = np.empty(stored_size((m, d)), np.uint16)
    out[:d] = cols
    out[d:d + m] = rows
    predict_rows(np.take(q, rows, axis=0), out[d + m:])
    return out


def encode_table_reference(table: np.ndarray) -> np.ndarray:
    """:func:`encode_table` in numpy (the reference tours, whole-array predictions; the test baseline)."""
    bits, m, d = _check_table(table)
    cols = tour_reference(bits)
    rows = tour_reference(np.ascontiguousarray(bits[:, cols].T))
    q = bits[rows][:, cols].astype(np.int64)
    pred = np.zeros_like(q)
    pred[:, 1:] += q[:, :-1]
    pred[1:, :] += q[:-1, :]
    pred[1:, 1:] -= q[:-1, :-1]
    codes = ((q - pred) % 65536).astype(np.uint16)
    return np.concatenate([cols.astype(np.uint16), rows.astype(np.uint16), codes.reshape(-1)])


def decode_tables(stored: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """stored : (n, D + M + M·D) uint16 → the tables (n, M, D) float16, bit for bit as encoded.

    A row whose orders are not permutations (the zero padding of a null row, or entries out of range) decodes
    to garbage of the right shape, never writing outside it, not an error: the caller masks null rows.
    """
    from .tour_delta_kernels import unpredict_rows

    m, d = _check_shape(shape)
    s = np.asarray(stored)
    if s.dtype != np.uint16 or s.ndim != 2 or s.shape[1] != stored_size((m, d)):
        raise ValueError(f"stored {LAYOUT} rows of a ({m}, {d}) table must be (n, {stored_size((m, d))}) uint16, "
                         f"got {s.shape} {s.dtype}")
    out = np.zeros((len(s), m, d), np.uint16)
    bad = (s[:, :d].max(axis=1, initial=0) >= d) | (s[:, d:d + m].max(axis=1, initial=0) >= m)
    unpredict_rows(np.where(bad[:, None], 0, s) if bad.any() else np.ascontiguousarray(s), m, d, out)
    return out.view(np.float16)


def decode_tables_reference(stored: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """:func:`decode_tables` one table and one value at a time, in Python integers (the test baseline)."""
    m, d = _check_shape(shape)
    s = np.asarray(stored)
    out = np.empty((len(s), m, d), np.uint16)
    for i, row in enumerate(s):
        cols, rows = [int(x) for x in row[:d]], [int(x) for x in row[d:d + m]]
        q = [[0] * d for _ in range(m)]
        for r in range(m):
            for c in range(d):
                left = q[r][c - 1] if c else 0
                up = q[r - 1][c] if r else 0
                upleft = q[r - 1][c - 1] if r and c else 0
                q[r][c] = (int(row[d + m + r * d + c]) + left + up - upleft) % 65536
                out[i, rows[r], cols[c]] = q[r][c]
    return out.view(np.float16)
