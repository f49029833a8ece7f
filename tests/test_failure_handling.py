"""Issue 11, the runs: output lock (two real processes), machine errors (RLIMIT_FSIZE, tmpfs), Ctrl-C
(a real SIGINT to the process group), retryable failures and --retry-failed, corrupt shards and
manifests, stale temp files. Every run here is a few small meshes through cheap stages."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import trimesh

from pipeline_helpers import cli, fsize_limit, read_all

CHEAP = ["--stages", "load,normalize,surface", "--set", "stages.surface.num_points=64",
         "--set", "stages.surface.dense_points=2000"]
# dense stage at 20k float16 points: a work file is ~120 kB, a 12-shape shard ~1 MB
BIG = ["--stages", "load,normalize,dense", "--set", "stages.dense.num_points=20000"]


def make_meshes(root: Path, n: int, subdivisions: int = 1) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        m = (trimesh.creation.box(extents=(1 + 0.1 * k, 1, 0.5)) if k % 2 else
             trimesh.creation.icosphere(subdivisions, radius=1 + 0.05 * k))
        m.export(root / f"s{k:02d}.obj")
    return root


def run(*args, **kw):
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=300, **kw)


def one_error_line(r) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    assert len(lines) == 1, r.stderr[-2000:]
    return lines[0]


def counts(out: Path) -> tuple[int, int]:
    ok = sum(pq.ParquetFile(f).metadata.num_rows for f in (out / "shapes").glob("part-*.parquet"))
    bad = sum(pq.ParquetFile(f).metadata.num_rows for f in (out / "failures").glob("part-*.parquet"))
    return ok, bad


# -- 1. the lock ---------------------------------------------------------------------------------
def test_second_concurrent_run_is_refused_and_the_first_finishes(tmp_path):
    src = make_meshes(tmp_path / "m", 12, subdivisions=5)  # ~20k faces each: the first run takes seconds
    out = tmp_path / "o"
    a = subprocess.Popen(cli("preprocess", "--dataset", "folder", "--root", src, "--out", out, "--workers", "1",
                             "--shard-size", "4", *CHEAP), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not (out / ".lock").is_file():
            assert a.poll() is None and time.monotonic() - t0 < 60, "first run ended before taking the lock"
            time.sleep(0.05)
        b = run("preprocess", "--dataset", "folder", "--root", src, "--out", out, "--workers", "1",
                "--shard-size", "4", *CHEAP)
        assert a.poll() is None, "the first run must still hold the lock while the second is refused"
    finally:
        _, a_err = a.communicate(timeout=300)
    assert b.returncode == 2
    line = one_error_line(b)
    assert "in use by another preprocess run" in line and f"pid {a.pid}" in line and socket.gethostname() in line
    assert a.returncode == 0, a_err[-2000:]
    assert counts(out) == (12, 0)
    assert not (out / ".lock").exists()  # released at the end


def test_stale_lock_of_a_dead_pid_is_taken_over(tmp_path):
    src = make_meshes(tmp_path / "m", 3)
    out = tmp_path / "o"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / ".lock").write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "started": "x",
                                           "token": "old"}))
    r = run("preprocess", "--dataset", "folder", "--root", src, "--out", out, "--executor", "inline", *CHEAP)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "taking over a stale lock" in r.stderr and f"pid {dead.pid}" in r.stderr
    assert counts(out) == (3, 0)


def test_lock_without_flock_decides_by_pid(tmp_path, monkeypatch):
    import errno
    import fcntl

    from gem3d_bench.errors import MachineError, UserError
    from gem3d_bench.store.lock import OutputLock

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    (tmp_path / ".lock").write_text(json.dumps({"pid": os.getppid(), "host": socket.gethostname()}))
    with pytest.raises(UserError, match=f"in use by another preprocess run \\(pid {os.getppid()} on host"):
        OutputLock(tmp_path).acquire()
    (tmp_path / ".lock").write_text(json.dumps({"pid": os.getpid(), "host": "elsewhere"}))
    with pytest.raises(UserError, match="on host elsewhere"):
        OutputLock(tmp_path).acquire()
    lock = OutputLock(tmp_path)
    (tmp_path / ".lock").unlink()
    lock.acquire()
    lock.verify()
    (tmp_path / ".lock").unlink()  # someone removed it under the run
    with pytest.raises(MachineError, match="lost the lock"):
        lock.verify()
    lock.release()


# -- 2 and 4. machine errors ------------------------------------------------------------------------


@pytest.mark.parametrize("executor,limit,where", [
    ("local", 60_000, "work file"),  # in a worker: the work file is over the limit
    ("inline", 300_000, "part-00000-of-00001"),  # work files fit; the shard does not
])
def test_file_too_large_stops_the_run_and_resume_retries(tmp_path, executor, limit, where):
    src = make_meshes(tmp_path / "m", 6)
    out = tmp_path / "o"
    args = ["preprocess", "--dataset", "folder", "--root", src, "--out", out, "--workers", "2",
            "--executor", executor, *BIG]
    r = run(*args, preexec_fn=fsize_limit(limit))
    assert r.returncode == 2
    line = one_error_line(r)
    assert "machine error" in line and "File too large" in line and "re-run the same command" in line
    assert where in line
    assert not list(out.glob("failures/part-*")) or counts(out)[1] == 0  # no shape blamed
    assert not list(out.rglob("*.tmp"))
    assert json.loads((out / "manifest.json").read_text())["status"] != "complete"
    r = run(*args)
    assert r.returncode == 0, r.stderr[-2000:]
    assert counts(out) == (6, 0)




def test_disk_full_and_read_only_output_are_one_line(tmp_path, tmpfs):
    src = make_meshes(tmp_path / "m", 12)
    args = ["preprocess", "--dataset", "folder", "--root", src, "--workers", "2", *BIG]
    r = run(*args, "--out", tmpfs / "o")
    assert r.returncode == 2
    line = one_error_line(r)
    assert "No space left on device" in line and "[ENOSPC]" in line and "free some space" in line
    assert counts(tmpfs / "o")[1] == 0 if (tmpfs / "o" / "failures").is_dir() else True
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    r = run(*args, "--out", tmpfs / "ro")
    assert r.returncode == 2
    line = one_error_line(r)
    assert "Read-only file system" in line and str(tmpfs / "ro") in line


def test_unwritable_output_folder_is_one_line(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root writes through permissions (the read-only tmpfs test covers this case as root)")
    src = make_meshes(tmp_path / "m", 2)
    parent = tmp_path / "ro"
    parent.mkdir()
    os.chmod(parent, 0o555)
    try:
        r = run("preprocess", "--dataset", "folder", "--root", src, "--out", parent / "o", "--executor", "inline",
                *CHEAP)
        assert r.returncode == 2, r.stderr[-2000:]
        line = one_error_line(r)
        assert "Permission denied" in line and str(parent / "o") in line and "writable" in line
    finally:
        os.chmod(parent, 0o755)


# -- 2. failure classes and --retry-failed --------------------------------------------------------
def test_retryable_failures_are_recorded_and_rerun_with_retry_failed(tmp_path):
    src = make_meshes(tmp_path / "m", 4)
    (src / "bad.obj").write_text("not a mesh\n")
    out = tmp_path / "o"
    base = ["preprocess", "--dataset", "folder", "--root", src, "--out", out, "--executor", "inline",
            "--shard-size", "2", *CHEAP]
    # a 1 MB memory cap: every readable shape fails as MemoryLimit (retryable); bad.obj fails at load (permanent)
    r = run(*base, "--max-memory-mb", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    from gem3d_bench import open_dataset

    f = open_dataset(out).failures().set_index("shape_id")
    assert sorted(f.index) == ["bad", "s00", "s01", "s02", "s03"]
    assert (f.loc[["s00", "s01", "s02", "s03"], "error_type"] == "MemoryLimit").all()
    assert f["retryable"].to_dict() == {"bad": False, "s00": True, "s01": True, "s02": True, "s03": True}
    r = run(*base, "--max-memory-mb", "1")  # a plain resume keeps them
    assert r.returncode == 0 and counts(out) == (0, 5)
    # the cap is runner config (not in the config hash): retry without it
    r = run(*base, "--retry-failed", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["retried"] == 4 and s["ok"] == 4 and s["failed"] == 0
    f = open_dataset(out).failures()
    assert list(f["shape_id"]) == ["bad"] and f["error_type"].iloc[0] == "StageError" and not f["retryable"].iloc[0]
    r = run(*base, "--retry-failed", "--json")  # a permanent failure is not retried
    assert json.loads(r.stdout)["retried"] == 0 and counts(out) == (4, 1)


def test_worker_crash_rows_are_retryable_on_every_executor():
    from gem3d_bench.pipelines.failures import is_retryable

    assert all(is_retryable(t) for t in ("Timeout", "MemoryLimit", "WorkerCrash"))
    assert not any(is_retryable(t) for t in ("StageError", "ValueError", "MeshLoadError"))


# -- 9. Ctrl-C ------------------------------------------------------------------------------------
def test_sigint_to_the_process_group_exits_130_and_resumes(tmp_path):
    src = make_meshes(tmp_path / "m", 12, subdivisions=5)
    out = tmp_path / "o"
    args = ["preprocess", "--dataset", "folder", "--root", src, "--out", out, "--workers", "2",
            "--shard-size", "3", *CHEAP]
    p = subprocess.Popen(cli(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)  # its own process group, as a terminal's job
    t0 = time.monotonic()
    while not list(out.glob(".work/part-*/*.arrow")) and not list(out.glob("shapes/part-*")):
        assert p.poll() is None and time.monotonic() - t0 < 120, p.stderr.read()[-2000:]
        time.sleep(0.02)
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err[-2000:]
    assert "interrupted — re-run the same command to resume" in err and "Traceback" not in err
    assert json.loads((out / "manifest.json").read_text())["status"] in ("running", "interrupted")
    done = len(list(out.glob(".work/part-*/*.ok.arrow"))) + 3 * len(list(out.glob("shapes/part-*")))
    assert done < 12, "interrupted too late to test anything"
    assert not list(out.glob(".work/part-*/*.fail.arrow"))  # no shape blamed for the interrupt
    r = run(*args, "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["skipped"] >= done - 2 and counts(out) == (12, 0)


# -- 10, 12. corrupt files, stale temp files -----------------------------------------------------
@pytest.fixture
def finished(tmp_path):
    src = make_meshes(tmp_path / "m", 6)
    out = tmp_path / "o"
    args = ["preprocess", "--dataset", "folder", "--root", src, "--out", out, "--executor", "inline",
            "--shard-size", "3", *CHEAP]
    r = run(*args)
    assert r.returncode == 0, r.stderr
    return out, args


def test_corrupt_shard_is_named_and_resume_rebuilds_it(finished):
    out, args = finished
    before = read_all(out)
    shard = out / "shapes" / "part-00001-of-00002.parquet"
    shard.write_bytes(shard.read_bytes()[:100])  # truncated
    for cmd in (["inspect", out], ["inspect", out, "--json"]):
        r = run(*cmd)
        assert r.returncode == 2 and str(shard) in one_error_line(r) and "re-run the preprocess" in r.stderr
    from gem3d_bench import open_dataset
    from gem3d_bench.errors import UserError

    with pytest.raises(UserError, match="part-00001-of-00002.parquet cannot be read"):
        len(open_dataset(out))
    r = run(*args, "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["rebuilt_shards"] == ["part-00001-of-00002.parquet"] and s["ok"] == 3 and s["skipped"] == 3
    assert "rebuilding shard 1" in r.stderr
    assert read_all(out).equals(before)


def test_corrupt_manifest_is_named_kept_and_overwrite_rebuilds(finished):
    out, args = finished
    m = out / "manifest.json"
    m.write_text(m.read_text()[:200])
    broken = m.read_text()
    for cmd in (["inspect", out], args):
        r = run(*cmd)
        assert r.returncode == 2 and str(m) in one_error_line(r) and "--overwrite" in r.stderr
    assert m.read_text() == broken  # a failed resume leaves the manifest as it was
    r = run(*args, "--overwrite")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(m.read_text())["status"] == "complete" and counts(out) == (6, 0)


def test_failed_resume_keeps_the_manifest(finished, monkeypatch):
    out, args = finished
    m = out / "manifest.json"
    text = m.read_text()
    r = run(*args[:-len(CHEAP)], "--stages", "load,normalize,surface", "--set", "stages.surface.num_points=32",
            "--set", "stages.surface.dense_points=2000")
    assert r.returncode == 2 and "different config" in one_error_line(r)
    assert m.read_text() == text


def test_stale_temp_files_are_removed_on_resume(finished):
    out, args = finished
    stale = [out / "shapes" / ".part-00000-of-00002.parquet.999.tmp", out / "failures" / ".part-00001-of-00002"
             ".parquet.999.tmp", out / ".manifest.json.999.tmp"]
    for f in stale:
        f.write_bytes(b"half")
    r = run(*args, "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["removed_temp_files"] == 3
    assert not any(f.exists() for f in stale)
