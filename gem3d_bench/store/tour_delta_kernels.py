"""numba kernels of :mod:`.tour_delta` (imported on first use). Each has a plain reference there.

greedy_tour(sig (D, k) int32) -> order (D,) int64;
predict_rows(q (M, D) uint16, the permuted table, out (M·D,) uint16): the codes;
unpredict_rows(stored (n, D + M + M·D) uint16 with orders in range, m, d, out (n, M, D) uint16): the tables.
Arithmetic on bit patterns is in int64, reduced modulo 2^16 (``& 0xFFFF``).
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def greedy_tour(sig: np.ndarray) -> np.ndarray:
    d, k = sig.shape
    order = np.empty(d, np.int64)
    left = np.ones(d, np.bool_)
    cur = 0
    order[0] = 0
    left[0] = False
    for step in range(1, d):
        best, best_j = np.int64(-1), -1
        for j in range(d):
            if not left[j]:
                continue
            s = np.int64(0)
            for t in range(k):
                s += abs(np.int64(sig[j, t]) - np.int64(sig[cur, t]))
            if best_j < 0 or s < best:
                best, best_j = s, j
        order[step] = best_j
        left[best_j] = False
        cur = best_j
    return order


@nb.njit(cache=True, nogil=True)
def predict_rows(q: np.ndarray, out: np.ndarray) -> None:
    # out[r·D + c] = q[r, c] - (q[r, c-1] + q[r-1, c] - q[r-1, c-1]) mod 2^16, zero outside q
    m, d = q.shape
    for r in range(m):
        for c in range(d):
            pred = np.int64(0)
            if c > 0:
                pred += np.int64(q[r, c - 1])
            if r > 0:
                pred += np.int64(q[r - 1, c])
                if c > 0:
                    pred -= np.int64(q[r - 1, c - 1])
            out[r * d + c] = np.uint16((np.int64(q[r, c]) - pred) & 0xFFFF)


@nb.njit(cache=True, nogil=True)
def unpredict_rows(stored: np.ndarray, m: int, d: int, out: np.ndarray) -> None:
    prev = np.zeros(d, np.int64)  # q of the previous row
    cur = np.zeros(d, np.int64)
    for i in range(stored.shape[0]):
        base = d + m
        prev[:] = 0
        for r in range(m):
            left = np.int64(0)
            upleft = np.int64(0)
            orow = stored[i, d + r]
            for c in range(d):
                up = prev[c]
                v = (np.int64(stored[i, base + r * d + c]) + left + up - upleft) & 0xFFFF
                cur[c] = v
                out[i, orow, stored[i, c]] = np.uint16(v)
                left = v
                upleft = up
            prev[:] = cur
