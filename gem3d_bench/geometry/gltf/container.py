"""glTF 2.0 containers: the JSON document, its buffers, buffer views and accessors.

A ``.glb`` is a 12-byte header (``glTF``, version 2, length) and chunks (JSON, then an optional BIN);
a ``.gltf`` is the JSON alone, its buffers as ``data:`` URIs or files next to it. Accessors are read
into numpy with the spec's rules: ``byteStride`` (else tightly packed), ``normalized`` integers mapped to
[0, 1] / [-1, 1] (KHR_mesh_quantization), sparse substitution, an accessor without a buffer view as zeros.
Buffer views compressed with ``EXT_meshopt_compression`` are decoded (:mod:`.meshopt`) when first read.

Every problem is a :class:`GltfError` naming what is wrong (a permanent property of the file).
"""
from __future__ import annotations

import base64
import json
import os
import struct
import urllib.parse
from pathlib import Path

import numpy as np

GLB_MAGIC = b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942

COMPONENT_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
                    5126: np.float32}
TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
# normalized integer → float (glTF 2.0 §3.11): signed types clamp at -1
NORMALIZE_DIVISOR = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0, 5125: 4294967295.0}


class GltfError(Exception):
    """The file is not a glTF this loader can read right; the message says why (permanent)."""


def read_document(path: str | os.PathLike) -> tuple[dict, bytes | None]:
    """A ``.glb`` / ``.gltf`` file → (JSON document, GLB binary chunk or None).

    Raises GltfError for a bad header, truncated chunks or JSON that is not an object.
    """
    p = Path(path)
    data = p.read_bytes()
    if p.suffix.lower() == ".glb" or data[:4] == GLB_MAGIC:
        return parse_glb(data)
    return _parse_json(data), None


def read_json_chunk(path: str | os.PathLike) -> dict:
    """Only the JSON document of a glTF file (a GLB's binary chunk is not read): cheap metadata access."""
    p = Path(path)
    with open(p, "rb") as f:
        head = f.read(20)
        if head[:4] != GLB_MAGIC:
            return _parse_json(head + f.read())
        if len(head) < 20:
            raise GltfError(f"GLB truncated: {len(head)} bytes, a header needs 20")
        length, ctype = struct.unpack_from("<II", head, 12)
        if ctype != CHUNK_JSON:
            raise GltfError(f"GLB's first chunk is type 0x{ctype:08x}, expected JSON")
        return _parse_json(f.read(length))


def parse_glb(data: bytes) -> tuple[dict, bytes | None]:
    """GLB bytes → (JSON document, BIN chunk or None)."""
    if len(data) < 12 or data[:4] != GLB_MAGIC:
        raise GltfError("not a GLB file (no 'glTF' magic)")
    version, total = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise GltfError(f"GLB version {version}, only glTF 2.0 is supported")
    if total > len(data):
        raise GltfError(f"GLB truncated: header says {total} bytes, file has {len(data)}")
    pos, doc, binary = 12, None, None
    while pos + 8 <= total:
        length, ctype = struct.unpack_from("<II", data, pos)
        body = data[pos + 8:pos + 8 + length]
        if len(body) < length:
            raise GltfError(f"GLB chunk at byte {pos} truncated ({len(body)} of {length} bytes)")
        if doc is None:
            if ctype != CHUNK_JSON:
                raise GltfError(f"GLB's first chunk is type 0x{ctype:08x}, expected JSON")
            doc = _parse_json(body)
        elif ctype == CHUNK_BIN and binary is None:
            binary = body
        pos += 8 + length
    if doc is None:
        raise GltfError("GLB has no JSON chunk")
    return doc, binary


def _parse_json(data: bytes) -> dict:
    try:
        doc = json.loads(data.decode("utf-8").rstrip("\x00 "))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise GltfError(f"glTF JSON is not valid: {e}") from None
    if not isinstance(doc, dict):
        raise GltfError(f"glTF JSON is a {type(doc).__name__}, expected an object")
    version = str((doc.get("asset") or {}).get("version", ""))
    if not version.startswith("2"):
        raise GltfError(f"asset.version is {version!r}: only glTF 2.0 is supported")
    return doc


class Document:
    """A parsed glTF: buffers fetched on first use, buffer views (meshopt decoded) and accessors cached.

    doc : the JSON document
    binary : the GLB BIN chunk (buffer 0 of a GLB without a URI)
    base : folder that relative buffer URIs are resolved against
    """

    def __init__(self, doc: dict, binary: bytes | None, base: Path):
        self.doc = doc
        self.binary = binary
        self.base = base
        self._buffers: dict[int, bytes] = {}
        self._views: dict[int, bytes] = {}
        self._accessors: dict[int, np.ndarray] = {}

    @classmethod
    def open(cls, path: str | os.PathLike) -> "Document":
        doc, binary = read_document(path)
        return cls(doc, binary, Path(path).parent)

    def items(self, key: str) -> list:
        v = self.doc.get(key, [])
        if not isinstance(v, list):
            raise GltfError(f"'{key}' is a {type(v).__name__}, expected a list")
        return v

    def item(self, key: str, index) -> dict:
        items = self.items(key)
        if not isinstance(index, int) or not 0 <= index < len(items) or not isinstance(items[index], dict):
            raise GltfError(f"{key}[{index!r}] does not exist ({len(items)} {key})")
        return items[index]

    # -- buffers ----------------------------------------------------------------------------
    def buffer(self, index: int) -> bytes:
        if index in self._buffers:
            return self._buffers[index]
        b = self.item("buffers", index)
        uri = b.get("uri")
        if uri is None:
            if index == 0 and self.binary is not None:
                data = self.binary
            elif ((b.get("extensions") or {}).get("EXT_meshopt_compression") or {}).get("fallback"):
                raise GltfError(f"buffers[{index}] is an EXT_meshopt_compression fallback without data, "
                                "read by a view that is not compressed")
            else:
                raise GltfError(f"buffers[{index}] has no uri and is not the GLB binary chunk")
        elif uri.startswith("data:"):
            head, _, payload = uri.partition(",")
            if not head.endswith(";base64"):
                raise GltfError(f"buffers[{index}]: data URI is not base64")
            try:
                data = base64.b64decode(payload, validate=False)
            except ValueError as e:
                raise GltfError(f"buffers[{index}]: bad base64 data URI ({e})") from None
        else:
            if "://" in uri:
                raise GltfError(f"buffers[{index}] is a remote URI ({uri[:60]}): only local files are read")
            target = self.base / urllib.parse.unquote(uri)
            try:
                data = target.read_bytes()
            except OSError as e:
                raise GltfError(f"buffers[{index}]: cannot read {target} ({e.strerror or type(e).__name__})") \
                    from None
        need = int(b.get("byteLength", 0))
        if len(data) < need:
            raise GltfError(f"buffers[{index}] has {len(data)} bytes, byteLength says {need} (truncated)")
        self._buffers[index] = data
        return data

    def buffer_view(self, index: int) -> bytes:
        """The bytes of ``bufferViews[index]`` (EXT_meshopt_compression decoded)."""
        if index in self._views:
            return self._views[index]
        v = self.item("bufferViews", index)
        ext = (v.get("extensions") or {}).get("EXT_meshopt_compression")
        if ext is not None:
            from .meshopt import decode_buffer_view

            src = self.buffer(int(ext.get("buffer", -1)))
            off = int(ext.get("byteOffset", 0))
            n = int(ext.get("byteLength", 0))
            if off + n > len(src):
                raise GltfError(f"bufferViews[{index}]: EXT_meshopt_compression range {off}+{n} is past the "
                                f"end of its buffer ({len(src)} bytes)")
            data = decode_buffer_view(src[off:off + n], count=int(ext.get("count", 0)),
                                      stride=int(ext.get("byteStride", 0)), mode=ext.get("mode"),
                                      filter_=ext.get("filter", "NONE"), where=f"bufferViews[{index}]")
        else:
            buf = self.buffer(int(v.get("buffer", -1)))
            off = int(v.get("byteOffset", 0))
            n = int(v.get("byteLength", 0))
            if off < 0 or n < 0 or off + n > len(buf):
                raise GltfError(f"bufferViews[{index}] range {off}+{n} is past the end of its buffer "
                                f"({len(buf)} bytes)")
            data = buf[off:off + n]
        self._views[index] = data
        return data

    # -- accessors ---------------------------------------------------------------------------
    def accessor(self, index: int, *, as_float: bool = True) -> np.ndarray:
        """``accessors[index]`` → (count, k) array (k = 1 for SCALAR); float64 with ``as_float`` (normalised
        integers mapped to [0, 1] / [-1, 1], other integers as their values), else the stored integer type."""
        key = index if as_float else -1 - index
        if key in self._accessors:
            return self._accessors[key]
        a = self.item("accessors", index)
        ctype = a.get("componentType")
        if ctype not in COMPONENT_DTYPES:
            raise GltfError(f"accessors[{index}]: unknown componentType {ctype!r}")
        if a.get("type") not in TYPE_SIZES:
            raise GltfError(f"accessors[{index}]: unknown type {a.get('type')!r}")
        k = TYPE_SIZES[a["type"]]
        count = int(a.get("count", 0))
        dt = np.dtype(COMPONENT_DTYPES[ctype]).newbyteorder("<")
        if "bufferView" in a:
            out = self._strided(index, a, dt, k, count)
        else:
            out = np.zeros((count, k), dt)
        sparse = a.get("sparse")
        if sparse:
            out = out.copy()
            self._apply_sparse(index, sparse, out, dt, k, count)
        if as_float:
            f = out.astype(np.float64)
            if a.get("normalized") and ctype != 5126:
                f = f / NORMALIZE_DIVISOR[ctype]
                if dt.kind == "i":
                    np.maximum(f, -1.0, out=f)
            out = f
        self._accessors[key] = out
        return out

    def _strided(self, index: int, a: dict, dt: np.dtype, k: int, count: int) -> np.ndarray:
        view_i = int(a["bufferView"])
        data = self.buffer_view(view_i)
        view = self.item("bufferViews", view_i)
        elem = dt.itemsize * k
        stride = int(view.get("byteStride") or 0) or elem
        off = int(a.get("byteOffset", 0))
        if count == 0:
            return np.zeros((0, k), dt)
        end = off + stride * (count - 1) + elem
        if off < 0 or end > len(data):
            raise GltfError(f"accessors[{index}]: {count} elements of {elem} bytes (stride {stride}) from byte "
                            f"{off} need {end} bytes, its buffer view has {len(data)}")
        if stride == elem:
            return np.frombuffer(data, dt, count * k, off).reshape(count, k)
        raw = np.frombuffer(data, np.uint8, end - off, off)
        rows = np.lib.stride_tricks.as_strided(raw, (count, elem), (stride, 1))
        return np.ascontiguousarray(rows).view(dt).reshape(count, k)

    def _apply_sparse(self, index: int, sparse: dict, out: np.ndarray, dt, k: int, count: int) -> None:
        n = int(sparse.get("count", 0))
        idx_spec, val_spec = sparse.get("indices") or {}, sparse.get("values") or {}
        ictype = idx_spec.get("componentType")
        if ictype not in (5121, 5123, 5125):
            raise GltfError(f"accessors[{index}].sparse.indices: componentType {ictype!r} is not unsigned")
        idt = np.dtype(COMPONENT_DTYPES[ictype]).newbyteorder("<")
        ib = self.buffer_view(int(idx_spec.get("bufferView", -1)))
        vb = self.buffer_view(int(val_spec.get("bufferView", -1)))
        ioff, voff = int(idx_spec.get("byteOffset", 0)), int(val_spec.get("byteOffset", 0))
        if ioff + n * idt.itemsize > len(ib) or voff + n * k * dt.itemsize > len(vb):
            raise GltfError(f"accessors[{index}].sparse: {n} entries run past the end of their buffer views")
        ids = np.frombuffer(ib, idt, n, ioff).astype(np.int64)
        vals = np.frombuffer(vb, dt, n * k, voff).reshape(n, k)
        if n and (ids.min() < 0 or ids.max() >= count):
            raise GltfError(f"accessors[{index}].sparse: index {int(ids.max())} out of range [0, {count})")
        out[ids] = vals
