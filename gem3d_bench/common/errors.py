"""The toolkit's user-facing error classes.

``UserError`` marks a mistake of the user's (a bad path, an unknown category, a dataset that lacks a stage,
a checkpoint of another config): the CLI prints its message on one line and exits with code 2. It subclasses
``ValueError`` so that the public Python API still raises a ``ValueError`` for user mistakes. Any other
exception that reaches the CLI is a bug and keeps its traceback.
"""
from __future__ import annotations


class UserError(ValueError):
    """A mistake of the user's: one line, exit code 2 in the CLI."""


class ConfigError(UserError):
    """Invalid configuration (unknown key, wrong type, bad value): a user mistake."""


class MachineError(UserError):
    """The machine, not the data, stopped a run: disk full, read-only or unwritable output, an I/O error,
    a lost output lock. One line and exit code 2 in the CLI, like a user mistake (the user fixes the machine
    and re-runs the same command to resume); the shapes it hit are not recorded as failures."""


class Interrupted(BaseException):
    """Ctrl-C (SIGINT) during a CLI command: a BaseException like KeyboardInterrupt, so that no
    ``except Exception`` swallows it, but not one (click turns KeyboardInterrupt into its own "Aborted!")."""
