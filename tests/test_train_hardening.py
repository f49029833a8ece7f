"""``train`` hardening: the run folder (marker, lock, overwrite rule, inputs), the resume fingerprint, resume
past missing checkpoints, machine errors, tampered checkpoints, divergence, Ctrl-C, and the model package's
registry / dry run. Every run here is the tiny autoencoder (or diffusion) for a few steps on the small
procedural dataset of conftest.py; real processes only where a lock, a signal or a file-size limit needs one."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

from gem3d_bench.errors import ConfigError, Interrupted, MachineError, UserError
from gem3d_bench.model import checkpoints as ck
from gem3d_bench.model.training import resolve_run_config, train
from pipeline_helpers import cli, fsize_limit, one_error_line

torch.set_num_threads(1)

AE = ["train.steps=2", "train.checkpoint_every=1", "train.log_every=1", "train.batch_size=2", "data.num_rays=64",
      "data.num_pairs=8"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _train(data, out, sets=(), kind="autoencoder", logs=None, **kw) -> dict:
    base = AE if kind == "autoencoder" else ["train.steps=2", "train.checkpoint_every=1", "train.batch_size=2"]
    return train(kind, data, out, config="tiny", overrides=[*base, *sets], device="cpu", progress=False,
                 log=(logs.append if logs is not None else (lambda m: None)), **kw)


def _steps(run: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()]


def _one_line(e: BaseException, *needles) -> str:
    text = str(e)
    assert "\n" not in text, text
    for n in needles:
        assert n in text, (n, text)
    return text




def _main(capsys, *args) -> tuple[int, str, str]:
    from gem3d_bench.cli import main

    rc = main([str(a) for a in args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def small_ae(model_dataset, tmp_path_factory) -> Path:
    """A finished 2-step autoencoder run (checkpoints step 1 and 2, final weights); tests tamper copies."""
    run = tmp_path_factory.mktemp("small_ae") / "run"
    _train(model_dataset, run)
    return run


def _copy(run: Path, dst: Path) -> Path:
    shutil.copytree(run, dst)
    return dst


# -- defect 2: overwrite deletes only what a run wrote; inputs are never the output ---------------------
def test_overwrite_keeps_unrelated_files_and_refuses_foreign_ones(model_dataset, tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "thesis.tex").write_text("\\chapter{mine}\n")
    _train(model_dataset, out)
    first = ck.sha256_file(out / "model.safetensors")
    s = _train(model_dataset, out, ["train.seed=1"], overwrite=True)
    assert s["finished"] and s["start_step"] == 0 and _steps(out) == [1, 2]
    assert (out / "thesis.tex").read_text() == "\\chapter{mine}\n"
    assert ck.sha256_file(out / "model.safetensors") != first
    mine = tmp_path / "u"
    mine.mkdir()
    (mine / "config.json").write_text('{"my": "settings"}\n')
    with pytest.raises(UserError) as e:
        _train(model_dataset, mine, overwrite=True)
    _one_line(e.value, "config.json", "not written by gem3d-bench")
    assert (mine / "config.json").read_text() == '{"my": "settings"}\n'
    # the dataset being trained on as --out: one line, nothing deleted
    before = sorted(p.relative_to(model_dataset) for p in model_dataset.rglob("*"))
    rc, _, err = _main(capsys, "train", "autoencoder", "--data", model_dataset, "--out", model_dataset, "--config",
                       "tiny", "--device", "cpu", "--overwrite")
    assert rc == 2 and err.count("error:") == 1 and "input" in err and "Traceback" not in err, err
    assert sorted(p.relative_to(model_dataset) for p in model_dataset.rglob("*")) == before


# -- defects 3 and 11: the lock (real processes) and Ctrl-C ------------------------------------------------
LONG = ["--config", "tiny", "--device", "cpu", "--set", "train.steps=100000", "--set", "train.log_every=1",
        "--set", "train.checkpoint_every=100000", "--set", "train.batch_size=2", "--set", "data.num_rays=64",
        "--set", "data.num_pairs=8"]


def _start_long(data, out) -> subprocess.Popen:
    p = subprocess.Popen(cli("train", "autoencoder", "--data", data, "--out", out, *LONG, "--set",
                             "train.num_workers=2"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=ENV, start_new_session=True)  # its own process group, as a terminal's job
    t0 = time.monotonic()
    while not ((out / "log.jsonl").is_file() and len(_steps(out)) >= 2):
        if p.poll() is not None or time.monotonic() - t0 > 120:
            p.kill()
            raise AssertionError(p.communicate()[1][-3000:])
        time.sleep(0.05)
    return p


def _stopped(p: subprocess.Popen, out: Path) -> int:
    _, err = p.communicate(timeout=90)
    assert p.returncode == 130, (p.returncode, err[-3000:])
    assert "interrupted — re-run the same command to resume" in err and "--resume" in err, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    steps = _steps(out)
    assert steps == list(range(1, len(steps) + 1))
    best = ck.latest_checkpoint(out)  # written at the interrupted step, though checkpoint_every is 100000
    assert best is not None and ck.read_state(best)["step"] == steps[-1]
    assert not list(out.rglob("*.tmp*")) and not (out / ".lock").exists()
    return steps[-1]


def test_lock_refuses_a_second_resume_and_an_overwrite_then_ctrl_c_keeps_a_checkpoint(model_dataset, tmp_path):
    out = tmp_path / "run"
    a = _start_long(model_dataset, out)
    try:
        for flag in ("--resume", "--overwrite"):
            r = subprocess.run(cli("train", "autoencoder", "--data", model_dataset, "--out", out, *LONG, flag),
                               capture_output=True, text=True, timeout=120, env=ENV)
            line = one_error_line(r)
            assert "in use by another train run" in line, line
            assert (out / "config.json").is_file() and a.poll() is None  # the live run is untouched
        os.killpg(a.pid, signal.SIGINT)  # a terminal's Ctrl-C: the loader workers get it too
    finally:
        if a.poll() is None:
            time.sleep(0.1)
    done = _stopped(a, out)
    sets = [s for s in LONG[4:] if s != "--set"]
    s = train("autoencoder", model_dataset, out, config="tiny", overrides=sets, device="cpu", progress=False,
              resume=True, stop_after=2, log=lambda m: None)
    assert s["start_step"] == done and s["steps"] == done + 2
    assert _steps(out) == list(range(1, done + 3))  # no record twice


def test_sigint_to_the_process_alone_stops_at_a_step_boundary(model_dataset, tmp_path):
    out = tmp_path / "run"
    p = _start_long(model_dataset, out)
    p.send_signal(signal.SIGINT)
    _stopped(p, out)


def test_second_ctrl_c_inside_the_loop_raises_at_once():
    from gem3d_bench.model.training import StopFlag

    with StopFlag() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        assert stop.set
        with pytest.raises(Interrupted):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)


# -- defect 4: the resume fingerprint ------------------------------------------------------------------
def test_resume_refuses_another_dataset_or_autoencoder_and_allows_cadence(model_dataset, small_ae, tmp_path):
    moved = _copy(model_dataset, tmp_path / "moved_dataset")  # same identity at another path: accepted
    assert _train(moved, _copy(small_ae, tmp_path / "a"), resume=True)["start_step"] == 2
    other = _copy(model_dataset, tmp_path / "other_dataset")
    m = json.loads((other / "manifest.json").read_text())
    m["listing_hash"] = "0" * 16
    (other / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(UserError) as e:
        _train(other, _copy(small_ae, tmp_path / "b"), resume=True)
    _one_line(e.value, "another dataset", str(other.resolve()))
    # cadence fields may change on resume, nothing else
    run = tmp_path / "c"
    _train(model_dataset, run, ["train.steps=4"], stop_after=2)
    s = _train(model_dataset, run, ["train.steps=4", "train.log_every=3", "train.checkpoint_every=3",
                                    "train.keep_checkpoints=0", "train.num_workers=1"], resume=True)
    assert s["start_step"] == 2 and s["finished"] and _steps(run) == [1, 2, 3, 4]
    with pytest.raises(UserError) as e:
        _train(model_dataset, run, ["train.steps=4", "train.weight_decay=0.5"], resume=True)
    _one_line(e.value, "another config", "train.weight_decay")
    old = _copy(small_ae, tmp_path / "old")  # a run of an older version: no fingerprint
    cfg = json.loads((old / "config.json").read_text())
    del cfg["fingerprint"]
    (old / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(UserError) as e:
        _train(model_dataset, old, resume=True)
    _one_line(e.value, "older gem3d-bench", "--overwrite")


def test_latent_resume_refuses_another_autoencoder(model_dataset, small_ae, tmp_path):
    ae2 = tmp_path / "ae2"
    _train(model_dataset, ae2, ["train.steps=1", "train.seed=5"])
    lat = tmp_path / "lat"
    _train(model_dataset, lat, kind="latent", autoencoder=small_ae)
    rec = json.loads((lat / "config.json").read_text())["autoencoder"]
    assert rec["weights_sha256"] == ck.sha256_file(small_ae / "model.safetensors")
    assert ck.sha256_file(lat / "autoencoder" / "model.safetensors") == rec["weights_sha256"]
    assert _train(model_dataset, lat, kind="latent", autoencoder=_copy(small_ae, tmp_path / "ae_copy"),
                  resume=True)["start_step"] == 2  # the same weights elsewhere
    with pytest.raises(UserError) as e:
        _train(model_dataset, lat, kind="latent", autoencoder=ae2, resume=True)
    _one_line(e.value, "another autoencoder", str(ae2))
    assert ck.sha256_file(lat / "autoencoder" / "model.safetensors") == rec["weights_sha256"]


# -- defect 5: latest names a missing / incomplete checkpoint; a damaged log ---------------------------
def test_resume_falls_back_to_the_newest_complete_checkpoint(model_dataset, small_ae, tmp_path):
    run = tmp_path / "run"
    sets = ["train.steps=4", "train.keep_checkpoints=3"]
    full = _train(model_dataset, tmp_path / "full", sets)
    _train(model_dataset, run, sets, stop_after=3)
    shutil.rmtree(run / "checkpoints" / "step-00000003")  # latest names it
    (run / "checkpoints" / "step-00000002" / "model.safetensors").unlink()  # incomplete
    with open(run / "log.jsonl", "a") as f:
        f.write('{"step": 4, "loss": 0.1')  # killed mid-write
    logs: list[str] = []
    s = _train(model_dataset, run, sets, resume=True, logs=logs)
    assert s["start_step"] == 1 and s["finished"]
    assert any("newest complete checkpoint" in m and "step-00000001" in m for m in logs), logs
    assert any("step-00000002 is incomplete" in m for m in logs), logs
    assert _steps(run) == [1, 2, 3, 4] and s["param_sha256"] == full["param_sha256"]
    gone = _copy(small_ae, tmp_path / "none_complete")
    for d in (gone / "checkpoints").glob("step-*"):
        (d / "state.json").unlink()
    with pytest.raises(UserError) as e:
        _train(model_dataset, gone, resume=True)
    _one_line(e.value, "no complete checkpoint", "--overwrite")


# -- defect 7: machine errors while training -------------------------------------------------------------


def test_file_size_limit_is_one_line_and_leaves_no_temp_folder(model_dataset, tmp_path):
    out = tmp_path / "run"
    sets = [x for s in AE for x in ("--set", s)]
    r = subprocess.run(cli("train", "autoencoder", "--data", model_dataset, "--out", out, "--config", "tiny",
                           "--device", "cpu", *sets), capture_output=True, text=True, timeout=180, env=ENV,
                       preexec_fn=fsize_limit(300_000))  # the config fits, a checkpoint does not
    line = one_error_line(r)
    assert "machine error" in line and "File too large" in line and "ulimit -f" in line and "--resume" in line
    assert not [p for p in out.rglob("*") if "tmp" in p.name], list(out.rglob("*"))
    assert _train(model_dataset, out, resume=True)["finished"]  # without the limit it resumes




def test_disk_full_and_read_only_are_machine_errors(model_dataset, tmpfs):
    with pytest.raises(MachineError) as e:
        _train(model_dataset, tmpfs / "o")
    _one_line(e.value, "No space left on device", "free some space")
    assert not [p for p in (tmpfs / "o").rglob("*") if "tmp" in p.name]
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    with pytest.raises(MachineError) as e:
        _train(model_dataset, tmpfs / "ro")
    _one_line(e.value, "Read-only file system")


# -- defect 8: tampered or foreign checkpoints ---------------------------------------------------------
def _rehash(ckpt: Path) -> None:
    """Make state.json agree with the files again (as a foreign tool would): deeper checks must still fire."""
    st = json.loads((ckpt / "state.json").read_text())
    for name in st["files"]:
        data = (ckpt / name).read_bytes()
        st["files"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    st.pop("checksum", None)
    st["checksum"] = hashlib.sha256(json.dumps(st, sort_keys=True, default=str).encode()).hexdigest()
    (ckpt / "state.json").write_text(json.dumps(st))


def _edit_tensors(path: Path, fn) -> None:
    from safetensors.torch import load_file, save_file

    t = load_file(str(path))
    fn(t)
    save_file(t, str(path))


def _flip(path: Path, at: int = -10) -> None:
    b = bytearray(path.read_bytes())
    b[at] ^= 0xFF
    path.write_bytes(bytes(b))


def _state(ckpt: Path, **changes) -> None:
    st = json.loads((ckpt / "state.json").read_text())
    for k, v in changes.items():
        if v is ...:
            st.pop(k, None)
        else:
            st[k] = v
    (ckpt / "state.json").write_text(json.dumps(st))


def _bad_header(c: Path) -> None:
    p = c / "model.safetensors"
    p.write_bytes(b"\xff" * 8 + p.read_bytes()[8:])
    _rehash(c)


def _reshape_first(t: dict) -> None:
    k = next(k for k, v in t.items() if v.ndim == 2)
    t[k] = t[k][:, :-1].contiguous()


def _opt_shape(c: Path) -> None:
    _edit_tensors(c / "optim-main.safetensors",
                  lambda t: t.update({k: v[..., :1].contiguous() for k, v in t.items() if k.endswith("exp_avg")}))
    _rehash(c)


TAMPER = {
    "flipped byte": (lambda c: _flip(c / "model.safetensors"), "model.safetensors", "altered or damaged"),
    "corrupt header": (_bad_header, "model.safetensors", "cannot read checkpoint tensors"),
    "wrong shape": (lambda c: (_edit_tensors(c / "model.safetensors", _reshape_first), _rehash(c)),
                    "model.safetensors", "has shape"),
    "extra key": (lambda c: (_edit_tensors(c / "model.safetensors", lambda t: t.update(bogus=torch.zeros(2))),
                             _rehash(c)), "model.safetensors", "unexpected tensor(s) ['bogus']"),
    "optimiser shape": (_opt_shape, "optim-main.safetensors", "exp_avg"),
    "state truncated": (lambda c: (c / "state.json").write_text((c / "state.json").read_text()[:40]),
                        "state.json", "not valid JSON"),
    "no step": (lambda c: _state(c, step=...), "state.json", "no integer step"),
    "step abc": (lambda c: _state(c, step="abc"), "state.json", "no integer step"),
    "step -5": (lambda c: _state(c, step=-5), "state.json", "outside [0, 2]"),
    "step 1e6": (lambda c: _state(c, step=1e6), "state.json", "no integer step"),
    "step 10**6": (lambda c: _state(c, step=10 ** 6), "state.json", "outside [0, 2]"),
    "epoch edited": (lambda c: _state(c, epoch=7), "state.json", "checksum differs"),
}


@pytest.mark.parametrize("case", sorted(TAMPER))
def test_tampered_checkpoint_is_one_line_naming_the_file(case, model_dataset, small_ae, tmp_path):
    run = _copy(small_ae, tmp_path / "run")
    fn, name, why = TAMPER[case]
    fn(run / "checkpoints" / "step-00000002")
    with pytest.raises(UserError) as e:
        _train(model_dataset, run, resume=True)
    _one_line(e.value, f"step-00000002/{name}", why)
    if case == "optimiser shape":  # sample/reconstruct read the weights only
        return
    (run / "model.safetensors").unlink()  # sample/reconstruct read the same checkpoint: the same checks
    with pytest.raises(UserError) as e:
        ck.load_trained(run, "autoencoder")
    _one_line(e.value, f"step-00000002/{name}", why)


def test_tampered_final_weights_and_run_configs(model_dataset, small_ae, tmp_path):
    run = _copy(small_ae, tmp_path / "final")
    _flip(run / "model.safetensors")
    with pytest.raises(UserError) as e:
        ck.load_trained(run, "autoencoder")
    _one_line(e.value, str(run / "model.safetensors"), "altered or damaged")
    _edit_tensors(run / "model.safetensors", lambda t: t.update(bogus=torch.zeros(2)))
    info = json.loads((run / "model.json").read_text())
    info["sha256"] = ck.sha256_file(run / "model.safetensors")
    (run / "model.json").write_text(json.dumps(info))
    with pytest.raises(UserError) as e:
        ck.load_trained(run, "autoencoder")
    _one_line(e.value, "model.safetensors", "bogus")
    for i, (content, why) in enumerate((("[1, 2]", "JSON list"), ('{"kind": "autoencoder", "train": {}}', "'network'"),
                                        ('{"kind": "autoencoder", "network": {}}', "'train'"))):
        run = _copy(small_ae, tmp_path / f"cfg{i}")
        (run / "config.json").write_text(content)
        for call in (lambda: ck.load_trained(run, "autoencoder"), lambda: _train(model_dataset, run, resume=True)):
            with pytest.raises(UserError) as e:
                call()
            _one_line(e.value, "config.json", why)


# -- defect 9: divergence, a section that is not a table --------------------------------------------------
def test_divergence_is_one_line_and_keeps_the_last_good_checkpoint(model_dataset, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(UserError) as e:
        _train(model_dataset, run, ["train.steps=20", "train.lr=1e8"])
    text = _one_line(e.value, "loss became non-finite at step", "lower train.lr (now 1e+08)")
    bad = int(text.split("at step ")[1].split(":")[0])
    best = ck.latest_checkpoint(run)
    assert best is not None and ck.read_state(best)["step"] == bad - 1
    weights = ck.load_tensors(best / "model.safetensors")
    assert all(torch.isfinite(v).all() for v in weights.values() if v.dtype.is_floating_point)
    assert not (run / ".lock").exists()


def test_sections_must_be_tables(tmp_path):
    for bad in ("train=5", "data=[1]", "network=x"):
        with pytest.raises(ConfigError) as e:
            resolve_run_config("autoencoder", "tiny", [bad])
        _one_line(e.value, bad.split("=")[0], "expected a table")
    cfg = tmp_path / "c.toml"
    cfg.write_text("preset = 'tiny'\ntrain = 3\n")
    with pytest.raises(ConfigError, match="train: expected a table"):
        resolve_run_config("skeleton", cfg)
    cfg.write_text("[train\n")
    with pytest.raises(ConfigError, match="cannot parse config file"):
        resolve_run_config("skeleton", cfg)


# -- the model package: registry, data options reach the dataset, --dry-run -----------------------------
def test_one_registry_and_data_options_reach_the_dataset(model_dataset):
    from gem3d_bench.model import kinds, tasks, training
    from gem3d_bench.model.runconfig import open_data

    assert tuple(kinds.KINDS) == ("autoencoder", "skeleton", "latent", "skeleton_predictor") == training.KINDS
    for name, k in kinds.KINDS.items():
        assert tasks.TASKS[name] is k.task and tasks.DATA_CLASSES[name] is k.data and k.data.kind == name
        assert training.TRAIN_PRESETS[name] is k.train_presets and training.DATA_PRESETS[name] is k.data_presets
        assert k.task.kind == name and set(k.presets) == set(k.network_presets)
    spec = resolve_run_config("skeleton", "tiny", ["data.medial_sampling=random", "data.num_medial=64"])
    _, vocab, ds = open_data(spec, model_dataset)
    assert ds.options["medial_sampling"] == "random" and ds.options["num_medial"] == 64 and vocab
    spec = resolve_run_config("latent", "tiny", ["data.surface_source=dense", "data.num_surface=300"])
    ds = open_data(spec, model_dataset)[2]
    assert "dense_points" in ds.columns and ds[0]["surface"].shape == (300, 3)
    with pytest.raises(ConfigError, match="medial_sampling"):
        resolve_run_config("skeleton", "tiny", ["data.medial_sampling=grid"])


def test_dry_run_prints_config_and_shape_count_and_writes_nothing(model_dataset, small_ae, tmp_path, capsys):
    out = tmp_path / "never"
    rc, stdout, err = _main(capsys, "train", "autoencoder", "--data", model_dataset, "--out", out, "--config", "tiny",
                            "--set", "data.split=", "--dry-run")
    assert rc == 0, err
    assert "6 shapes would be trained on" in stdout and '"run_config"' in err and not out.exists()
    rc, stdout, err = _main(capsys, "train", "latent", "--data", model_dataset, "--out", out, "--config", "tiny",
                            "--autoencoder", small_ae, "--dry-run", "--json")
    assert rc == 0, err
    assert json.loads(stdout)["shapes"] == 4 and not out.exists()
