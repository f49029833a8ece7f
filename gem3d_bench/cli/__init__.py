"""The ``gem3d-bench`` command line (also ``python -m gem3d_bench``).

Each sub-command lives in its own module with a ``register(app)`` function, listed once in
:data:`SUBCOMMANDS`. Error handling, in one place (:func:`main`):

* a user mistake raises :class:`UserError` (``gem3d_bench.errors.UserError``; ``ConfigError`` and
  ``DatasetError`` are subclasses): one ``error: ...`` line on stderr, exit code 2;
* a usage mistake (unknown option or command, missing option, bad value, no arguments) is click's:
  the usage line and the error, exit code 2;
* a machine error (disk full, read-only output, EIO, ``ulimit -f``) is a ``MachineError`` (one line, exit 2);
  an ``OSError`` of those kinds that no command wrapped is printed the same way;
* Ctrl-C (SIGINT) raises :class:`~gem3d_bench.errors.Interrupted` in this process (workers ignore it;
  their parent stops them): "interrupted — re-run the same command to resume", exit code 130;
* anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import signal
import sys
import threading

import typer

from ..errors import Interrupted, UserError

__all__ = ["SUBCOMMANDS", "UserError", "app", "main", "run"]

# (module under gem3d_bench.cli, group): "" = the top-level app, "score" = ``gem3d-bench score ...``
SUBCOMMANDS: list[tuple[str, str]] = [
    ("preprocess", ""),
    ("inspect_cmd", ""),
    ("demo", ""),
    ("score_recon", "score"),
    ("score_gen", "score"),
    ("report", ""),
    ("train", ""),
    ("generate", ""),
    ("import_released", ""),
]

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Preprocess 3D shape datasets, score generators, build report tables.")
score_app = typer.Typer(no_args_is_help=True, help="Score a method's outputs against a dataset.")
app.add_typer(score_app, name="score")
_GROUPS = {"": app, "score": score_app}
_registered = False


def _version(value: bool) -> None:
    if value:
        from ..common.version import __version__

        typer.echo(f"gem3d-bench {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="print the toolkit's version and exit")) -> None:
    """Preprocess 3D shape datasets, score generators, build report tables."""


def register_all() -> typer.Typer:
    """Register every sub-command of :data:`SUBCOMMANDS` once; returns the app."""
    global _registered
    if not _registered:
        import importlib

        for mod, group in SUBCOMMANDS:
            importlib.import_module(f"{__name__}.{mod}").register(_GROUPS[group])
        _registered = True
    return app


INTERRUPTED_MESSAGE = "interrupted — re-run the same command to resume"


def _on_sigint(signum, frame):
    raise Interrupted()


def main(argv: list[str] | None = None) -> int:
    """Run the command line on ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    register_all()
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, _on_sigint) if main_thread else None
    try:
        # standalone mode: click prints usage errors itself (usage line + error, exit 2) and exits
        app(args=argv, prog_name="gem3d-bench", standalone_mode=True)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a machine error no command wrapped (each should): still one line, not a traceback
        from ..common.machine import FALLBACK_ERRNOS, machine_error

        if e.errno not in FALLBACK_ERRNOS:
            raise
        print(f"error: {machine_error(e)}", file=sys.stderr)
        return 2
    except (Interrupted, KeyboardInterrupt):
        print(INTERRUPTED_MESSAGE, file=sys.stderr)
        return 130  # 128 + SIGINT, as shells report a Ctrl-C
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
    return 0


def run() -> None:
    sys.exit(main())
