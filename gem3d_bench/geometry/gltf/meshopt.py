"""EXT_meshopt_compression decoder (bitstream version 0), written from the extension's specification.

count : elements in the buffer view; stride : bytes per element (``byteStride`` of the extension)

* mode ``ATTRIBUTES`` (header 0xa0): per-byte zigzag deltas in blocks of up to 256 elements, groups of 16
  with 0 / 2-bit / 4-bit (sentinel) / 8-bit deltas, the baseline element at the end of the stream;
* mode ``TRIANGLES`` (header 0xe1): one code byte per triangle, an edge FIFO and a vertex FIFO of 16;
* mode ``INDICES`` (header 0xd1): LEB128 zigzag deltas against one of two baselines;
* filters ``OCTAHEDRAL``, ``QUATERNION``, ``EXPONENTIAL`` applied after the attribute decoder.

The decoders are plain loops (a straightforward reading of the spec, not the SIMD reference); they are
meant for the few meshopt files of a dataset: attributes decode at about 0.5 µs a byte (240 kB, 20k
vertices of 12 bytes, in 0.11 s CPU), so a 1M-vertex mesh takes seconds. A stream that does not decode
raises GltfError naming the extension and the buffer view — never zeros.
"""
from __future__ import annotations

import numpy as np

from .container import GltfError

EXT = "EXT_meshopt_compression"


def decode_buffer_view(data: bytes, *, count: int, stride: int, mode, filter_, where: str) -> bytes:
    """One compressed buffer view → its ``count * stride`` decoded bytes."""
    try:
        if mode == "ATTRIBUTES":
            if stride <= 0 or stride > 256 or stride % 4:
                raise ValueError(f"byteStride {stride} (ATTRIBUTES needs a multiple of 4, at most 256)")
            out = decode_vertex_buffer(data, count, stride)
            if filter_ not in (None, "NONE"):
                out = apply_filter(out, count, stride, filter_)
            return out
        if mode in ("TRIANGLES", "INDICES"):
            if stride not in (2, 4):
                raise ValueError(f"byteStride {stride} ({mode} needs 2 or 4)")
            if filter_ not in (None, "NONE"):
                raise ValueError(f"filter {filter_!r} with mode {mode}")
            if mode == "TRIANGLES":
                if count % 3:
                    raise ValueError(f"count {count} is not a multiple of 3 (mode TRIANGLES)")
                idx = decode_triangles(data, count)
            else:
                idx = decode_index_sequence(data, count)
            return np.asarray(idx, dtype="<u2" if stride == 2 else "<u4").tobytes()
        raise ValueError(f"unknown mode {mode!r}")
    except (ValueError, IndexError) as e:
        raise GltfError(f"{where}: {EXT} stream does not decode ({e})") from None


def _unzigzag8(v: int) -> int:
    return (~(v >> 1)) & 0xFF if v & 1 else v >> 1


def _group_deltas(data: bytes, pos: int, bits: int) -> tuple[list[int], int]:
    """16 zigzag-coded byte deltas of one group with header ``bits`` from ``data[pos:]`` → (deltas, new pos)."""
    if bits == 0:
        return [0] * 16, pos
    if bits == 3:
        raw = data[pos:pos + 16]
        if len(raw) < 16:
            raise ValueError("attribute group runs past the end of the stream")
        return list(raw), pos + 16
    width = 2 if bits == 1 else 4
    nbytes = 16 * width // 8
    packed = data[pos:pos + nbytes]
    if len(packed) < nbytes:
        raise ValueError("attribute group runs past the end of the stream")
    pos += nbytes
    sentinel = (1 << width) - 1
    per = 8 // width
    out = []
    for b in packed:
        for j in range(per):  # most significant bits first
            out.append((b >> (8 - width * (j + 1))) & sentinel)
    for i, v in enumerate(out):
        if v == sentinel:
            if pos >= len(data):
                raise ValueError("sentinel byte past the end of the stream")
            out[i] = data[pos]
            pos += 1
    return out, pos


def decode_vertex_buffer(data: bytes, count: int, stride: int) -> bytes:
    """Mode ATTRIBUTES → ``count * stride`` bytes."""
    if not data or data[0] != 0xA0:
        head = f"0x{data[0]:02x}" if data else "nothing"
        raise ValueError(f"attribute stream starts with {head}, expected 0xa0 (version 0)")
    tail = max(stride, 32)
    if len(data) < 1 + tail:
        raise ValueError(f"attribute stream of {len(data)} bytes is shorter than its tail block ({tail})")
    last = list(data[len(data) - stride:])
    end = len(data) - tail
    out = bytearray(count * stride)
    max_block = min((8192 // stride) & ~15, 256)
    pos = 1
    done = 0
    while done < count:
        n = min(count - done, max_block)
        groups = (n + 15) // 16
        for k in range(stride):
            hdr = data[pos:pos + (groups + 3) // 4]
            if len(hdr) < (groups + 3) // 4 or pos > end:
                raise ValueError("attribute block header past the end of the stream")
            pos += (groups + 3) // 4
            prev = last[k]
            for g in range(groups):
                bits = (hdr[g // 4] >> (2 * (g % 4))) & 3
                deltas, pos = _group_deltas(data, pos, bits)
                for i in range(min(16, n - 16 * g)):
                    prev = (prev + _unzigzag8(deltas[i])) & 0xFF
                    out[(done + 16 * g + i) * stride + k] = prev
            last[k] = prev
        if pos > end:
            raise ValueError("attribute blocks run into the tail block")
        done += n
    if pos != end:
        raise ValueError(f"{end - pos} unread byte(s) before the tail block")
    return bytes(out)


class _Reader:
    def __init__(self, data: bytes, pos: int, end: int):
        self.data, self.pos, self.end = data, pos, end

    def byte(self) -> int:
        if self.pos >= self.end:
            raise ValueError("extra data runs past the end of the stream")
        b = self.data[self.pos]
        self.pos += 1
        return b

    def leb128(self) -> int:
        v, shift = 0, 0
        while True:
            b = self.byte()
            v |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return v & 0xFFFFFFFF
            if shift > 35:
                raise ValueError("varint longer than 5 bytes")


def decode_triangles(data: bytes, count: int) -> list[int]:
    """Mode TRIANGLES → ``count`` indices (a triangle list)."""
    if not data or data[0] != 0xE1:
        head = f"0x{data[0]:02x}" if data else "nothing"
        raise ValueError(f"triangle stream starts with {head}, expected 0xe1")
    ntri = count // 3
    if len(data) < 1 + ntri + 16:
        raise ValueError(f"triangle stream of {len(data)} bytes is too short for {ntri} triangles")
    codeaux = data[len(data) - 16:]
    extra = _Reader(data, 1 + ntri, len(data) - 16)
    edges: list[tuple[int, int]] = [(0, 0)] * 16
    verts: list[int] = [0] * 16
    e_head = v_head = 0  # number pushed so far; entry X (0 = newest) is at (head - 1 - X) % 16
    nxt = last = 0
    out: list[int] = []

    def push_edge(a, b):
        nonlocal e_head
        edges[e_head % 16] = (a, b)
        e_head += 1

    def push_vert(v):
        nonlocal v_head
        verts[v_head % 16] = v
        v_head += 1

    def vert(i):
        return verts[(v_head - 1 - i) % 16]

    def index():
        nonlocal last
        v = extra.leb128()
        delta = ~(v >> 1) if v & 1 else v >> 1
        last = (last + delta) & 0xFFFFFFFF
        return last

    for t in range(ntri):
        code = data[1 + t]
        hi, lo = code >> 4, code & 15
        if hi < 15:
            a, b = edges[(e_head - 1 - hi) % 16]
            if lo == 0:
                c = nxt
                nxt += 1
                push_vert(c)
            elif lo < 13:
                c = vert(lo)
            elif lo < 15:
                c = (last - 1 if lo == 13 else last + 1) & 0xFFFFFFFF
                last = c
                push_vert(c)
            else:
                c = index()
                push_vert(c)
            push_edge(c, b)
            push_edge(a, c)
        else:
            if lo < 14:
                zw = codeaux[lo]
                z, w = zw >> 4, zw & 15
                a = nxt
                nxt += 1
                if z == 0:
                    b = nxt
                    nxt += 1
                else:
                    b = vert(z - 1)
                if w == 0:
                    c = nxt
                    nxt += 1
                else:
                    c = vert(w - 1)
                push_vert(a)
                if z == 0:
                    push_vert(b)
                if w == 0:
                    push_vert(c)
            else:
                zw = extra.byte()
                if zw == 0:
                    nxt = 0
                z, w = zw >> 4, zw & 15
                if lo == 14:
                    a = nxt
                    nxt += 1
                else:
                    a = index()
                picks = []
                for s in (z, w):
                    if s == 0:
                        picks.append(nxt)
                        nxt += 1
                    elif s < 15:
                        picks.append(vert(s - 1))
                    else:
                        picks.append(index())
                b, c = picks
                push_vert(a)
                if z == 0 or z == 15:
                    push_vert(b)
                if w == 0 or w == 15:
                    push_vert(c)
            push_edge(b, a)
            push_edge(c, b)
            push_edge(a, c)
        out += (a, b, c)
    if extra.pos != extra.end:
        raise ValueError(f"{extra.end - extra.pos} unread byte(s) of extra data")
    return out


def decode_index_sequence(data: bytes, count: int) -> list[int]:
    """Mode INDICES → ``count`` indices."""
    if not data or data[0] != 0xD1:
        head = f"0x{data[0]:02x}" if data else "nothing"
        raise ValueError(f"index stream starts with {head}, expected 0xd1")
    if len(data) < 1 + 4:
        raise ValueError("index stream is shorter than its tail")
    r = _Reader(data, 1, len(data) - 4)
    base = [0, 0]
    out = []
    for _ in range(count):
        v = r.leb128()
        which = v & 1
        delta = ~(v >> 2) if v & 2 else v >> 2
        base[which] = (base[which] + delta) & 0xFFFFFFFF
        out.append(base[which])
    if r.pos != r.end:
        raise ValueError(f"{r.end - r.pos} unread byte(s) before the tail")
    return out


def apply_filter(raw: bytes, count: int, stride: int, name: str) -> bytes:
    """The ATTRIBUTES filters of the spec's Appendix B, on decoded bytes."""
    if name == "OCTAHEDRAL":
        if stride not in (4, 8):
            raise ValueError(f"OCTAHEDRAL filter needs byteStride 4 or 8, got {stride}")
        dt, top = (np.int8, 127.0) if stride == 4 else (np.dtype("<i2"), 32767.0)
        v = np.frombuffer(raw, dt).reshape(count, 4).astype(np.float32)
        one = np.where(v[:, 2] == 0, 1.0, v[:, 2])
        x, y = v[:, 0] / one, v[:, 1] / one
        z = 1.0 - np.abs(x) - np.abs(y)
        t = np.minimum(z, 0.0)
        x = x - np.copysign(t, x)
        y = y - np.copysign(t, y)
        n = np.sqrt(x * x + y * y + z * z)
        n[n == 0] = 1.0
        out = np.empty((count, 4), dt)
        out[:, 0], out[:, 1], out[:, 2] = (np.round(c / n * top) for c in (x, y, z))
        out[:, 3] = v[:, 3]
        return out.tobytes()
    if name == "QUATERNION":
        if stride != 8:
            raise ValueError(f"QUATERNION filter needs byteStride 8, got {stride}")
        v = np.frombuffer(raw, "<i2").reshape(count, 4).astype(np.int32)
        one = (v[:, 3] | 3).astype(np.float32)
        s = np.float32(1.0 / np.sqrt(2.0))
        xyz = v[:, :3] / one[:, None] * s
        w = np.sqrt(np.maximum(0.0, 1.0 - (xyz ** 2).sum(axis=1)))
        maxc = v[:, 3] & 3
        out = np.empty((count, 4), "<i2")
        rows = np.arange(count)
        for j in range(3):
            out[rows, (maxc + 1 + j) % 4] = np.round(xyz[:, j] * 32767.0)
        out[rows, maxc % 4] = np.round(w * 32767.0)
        return out.tobytes()
    if name == "EXPONENTIAL":
        v = np.frombuffer(raw, "<i4").astype(np.int64)
        e = v >> 24
        m = ((v << 8) & 0xFFFFFFFF).astype(np.uint32).view(np.int32).astype(np.int64) >> 8
        return (np.ldexp(m.astype(np.float64), e.astype(np.int32))).astype("<f4").tobytes()
    raise ValueError(f"unknown filter {name!r}")
