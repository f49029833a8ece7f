"""Issue 19, the sample/reconstruct side: settings checked before any work (one line, exit 2), ``--out``
through RunFolder (lock, inputs, kinds, files), machine errors (``ulimit -f``, a full and a read-only
tmpfs) without partial files, resume that redoes truncated meshes, progress through common.progress.
Real CLI processes on the tiny runs, with small settings."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline_helpers import cli, cli_in_process, fsize_limit

SAMPLE = ["--num-points", "256", "--skeleton-steps", "4", "--latent-steps", "4", "--resolution", "32",
          "--bound-dirs", "64", "--device", "cpu"]
RECON = ["--resolution", "40", "--bound-dirs", "64", "--device", "cpu"]


def run(*args, **kw):
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=600, **kw)


def run_here(*args):
    """The refusals inside a command, through ``cli.main`` in this process (no 4 s subprocess start): the
    process boundary (exit status 2 of a real process, locks, ``ulimit``, signals) is checked by ``run``."""
    return cli_in_process(*args)


def one_line_error(r, *needles) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    err = r.stderr.strip().splitlines()
    assert err and err[-1].startswith("error: "), r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    for n in needles:
        assert n in err[-1], (n, err[-1])
    return err[-1]


def sample_args(tiny_runs, out, *extra):
    return ["sample", "--skeleton", tiny_runs["skeleton"][0], "--latent", tiny_runs["latent"][0],
            "--category", "torus", "--out", out, *SAMPLE, *extra]


def recon_args(tiny_runs, data, out, *extra):
    return ["reconstruct", "--autoencoder", tiny_runs["autoencoder"][0], "--data", data, "--out", out, *RECON,
            *extra]


def no_partial_files(out: Path) -> None:
    """Nothing a killed or failed write leaves: no temp file, no mesh that is not whole."""
    from gem3d_bench.model.mesh_files import mesh_file_complete

    assert not list(out.rglob("*.tmp")), list(out.rglob("*.tmp"))
    for p in out.rglob("*.ply"):
        assert mesh_file_complete(p), p






def fill(mnt: Path, leave: int) -> None:
    """Fill the tmpfs until about ``leave`` bytes are free."""
    (mnt / "filler").unlink(missing_ok=True)
    st = os.statvfs(mnt)
    free = st.f_bavail * st.f_frsize
    with open(mnt / "filler", "wb") as f:
        f.write(b"\0" * max(free - leave, 0))


# -- 1. settings: one line, exit 2, before anything is loaded or created ------------------------------------
@pytest.mark.parametrize("args,needle", [
    (["--num", "1000000000"], "--num"),  # was a MemoryError building 1e9 seeds
    (["--skeleton-steps", "0"], "--skeleton-steps"),  # was accepted
    (["--latent-steps", "-1"], "--latent-steps"),  # was accepted
    (["--bound-dirs", "0"], "--bound-dirs"),  # was a per-item failure with exit 0
    (["--seeds", "4,x"], "--seeds"),
])
def test_sample_settings_are_refused_before_any_work(tmp_path, args, needle):
    out = tmp_path / "o"
    # the runs do not exist: the settings are checked first
    r = run_here("sample", "--skeleton", tmp_path / "nope", "--latent", tmp_path / "nope", "--category", "torus",
                 "--out", out, "--device", "cpu", *args)
    line = one_line_error(r, needle)
    assert args[1] in line  # names the value too
    assert not out.exists()


@pytest.mark.parametrize("args,needle", [
    (["--resolution", "20000"], "--resolution"),  # was a per-shape failure with exit 0
    (["--num-medial", "0"], "--num-medial"),
    (["--limit", "0"], "--limit"),
    (["--device", "tpu"], "--device"),
])
def test_reconstruct_settings_are_refused_before_any_work(tmp_path, args, needle):
    out = tmp_path / "o"
    r = run_here("reconstruct", "--autoencoder", tmp_path / "nope", "--data", tmp_path / "nope", "--out", out,
                 *args)
    line = one_line_error(r, needle)
    assert args[1] in line
    assert not out.exists()


@pytest.mark.parametrize("kw,needle", [
    ({"batch_size": 0}, "--batch-size"), ({"num": 0}, "--num"), ({"num": 2.5}, "--num"), ({"num": True}, "--num"),
    ({"per_skeleton": 0}, "--per-skeleton"), ({"num_points": 0}, "--num-points"), ({"resolution": 7}, "--resolution"),
    ({"resolution": 1025}, "--resolution"), ({"seed": -1}, "--seed"), ({"seeds": []}, "--seeds"),
    ({"seeds": [1, 1]}, "--seeds"), ({"seeds": [-3]}, "--seeds"), ({"seeds": range(1_000_001)}, "--seeds"),
    ({"device": "gpu"}, "--device"),
])
def test_python_sample_validates_keywords_and_settings(tmp_path, kw, needle):
    from gem3d_bench.errors import UserError
    from gem3d_bench.model.generate import SampleSettings, sample

    with pytest.raises(UserError, match=needle):  # was: range() died on batch_size=0
        sample(tmp_path / "nope", tmp_path / "nope", "torus", out=tmp_path / "o", **kw)
    with pytest.raises(UserError, match=needle):  # a settings object and keywords go through the same check
        sample(tmp_path / "nope", tmp_path / "nope", "torus", out=tmp_path / "o", settings=SampleSettings(), **kw)
    with pytest.raises(UserError, match=needle):
        SampleSettings(**kw)
    assert not (tmp_path / "o").exists()


def test_settings_defaults_and_normalisation(tmp_path):
    import dataclasses

    from gem3d_bench.errors import UserError
    from gem3d_bench.model.generate import ReconstructSettings, SampleSettings, reconstruct
    from gem3d_bench.model.generate_settings import MAX_NUM

    s = SampleSettings()
    assert (s.num, s.seed, s.per_skeleton, s.resolution, s.bound_dirs, s.batch_size) == (1, 0, 1, 128, 1000, 8)
    big = SampleSettings(num=MAX_NUM).seed_sequence()
    assert isinstance(big, range) and len(big) == MAX_NUM  # never a list of MAX_NUM ints
    assert SampleSettings(seeds=[np.int64(3), 5]).seeds == (3, 5)
    assert SampleSettings(num=0, seeds=(2,)).seed_sequence() == (2,)  # explicit seeds override --num
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.num = 3
    r = ReconstructSettings(categories="torus, capsule", split=None)
    assert r.categories == ("torus", "capsule") and r.limit is None and r.num_medial is None
    for kw, needle in [({"resolution": 20000}, "--resolution"), ({"bound_dirs": 0}, "--bound-dirs"),
                       ({"num_surface": 0}, "num_surface"), ({"split": ""}, "--split"),
                       ({"categories": []}, "--category")]:
        with pytest.raises(UserError, match=needle):
            reconstruct(tmp_path / "nope", tmp_path / "nope", tmp_path / "o", **kw)
    with pytest.raises(TypeError, match="resolutoin"):
        reconstruct(tmp_path / "nope", tmp_path / "nope", tmp_path / "o", resolutoin=32)
    assert not (tmp_path / "o").exists()


# -- 2. --out through RunFolder -----------------------------------------------------------------------------
def _wait_for_lock(out: Path, pid: int, proc, timeout=300.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            if json.loads((out / ".lock").read_text()).get("pid") == pid:
                return
        except (OSError, ValueError):
            pass
        assert proc.poll() is None, f"the first run ended before it was caught holding the lock: {proc.returncode}"
        time.sleep(0.01)
    raise AssertionError("the first run never took the lock")


@pytest.mark.slow  # trains the tiny runs (about 45 s) and decodes: CI runs it (CI=true)
def test_second_reconstruct_into_one_out_is_refused_while_the_first_runs(tiny_runs, model_dataset, tmp_path):
    out = tmp_path / "o"
    first = subprocess.Popen(cli(*recon_args(tiny_runs, model_dataset, out, "--split", "all")),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_lock(out, first.pid, first)
        os.kill(first.pid, signal.SIGSTOP)  # hold it mid-run, so the second surely meets a running first
        try:
            second = run(*recon_args(tiny_runs, model_dataset, out, "--split", "all"))
        finally:
            os.kill(first.pid, signal.SIGCONT)
        one_line_error(second, "in use by another reconstruct run", f"pid {first.pid}")
        _, err = first.communicate(timeout=600)
        assert first.returncode == 0, err[-2000:]
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    s = json.loads((out / "reconstruct.json").read_text())
    assert s["shapes"] == 6 and s["written"] + len(s["failures"]) == 6
    assert json.loads((out / ".gem3d-bench.json").read_text())["kind"] == "reconstruct"
    assert not (out / ".lock").exists()


@pytest.mark.slow  # trains the tiny runs (about 45 s) and decodes: CI runs it (CI=true)
def test_out_that_is_an_input_a_file_or_another_kind_is_one_line(tiny_runs, model_dataset, tmp_path):
    from gem3d_bench.common.runfolder import RunFolder

    ae, skel, lat = (tiny_runs[k][0] for k in ("autoencoder", "skeleton", "latent"))
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    one_line_error(run(*recon_args(tiny_runs, model_dataset, a_file)), "not a folder")  # was a traceback (a real process)
    assert a_file.read_text() == "mine"
    def listing():  # every input, with its marker's bytes: nothing may be added, removed or rewritten
        return {str(p): (sorted(q.name for q in Path(p).iterdir()), (Path(p) / ".gem3d-bench.json").read_bytes()
                         if (Path(p) / ".gem3d-bench.json").exists() else None) for p in (model_dataset, ae, skel, lat)}

    before = listing()
    one_line_error(run_here(*recon_args(tiny_runs, model_dataset, model_dataset)), "is the input")
    one_line_error(run_here(*recon_args(tiny_runs, model_dataset, Path(model_dataset) / "recon")),
                   "lies inside the input")
    one_line_error(run_here(*sample_args(tiny_runs, lat)), "is the input")
    one_line_error(run_here(*sample_args(tiny_runs, Path(skel) / "gen")), "lies inside the input")
    assert listing() == before
    # an input inside --out is refused where the command would write it: here the category folder
    wrap = tmp_path / "wrap"
    shutil.copytree(skel, wrap / "torus")
    args = sample_args(tiny_runs, wrap)
    args[args.index("--skeleton") + 1] = wrap / "torus"
    one_line_error(run_here(*args), "contains the input")
    assert sorted(p.name for p in wrap.iterdir()) == ["torus"]
    other = tmp_path / "recon_out"
    RunFolder(other, "reconstruct", command="reconstruct").open().close()
    one_line_error(run_here(*sample_args(tiny_runs, other)), "holds a gem3d-bench reconstruct")
    one_line_error(run_here(*sample_args(tiny_runs, a_file)), "not a folder")


# -- 3. machine errors: one line, exit 2, no partial file; a re-run finishes ---------------------------------
@pytest.mark.slow  # trains the tiny runs (about 45 s) and decodes: CI runs it (CI=true)
def test_file_size_limit_stops_sample_and_reconstruct_with_one_line(tiny_runs, model_dataset, tmp_path):
    # 2 kB: the lock and the marker fit, a skeleton .npy (256×3 float32) and every mesh do not
    for args in (sample_args(tiny_runs, tmp_path / "gen", "--num", "2"),
                 recon_args(tiny_runs, model_dataset, tmp_path / "recon")):
        out = Path(args[args.index("--out") + 1])
        r = run(*args, preexec_fn=fsize_limit(2048))
        line = one_line_error(r, "machine error", "File too large", "ulimit -f", "re-run the same command")
        assert str(out) in line
        no_partial_files(out)
        assert not list(out.rglob("*.npy"))  # a skeleton is over the limit: none was left half-written
        assert not list(out.rglob("samples.json")) and not (out / "reconstruct.json").exists()
    r = run(*recon_args(tiny_runs, model_dataset, tmp_path / "recon", "--json"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["written"] == 2  # resumed on the same folder


@pytest.mark.slow  # trains the tiny runs (about 45 s) and decodes: CI runs it (CI=true)
def test_full_and_read_only_disk_are_one_line(tiny_runs, model_dataset, tmpfs):
    for args in (sample_args(tiny_runs, tmpfs / "gen", "--num", "8"),
                 recon_args(tiny_runs, model_dataset, tmpfs / "recon")):
        out = Path(args[args.index("--out") + 1])
        shutil.rmtree(tmpfs / "gen", ignore_errors=True)  # each command meets the same nearly full disk
        fill(tmpfs, 16 * 1024)  # four pages: the lock and the marker fit, 8 skeletons or a mesh do not
        line = one_line_error(run(*args), "machine error", "No space left on device", "[ENOSPC]",
                              "free some space")
        assert str(out) in line
        no_partial_files(out)
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    for args in (sample_args(tiny_runs, tmpfs / "ro"), recon_args(tiny_runs, model_dataset, tmpfs / "recon")):
        line = one_line_error(run(*args), "machine error", "Read-only file system", "writable")
        assert str(tmpfs) in line


# -- 4. resume of reconstruct: only whole meshes count as done ----------------------------------------------
@pytest.mark.slow  # trains the tiny runs (about 45 s) and decodes: CI runs it (CI=true)
def test_reconstruct_redoes_empty_and_truncated_meshes(tiny_runs, model_dataset, tmp_path):
    out = tmp_path / "recon"
    r = run(*recon_args(tiny_runs, model_dataset, out, "--json"))
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["written"] == 2 and s["kept_existing"] == 0 and s["redone_incomplete"] == 0
    assert "[shapes] 2/2 done, 0 failed" in r.stderr and "/s, ETA" in r.stderr  # common.progress
    assert "[reconstruct]" not in r.stderr  # the hand-written printer is gone
    torus, capsule = out / "torus" / "torus_b.ply", out / "capsule" / "capsule_b.ply"
    whole = torus.read_bytes()
    torus.write_bytes(whole[: len(whole) // 2])  # what a killed writer without atomic renames left
    capsule.write_bytes(b"")
    stale = out / "torus" / ".torus_b.ply.999.abcd1234.tmp"
    stale.write_bytes(b"half")
    r = run(*recon_args(tiny_runs, model_dataset, out, "--json"))
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["redone_incomplete"] == 2 and s["written"] == 2 and s["kept_existing"] == 0  # they counted as done
    assert torus.read_bytes() == whole  # the same mesh again
    assert len(trimesh.load(capsule, process=False).faces) > 0
    assert not stale.exists()
    s = json.loads(run(*recon_args(tiny_runs, model_dataset, out, "--json")).stdout)
    assert s["kept_existing"] == 2 and s["written"] == 0 and s["redone_incomplete"] == 0
    assert json.loads((out / "reconstruct.json").read_text())["kept_existing"] == 2


def test_mesh_file_complete_reads_the_ply_header(tmp_path):
    from gem3d_bench.model.mesh_files import mesh_file_complete

    m = trimesh.creation.icosphere(2)
    p = tmp_path / "a.ply"
    m.export(p)
    data = p.read_bytes()
    assert mesh_file_complete(p)
    for bad in (data[:-1], data + b"\0", data[:40], b"", b"ply\nformat binary_little_endian 1.0\n"):
        p.write_bytes(bad)
        assert not mesh_file_complete(p), len(bad)
    trimesh.PointCloud(m.vertices).export(p)  # vertices, no faces: not a reconstruction
    assert not mesh_file_complete(p)
    a = tmp_path / "ascii.ply"
    m.export(a, encoding="ascii")
    assert mesh_file_complete(a)
    a.write_text(a.read_text()[:200])
    assert not mesh_file_complete(a)
    (tmp_path / "link.ply").symlink_to(tmp_path / "ascii.ply")
    assert not mesh_file_complete(tmp_path / "link.ply") and not mesh_file_complete(tmp_path / "none.ply")


# -- 5 and 6. sample: progress, the outputs score reads ------------------------------------------------------
@pytest.mark.slow  # trains the tiny runs (about 45 s) and decodes: CI runs it (CI=true)
def test_sample_outputs_progress_and_folder(tiny_runs, tmp_path):
    out = tmp_path / "gen"
    r = run(*sample_args(tiny_runs, out, "--seeds", "3,5", "--per-skeleton", "2", "--json"))
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    keys = {"category", "synset", "category_index", "seeds", "per_skeleton", "num_points", "skeleton_steps",
            "latent_steps", "resolution", "bound_dirs", "batch_size", "device", "skeleton_run", "latent_run",
            "meshes", "failures", "seconds_total", "folder"}
    assert keys <= set(s) and s["seeds"] == [3, 5] and s["meshes"] + len(s["failures"]) == 4
    assert "[meshes] 4/4 done" in r.stderr and "ETA" in r.stderr and "[sample]" not in r.stderr
    folder = out / "torus"
    assert json.loads((folder / "samples.json").read_text()) == s
    assert {p.name for p in folder.glob("*.npy")} == {"torus_gen_skel_seed_3.npy", "torus_gen_skel_seed_5.npy"}
    assert {p.name for p in folder.glob("*.ply")} <= {f"torus-{a}-{k}.ply" for a in (3, 5) for k in (0, 1)}
    assert json.loads((out / ".gem3d-bench.json").read_text())["kind"] == "samples"
    assert not (out / ".lock").exists()
    no_partial_files(out)
    r = run(*sample_args(tiny_runs, out, "--seed", "9", "--json"))  # the same folder again: same kind
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["seeds"] == [9] and s["seed_range"] == [9, 10] and s["seed_count"] == 1
