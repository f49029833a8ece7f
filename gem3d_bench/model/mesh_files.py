"""The files of ``sample`` and ``reconstruct``: atomic writes that stop with one line on a machine error,
and the check that tells a finished mesh from what a killed run left behind.

Every write goes through :func:`gem3d_bench.common.atomic.atomic_file` (a temp name renamed onto the target),
so a reader — or a resumed run — sees a whole file or none. Disk full, a read-only folder or ``ulimit -f``
raise a one-line :class:`~gem3d_bench.common.errors.MachineError` and leave no temp file.
"""
from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np

from ..common.atomic import atomic_file, write_json_atomic, write_npy_atomic
from ..common.machine import machine_errors

# byte sizes of the PLY scalar types (both spellings)
PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
             "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_HEADER_MAX = 1 << 16


def export_mesh(mesh, path: Path) -> None:
    """``mesh`` to ``path`` (format from the suffix), atomically."""
    path = Path(path)
    with machine_errors("writing a mesh"), atomic_file(path) as tmp:
        mesh.export(tmp, file_type=path.suffix.lstrip("."))


def save_npy(arr: np.ndarray, path: Path) -> None:
    """``arr`` to ``path`` as ``.npy``, atomically (see :func:`~gem3d_bench.common.atomic.write_npy_atomic`)."""
    with machine_errors("writing an array"):
        write_npy_atomic(path, arr, fsync=False)


def save_summary(path: Path, summary: dict) -> None:
    """A command's summary JSON (the toolkit's one format), atomically."""
    with machine_errors("writing the summary"):
        write_json_atomic(path, summary)


def _binary_ply_verdict(path: Path, size: int) -> bool | None:
    """True when the binary PLY at ``path`` holds vertices and faces and exactly the bytes its header
    announces; False when it is truncated, padded or malformed; None when only a full parse can tell
    (ASCII, or list properties this check does not size)."""
    with open(path, "rb") as f:
        head = f.read(_HEADER_MAX)
        end = head.find(b"end_header")
        nl = head.find(b"\n", end) if end >= 0 else -1
        if not head.startswith(b"ply") or nl < 0:
            return False
        fmt, elements = None, []  # [name, count, [size | (count size, item size)]]
        try:
            for line in head[:end].decode("ascii").splitlines()[1:]:
                t = line.split()
                if not t or t[0] in ("comment", "obj_info"):
                    continue
                if t[0] == "format":
                    fmt = t[1]
                elif t[0] == "element":
                    elements.append([t[1], int(t[2]), []])
                elif t[0] == "property":
                    props = elements[-1][2]
                    props.append((PLY_SIZES[t[2]], PLY_SIZES[t[3]]) if t[1] == "list" else PLY_SIZES[t[1]])
                else:
                    return False
        except (UnicodeDecodeError, IndexError, KeyError, ValueError):
            return False
        if fmt == "ascii":
            return None
        if fmt not in ("binary_little_endian", "binary_big_endian"):
            return False
        counts = {name: n for name, n, _ in elements}
        if counts.get("vertex", 0) < 1 or counts.get("face", 0) < 1:
            return False  # a mesh without faces is not a reconstruction
        order = "little" if fmt == "binary_little_endian" else "big"
        offset = nl + 1
        for _, n, props in elements:
            lists = [p for p in props if isinstance(p, tuple)]
            if not lists:
                offset += n * sum(props)
                continue
            if len(lists) > 1 or not isinstance(props[-1], tuple):
                return None
            fixed, (csize, isize) = sum(props[:-1]), props[-1]
            # our meshes are all triangles: the first list's length sizes them all (a file with mixed
            # polygons is counted incomplete and redone, which is safe)
            f.seek(offset + fixed)
            b = f.read(csize)
            if len(b) < csize:
                return False
            offset += n * (fixed + csize + int.from_bytes(b, order) * isize)
        return offset == size


def mesh_file_complete(path: Path) -> bool:
    """Whether ``path`` is a whole, loadable mesh with faces (what a finished write leaves), cheaply: a
    binary PLY is checked from its header and size; anything else is loaded."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    if not stat.S_ISREG(st.st_mode) or st.st_size == 0:
        return False
    if path.suffix.lower() == ".ply":
        try:
            verdict = _binary_ply_verdict(path, st.st_size)
        except OSError:
            return False
        if verdict is not None:
            return verdict
    try:
        import trimesh

        mesh = trimesh.load(path, process=False, force="mesh")
        return len(mesh.faces) > 0 and bool(np.isfinite(mesh.vertices).all())
    except Exception:  # any parse error: not a finished mesh
        return False
