"""The console script: usage errors are click's (usage line + error, exit 2), user mistakes one line
(exit 2), bugs keep their traceback; --version; every command registered once."""
import subprocess
import sys
from pathlib import Path

import pytest

from gem3d_bench import __version__
from gem3d_bench.errors import UserError

SCRIPT = Path(sys.executable).parent / "gem3d-bench"


def run(*args):
    if not SCRIPT.exists():
        pytest.skip(f"console script not installed at {SCRIPT} (pip install -e .)")
    import os

    env = {**os.environ, "COLUMNS": "250"}  # rich wraps click's error box at the terminal width
    return subprocess.run([str(SCRIPT), *map(str, args)], capture_output=True, text=True, timeout=120, env=env)


@pytest.mark.parametrize("args,usage,msg", [
    (["preprocess", "--bogus"], "Usage: gem3d-bench preprocess [OPTIONS]", "No such option: --bogus"),
    (["score", "recon"], "Usage: gem3d-bench score recon [OPTIONS]", "Missing option '--pred'"),
    (["bogus"], "Usage: gem3d-bench [OPTIONS] COMMAND [ARGS]...", "No such command 'bogus'"),
    (["score", "gen", "--samples", ".", "--ref", ".", "--category", "chair", "--seed", "x"],
     "Usage: gem3d-bench score gen [OPTIONS]", "Invalid value for '--seed'"),
])
def test_usage_errors_print_usage_and_exit_2(args, usage, msg):
    r = run(*args)
    assert r.returncode == 2, r.stderr
    assert usage in r.stderr and msg in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.splitlines()) < 12


def test_no_arguments_shows_help_and_exits_2():
    r = run()
    assert r.returncode == 2
    out = r.stdout + r.stderr
    assert "Usage: gem3d-bench" in out and "preprocess" in out and "score" in out and "Traceback" not in out


def test_version():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"gem3d-bench {__version__}"


def test_user_error_is_one_line(tmp_path):
    r = run("score", "recon", "--pred", tmp_path / "nope", "--ref", tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"error: --pred must be a folder of predictions, got '{tmp_path / 'nope'}' (not a folder)"]


def test_one_user_mistake_class():
    from gem3d_bench import cli
    from gem3d_bench.datasets.base import DatasetError
    from gem3d_bench.pipelines.config import ConfigError

    assert cli.UserError is UserError
    assert issubclass(ConfigError, UserError) and issubclass(DatasetError, UserError)
    assert issubclass(UserError, ValueError)


def test_a_bug_keeps_its_traceback(tmp_path, monkeypatch):
    """A ValueError from inside the package is not dressed up as a user mistake."""
    import gem3d_bench.scoring.recon as recon
    from gem3d_bench.cli import main

    (tmp_path / "pred").mkdir()
    monkeypatch.setattr(recon, "score_recon", lambda *a, **k: (_ for _ in ()).throw(ValueError("internal bug")))
    monkeypatch.setattr("gem3d_bench.store.reader.open_dataset", lambda p: None)
    with pytest.raises(ValueError, match="internal bug"):
        main(["score", "recon", "--pred", str(tmp_path / "pred"), "--ref", str(tmp_path)])


def test_commands_are_registered_once():
    from gem3d_bench import cli

    cli.register_all()
    n = len(cli.app.registered_commands), len(cli.score_app.registered_commands)
    cli.register_all()
    assert (len(cli.app.registered_commands), len(cli.score_app.registered_commands)) == n
    names = {c.name or c.callback.__name__ for c in cli.score_app.registered_commands}
    assert {"recon", "gen"} <= names
