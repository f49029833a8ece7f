"""Shared helpers for pipeline tests (small, fast configs)."""
import contextlib
import io
import resource
import subprocess
import sys

import pyarrow as pa
import pyarrow.parquet as pq

CHEAP_STAGES = {"load": {}, "normalize": {}, "surface": {"num_points": 128, "dense_points": 4000}}


def folder_cfg(root, stages, **runner) -> dict:
    """A raw run config over the meshes of folder ``root``: 2 shapes a shard, inline, no progress."""
    return {"dataset": {"kind": "folder", "root": str(root)}, "stages": stages, "shard_size": 2,
            "runner": {"progress": False, "executor": "inline", **runner}}


def write_procedural_meshes(d) -> None:
    """A torus, a capsule and a plate with two holes (genus 1, 0, 2) as PLY files in folder ``d``."""
    import numpy as np

    from gem3d_bench.datasets import procedural as P

    P.torus(np.random.default_rng(0)).export(d / "torus.ply")
    P.capsule(np.random.default_rng(1)).export(d / "capsule.ply")
    P.plate_with_holes(2, rng=np.random.default_rng(2)).export(d / "plate.ply")


def counting(monkeypatch, name) -> list:
    """Stage ``name`` records the shape id of every run in the returned list (for this test only)."""
    import dataclasses

    from gem3d_bench.pipelines.stage import STAGES

    calls = []
    spec = STAGES[name]

    def run(ctx, c):
        calls.append(ctx.source.shape_id)
        return spec.run(ctx, c)
    monkeypatch.setitem(STAGES, name, dataclasses.replace(spec, run=run))
    return calls


def cli(*args):
    return [sys.executable, "-m", "gem3d_bench", *map(str, args)]


def cli_in_process(*args) -> subprocess.CompletedProcess:
    """``gem3d-bench ARGS`` through ``gem3d_bench.cli.main`` in this process (what the console script and
    ``python -m gem3d_bench`` call: ``sys.exit(main())``), stdout and stderr captured, as a CompletedProcess.

    For the refusals that happen inside a command (one ``error:`` line, exit 2): it saves the ~4 s interpreter,
    torch and sub-command import of each subprocess. An exception ``main`` does not turn into a line propagates
    (the test fails with it, as a traceback on a subprocess's stderr would). Tests about the process boundary
    (signals, locks, ``ulimit``, a real exit status) keep real processes through :func:`cli`."""
    from gem3d_bench.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return subprocess.CompletedProcess(cli(*args), code, out.getvalue(), err.getvalue())


def read_all(out, sub="shapes", drop_timing=True) -> pa.Table:
    files = sorted((out / sub).glob("part-*.parquet"))
    t = pa.concat_tables([pq.read_table(f) for f in files])
    if drop_timing:
        t = t.drop([c for c in t.column_names if c.startswith("seconds")])
    return t.replace_schema_metadata(None)


def one_error_line(r) -> str:
    """The CLI's one ``error:`` line of a finished process: exit 2, no traceback, exactly one such line."""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, r.stderr[-2000:]
    return lines[0]


def fsize_limit(nbytes: int):
    """A ``preexec_fn`` that caps the files a child process may write at ``nbytes`` (``ulimit -f``)."""
    def set_limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return set_limit
