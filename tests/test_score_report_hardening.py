"""Issue 19, the score/report side: atomic writes in the one JSON format, machine errors (RLIMIT_FSIZE, a full
or read-only tmpfs) as one line with nothing half-written, ``report --out`` as a run folder (lock, kinds,
the user's files), ``score --out`` never a folder or an input, schema versions of result files, references
streamed by ``score recon`` (same results, memory flat in the number of references), one device vocabulary.

The real commands run as processes on a small folder dataset (8 shapes, watertight at 16^3)."""
from __future__ import annotations

import json
import os
import resource
import subprocess
import weakref
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import trimesh

from gem3d_bench.common.atomic import dumps_json
from gem3d_bench.common.errors import MachineError, UserError
from gem3d_bench.common.runfolder import MARKER, OutputLock
from gem3d_bench.reports.build import OWNED, make_report
from gem3d_bench.reports.load import GEN_VERSIONS, RECON_VERSIONS, load_results
from gem3d_bench.scoring.config import GenConfig, ReconConfig
from gem3d_bench.scoring.gen import GEN_SCHEMA_VERSION
from gem3d_bench.scoring.recon import score_recon
from gem3d_bench.scoring.results import RECON_SCHEMA_VERSION
from pipeline_helpers import cli, cli_in_process, one_error_line

FAST = ["--points", "2000", "--emd", "none", "--iou-resolution", "32"]
FEW = ["--points", "2000", "--emd", "none", "--iou-resolution", "32", "--min-coverage", "0"]


def run(*args, limit: int | None = None, **kw):
    pre = None
    if limit is not None:
        def pre():  # Python ignores SIGXFSZ: a write past the limit fails with EFBIG
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=300, preexec_fn=pre, **kw)




def main_error(capsys, *argv) -> str:
    """The one error line of the CLI run in this process (user mistakes: no need for a process)."""
    from gem3d_bench.cli import main

    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and err.startswith("error:"), err
    return err


def temps(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.endswith(".tmp") or ".tmp-dir" in p.name]


# -- fixtures ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """8 meshes, their watertight dataset (3 shards), reconstructions 2% too large, a surface dataset and
    generated clouds for score gen, and one recon results file."""
    from gem3d_bench.pipelines import run_preprocess
    from gem3d_bench.store.reader import open_dataset

    root = tmp_path_factory.mktemp("hardening")
    src = root / "m"
    src.mkdir()
    for k in range(8):
        m = (trimesh.creation.box(extents=(1 + 0.1 * k, 1, 0.5)) if k % 2 else
             trimesh.creation.icosphere(2, radius=1 + 0.05 * k))
        m.export(src / f"s{k:02d}.obj")
    runner = {"workers": 0, "executor": "inline", "progress": False}
    run_preprocess({"dataset": {"kind": "folder", "root": str(src)}, "shard_size": 3, "runner": runner,
                    "stages": {"load": {}, "normalize": {}, "watertight": {"resolution": 16, "quality_points": 200}}},
                   root / "ds")
    run_preprocess({"dataset": {"kind": "folder", "root": str(src)}, "runner": runner,
                    "stages": {"load": {}, "normalize": {}, "surface": {"num_points": 128, "dense_points": 2000}}},
                   root / "gds")
    ds = open_dataset(root / "ds")
    pred = root / "pred"
    pred.mkdir()
    for r in ds.iter_shapes(columns=["shape_id", "mesh_vertices", "mesh_faces"]):
        trimesh.Trimesh(np.asarray(r["mesh_vertices"], np.float64) * 1.02, r["mesh_faces"],
                        process=False).export(pred / f"{r['shape_id']}.ply")
    few = root / "few"  # 2 of the 8: quick runs that still write 8 rows (6 missing)
    few.mkdir()
    for sid in ("s00", "s01"):
        (few / f"{sid}.ply").write_bytes((pred / f"{sid}.ply").read_bytes())
    samples = root / "samples"
    samples.mkdir()
    rng = np.random.default_rng(0)
    for i, p in enumerate(open_dataset(root / "gds").array("surface_points")):
        np.save(samples / f"g{i}.npy", p + rng.normal(0, 0.01, p.shape))
    results = root / "results.parquet"
    r = run("score", "recon", "--pred", pred, "--ref", root / "ds", *FAST, "--out", results)
    assert r.returncode == 0, r.stderr[-2000:]
    return {"root": root, "ds": root / "ds", "gds": root / "gds", "pred": pred, "few": few, "samples": samples,
            "results": results}




def fill(mnt: Path, leave: int = 0) -> None:
    """Fill the tmpfs up to ``leave`` free bytes."""
    with open(mnt / "filler", "wb") as f:
        try:
            while os.statvfs(mnt).f_bavail * os.statvfs(mnt).f_frsize > leave:
                f.write(b"\0" * 4096)
                f.flush()
        except OSError:
            pass


# -- 1. atomic writes in the one JSON format ------------------------------------------------------------
def test_result_and_report_json_files_are_in_the_one_format(small, tmp_path, capsys):
    from gem3d_bench.cli import main

    meta = json.loads(pq.read_table(small["results"]).schema.metadata[b"gem3d_bench.meta"])
    assert meta["schema_version"] == RECON_SCHEMA_VERSION
    csv = tmp_path / "r.csv"
    assert main(["score", "recon", "--pred", str(small["pred"]), "--ref", str(small["ds"]), *FAST, "--out", str(csv),
                 "--json"]) == 0
    out = capsys.readouterr().out
    assert out == dumps_json(json.loads(out))  # --json stdout too
    side = Path(str(csv) + ".meta.json").read_text()
    assert side == dumps_json(json.loads(side)) and json.loads(side)["schema_version"] == RECON_SCHEMA_VERSION
    assert pd.read_csv(csv)["status"].eq("ok").all()
    _, written = make_report([small["results"]], tmp_path / "rep", formats_=["md", "json"])
    text = written["json"].read_text()
    assert text == dumps_json(json.loads(text))
    assert not temps(tmp_path)


def test_feature_cache_entries_are_atomic_and_a_full_disk_is_a_machine_error(tmp_path, monkeypatch):
    import errno

    import gem3d_bench.common.atomic as atomic
    from gem3d_bench.metrics.features import get_extractor
    from gem3d_bench.metrics.features.cache import FeatureCache

    ext = get_extractor("default")
    clouds = np.random.default_rng(0).random((3, 64, 3))
    cache = FeatureCache(tmp_path / "cache")
    first = cache.extract(ext, clouds)
    assert [p.suffix for p in (tmp_path / "cache").iterdir()] == [".npy"]
    np.testing.assert_array_equal(cache.extract(ext, clouds), first)
    assert (cache.hits, cache.misses) == (1, 1)

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", full)
    with pytest.raises(MachineError, match=r"feature cache entry .*No space left on device.*free some space"):
        FeatureCache(tmp_path / "c2").extract(ext, clouds)
    assert list((tmp_path / "c2").iterdir()) == []  # neither a partial entry nor a temp file


# -- 2. machine errors: one line, nothing half-written ---------------------------------------------------
def test_score_recon_over_the_file_size_limit_is_one_line_and_leaves_nothing(small, tmp_path):
    out = tmp_path / "r.parquet"
    r = run("score", "recon", "--pred", small["few"], "--ref", small["ds"], *FEW, "--out", out, limit=8000)
    line = one_error_line(r)
    assert "machine error" in line and "File too large" in line and str(out) in line and "ulimit -f" in line
    assert not out.exists() and not temps(tmp_path)
    out = tmp_path / "r.csv"  # CSV and its .meta.json: the same
    r = run("score", "recon", "--pred", small["few"], "--ref", small["ds"], *FEW, "--out", out, limit=1500)
    assert "File too large" in one_error_line(r)
    assert not out.exists() and not Path(str(out) + ".meta.json").exists() and not temps(tmp_path)


def test_score_recon_disk_full_and_read_only(small, tmpfs):
    fill(tmpfs)
    out = tmpfs / "r.parquet"
    r = run("score", "recon", "--pred", small["few"], "--ref", small["ds"], *FEW, "--out", out)
    line = one_error_line(r)
    assert "No space left on device" in line and "[ENOSPC]" in line and str(out) in line and "free some space" in line
    assert not out.exists() and not temps(tmpfs)
    (tmpfs / "filler").unlink()
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    r = run("score", "recon", "--pred", small["few"], "--ref", small["ds"], *FEW, "--out", out)
    line = one_error_line(r)  # found before scoring: the per-shape log never started
    assert "Read-only file system" in line and str(out) in line and "writable" in line
    assert "reference shapes" not in r.stdout


def test_score_gen_over_the_file_size_limit_is_one_line(small, tmp_path):
    out = tmp_path / "g.json"
    args = ("score", "gen", "--samples", small["samples"], "--ref", small["gds"], "--category", "m", "--split", "all",
            "--emd", "none")
    # first without the limit, so that numba's cache of the matrix kernels is written (a cold cache is a file the
    # limited run would have to write first; with test files in parallel no other test need have compiled them);
    # in this process: the cache files are the same, without a second interpreter start
    warm = cli_in_process(*args, "--out", tmp_path / "warm" / "g.json")
    assert warm.returncode == 0, warm.stderr[-2000:]
    r = run(*args, "--out", out, limit=2000)
    line = one_error_line(r)
    assert "machine error" in line and "File too large" in line and str(out) in line
    assert not out.exists() and not temps(tmp_path)


def test_report_disk_full_keeps_the_previous_report_whole(small, tmp_path):
    out = tmp_path / "rep"
    args = ["report", small["results"], "--out", out, "--format", "md,json", "--quiet"]
    r = run(*args)
    assert r.returncode == 0, r.stderr[-2000:]
    before = {n: (out / n).read_bytes() for n in ("report.md", "report.json")}
    assert len(before["report.json"]) > 3000 > len(before["report.md"])
    r = run(*args, "--title", "again", limit=3000)  # md, lock and marker fit; report.json does not
    line = one_error_line(r)
    assert "machine error" in line and "File too large" in line and str(out / "report.json") in line
    # the previous report, whole: not even the retitled report.md (which fit) replaced it
    assert {n: (out / n).read_bytes() for n in before} == before
    assert not temps(tmp_path) and not (out / ".lock").exists()
    r = run(*args)  # the same command, with room, goes on
    assert r.returncode == 0, r.stderr[-2000:]


def test_report_on_a_full_or_read_only_tmpfs(small, tmpfs):
    out = tmpfs / "rep"
    args = ["report", small["results"], "--out", out, "--format", "md,csv,tex,json,html", "--quiet"]
    fill(tmpfs, leave=64 * 1024)  # the small files fit, the html (plots) does not
    r = run(*args)
    line = one_error_line(r)
    assert "No space left on device" in line and "report.html" in line and "free some space" in line
    # the files are renamed into place together: none of this report's files, no temp file
    assert not temps(tmpfs) and not [n for n in OWNED if (out / n).exists()]
    (tmpfs / "filler").unlink()
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    r = run("report", small["results"], "--out", tmpfs / "other", "--quiet")
    line = one_error_line(r)
    assert "Read-only file system" in line and str(tmpfs / "other") in line


# -- 3. report --out is a run folder; score --out is a file ---------------------------------------------
def test_report_folder_lock_is_refused_with_one_line(small, tmp_path):
    out = tmp_path / "rep"
    out.mkdir()
    with OutputLock(out, command="report"):  # another report holding the folder (flock across processes)
        r = run("report", small["results"], "--out", out, "--format", "md", "--quiet")
        line = one_error_line(r)
        assert f"{out} is in use by another report run" in line and "report.md" not in os.listdir(out)
    r = run("report", small["results"], "--out", out, "--format", "md", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / MARKER).read_text())["kind"] == "report"


def test_report_folder_refuses_other_kinds_foreign_files_files_and_inputs(small, tmp_path, capsys):
    res = small["results"]
    assert "holds a gem3d-bench dataset" in main_error(capsys, "report", res, "--out", small["ds"], "--quiet")
    assert not (small["ds"] / "report.md").exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "report.md").write_text("my notes\n")
    assert "report.md not written by gem3d-bench" in main_error(capsys, "report", res, "--out", mine, "--quiet")
    assert (mine / "report.md").read_text() == "my notes\n" and not (mine / MARKER).exists()
    line = main_error(capsys, "report", res, "--out", res, "--quiet")
    assert f"--out {res} exists and is not a folder" in line
    line = main_error(capsys, "report", res, "--dataset", small["ds"], "--out", small["ds"] / "rep", "--quiet")
    assert "lies inside the input" in line and not (small["ds"] / "rep").exists()


def test_report_reruns_into_its_folder_and_reads_a_legacy_one(small, tmp_path):
    out = tmp_path / "rep"
    _, w1 = make_report([small["results"]], out, by=["category", "genus"], formats_=["md", "csv", "json"])
    assert {"category.csv", "genus.csv"} <= set(os.listdir(out))
    _, w2 = make_report([small["results"]], out, by=["category"], formats_=["md", "csv", "json"])
    assert w1["md"] == w2["md"]
    # the genus table of the earlier run would not match these inputs: removed; nothing else was touched
    assert sorted(p for p in os.listdir(out) if not p.startswith(".")) == ["category.csv", "report.json", "report.md"]
    (out / "notes.txt").write_text("kept")
    make_report([small["results"]], out, formats_=["md"])
    assert (out / "notes.txt").read_text() == "kept"
    assert set(OWNED) >= {"report.md", "report.json", "report.html", "category.csv", "genus.tex"}
    legacy = tmp_path / "legacy"  # written before markers: report.json says it is a report folder
    legacy.mkdir()
    (legacy / "report.md").write_text("old")
    (legacy / "report.json").write_text("{}")
    make_report([small["results"]], legacy, formats_=["md"])
    assert (legacy / "report.md").read_text() != "old" and (legacy / MARKER).exists()


def test_score_out_may_not_be_a_folder_or_an_input(small, tmp_path, capsys):
    base = ["score", "recon", "--pred", small["pred"], "--ref", small["ds"], *FAST]
    (tmp_path / "dir").mkdir()
    assert "is an existing folder" in main_error(capsys, *base, "--out", tmp_path / "dir")
    line = main_error(capsys, *base, "--out", small["ds"] / "r.parquet")
    assert "lies inside the input" in line and not (small["ds"] / "r.parquet").exists()
    (tmp_path / "r.csv.meta.json").mkdir()
    assert "r.csv.meta.json is an existing folder" in main_error(capsys, *base, "--out", tmp_path / "r.csv")
    gen = ["score", "gen", "--samples", small["samples"], "--ref", small["gds"], "--category", "m", "--split", "all"]
    assert "is an existing folder" in main_error(capsys, *gen, "--out", tmp_path / "dir")
    line = main_error(capsys, *gen, "--out", small["samples"] / "g.json")
    assert "lies inside the input" in line and not (small["samples"] / "g.json").exists()
    # the check before scoring creates nothing (the writer makes the folders once there is a result)
    from gem3d_bench.scoring.results import check_output_file

    check_output_file(tmp_path / "a" / "b" / "r.parquet", [small["pred"]])
    assert not (tmp_path / "a").exists() and not temps(tmp_path)
    with pytest.raises(UserError, match="exists and is not a folder"):
        check_output_file(small["results"] / "r.parquet", [])


# -- 4. schema versions of result files -----------------------------------------------------------------
def _recon_with_meta(path: Path, meta: dict | None) -> Path:
    t = pa.Table.from_pandas(pd.DataFrame({"shape_id": ["1"], "category": ["chair"], "status": ["ok"],
                                           "chamfer_3ds2vs": [0.01]}), preserve_index=False)
    kv = {b"gem3d_bench.kind": b"recon_results"}
    if meta is not None:
        kv[b"gem3d_bench.meta"] = json.dumps(meta).encode()
    pq.write_table(t.replace_schema_metadata(kv), path)
    return path


def _gen(path: Path, version) -> Path:
    doc = {"kind": "gen_results", "method": "G", "categories": {"chair": {"metrics": {"mmd_cd": 1.0}}}}
    if version is not None:
        doc["schema_version"] = version
    path.write_text(json.dumps(doc))
    return path


def test_schema_versions_known_are_read_newer_are_refused(tmp_path, capsys):
    from gem3d_bench.cli import main

    assert RECON_SCHEMA_VERSION in RECON_VERSIONS and GEN_SCHEMA_VERSION in GEN_VERSIONS  # we read what we write
    assert load_results(_recon_with_meta(tmp_path / "old.parquet", {"method": "A"})).method == "A"  # version 1
    assert load_results(_recon_with_meta(tmp_path / "v1.parquet", {"schema_version": 1})).kind == "recon_results"
    new = _recon_with_meta(tmp_path / "new.parquet", {"schema_version": 7})
    with pytest.raises(UserError, match=r"new\.parquet: recon results schema_version 7 is newer than this "
                                        r"gem3d-bench reads \(1\)"):
        load_results(new)
    for v in (None, 1, 2):
        assert load_results(_gen(tmp_path / f"g{v}.json", v)).metrics == ["mmd_cd"]
    with pytest.raises(UserError, match=r"g3\.json: gen results schema_version 3 is newer .* reads \(1, 2\)"):
        load_results(_gen(tmp_path / "g3.json", 3))
    with pytest.raises(UserError, match=r"gx\.json: gen results schema_version 'x' is not one"):
        load_results(_gen(tmp_path / "gx.json", "x"))
    csv = tmp_path / "r.csv"
    pd.DataFrame({"shape_id": ["1"], "status": ["ok"], "chamfer_3ds2vs": [0.1]}).to_csv(csv, index=False)
    assert load_results(csv).metrics == ["chamfer_3ds2vs"]  # no sidecar: a hand-made CSV
    Path(str(csv) + ".meta.json").write_text(json.dumps({"schema_version": 5}))
    with pytest.raises(UserError, match=r"r\.csv\.meta\.json: recon results schema_version 5 is newer"):
        load_results(csv)
    rc = main(["report", str(_gen(tmp_path / "g9.json", 9)), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "g9.json" in err and "9" in err and "(1, 2)" in err
    assert not (tmp_path / "o").exists()


# -- 5. score recon streams its references --------------------------------------------------------------
class _Counting:
    """A dataset without ``iter_shapes`` (the all-in-memory path) that records a weak reference to every
    reference mesh it hands out."""

    def __init__(self, ds):
        self._ds, self.handed = ds, []

    def __getattr__(self, name):
        if name == "iter_shapes":
            raise AttributeError(name)
        return getattr(self._ds, name)

    def _track(self, v):
        if isinstance(v, np.ndarray):
            self.handed.append(weakref.ref(v))

    def shapes(self, columns=None, **kw):
        df = self._ds.shapes(columns=columns, **kw)
        for v in df.get("mesh_vertices", []):
            self._track(v)
        return df

    def alive(self) -> int:
        return sum(r() is not None for r in self.handed)


class _CountingStream(_Counting):
    """The same, streaming through the reader's ``iter_shapes``."""

    def __getattr__(self, name):
        return getattr(self._ds, name)

    def iter_shapes(self, **kw):
        for rec in self._ds.iter_shapes(**kw):
            self._track(rec.get("mesh_vertices"))
            yield rec


def _peak_alive(ds, cfg, monkeypatch) -> tuple[pd.DataFrame, int, int]:
    """Score with a loader that counts the reference meshes alive whenever one is used."""
    import gem3d_bench.scoring.recon as recon

    seen = []
    real = recon.reference_surface

    def counting(row, *a):
        seen.append(ds.alive())
        return real(row, *a)

    monkeypatch.setattr(recon, "reference_surface", counting)
    df, _ = score_recon(cfg, ds)
    monkeypatch.undo()
    return df, max(seen), len(seen)


def test_streamed_references_give_the_same_results_with_flat_memory(small, monkeypatch):
    from gem3d_bench.store.reader import open_dataset

    cfg = ReconConfig(pred=str(small["pred"]), ref=str(small["ds"]), points=2000, iou_resolution=32)
    streamed, peak_stream, n = _peak_alive(_CountingStream(open_dataset(small["ds"])), cfg, monkeypatch)
    in_memory, peak_memory, _ = _peak_alive(_Counting(open_dataset(small["ds"])), cfg, monkeypatch)
    assert n == 8 and peak_memory == 8  # the previous path: every reference mesh alive at once
    assert peak_stream == 1  # streamed: only the mesh being scored
    drop = ["seconds_total"]
    pd.testing.assert_frame_equal(streamed.drop(columns=drop), in_memory.drop(columns=drop))
    assert (streamed["status"] == "ok").all() and np.isfinite(streamed["iou@32"]).all()
    # with two references the peak is the same: it does not grow with their number
    two = ReconConfig(pred=str(small["pred"]), ref=str(small["ds"]), points=2000, iou_resolution=32,
                      min_coverage=0.0)
    sub = _CountingStream(_Only(open_dataset(small["ds"]), {"s00", "s05"}))
    df2, peak2, n2 = _peak_alive(sub, two, monkeypatch)
    assert n2 == 2 and peak2 == peak_stream
    pd.testing.assert_frame_equal(df2.drop(columns=drop).reset_index(drop=True),
                                  streamed[streamed["shape_id"].isin(["s00", "s05"])].drop(columns=drop)
                                  .reset_index(drop=True))


class _Only:
    """A dataset restricted to some shape ids (both reading paths)."""

    def __init__(self, ds, ids):
        self._ds, self._ids = ds, ids

    def __getattr__(self, name):
        return getattr(self._ds, name)

    def shapes(self, columns=None, **kw):
        df = self._ds.shapes(columns=columns, **kw)
        return df[df["shape_id"].isin(self._ids)].reset_index(drop=True)

    def iter_shapes(self, **kw):
        return (r for r in self._ds.iter_shapes(**kw) if r["shape_id"] in self._ids)


# -- 6. one device vocabulary ---------------------------------------------------------------------------
def test_gen_device_uses_the_common_vocabulary(tmp_path, capsys):
    import torch

    def cfg(dev):
        c = GenConfig(samples=tmp_path, ref=None, categories=["chair"], device=dev)
        c.validate()
        return c.device

    assert cfg(None) is None  # the CPU kernels, as before
    assert cfg("cpu") == "cpu"
    assert cfg("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(UserError, match=r"--device must be auto \| cpu \| cuda \| cuda:I .*got 'gpu0'"):
        cfg("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="--device cuda:0: no CUDA device is available"):
            cfg("cuda:0")
    line = main_error(capsys, "score", "gen", "--samples", tmp_path, "--ref", tmp_path, "--category", "chair",
                      "--device", "tpu")
    assert "--device must be auto | cpu | cuda | cuda:I" in line
