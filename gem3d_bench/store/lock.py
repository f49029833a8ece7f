"""The output folder's lock: one preprocessing run per ``--out`` at a time.

``OUT/.lock`` holds the holder's pid, host and start time (JSON) and is ``flock``-ed for the
run's lifetime: the kernel drops the lock when the holder dies (``kill -9`` included), so a lock
file left by a dead run is taken over without a question. Where ``flock`` is not available
(some network filesystems), the pid and host in the file decide: a lock of this host whose pid
is gone is stale and taken over; a live holder, or one on another host, refuses the run.

A second run is refused with :class:`~gem3d_bench.errors.UserError` naming the holder.
:meth:`OutputLock.verify` notices a lock file deleted or replaced under a running run
(a :class:`~gem3d_bench.errors.MachineError`: the run stops rather than racing another).
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import time
import uuid
from pathlib import Path

from ..errors import MachineError, UserError

LOCK = ".lock"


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
        return json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}


def _holder_text(h: dict) -> str:
    return f"pid {h.get('pid', '?')} on host {h.get('host', '?')}, since {h.get('started', '?')}"


class OutputLock:
    """``with OutputLock(out):`` — hold ``out/.lock`` for the block (see the module docstring)."""

    def __init__(self, out: str | os.PathLike, log=None):
        self.path = Path(out) / LOCK
        self.log = log or (lambda msg: None)
        self.fd: int | None = None
        self.token = uuid.uuid4().hex

    def acquire(self) -> "OutputLock":
        for _ in range(20):  # retried only when the file was replaced between open and flock
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                flocked = True
            except BlockingIOError:
                os.close(fd)
                raise UserError(f"{self.path.parent} is in use by another preprocess run "
                                f"({_holder_text(_read_holder(self.path))}); wait for it to finish or use "
                                f"another --out (lock file {self.path})") from None
            except OSError as e:
                if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                    os.close(fd)
                    raise
                flocked = False  # no flock here: the pid in the file decides
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the previous holder removed the file after we opened it: lock the new one
                os.close(fd)
                continue
            old = _read_holder(self.path)
            if old.get("pid") is not None and old.get("token") != self.token:
                here = old.get("host") == socket.gethostname()
                if not flocked and (not here or pid_alive(int(old["pid"]))):
                    os.close(fd)
                    raise UserError(f"{self.path.parent} is in use by another preprocess run "
                                    f"({_holder_text(old)}); if that run is gone, delete {self.path}")
                self.log(f"taking over a stale lock of {self.path.parent} ({_holder_text(old)}: not running)")
            info = {"pid": os.getpid(), "host": socket.gethostname(),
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
