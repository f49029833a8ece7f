"""The output folder of a command: one lock, one ownership marker, one overwrite rule, inputs never touched.

Every command that writes a folder (``preprocess``, ``train``, ``sample``, ``reconstruct``, ``report``) opens
it through :class:`RunFolder`:

* **Lock.** ``OUT/.lock`` (pid, host, start time, JSON) is ``flock``-ed for the command's lifetime; the kernel
  drops it when the holder dies (``kill -9`` included), so the lock of a dead run is taken over. Where
  ``flock`` is not available (some network filesystems) the pid and host decide. A second command on the same
  folder is refused with one line; :meth:`RunFolder.verify` notices a lock deleted or replaced under a running
  command (a MachineError: it stops rather than racing another). The lock file is opened with ``O_NOFOLLOW``
  and must be a regular file: a planted symlink is refused, never written through.
* **Marker.** ``OUT/.gem3d-bench.json`` says which kind of output the folder holds (``dataset``, ``train``,
  ``samples``, ``reconstruct``, ``report``). A folder holding another kind is refused; entries a command
  would write (its *owned* names) that exist without a marker are the user's files and are never
  overwritten or deleted (folders of older versions are recognised by a ``legacy`` check).
* **Overwrite** deletes only the owned names of a folder of the same kind; unrelated files stay.
* **Inputs** of the command (a dataset, a run it reads) may not be the output folder, contain it or lie
  inside it: nothing a command reads is ever deleted or written by it.
* **Machine errors** while setting up are one-line MachineErrors (see :mod:`.machine`).
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import socket
import time
import uuid
from pathlib import Path
from typing import Callable, Iterable

from .atomic import open_regular, read_text_regular, write_json_atomic
from .errors import MachineError, UserError
from .machine import machine_errors
from .version import __version__

LOCK = ".lock"
MARKER = ".gem3d-bench.json"
KINDS = ("dataset", "train", "samples", "reconstruct", "report")


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


def _read_holder(path: Path) -> dict:
    try:
        h = json.loads(read_text_regular(path) or "{}")
        return h if isinstance(h, dict) else {}
    except (OSError, ValueError):
        return {}


def _holder_text(h: dict) -> str:
    return f"pid {h.get('pid', '?')} on host {h.get('host', '?')}, since {h.get('started', '?')}"


class OutputLock:
    """``with OutputLock(out, command="train"):`` — hold ``out/.lock`` for the block (module docstring)."""

    def __init__(self, out: str | os.PathLike, log=None, command: str = "preprocess"):
        self.path = Path(out) / LOCK
        self.log = log or (lambda msg: None)
        self.command = command
        self.fd: int | None = None
        self.token = uuid.uuid4().hex

    def _busy(self, holder: dict, tail: str) -> UserError:
        return UserError(f"{self.path.parent} is in use by another {self.command} run ({_holder_text(holder)}); "
                         + tail)

    def acquire(self) -> "OutputLock":
        for _ in range(20):  # retried only when the file was replaced between open and flock
            fd = open_regular(self.path, os.O_RDWR | os.O_CREAT)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                flocked = True
            except BlockingIOError:
                os.close(fd)
                raise self._busy(_read_holder(self.path), f"wait for it to finish or use another --out "
                                                          f"(lock file {self.path})") from None
            except OSError as e:
                if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                    os.close(fd)
                    raise
                flocked = False  # no flock here: the pid in the file decides
            try:
                same = os.fstat(fd).st_ino == os.lstat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the previous holder removed the file after we opened it: lock the new one
                os.close(fd)
                continue
            old = _read_holder(self.path)
            if old.get("pid") is not None and old.get("token") != self.token:
                here = old.get("host") == socket.gethostname()
                try:
                    alive = pid_alive(int(old["pid"]))
                except (TypeError, ValueError):
                    alive = False
                if not flocked and (not here or alive):
                    os.close(fd)
                    raise self._busy(old, f"if that run is gone, delete {self.path}")
                self.log(f"taking over a stale lock of {self.path.parent} ({_holder_text(old)}: not running)")
            info = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command,
                    "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "token": self.token}
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
            os.fsync(fd)
            self.fd = fd
            return self
        raise MachineError(f"could not take the lock {self.path}: the file keeps being replaced")

    def verify(self) -> None:
        """MachineError when the lock file is gone or no longer ours (someone removed or took it)."""
        h = _read_holder(self.path)
        if h.get("token") != self.token:
            raise MachineError(f"lost the lock of {self.path.parent}: {self.path} was removed or replaced "
                               f"({'now ' + _holder_text(h) if h else 'missing'}); run stopped so that two runs "
                               "do not write one folder; re-run the same command to resume")

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if _read_holder(self.path).get("token") == self.token:
                self.path.unlink(missing_ok=True)  # unlink first: a waiter that opened it re-checks the inode
        except OSError:
            pass
        os.close(self.fd)  # closing drops the flock
        self.fd = None

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _resolved(p) -> Path:
    return Path(os.path.abspath(os.path.expanduser(str(p)))).resolve(strict=False)


def check_not_input(out: str | os.PathLike, inputs: Iterable, what: str = "--out",
                    owned: Iterable[str] | None = None) -> None:
    """UserError when ``out`` is one of ``inputs``, contains one or lies inside one (symlinks resolved).

    owned : for an output folder, the names it writes: an input inside ``out`` under another name is never
        touched (``report results/*.parquet --out results``), so it is allowed
    """
    o = _resolved(out)
    owned = None if owned is None else set(owned)
    for inp in inputs:
        if inp is None:
            continue
        i = _resolved(inp)
        if o == i:
            rel = "is"
        elif i.is_relative_to(o):
            if owned is not None and i.relative_to(o).parts[0] not in owned:
                continue
            rel = "contains"
        elif o.is_relative_to(i):
            rel = "lies inside"
        else:
            continue
        raise UserError(f"{what} {out} {rel} the input {inp} of this command; an input is never written or "
                        "deleted: choose another output folder")


class RunFolder:
    """The output folder of one command (see the module docstring).

    out : the folder; kind : one of :data:`KINDS`; command : the command's name (in messages and the lock)
    owned : names (files or folders, relative to ``out``) this kind writes — what ``clear`` deletes
    inputs : paths the command reads; legacy : ``fn(out) -> bool``, a folder of this kind from before markers
    """

    def __init__(self, out: str | os.PathLike, kind: str, *, command: str, owned: Iterable[str] = (),
                 inputs: Iterable = (), legacy: Callable[[Path], bool] | None = None, log=None):
        assert kind in KINDS, kind
        self.path = Path(out)
        self.kind = kind
        self.command = command
        self.owned = tuple(owned)
        self.inputs = [p for p in inputs if p is not None]
        self.legacy = legacy
        self.log = log or (lambda msg: None)
        self.lock: OutputLock | None = None

    # -- opening -------------------------------------------------------------------------------------
    def open(self, *, overwrite: bool = False) -> "RunFolder":
        """Check, create and lock the folder; with ``overwrite`` delete what an earlier run of this kind
        wrote. Returns self (also a context manager that releases the lock)."""
        out = self.path
        if out.is_symlink() and not out.is_dir() or (out.exists() and not out.is_dir()):
            raise UserError(f"--out {out} exists and is not a folder")
        check_not_input(out, self.inputs, owned=self.owned)
        with machine_errors(f"creating the output folder {out}"):
            out.mkdir(parents=True, exist_ok=True)
            self.lock = OutputLock(out, self.log, command=self.command).acquire()
        try:
            with machine_errors(f"preparing {out}"):
                ours = self._check_owner()
                if overwrite and ours:
                    self.clear()
                if not (out / MARKER).exists():
                    write_json_atomic(out / MARKER, {"kind": self.kind, "command": self.command,
                                                     "toolkit_version": __version__,
                                                     "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        except BaseException:
            self.close()
            raise
        return self

    def marker(self) -> dict | None:
        """The folder's marker (None without one); a marker that is a link or not a JSON table is refused."""
        p = self.path / MARKER
        if not p.exists() and not p.is_symlink():
            return None
        try:
            m = json.loads(read_text_regular(p))
        except ValueError:
            m = None
        if not isinstance(m, dict) or m.get("kind") not in KINDS:
            raise UserError(f"{p} is not a gem3d-bench marker (corrupt or foreign); remove it if {self.path} is "
                            "yours, or choose another --out")
        return m

    def _check_owner(self) -> bool:
        """True when the folder holds output of this kind (or is new); refuses another kind or foreign files."""
        m = self.marker()
        if m is not None:
            if m["kind"] != self.kind:
                raise UserError(f"{self.path} holds a gem3d-bench {m['kind']} (written by '{m.get('command')}'), not "
                                f"a {self.kind}: choose another --out")
            return True
        present = [n for n in self.owned if (self.path / n).exists() or (self.path / n).is_symlink()]
        if not present:
            return True  # new or unrelated files only: ours from now on
        if self.legacy is not None and self.legacy(self.path):
            return True
        raise UserError(f"{self.path} holds {', '.join(present[:4])} not written by gem3d-bench (no {MARKER}); "
                        "refusing to overwrite or delete them: choose another --out")

    # -- while open ----------------------------------------------------------------------------------
    def clear(self, names: Iterable[str] | None = None) -> None:
        """Delete the owned entries (or ``names`` among them); unrelated files are kept."""
        assert self.lock is not None, "clear() needs the folder's lock"
        for n in (self.owned if names is None else names):
            assert n in self.owned, n
            p = self.path / n
            if p.is_symlink() or p.is_file():
                p.unlink()
            elif p.is_dir():
                shutil.rmtree(p)

    def verify(self) -> None:
        """MachineError when the lock was removed or taken under this command."""
        if self.lock is not None:
            self.lock.verify()

    def close(self) -> None:
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def __enter__(self) -> "RunFolder":
        if self.lock is None:
            self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
