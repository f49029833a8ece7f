"""Progress for long runs: :class:`gem3d_bench.common.progress.Progress` (one printer for every command)."""
from ..common.progress import Progress

__all__ = ["Progress"]
