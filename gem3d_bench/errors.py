"""The toolkit's user-facing error classes (defined in :mod:`gem3d_bench.common.errors`, re-exported here).

``UserError`` (a ``ValueError``): one line, exit code 2 in the CLI; ``ConfigError`` and ``DatasetError`` subclass
it; ``MachineError``: the machine stopped a run (one line, exit 2); ``Interrupted``: Ctrl-C (exit 130).
"""
from .common.errors import ConfigError, Interrupted, MachineError, UserError

__all__ = ["ConfigError", "Interrupted", "MachineError", "UserError"]
