"""The ``gem3d-bench`` command line (also ``python -m gem3d_bench``).

Each sub-command lives in its own module with a ``register(app)`` function.
User mistakes raise :class:`UserError` (or ``ValueError`` from a public API):
the command prints one line and exits with code 2, never a traceback.
"""
from __future__ import annotations

import sys

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Preprocess 3D shape datasets, score generators, build report tables.")
score_app = typer.Typer(no_args_is_help=True, help="Score a method's outputs against a dataset.")
app.add_typer(score_app, name="score")


class UserError(Exception):
    """A mistake of the user's (bad path, unknown category, …): one line, exit code 2."""


def _register_all() -> None:
    import importlib

    for mod, target in [
        ("preprocess", app), ("inspect_cmd", app), ("demo", app),
        ("score_recon", score_app), ("score_gen", score_app), ("report", app),
    ]:
        try:
            m = importlib.import_module(f"{__name__}.{mod}")
        except ModuleNotFoundError as e:  # a sub-command not built yet
            if e.name != f"{__name__}.{mod}":
                raise
            continue
        m.register(target)


def main(argv: list[str] | None = None) -> int:
    _register_all()
    try:
        app(args=argv, standalone_mode=False)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except SystemExit as e:
        return int(e.code or 0)
    except Exception as e:  # click usage errors
        import click

        if isinstance(e, click.exceptions.ClickException):
            e.show()
            return e.exit_code
        if isinstance(e, click.exceptions.Exit):
            return e.exit_code
        if isinstance(e, click.exceptions.Abort):
            return 1
        raise
    return 0


def run() -> None:
    sys.exit(main())
