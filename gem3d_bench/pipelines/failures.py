"""Failure classes of the preprocessing runner: permanent, retryable, or a machine error.

* **permanent** — a property of the shape under this config (unreadable or unparsable file, no faces,
  degenerate, over ``stages.load.max_faces``, an exception in a stage): re-running gives the same row.
* **retryable** — the shape met a limit of this run or machine (over ``--timeout``, over
  ``--max-memory-mb``, its worker crashed or was killed): ``--retry-failed`` re-runs these.
* **machine error** — the output cannot be written or the machine failed (disk full, quota, read-only or
  unwritable folder, EIO, file too large, a lost output lock): not a shape's fault, so no failure row; the
  run stops with one line (:class:`~gem3d_bench.errors.MachineError`) and a re-run resumes.

The failures table records the class in its ``retryable`` column.
"""
from __future__ import annotations

import errno

from ..errors import MachineError

# error_type values (failures.error_type) that depend on the run, not on the shape
RETRYABLE_TYPES = frozenset({"Timeout", "MemoryLimit", "WorkerCrash"})

# errnos that mean "the machine", when raised inside a stage (a source file's EACCES is the shape's: unreadable)
STAGE_MACHINE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EFBIG, errno.EROFS,
                                  errno.ESTALE, errno.ENOLCK, errno.ENOMEM})


def is_retryable(error_type: str) -> bool:
    """Whether a failure of this ``error_type`` is worth re-running (see the module docstring)."""
    return error_type in RETRYABLE_TYPES


def is_stage_machine_error(e: BaseException) -> bool:
    """An exception inside a stage that is the machine's fault (disk full, EIO, ...), not the shape's."""
    return isinstance(e, OSError) and e.errno in STAGE_MACHINE_ERRNOS


def describe_os_error(e: OSError, doing: str = "") -> str:
    """One line for an OSError: what was done, the path(s), the errno name and text."""
    name = errno.errorcode.get(e.errno, "") if e.errno is not None else ""
    what = e.strerror or str(e) or type(e).__name__
    paths = " → ".join(str(p) for p in (e.filename, e.filename2) if p is not None)
    head = f"{doing}: " if doing else ""
    return f"{head}{what}" + (f" [{name}]" if name else "") + (f": {paths}" if paths else "")


def machine_error(e: OSError | str, doing: str = "", code: int | None = None) -> MachineError:
    """The MachineError (one line, with the resume hint) for an OSError of the output or the machine,
    or for a worker's description of one (``e`` a string, ``code`` its errno)."""
    text = e if isinstance(e, str) else describe_os_error(e, doing)
    code = code if isinstance(e, str) else e.errno
    hint = ("; free some space" if code in (errno.ENOSPC, errno.EDQUOT) else
            "; raise the file size limit (ulimit -f)" if code == errno.EFBIG else
            "; make the output folder writable" if code in (errno.EACCES, errno.EPERM, errno.EROFS) else "")
    return MachineError(f"machine error, run stopped: {text}{hint}, then re-run the same command to resume "
                        "(shapes it hit are retried)")
