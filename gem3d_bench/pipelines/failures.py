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

from ..common.machine import describe_os_error, machine_error  # noqa: F401 (re-exported)
from ..store.failures import RETRYABLE_TYPES, is_retryable  # noqa: F401 (re-exported)

# errnos that mean "the machine", when raised inside a stage (a source file's EACCES is the shape's: unreadable)
STAGE_MACHINE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EFBIG, errno.EROFS,
                                  errno.ESTALE, errno.ENOLCK, errno.ENOMEM})


def is_stage_machine_error(e: BaseException) -> bool:
    """An exception inside a stage that is the machine's fault (disk full, EIO, ...), not the shape's."""
    return isinstance(e, OSError) and e.errno in STAGE_MACHINE_ERRNOS
