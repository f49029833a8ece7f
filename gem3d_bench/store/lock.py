"""The output folder's lock: :class:`gem3d_bench.common.runfolder.OutputLock` (one lock rule for every
command that writes a folder), re-exported for the store's users."""
from ..common.runfolder import LOCK, OutputLock, pid_alive

__all__ = ["LOCK", "OutputLock", "pid_alive"]
