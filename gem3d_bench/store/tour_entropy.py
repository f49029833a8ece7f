"""A lossless stored layout of float16 tables (``ray_distances``, schema version 5): the ``tour_delta`` residuals,
entropy-coded with a canonical Huffman code per context.

table : (M, D) float16. The tours and the prediction are :mod:`.tour_delta`'s (its :func:`~.tour_delta.encode_table`
gives the column tour, the row tour and the residuals ``q − (left + up − up-left)`` modulo 2^16); this layout
entropy-codes the residuals instead of leaving them to zstd. Each residual is zigzag-coded (``z`` in 0..65535:
0, −1, 1, −2, … → 0, 1, 2, 3, …) and written as a *token* and raw bits:

* ``z < 16``: token ``z``, no raw bits;
* else, with ``b`` the bit length of ``z`` (5..16): token ``16 + 4·(b − 5) + m``, ``m`` the 2 bits below the
  leading one, then the ``b − 3`` bits below those, raw (:data:`TOKENS` = 64 tokens).

The coded table's columns are cut into :data:`STREAMS` = 4 blocks of ``ceil(D / 4)`` (:func:`stream_columns`),
each coded row by row into its own bit stream, so that the decoder runs four independent chains at once. The
token is coded with the canonical Huffman code of its *context*: the bit length of ``z_left + z_up`` (the zigzag
residuals to the left in the same block and above, 0 outside the block), capped at 15 (:data:`CONTEXTS` = 16);
all blocks share the codes. The codes are built from the table's own token counts per context (integer counts,
heap ties to the lowest node id, lengths limited to :data:`MAX_CODE` bits by halving the counts until they fit),
so the same table gives the same bytes on every machine. One stored row (``large_binary``) is the bytes

``FORMAT (1 byte) | column tour (D × uint16 LE) | row tour (M × uint16 LE) | code lengths (CONTEXTS × TOKENS
nibbles, context-major, low nibble first) | stream bytes (STREAMS × uint32 LE) | the bit streams (each most
significant bit first, zero-padded to a byte)``.

Decoding is one table lookup a value (``2^MAX_CODE`` entries per context) fused with the prediction and the
scatter back to the stored rows and columns: every value comes back bit for bit (``inf``, NaN payloads, ``-0``).
A row whose header is not one this layout writes (too short, another format byte, tours that are not
permutations, code lengths that are not a prefix code, stream sizes that do not add up to the row: a truncated
row) is a ValueError naming the row; a corrupt bit stream
decodes to garbage of the right shape (bytes past the end read as zeros), never outside it. The worst case
(random bit patterns) costs at most 24 bits a value (:func:`max_stored_size`), 16.01 measured on all 65,536 shuffled.
The numba kernels are in :mod:`.tour_entropy_kernels`, imported on first use; each has a plain reference here.
"""
from __future__ import annotations

import heapq

import numpy as np

from . import tour_delta

LAYOUT = "tour_entropy"  # the value of a field's ``gem3d.layout`` metadata
CONTEXTS = 16  # contexts: the bit length of z_left + z_up, capped at 15
SMALL = 16  # zigzag residuals below this are tokens of their own; above: (bit length, the 2 bits below the top one)
TOKENS = SMALL + 12 * 4  # bit lengths 5..16, 4 tokens each
MAX_CODE = 11  # longest code word (bits): decoding is one lookup in a 2^MAX_CODE table per context
STREAMS = 4  # column blocks of ceil(D / STREAMS) columns, each its own bit stream (decoded interleaved)
FORMAT = 1  # the first byte of every stored row
MAX_SIDE = tour_delta.MAX_SIDE
_LENGTH_BYTES = CONTEXTS * TOKENS // 2


def header_size(shape: tuple[int, int]) -> int:
    """Bytes of a stored row before its bit streams: format, tours, code lengths, stream sizes."""
    m, d = shape
    return 1 + 2 * d + 2 * m + _LENGTH_BYTES + 4 * STREAMS


def max_stored_size(shape: tuple[int, int]) -> int:
    """An upper bound of a stored row's bytes (24 bits a value: an 11-bit code and 13 raw bits)."""
    m, d = shape
    return header_size(shape) + (24 * m * d + 7) // 8 + STREAMS


def _check_shape(shape) -> tuple[int, int]:
    if len(shape) != 2 or not (1 <= shape[0] <= MAX_SIDE and 1 <= shape[1] <= MAX_SIDE):
        raise ValueError(f"the {LAYOUT} layout stores (M, D) tables with 1 <= M, D <= {MAX_SIDE}, "
                         f"got shape {tuple(shape)}")
    return int(shape[0]), int(shape[1])


def _check_table(table) -> tuple[np.ndarray, int, int]:
    a = np.asarray(table)
    if a.dtype != np.float16:
        raise ValueError(f"the {LAYOUT} layout stores float16 tables, got dtype {a.dtype}")
    m, d = _check_shape(a.shape)
    return np.ascontiguousarray(a), m, d


# -- the code (plain Python, shared by the kernels' callers and the references) -------------------------------
def code_lengths(counts, limit: int = MAX_CODE) -> list[int]:
    """counts : (TOKENS,) int, one context's token counts → Huffman code lengths (0 = unused), each <= ``limit``.

    Ties between equal weights go to the lowest node id (tokens 0.., then merged nodes in order); a single used
    token gets length 1; lengths over ``limit`` halve the counts (rounding up) and build again.
    """
    counts = [int(c) for c in counts]
    used = [t for t, c in enumerate(counts) if c > 0]
    out = [0] * len(counts)
    if len(used) == 1:
        out[used[0]] = 1
    if len(used) <= 1:
        return out
    weight = {t: counts[t] for t in used}
    while True:
        heap = [(weight[t], t) for t in used]
        heapq.heapify(heap)
        parent, node = {}, len(counts)
        while len(heap) > 1:
            (wa, a), (wb, b) = heapq.heappop(heap), heapq.heappop(heap)
            parent[a] = parent[b] = node
            heapq.heappush(heap, (wa + wb, node))
            node += 1
        for t in used:
            depth, x = 0, t
            while x in parent:
                x, depth = parent[x], depth + 1
            out[t] = depth
        if max(out) <= limit:
            return out
        weight = {t: (w + 1) // 2 for t, w in weight.items()}


def canonical_words(lengths: np.ndarray) -> np.ndarray:
    """lengths : (CONTEXTS, TOKENS) int → (CONTEXTS, TOKENS) int64 code words: per context, by (length, token)."""
    words = np.zeros(lengths.shape, np.int64)
    for ctx, row in enumerate(np.asarray(lengths).tolist()):
        code, prev = 0, 0
        for ln, t in sorted((ln, t) for t, ln in enumerate(row) if ln):
            code <<= ln - prev
            words[ctx, t] = code
            code, prev = code + 1, ln
    return words


def _pack_lengths(lengths: np.ndarray) -> np.ndarray:
    flat = np.asarray(lengths, np.uint8).reshape(-1)
    return (flat[0::2] | (flat[1::2] << 4)).astype(np.uint8)


def _unpack_lengths(packed: np.ndarray) -> np.ndarray:
    out = np.empty(2 * len(packed), np.int64)
    out[0::2] = packed & 15
    out[1::2] = packed >> 4
    return out.reshape(CONTEXTS, TOKENS)


def _header(cols: np.ndarray, rows: np.ndarray, lengths: np.ndarray, sizes) -> bytes:
    return (bytes([FORMAT]) + cols.astype("<u2").tobytes() + rows.astype("<u2").tobytes()
            + _pack_lengths(lengths).tobytes() + np.asarray(sizes).astype("<u4").tobytes())


def stream_columns(d: int) -> list[range]:
    """The columns (in the coded order) of each of the :data:`STREAMS` bit streams: blocks of ceil(D / STREAMS)."""
    width = -(-d // STREAMS)
    return [range(min(s * width, d), min((s + 1) * width, d)) for s in range(STREAMS)]


# -- encoding -----------------------------------------------------------------------------------------------
def encode_table(table: np.ndarray) -> bytes:
    """table : (M, D) float16 → one stored row, bytes (module docstring)."""
    from .tour_entropy_kernels import STREAMS as KERNEL_STREAMS, encode_bits, tokenize

    assert KERNEL_STREAMS == STREAMS
    a, m, d = _check_table(table)
    stored = tour_delta.encode_table(a)
    codes = stored[d + m:]
    keys = np.empty(m * d, np.uint16)
    tokenize(codes, m, d, keys)
    counts = np.bincount(keys, minlength=CONTEXTS * TOKENS).reshape(CONTEXTS, TOKENS)
    lengths = np.array([code_lengths(c) for c in counts], np.int64)
    out = np.empty(max_stored_size((m, d)) - header_size((m, d)), np.uint8)
    sizes = np.zeros(STREAMS, np.int64)
    n = encode_bits(codes, keys, m, d, canonical_words(lengths).reshape(-1), lengths.reshape(-1), out, sizes)
    if sizes.max() >= 1 << 32:
        raise ValueError(f"a ({m}, {d}) table codes to a stream of {int(sizes.max())} bytes, over the "
                         f"{LAYOUT} layout's uint32 stream sizes")
    return _header(stored[:d], stored[d:d + m], lengths, sizes) + out[:n].tobytes()


def _context_reference(z: list[int], r: int, c: int, cols: range, d: int) -> int:
    """The context of value (r, c) of a stream over columns ``cols``: z already decoded left (in the stream) and up."""
    x = (z[r * d + c - 1] if c > cols.start else 0) + (z[(r - 1) * d + c] if r else 0)
    return min(x.bit_length(), CONTEXTS - 1)


def _tokens_reference(codes: list[int], m: int, d: int):
    """Per stream, (context, token, raw bit count, raw bits) of each residual in its order, in Python integers."""
    z = [2 * (65536 - c) - 1 if c >= 32768 else 2 * c for c in codes]
    streams = []
    for cols in stream_columns(d):
        out = []
        for r in range(m):
            for c in cols:
                v, ctx = z[r * d + c], _context_reference(z, r, c, cols, d)
                if v < SMALL:
                    out.append((ctx, v, 0, 0))
                else:
                    b = v.bit_length()
                    out.append((ctx, SMALL + 4 * (b - 5) + ((v >> (b - 3)) & 3), b - 3, v & ((1 << (b - 3)) - 1)))
        streams.append(out)
    return streams


def encode_table_reference(table: np.ndarray) -> bytes:
    """:func:`encode_table` in Python integers (tour_delta's reference, a bit string; the test baseline)."""
    a, m, d = _check_table(table)
    stored = tour_delta.encode_table_reference(a)
    streams = _tokens_reference([int(x) for x in stored[d + m:]], m, d)
    counts = np.zeros((CONTEXTS, TOKENS), np.int64)
    for ctx, t, _, _ in (x for toks in streams for x in toks):
        counts[ctx, t] += 1
    lengths = np.array([code_lengths(c) for c in counts], np.int64)
    words = canonical_words(lengths)
    coded = []
    for toks in streams:
        bits = "".join(format(int(words[ctx, t]), f"0{lengths[ctx, t]}b") + (format(raw, f"0{k}b") if k else "")
                       for ctx, t, k, raw in toks)
        bits += "0" * (-len(bits) % 8)
        coded.append(bytes(int(bits[i:i + 8], 2) for i in range(0, len(bits), 8)))
    return _header(stored[:d], stored[d:d + m], lengths, [len(b) for b in coded]) + b"".join(coded)


# -- decoding -----------------------------------------------------------------------------------------------
def _parse_header(data: np.ndarray, start: int, end: int, m: int, d: int, i: int):
    """(cols, rows, lengths, stream starts, stream ends) of stored row ``i`` = ``data[start:end]``; ValueError
    naming the row if malformed."""
    h = header_size((m, d))
    where = f"stored {LAYOUT} row {i} of a ({m}, {d}) table"
    if end - start < h:
        raise ValueError(f"{where} is {end - start} bytes, shorter than its {h}-byte header")
    if data[start] != FORMAT:
        raise ValueError(f"{where} starts with format byte {int(data[start])}, not {FORMAT}; upgrade gem3d-bench")
    cols = data[start + 1:start + 1 + 2 * d].view("<u2").astype(np.int64)
    rows = data[start + 1 + 2 * d:start + 1 + 2 * d + 2 * m].view("<u2").astype(np.int64)
    for name, order, n in (("column", cols, d), ("row", rows, m)):
        if not np.array_equal(np.sort(order), np.arange(n)):
            raise ValueError(f"{where}: its {name} tour is not a permutation of 0..{n - 1} (a corrupt row)")
    at = start + 1 + 2 * d + 2 * m
    lengths = _unpack_lengths(data[at:at + _LENGTH_BYTES])
    if lengths.max() > MAX_CODE:
        raise ValueError(f"{where}: a code length {int(lengths.max())} over {MAX_CODE} (a corrupt row)")
    sizes = data[at + _LENGTH_BYTES:start + h].view("<u4").astype(np.int64)
    if sizes.sum() != end - start - h:
        raise ValueError(f"{where} is {end - start} bytes, its header says {h + int(sizes.sum())} (a truncated or "
                         "corrupt row)")
    ends = start + h + np.cumsum(sizes)
    return cols, rows, lengths, ends - sizes, ends


def _as_rows(stored) -> tuple[np.ndarray, np.ndarray]:
    """A list of bytes-like (None = a null row) → (flat uint8 data, (n + 1,) int64 offsets)."""
    parts = [b"" if s is None else bytes(s) for s in stored]
    offsets = np.zeros(len(parts) + 1, np.int64)
    np.cumsum([len(p) for p in parts], out=offsets[1:])
    return np.frombuffer(b"".join(parts), np.uint8), offsets


def decode_rows(data: np.ndarray, offsets: np.ndarray, shape: tuple[int, int],
                null: np.ndarray | None = None) -> np.ndarray:
    """data : (bytes,) uint8, offsets : (n + 1,) int64, row i = ``data[offsets[i]:offsets[i + 1]]`` → the tables
    (n, M, D) float16, bit for bit as encoded; rows where ``null`` (n,) bool is set stay zeros, undecoded."""
    from .tour_entropy_kernels import build_table, decode_row

    m, d = _check_shape(shape)
    data = np.asarray(data)
    offsets = np.asarray(offsets, np.int64)
    if data.dtype != np.uint8 or data.ndim != 1 or offsets.ndim != 1 or len(offsets) < 1:
        raise ValueError(f"stored {LAYOUT} rows must be flat uint8 data and (n + 1,) offsets, got data "
                         f"{data.shape} {data.dtype}, offsets {offsets.shape}")
    n = len(offsets) - 1
    if n and (offsets[0] < 0 or offsets[-1] > len(data) or np.any(np.diff(offsets) < 0)):
        raise ValueError(f"stored {LAYOUT} offsets {offsets[0]}..{offsets[-1]} are not increasing within the "
                         f"{len(data)} bytes of data")
    out = np.zeros((n, m, d), np.uint16)
    table = np.empty((CONTEXTS, 1 << MAX_CODE), np.uint16)
    for i in range(n):
        if null is not None and null[i]:
            continue
        start, end = int(offsets[i]), int(offsets[i + 1])
        cols, rows, lengths, starts, ends = _parse_header(data, start, end, m, d, i)
        if not build_table(lengths, table):
            raise ValueError(f"stored {LAYOUT} row {i} of a ({m}, {d}) table: its code lengths are not a prefix "
                             "code (a corrupt row)")
        decode_row(data, starts, ends, table, cols, rows, out[i])
    return out.view(np.float16)


def decode_tables(stored: list, shape: tuple[int, int]) -> np.ndarray:
    """stored : list of n stored rows (bytes-like; None = null, decoded as zeros) → (n, M, D) float16."""
    data, offsets = _as_rows(stored)
    return decode_rows(data, offsets, shape, null=np.array([s is None for s in stored], bool))


def decode_table_reference(stored: bytes, shape: tuple[int, int]) -> np.ndarray:
    """One stored row → (M, D) float16: the bit stream read one bit at a time into tour_delta's stored array,
    then :func:`tour_delta.decode_tables_reference` (the test baseline)."""
    m, d = _check_shape(shape)
    data = np.frombuffer(bytes(stored), np.uint8)
    cols, rows, lengths, starts, ends = _parse_header(data, 0, len(data), m, d, 0)
    words = canonical_words(lengths)
    code_of = [{(int(lengths[c, t]), int(words[c, t])): t for t in range(TOKENS) if lengths[c, t]}
               for c in range(CONTEXTS)]
    z = [0] * (m * d)
    for s, cols_s in enumerate(stream_columns(d)):
        bits, pos = "".join(format(int(b), "08b") for b in data[starts[s]:ends[s]]), 0

        def take(k: int) -> int:
            nonlocal pos
            chunk = bits[pos:pos + k].ljust(k, "0")  # past the end: zeros
            pos += k
            return int(chunk, 2) if k else 0

        for r in range(m):
            for c in cols_s:
                ctx, word, ln = _context_reference(z, r, c, cols_s, d), 0, 0
                while (ln, word) not in code_of[ctx]:
                    if ln == MAX_CODE:
                        raise ValueError(f"stored {LAYOUT} row: no code word at bit {pos} of stream {s} (corrupt)")
                    word, ln = (word << 1) | take(1), ln + 1
                t = code_of[ctx][(ln, word)]
                k = (t - SMALL) // 4 + 2
                z[r * d + c] = t if t < SMALL else ((4 + ((t - SMALL) & 3)) << k) | take(k)
    codes = [(65536 - (v + 1) // 2) % 65536 if v & 1 else v >> 1 for v in z]
    flat = np.concatenate([cols, rows, codes]).astype(np.uint16)
    return tour_delta.decode_tables_reference(flat[None], (m, d))[0]
