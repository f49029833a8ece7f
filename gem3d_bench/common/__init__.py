"""The shared layer every subsystem inherits; it imports nothing else of the package.

* :mod:`.errors` — ``UserError`` (one line, exit 2), ``ConfigError``, ``MachineError``, ``Interrupted``.
* :mod:`.machine` — which ``OSError`` is the machine's (disk full, read-only, EIO, ``ulimit -f``) and its
  one-line message; ``machine_errors(doing)`` turns them into ``MachineError``.
* :mod:`.atomic` — the one atomic writer (files, bytes, text, JSON in one format, folders), never following a
  symlink it finds in an output folder.
* :mod:`.config` — the one config dialect: dataclasses from dicts / JSON / TOML files / ``--set`` with unknown
  keys and wrong types rejected.
* :mod:`.device` — ``auto | cpu | cuda[:i]`` for every ``--device``.
* :mod:`.progress` — counts, rate and ETA (a live bar on a terminal, plain lines elsewhere).
* :mod:`.runfolder` — the output folder of a command: lock, ownership marker, overwrite rule, inputs
  that are never deleted.
* :mod:`.seeds` — ``derive_seed``; :mod:`.frames` — the normalisation frames; :mod:`.version`.
"""
from .version import __version__

__all__ = ["__version__"]
