"""The shared layer (gem3d_bench/common): atomic writes, the run folder (lock, marker, overwrite rule, inputs),
machine errors, the config dialect, the device vocabulary and the progress printer; and issue 19's defect 1
(``OUT/.lock`` a symlink) and defect 10 (``--timeout -5`` / ``nan``) through the real command."""
from __future__ import annotations

import errno
import io
import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from gem3d_bench.common import atomic, config, device, machine, progress, runfolder
from gem3d_bench.common.errors import ConfigError, MachineError, UserError
from pipeline_helpers import cli, cli_in_process, one_error_line

CHEAP = ["--stages", "load,normalize,surface", "--set", "stages.surface.num_points=64",
         "--set", "stages.surface.dense_points=2000", "--executor", "inline"]




def boxes(root: Path, n: int = 2) -> Path:
    import trimesh

    root.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        trimesh.creation.box(extents=(1 + 0.1 * k, 1, 0.5)).export(root / f"b{k}.obj")
    return root


# -- atomic writes ------------------------------------------------------------------------------------
def test_atomic_writes_replace_a_planted_symlink_instead_of_writing_through_it(tmp_path):
    precious = tmp_path / "precious.txt"
    precious.write_text("mine")
    (tmp_path / "out").mkdir()
    for name, write in (("a.json", lambda p: atomic.write_json_atomic(p, {"x": 1})),
                        ("b.txt", lambda p: atomic.write_text_atomic(p, "text")),
                        ("c.bin", lambda p: atomic.write_bytes_atomic(p, b"\x00\x01"))):
        target = tmp_path / "out" / name
        target.symlink_to(precious)
        write(target)
        assert not target.is_symlink() and target.is_file()
        assert precious.read_text() == "mine"
    assert json.loads((tmp_path / "out" / "a.json").read_text()) == {"x": 1}
    assert atomic.dumps_json({"b": 1, "a": [1, 2]}) == '{\n "b": 1,\n "a": [\n  1,\n  2\n ]\n}\n'  # one format


def test_atomic_file_removes_its_temp_file_on_error_and_names_the_target(tmp_path):
    target = tmp_path / "f.parquet"
    with pytest.raises(OSError) as e:
        with atomic.atomic_file(target) as tmp:
            assert tmp.is_file() and tmp.name.startswith(".f.parquet.") and tmp.name.endswith(".tmp")
            raise OSError(errno.ENOSPC, "No space left on device")  # as pyarrow raises: no file name
    assert e.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError):
        with atomic.atomic_file(target):
            raise RuntimeError("a bug")
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_replaces_the_folder_whole_or_not_at_all(tmp_path):
    final = tmp_path / "ckpt"
    with atomic.atomic_dir(final) as d:
        (d / "a").write_text("1")
    assert (final / "a").read_text() == "1"
    with pytest.raises(RuntimeError):
        with atomic.atomic_dir(final) as d:
            (d / "a").write_text("2")
            raise RuntimeError("killed")
    assert (final / "a").read_text() == "1" and sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    with atomic.atomic_dir(final) as d:
        (d / "b").write_text("3")
    assert sorted(p.name for p in final.iterdir()) == ["b"]


def test_remove_stale_temps(tmp_path):
    (tmp_path / ".x.json.123.ab.tmp").write_text("half")
    (tmp_path / ".ck.1.cd.tmp-dir").mkdir()
    (tmp_path / "keep.json").write_text("{}")
    assert atomic.remove_stale_temps(tmp_path) == 2
    assert [p.name for p in tmp_path.iterdir()] == ["keep.json"]


def test_open_regular_refuses_links_and_non_files(tmp_path):
    (tmp_path / "f").write_text("x")
    (tmp_path / "link").symlink_to(tmp_path / "f")
    with pytest.raises(UserError, match="is a symbolic link"):
        atomic.open_regular(tmp_path / "link")
    (tmp_path / "d").mkdir()
    with pytest.raises((UserError, IsADirectoryError)):
        atomic.open_regular(tmp_path / "d")
    os.close(atomic.open_regular(tmp_path / "f"))


# -- the run folder -----------------------------------------------------------------------------------
def folder(out, **kw):
    kw.setdefault("owned", ("config.json", "checkpoints"))
    return runfolder.RunFolder(out, "train", command="train", **kw)


def test_lock_symlink_is_refused_and_its_target_untouched(tmp_path):
    precious = tmp_path / "precious.txt"
    precious.write_text("thesis")
    out = tmp_path / "run"
    out.mkdir()
    (out / ".lock").symlink_to(precious)
    with pytest.raises(UserError, match="symbolic link"):
        folder(out).open()
    assert precious.read_text() == "thesis"
    (out / ".lock").unlink()
    (out / ".lock").symlink_to(tmp_path / "nowhere")  # dangling: would create a file outside --out
    with pytest.raises(UserError, match="symbolic link"):
        folder(out).open()
    assert not (tmp_path / "nowhere").exists()


def test_second_open_is_refused_while_the_first_holds_the_lock(tmp_path):
    a = folder(tmp_path / "run").open()
    try:
        with pytest.raises(UserError, match=r"in use by another train run \(pid"):
            folder(tmp_path / "run").open()
    finally:
        a.close()
    assert not (tmp_path / "run" / ".lock").exists()
    folder(tmp_path / "run").open().close()  # free again


def test_overwrite_deletes_only_owned_entries_of_our_own_folder(tmp_path):
    out = tmp_path / "run"
    with folder(out).open() as f:
        (out / "config.json").write_text("{}")
        (out / "checkpoints").mkdir()
        (out / "thesis.tex").write_text("mine")
        assert f.marker()["kind"] == "train"
    with folder(out).open(overwrite=True):
        pass
    assert sorted(p.name for p in out.iterdir()) == [runfolder.MARKER, "thesis.tex"]


def test_foreign_files_and_other_kinds_are_refused(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "config.json").write_text('{"my": "own config"}')
    for overwrite in (False, True):
        with pytest.raises(UserError, match="not written by gem3d-bench"):
            folder(out).open(overwrite=overwrite)
    assert (out / "config.json").read_text() == '{"my": "own config"}'
    assert folder(out, legacy=lambda p: True).open().close() is None  # a pre-marker run folder is recognised
    ds = tmp_path / "ds"
    runfolder.RunFolder(ds, "dataset", command="preprocess").open().close()
    with pytest.raises(UserError, match="holds a gem3d-bench dataset"):
        folder(ds).open(overwrite=True)
    (ds / runfolder.MARKER).write_text("[1, 2]")
    with pytest.raises(UserError, match="not a gem3d-bench marker"):
        folder(ds).open()


def test_inputs_are_never_the_output(tmp_path):
    ds = tmp_path / "ds"
    ds.mkdir()
    for out, rel in ((ds, "is"), (ds / "sub", "lies inside")):
        with pytest.raises(UserError, match=f"{rel} the input"):
            folder(out, inputs=[ds]).open(overwrite=True)
    with pytest.raises(UserError, match="contains the input"):
        runfolder.check_not_input(tmp_path, [ds])
    (tmp_path / "link").symlink_to(ds)
    with pytest.raises(UserError, match="is the input"):
        runfolder.check_not_input(tmp_path / "link", [ds])
    runfolder.check_not_input(tmp_path / "other", [ds, None])
    # an input inside the output folder under a name the folder does not write is never touched
    folder(tmp_path, inputs=[ds]).open().close()
    with pytest.raises(UserError, match="contains the input"):
        folder(tmp_path, inputs=[tmp_path / "checkpoints" / "x"]).open()
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="exists and is not a folder"):
        folder(tmp_path / "file").open()


# -- machine errors -----------------------------------------------------------------------------------
def test_machine_errors_are_one_line_with_a_hint():
    with pytest.raises(MachineError) as e:
        with machine.machine_errors("writing a checkpoint"):
            raise OSError(errno.ENOSPC, "No space left on device", "/x/y")
    assert str(e.value) == ("machine error, run stopped: writing a checkpoint: No space left on device [ENOSPC]: "
                            "/x/y; free some space, then re-run the same command to resume")
    with pytest.raises(MachineError, match=r"File too large \[EFBIG\].*ulimit -f"):
        with machine.machine_errors():
            raise OSError(errno.EFBIG, "File too large", "/x")
    with pytest.raises(FileNotFoundError):  # not the machine's: propagates
        with machine.machine_errors(output=False):
            raise FileNotFoundError(errno.ENOENT, "No such file", "/in")


# -- config dialect -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Settings:
    steps: int = 10
    lr: float = 1e-3
    names: tuple[str, ...] = ()
    flag: bool = False
    note: str | None = None

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")


def test_config_dialect_rejects_unknown_keys_wrong_types_and_nan(tmp_path):
    s = config.coerce(Settings, {"steps": "5", "lr": 2, "names": "a,b", "flag": "yes"}, "train")
    assert s == Settings(steps=5, lr=2.0, names=("a", "b"), flag=True)
    for values, msg in (({"stepz": 1}, r"train: unknown key\(s\) \['stepz'\]"), ({"steps": 1.5}, "expected an integer"),
                        ({"lr": "nan"}, "expected a number"), ({"flag": 3}, "true/false"), ({"steps": 0}, ">= 1"),
                        ({"steps": True}, "expected an integer")):
        with pytest.raises(ConfigError, match=msg):
            config.coerce(Settings, values, "train")
    with pytest.raises(ConfigError, match="train: expected a table of settings, got int 5"):
        config.coerce(Settings, 5, "train")
    raw = config.apply_sets({}, ["train.steps=3", "train.names=[\"x\"]", "note=hello"])
    assert raw == {"train": {"steps": 3, "names": ["x"]}, "note": "hello"}
    with pytest.raises(ConfigError, match="is not a table"):
        config.apply_sets({"train": 5}, ["train.steps=3"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        config.apply_sets({}, ["train.steps"])
    (tmp_path / "c.toml").write_text("[train]\nsteps = 4\n")
    (tmp_path / "c.json").write_text("[1, 2]")
    (tmp_path / "bad.json").write_text("{")
    assert config.read_config_file(tmp_path / "c.toml") == {"train": {"steps": 4}}
    with pytest.raises(ConfigError, match="must hold a table, not a list"):
        config.read_config_file(tmp_path / "c.json")
    with pytest.raises(ConfigError, match="cannot parse config file"):
        config.read_config_file(tmp_path / "bad.json")
    with pytest.raises(ConfigError, match="does not exist"):
        config.read_config_file(tmp_path / "nope.json")


def test_device_vocabulary():
    for ok in ("auto", "cpu", "cuda", "cuda:1"):
        assert device.check_device(ok) == ok
    for bad in ("gpu", "cuda:", "cuda:x", "", "CPU "):
        with pytest.raises(UserError, match="must be auto"):
            device.check_device(bad)
    assert str(device.pick_device("cpu")) == "cpu"
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="no CUDA device"):
            device.pick_device("cuda:0")
        assert str(device.pick_device("auto")) == "cpu"


def test_progress_line_counts_rate_and_eta():
    buf = io.StringIO()
    p = progress.Progress(10, already=2, label="steps", stream=buf, every=0.0)
    p.t0 -= 4.0  # 4 s ago
    p.update(True, n=2, extra="loss 0.5")
    line = buf.getvalue().strip()
    assert line.startswith("[steps] 4/10 done, 0 failed, 0.50/s, ETA ") and line.endswith(", loss 0.5")
    assert progress.format_seconds(12) == "12s" and progress.format_seconds(125) == "2m05s"
    assert progress.format_seconds(float("inf")) == "?" and progress.format_seconds(3725) == "1h02m"


# -- through the command ------------------------------------------------------------------------------
def test_preprocess_refuses_a_symlinked_lock_and_keeps_its_target(tmp_path):
    src = boxes(tmp_path / "m")
    out = tmp_path / "ds" / "d1"
    out.mkdir(parents=True)
    precious = tmp_path / "precious.txt"
    precious.write_text("do not touch")
    (out / ".lock").symlink_to(precious)
    r = subprocess.run(cli("preprocess", "--dataset", "folder", "--root", src, "--out", out, *CHEAP),
                       capture_output=True, text=True, timeout=300)
    line = one_error_line(r)
    assert "symbolic link" in line and ".lock" in line
    assert precious.read_text() == "do not touch"
    assert not (out / "manifest.json").exists()


@pytest.mark.parametrize("value", ["-5", "0", "nan", "inf"])
def test_preprocess_timeout_must_be_positive_and_finite(tmp_path, value):
    src = boxes(tmp_path / "m", 1)
    r = subprocess.run(cli("preprocess", "--dataset", "folder", "--root", src, "--out", tmp_path / "o",
                           "--timeout", value, *CHEAP), capture_output=True, text=True, timeout=300)
    assert "runner.timeout" in one_error_line(r)
    assert not (tmp_path / "o").exists()


def test_preprocess_overwrite_keeps_unrelated_files(tmp_path):
    src = boxes(tmp_path / "m")
    out = tmp_path / "o"
    base = ["preprocess", "--dataset", "folder", "--root", src, "--out", out, *CHEAP]
    assert subprocess.run(cli(*base), capture_output=True, timeout=300).returncode == 0
    (out / "notes.txt").write_text("mine")
    # the overwrite and the refusal through cli.main in this process (no second and third interpreter start)
    r = cli_in_process(*base, "--set", "stages.surface.num_points=32", "--overwrite")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "notes.txt").read_text() == "mine"
    r = cli_in_process("preprocess", "--dataset", "folder", "--root", src, "--out", src, *CHEAP)
    assert "is the input" in one_error_line(r)
