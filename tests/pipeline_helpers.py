"""Shared helpers for pipeline tests (small, fast configs)."""
import resource
import sys

import pyarrow as pa
import pyarrow.parquet as pq

CHEAP_STAGES = {"load": {}, "normalize": {}, "surface": {"num_points": 128, "dense_points": 4000}}


def cli(*args):
    return [sys.executable, "-m", "gem3d_bench", *map(str, args)]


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
