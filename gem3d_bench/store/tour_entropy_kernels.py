"""numba kernels of :mod:`.tour_entropy` (imported on first use). Each has a plain reference there.

tokenize(codes (M·D,) uint16, m, d, keys (M·D,) uint16): each residual's context · TOKENS + token;
encode_bits(codes, keys, m, d, words (CONTEXTS · TOKENS,) int64, lengths (CONTEXTS · TOKENS,) int64, out (n,)
    uint8, sizes (STREAMS,) int64) -> bytes written: the STREAMS bit streams, one after the other;
build_table(lengths (CONTEXTS, TOKENS) int64, table (CONTEXTS, 2^MAX_CODE) uint16) -> bool: the decoding table of
    the canonical codes, entry = token | length << 8, entries of no code word = length MAX_CODE, token 0 (False
    when the lengths are not a prefix code; nothing is written outside the table);
decode_row(data (n,) uint8, starts (STREAMS,) int64, ends (STREAMS,) int64, table, cols (D,) int64, rows (M,)
    int64, out (M, D) uint16): one table, its streams decoded interleaved (independent dependency chains).
The longest code, MAX_CODE, is read from the table (log2 of its width), not from a global of another module
(numba's cache would keep a changed constant). The stream count is :data:`STREAMS` here (tour_entropy checks its
own copy against it). Bit patterns are int64 reduced modulo 2^16; bit streams are most significant bit first.
"""
from __future__ import annotations

import numba as nb
import numpy as np

STREAMS = 4  # column blocks of B = ceil(D / 4) columns, each its own bit stream
_BITLEN = np.array([0] + [int(x).bit_length() for x in range(1, 256)], np.int64)
_RAW_BITS = np.array([0] * 16 + [(t - 16) // 4 + 2 for t in range(16, 64)], np.int64)  # b − 3 for tokens >= 16
_BASE = np.array(list(range(16)) + [(4 + ((t - 16) & 3)) << ((t - 16) // 4 + 2) for t in range(16, 64)], np.int64)


@nb.njit(cache=True, nogil=True, inline="always")
def _context(x, bl):
    # bit length of 0 <= x < 2^17, capped at 15 (CONTEXTS - 1); selects, not branches
    lo = bl[x & 255]
    hi = bl[(x >> 8) & 255]
    ctx = lo if hi == 0 else hi + 8
    return 15 if (x >> 15) != 0 else ctx


@nb.njit(cache=True, nogil=True, inline="always")
def _zigzag(code):
    # uint16 residual (mod 2^16) → 0..65535: 0, -1, 1, -2, … → 0, 1, 2, 3, …
    s = code - 65536 if code >= 32768 else code
    return (s << 1) ^ (s >> 63)


@nb.njit(cache=True, nogil=True, inline="always")
def _token(z, bl):
    # 0 <= z < 2^16 → (token, raw bit count)
    if z < 16:
        return z, 0
    b = bl[z >> 8] + 8 if z >= 256 else bl[z]
    k = b - 3
    return 16 + 4 * (b - 5) + ((z >> k) & 3), k


@nb.njit(cache=True, nogil=True)
def tokenize(codes, m, d, keys):
    # keys[r·D + c] = context · 64 + token of each residual (the contexts of the stream blocks)
    bl = _BITLEN
    width = (d + STREAMS - 1) // STREAMS
    zprev = np.zeros(d, np.int64)
    for r in range(m):
        zl = 0
        for c in range(d):
            if c % width == 0:
                zl = 0  # a stream's first column: no left neighbour in the stream
            z = _zigzag(np.int64(codes[r * d + c]))
            t, _k = _token(z, bl)
            keys[r * d + c] = np.uint16(_context(zl + zprev[c], bl) * 64 + t)
            zprev[c] = z
            zl = z


@nb.njit(cache=True, nogil=True)
def encode_bits(codes, keys, m, d, words, lengths, out, sizes):
    # words, lengths : (CONTEXTS · TOKENS,) int64 by key
    rawbits = _RAW_BITS
    width = (d + STREAMS - 1) // STREAMS
    pos = 0
    for s in range(STREAMS):
        lo, hi = min(s * width, d), min((s + 1) * width, d)
        acc = np.uint64(0)
        nbits = 0
        start = pos
        for r in range(m):
            for c in range(lo, hi):
                i = r * d + c
                key = np.int64(keys[i])
                k = rawbits[key & 63]
                z = _zigzag(np.int64(codes[i]))
                ln = lengths[key]
                val = (words[key] << k) | (z & ((1 << k) - 1))
                acc = (acc << np.uint64(ln + k)) | np.uint64(val)
                nbits += ln + k
                if nbits >= 32:  # at most 31 + 24 bits pending: flush 4 bytes
                    nbits -= 32
                    w = acc >> np.uint64(nbits)
                    out[pos] = np.uint8((w >> np.uint64(24)) & np.uint64(0xFF))
                    out[pos + 1] = np.uint8((w >> np.uint64(16)) & np.uint64(0xFF))
                    out[pos + 2] = np.uint8((w >> np.uint64(8)) & np.uint64(0xFF))
                    out[pos + 3] = np.uint8(w & np.uint64(0xFF))
                    pos += 4
        while nbits >= 8:
            nbits -= 8
            out[pos] = np.uint8((acc >> np.uint64(nbits)) & np.uint64(0xFF))
            pos += 1
        if nbits > 0:
            out[pos] = np.uint8((acc << np.uint64(8 - nbits)) & np.uint64(0xFF))
            pos += 1
        sizes[s] = pos - start
    return pos


@nb.njit(cache=True, nogil=True, inline="always")
def _log2(size):
    k = 0
    while (1 << (k + 1)) <= size:
        k += 1
    return k


@nb.njit(cache=True, nogil=True)
def build_table(lengths, table):
    size = table.shape[1]
    max_code = _log2(size)
    for ctx in range(lengths.shape[0]):
        count = np.zeros(16, np.int64)
        for t in range(lengths.shape[1]):
            ln = lengths[ctx, t]
            if ln < 0 or ln > max_code:
                return False
            count[ln] += 1
        kraft = 0
        for ln in range(1, max_code + 1):
            kraft += count[ln] << (max_code - ln)
        if kraft > size:
            return False
        nxt = np.zeros(max_code + 2, np.int64)
        code = 0
        for ln in range(1, max_code + 1):  # canonical: shorter codes first, then by token
            code = (code + (count[ln - 1] if ln > 1 else 0)) << 1
            nxt[ln] = code
        for i in range(size):
            table[ctx, i] = np.uint16(max_code << 8)  # no code word (a corrupt stream): garbage, in bounds
        for t in range(lengths.shape[1]):
            ln = lengths[ctx, t]
            if ln == 0:
                continue
            lo = nxt[ln] << (max_code - ln)
            nxt[ln] += 1
            for i in range(lo, lo + (1 << (max_code - ln))):
                table[ctx, i] = np.uint16(t | (ln << 8))
    return True


@nb.njit(cache=True, nogil=True, inline="always")
def _next(data, acc, nbits, pos, end, table, shift, x, bl, rawbits, base):
    # one value of one stream → (z, acc, nbits, pos); acc holds the next bits left-aligned, nbits of them valid
    if nbits <= 32:  # a value takes at most 11 + 13 bits: refill 4 bytes (zeros past the stream's end)
        if pos + 4 <= end:
            w = ((np.uint64(data[pos]) << np.uint64(24)) | (np.uint64(data[pos + 1]) << np.uint64(16))
                 | (np.uint64(data[pos + 2]) << np.uint64(8)) | np.uint64(data[pos + 3]))
        else:
            w = np.uint64(0)
            for j in range(4):
                w = w << np.uint64(8)
                if pos + j < end:
                    w |= np.uint64(data[pos + j])
        acc |= w << np.uint64(32 - nbits)
        pos += 4
        nbits += 32
    e = np.int64(table[_context(x, bl), np.int64(acc >> shift)])
    ln = e >> 8
    t = e & 0xFF
    k = rawbits[t]
    acc <<= np.uint64(ln)
    raw = np.int64((acc >> np.uint64(32)) >> np.uint64(32 - k))  # the top k bits (none for k = 0)
    acc <<= np.uint64(k)
    return base[t] | raw, acc, nbits - ln - k, pos


@nb.njit(cache=True, nogil=True)
def decode_row(data, starts, ends, table, cols, rows, out):
    m = rows.shape[0]
    d = cols.shape[0]
    bl, rawbits, base = _BITLEN, _RAW_BITS, _BASE
    shift = np.uint64(64 - _log2(table.shape[1]))
    width = (d + STREAMS - 1) // STREAMS
    zprev = np.zeros(d, np.int64)
    zcur = np.zeros(d, np.int64)
    qprev = np.zeros(d, np.int64)
    a0 = a1 = a2 = a3 = np.uint64(0)
    n0 = n1 = n2 = n3 = 0
    p0, p1, p2, p3 = starts[0], starts[1], starts[2], starts[3]
    e0, e1, e2, e3 = ends[0], ends[1], ends[2], ends[3]
    for r in range(m):
        z0 = z1 = z2 = z3 = 0
        for i in range(width):  # the four streams' chains, interleaved
            c = i
            z0, a0, n0, p0 = _next(data, a0, n0, p0, e0, table, shift, z0 + zprev[c], bl, rawbits, base)
            zcur[c] = z0
            c = width + i
            if c < d:
                z1, a1, n1, p1 = _next(data, a1, n1, p1, e1, table, shift, z1 + zprev[c], bl, rawbits, base)
                zcur[c] = z1
            c = 2 * width + i
            if c < d:
                z2, a2, n2, p2 = _next(data, a2, n2, p2, e2, table, shift, z2 + zprev[c], bl, rawbits, base)
                zcur[c] = z2
            c = 3 * width + i
            if c < d:
                z3, a3, n3, p3 = _next(data, a3, n3, p3, e3, table, shift, z3 + zprev[c], bl, rawbits, base)
                zcur[c] = z3
        left = np.int64(0)
        upleft = np.int64(0)
        orow = rows[r]
        for c in range(d):  # the prediction, forward
            z = zcur[c]
            code = ((z >> 1) ^ (-(z & 1))) & 0xFFFF  # zigzag back
            up = qprev[c]
            v = (code + left + up - upleft) & 0xFFFF
            qprev[c] = v
            out[orow, cols[c]] = np.uint16(v)
            left = v
            upleft = up
        zprev, zcur = zcur, zprev
