"""Machine errors: the ``OSError`` s that are the machine's fault, not the data's or the user's.

Disk full, quota, a read-only or unwritable output, EIO, a file over ``ulimit -f`` (Python ignores SIGXFSZ, so
the write fails with EFBIG), a stale NFS handle, no locks: a command stops with one line (a
:class:`~.errors.MachineError`, exit 2) that names the file and says how to go on. Every command wraps its
writes in :func:`machine_errors`.
"""
from __future__ import annotations

import errno
from contextlib import contextmanager

from .errors import MachineError

# errnos that mean "the machine" wherever they come from
MACHINE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EFBIG, errno.EROFS, errno.ESTALE,
                            errno.ENOLCK, errno.ENOMEM})
# ... and these too when they come from writing an output (reading a user's input with EACCES is the input's)
OUTPUT_ERRNOS = MACHINE_ERRNOS | {errno.EACCES, errno.EPERM, errno.ENOTDIR, errno.EISDIR, errno.ELOOP,
                                  errno.EEXIST, errno.ENAMETOOLONG, errno.EMFILE, errno.ENFILE}

# what the CLI prints as one line when such an OSError reaches it unwrapped
FALLBACK_ERRNOS = MACHINE_ERRNOS | {errno.EACCES, errno.EPERM}


def is_machine_error(e: BaseException) -> bool:
    """An exception that is the machine's fault wherever it was raised (disk full, EIO, ...)."""
    return isinstance(e, OSError) and e.errno in MACHINE_ERRNOS


def describe_os_error(e: OSError, doing: str = "") -> str:
    """One line for an OSError: what was done, the path(s), the errno name and text."""
    name = errno.errorcode.get(e.errno, "") if e.errno is not None else ""
    what = e.strerror or str(e) or type(e).__name__
    paths = " → ".join(str(p) for p in (e.filename, e.filename2) if p is not None)
    head = f"{doing}: " if doing else ""
    return f"{head}{what}" + (f" [{name}]" if name else "") + (f": {paths}" if paths else "")


def machine_error(e: OSError | str, doing: str = "", code: int | None = None,
                  resume: str = "re-run the same command to resume") -> MachineError:
    """The MachineError (one line, with a hint and how to go on) for an OSError of the output or the
    machine, or for a worker's description of one (``e`` a string, ``code`` its errno)."""
    text = e if isinstance(e, str) else describe_os_error(e, doing)
    code = code if isinstance(e, str) else e.errno
    hint = ("; free some space" if code in (errno.ENOSPC, errno.EDQUOT) else
            "; raise the file size limit (ulimit -f)" if code == errno.EFBIG else
            "; make the output folder writable" if code in (errno.EACCES, errno.EPERM, errno.EROFS) else "")
    return MachineError(f"machine error, run stopped: {text}{hint}, then {resume}")


@contextmanager
def machine_errors(doing: str = "", *, resume: str = "re-run the same command to resume", output: bool = True):
    """Turn the machine's OSErrors raised in the block into one-line MachineErrors.

    output : the block writes an output, so permission and path errors (EACCES, EROFS, ENOTDIR, ELOOP...)
        are the machine's too; with ``output=False`` only :data:`MACHINE_ERRNOS` are.
    """
    try:
        yield
    except OSError as e:
        if e.errno in (OUTPUT_ERRNOS if output else MACHINE_ERRNOS):
            raise machine_error(e, doing, resume=resume) from None
        raise
