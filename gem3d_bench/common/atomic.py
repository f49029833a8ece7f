"""The one atomic writer: files, bytes, text, JSON (one format) and folders.

Every write goes to a fresh temporary name beside its target (``.<name>.<pid>.<random>.tmp``, created with
``O_EXCL | O_NOFOLLOW``) and is renamed onto it: a reader sees the old file or the new one, never half of one;
a symlink planted at the target is replaced, never written through; a failed write removes its temp file
(a ``kill -9`` can leave one: :func:`remove_stale_temps` clears them on resume). OSErrors that carry no file
name (pyarrow's) are re-raised naming the target.
"""
from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import stat
from contextlib import contextmanager
from pathlib import Path

from .errors import UserError

JSON_FORMAT = {"indent": 1, "sort_keys": False, "default": str}  # every JSON file the toolkit writes
TEMP_GLOBS = (".*.tmp", ".*.tmp-dir")  # what a killed writer can leave behind


def dumps_json(obj) -> str:
    """``obj`` as the toolkit writes JSON files (one format everywhere), with a final newline."""
    return json.dumps(obj, **JSON_FORMAT) + "\n"


def _temp_name(path: Path, suffix: str = ".tmp") -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}{suffix}")


def _name_error(e: OSError, path: Path) -> OSError:
    return OSError(e.errno, e.strerror or str(e), str(path)) if e.filename is None else e


@contextmanager
def atomic_file(path: str | os.PathLike):
    """Yield a temporary path beside ``path`` (an empty regular file); on success rename it onto ``path``,
    on any error remove it. The parent folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise _name_error(e, path) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (fsync'ed before the rename unless ``fsync=False``)."""
    path = Path(path)
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
    return path


def write_text_atomic(path: str | os.PathLike, text: str, *, fsync: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync)


def write_npy_atomic(path: str | os.PathLike, arr, *, fsync: bool = True) -> Path:
    """``arr`` as ``.npy`` (no pickles) at ``path`` atomically. Serialised in memory, then one Python write:
    ``np.save`` onto a real file goes through C stdio, which loses the short write of a full disk or
    ``ulimit -f`` and leaves a truncated file without an error."""
    import io

    import numpy as np

    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return write_bytes_atomic(path, buf.getvalue(), fsync=fsync)


def write_json_atomic(path: str | os.PathLike, obj, *, fsync: bool = True) -> Path:
    """Write ``obj`` as JSON in the toolkit's one format (:data:`JSON_FORMAT`) atomically."""
    return write_text_atomic(path, dumps_json(obj), fsync=fsync)


@contextmanager
def atomic_dir(path: str | os.PathLike):
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` (an existing folder there is
    removed first: callers own it), on any error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path, ".tmp-dir")
    tmp.mkdir()
    try:
        yield tmp
        if path.is_symlink() or path.is_file():
            path.unlink()
        elif path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _name_error(e, path) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """The SHA-256 hex digest of a file, read in ``chunk``-byte blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def open_regular(path: str | os.PathLike, flags: int = os.O_RDONLY, mode: int = 0o644) -> int:
    """``os.open`` that never follows a symlink and accepts only a regular file (returns the fd).

    A symlink or another kind of file at ``path`` is a :class:`UserError` naming it: files the toolkit keeps
    inside its output folders (locks, markers) are never links.
    """
    path = Path(path)
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW, mode)
    except OSError as e:
        if e.errno == 40 or path.is_symlink():  # ELOOP: the last component is a symlink
            raise UserError(f"{path} is a symbolic link; refusing to follow it (remove it and re-run)") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise UserError(f"{path} is not a regular file; refusing to use it (remove it and re-run)")
    return fd


def read_text_regular(path: str | os.PathLike) -> str:
    """The text of a regular file that is not a symlink (see :func:`open_regular`)."""
    fd = open_regular(path)
    with os.fdopen(fd, "rb") as f:
        return f.read().decode("utf-8", errors="replace")


def remove_stale_temps(folder: str | os.PathLike, subfolders=("",)) -> int:
    """Delete temp files and folders a killed writer left in ``folder`` (and the given subfolders).

    Call it only while holding the folder's lock (no live writer owns them). Returns how many were removed.
    """
    n = 0
    for sub in subfolders:
        base = Path(folder) / sub
        for pattern in TEMP_GLOBS:
            for f in base.glob(pattern):
                if f.is_dir() and not f.is_symlink():
                    shutil.rmtree(f, ignore_errors=True)
                else:
                    f.unlink(missing_ok=True)
                n += 1
    return n
