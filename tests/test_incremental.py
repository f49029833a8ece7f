"""Incremental re-runs: per-stage fingerprints decide which stages a changed config recomputes.

Change a medial setting on a 3-shape dataset: the watertight columns stay byte-identical and watertight does not
run again (counted), the medial / raycast / raypairs columns are recomputed and equal a from-scratch run with
the new settings; a kill in the middle of the update resumes to the same tables.
"""
from __future__ import annotations

import dataclasses
import json
import subprocess

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gem3d_bench.common.errors import ConfigError
from gem3d_bench.pipelines import run_preprocess
from gem3d_bench.pipelines.config import resolve_config
from gem3d_bench.pipelines.fingerprint import plan_actions, reuses_something, stage_fingerprints
from gem3d_bench.pipelines.runner import plan_preprocess
from gem3d_bench.pipelines.stage import STAGES

from pipeline_helpers import cli, counting, write_procedural_meshes
from pipeline_helpers import folder_cfg as cfg

SMALL = {"load": {}, "normalize": {}, "watertight": {"resolution": 32, "quality_points": 500},
         "surface": {"num_points": 128, "dense_points": 3000}, "dense": {"num_points": 2000},
         "medial": {"num_points": 128, "num_samples": 600, "iterations": 8},
         "raycast": {"num_points": 128, "num_directions": 48},
         "raypairs": {"num_samples": 256, "num_pairs": 600}}
CHANGED = {**SMALL, "medial": {**SMALL["medial"], "iterations": 4}}
WATERTIGHT_COLS = ["mesh_vertices", "mesh_faces", "volume", "mesh_area", "chamfer_l1_sym", "seconds_watertight",
                   "genus", "num_faces"]
RECOMPUTED = ["medial_points", "medial_radii", "medial_num_full", "ray_distances", "ray_hit", "ray_pair_medial",
              "ray_pair_points", "ray_pair_count", "visibility_coverage"]


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("inc") / "meshes"
    d.mkdir()
    write_procedural_meshes(d)
    return d


@pytest.fixture(scope="module")
def scratch(meshes, tmp_path_factory):
    """A from-scratch run with the changed settings (the reference)."""
    out = tmp_path_factory.mktemp("scratch") / "ds"
    run_preprocess(cfg(meshes, CHANGED), out)
    return out


def table(out):
    return pa.concat_tables([pq.read_table(f) for f in sorted((out / "shapes").glob("*.parquet"))])


def test_medial_change_recomputes_only_downstream(meshes, scratch, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    run_preprocess(cfg(meshes, SMALL), out)
    before = table(out)
    plan = plan_preprocess(cfg(meshes, CHANGED), out)
    assert plan["mode"] == "update"
    assert {s: d["action"] for s, d in plan["stages"].items()} == {
        "load": "copy", "normalize": "copy", "watertight": "restore", "surface": "restore", "dense": "copy",
        "medial": "run", "raycast": "run", "raypairs": "run"}
    assert plan["stages"]["medial"]["shapes"] == 3
    wt_calls, medial_calls = counting(monkeypatch, "watertight"), counting(monkeypatch, "medial")
    s = run_preprocess(cfg(meshes, CHANGED), out)
    assert wt_calls == [] and len(medial_calls) == 3
    assert s.stage_runs == {"medial": 3, "raycast": 3, "raypairs": 3}
    after, ref = table(out), table(scratch)
    for c in WATERTIGHT_COLS + ["dense_points", "surface_points", "center", "scale"]:
        assert after.column(c).equals(before.column(c)), c  # kept: the stored values, byte for byte
    for c in RECOMPUTED:
        assert after.column(c).equals(ref.column(c)), c  # recomputed: what a fresh run gives
    assert not after.column("medial_points").equals(before.column("medial_points"))
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "complete" and "update" not in m and not (out / ".previous").exists()
    assert m["stage_fingerprints"] == stage_fingerprints(resolve_config(cfg(meshes, CHANGED)).stages, 0)
    assert json.loads(after.column("stage_fingerprints")[0].as_py()) == m["stage_fingerprints"]
    # the same command again: nothing to do
    s = run_preprocess(cfg(meshes, CHANGED), out)
    assert s.skipped == 3 and s.ok == 0


def test_killed_update_resumes_exactly(meshes, scratch, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    run_preprocess(cfg(meshes, SMALL), out)
    kept = table(out).column("mesh_vertices")
    spec = STAGES["raycast"]
    seen = []

    def dies(ctx, c):  # the second shape's raycast: a Ctrl-C in the middle of the update
        seen.append(1)
        if len(seen) == 2:
            raise KeyboardInterrupt
        return spec.run(ctx, c)
    monkeypatch.setitem(STAGES, "raycast", dataclasses.replace(spec, run=dies))
    with pytest.raises(KeyboardInterrupt):
        run_preprocess(cfg(meshes, CHANGED), out)
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "interrupted" and m["update"]["actions"]["medial"] == "run"
    assert (out / ".previous").is_dir()
    # another config while the update is unfinished: refused, nothing touched
    other = {**SMALL, "medial": {**SMALL["medial"], "iterations": 5}}
    with pytest.raises(ConfigError, match="interrupted; re-run that command"):
        run_preprocess(cfg(meshes, other), out)
    monkeypatch.setitem(STAGES, "raycast", spec)
    wt = counting(monkeypatch, "watertight")
    run_preprocess(cfg(meshes, CHANGED), out)
    assert wt == []
    after, ref = table(out), table(scratch)
    assert after.column("mesh_vertices").equals(kept) and after.num_rows == 3
    for c in RECOMPUTED:
        assert after.column(c).equals(ref.column(c)), c


def test_nothing_to_keep_is_refused_and_says_why(meshes, tmp_path):
    out = tmp_path / "ds"
    cheap = {"load": {}, "normalize": {}, "surface": {"num_points": 32, "dense_points": 500}}
    run_preprocess(cfg(meshes, cheap), out)
    changed = {**cheap, "surface": {"num_points": 16, "dense_points": 500}}
    with pytest.raises(ConfigError, match=r"nothing can be kept: stage\(s\) surface changed.*--overwrite"):
        run_preprocess(cfg(meshes, changed), out)
    assert plan_preprocess(cfg(meshes, changed), out)["mode"] == "refused"
    # removing a stage nothing reads keeps every other column
    s = run_preprocess(cfg(meshes, {"load": {}, "normalize": {}}), out)
    assert s.stage_runs == {} and s.ok == 3
    assert "surface_points" not in table(out).column_names


def test_fingerprints_follow_what_a_stage_reads():
    def fps(stages):
        return stage_fingerprints(resolve_config({"dataset": {"kind": "folder", "root": "/x"},
                                                  "stages": stages}).stages, 0)
    a = fps(SMALL)
    b = fps({**SMALL, "surface": {"num_points": 64, "dense_points": 3000}})  # FPS count only
    assert [k for k in a if a[k] != b[k]] == ["surface"]  # raycast reads the dense sample, not the FPS
    c = fps({**SMALL, "surface": {"num_points": 128, "dense_points": 4000}})
    assert [k for k in a if a[k] != c[k]] == ["surface", "dense", "raycast", "raypairs"]
    d = fps({**SMALL, "watertight": {"resolution": 48, "quality_points": 500}})
    assert [k for k in a if a[k] != d[k]] == ["watertight", "surface", "dense", "medial", "raycast", "raypairs"]
    assert fps(SMALL) == a and stage_fingerprints(resolve_config(
        {"dataset": {"kind": "folder", "root": "/x"}, "stages": SMALL}).stages, 1) != a  # the seed counts
    act = plan_actions(d, a)
    assert act["watertight"] == "run" and act["normalize"] == "replay" and act["load"] == "replay"
    assert not reuses_something(act)


def test_cli_dry_run_shows_the_plan_and_inspect_the_fingerprints(meshes, tmp_path):
    out = tmp_path / "ds"
    run_preprocess(cfg(meshes, SMALL), out)
    args = ["preprocess", "--dataset", "folder", "--root", meshes, "--out", out, "--executor", "inline",
            "--shard-size", "2", "--stages", ",".join(SMALL)]
    for k, v in SMALL.items():
        args += [x for kk, vv in v.items() for x in ("--set", f"stages.{k}.{kk}={vv}")]
    args += ["--set", "stages.medial.iterations=4"]
    r = subprocess.run(cli(*args, "--dry-run"), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "update" in r.stdout and "watertight" in r.stdout and "kept, rebuilt from its columns for 3" in r.stdout
    assert "medial" in r.stdout and "runs for 3 shapes" in r.stdout
    m = json.loads((out / "manifest.json").read_text())
    assert "update" not in m and m["status"] == "complete"  # a dry run writes nothing
    r = subprocess.run(cli("inspect", out, "--json"), capture_output=True, text=True)
    assert r.returncode == 0 and json.loads(r.stdout)["stage_fingerprints"] == m["stage_fingerprints"]


def test_kept_columns_of_an_older_layout_are_recoded_not_relabelled(meshes, tmp_path, monkeypatch):
    """A dataset written before schema 4 stores mesh_faces / mesh_vertices / dense_points plain; an update that
    keeps the watertight and dense stages writes them in today's layouts with the same values (a cast would keep
    the plain values under the new label: planar keeps the Arrow type, so they would read back wrong)."""
    from gem3d_bench.store import schema as sch

    out = tmp_path / "ds"
    with monkeypatch.context() as m:
        m.setattr(sch, "STORED_FORMATS", {})  # the layouts of schema 3: every array column plain
        run_preprocess(cfg(meshes, SMALL), out)
    before = table(out)
    assert b"gem3d.layout" not in (before.schema.field("mesh_faces").metadata or {})
    s = run_preprocess(cfg(meshes, CHANGED), out)
    assert s.stage_runs == {"medial": 3, "raycast": 3, "raypairs": 3}
    after = table(out)
    for c in ("mesh_faces", "mesh_vertices", "dense_points"):
        f = after.schema.field(c)
        assert f.metadata[b"gem3d.layout"] == sch.STORED_FORMATS[c][0].encode(), c
        old = sch.decode_array_column(before.column(c), before.schema.field(c))
        new = sch.decode_array_column(after.column(c), f)
        assert len(old) == len(new) == 3
        for a, b in zip(old, new):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), c
