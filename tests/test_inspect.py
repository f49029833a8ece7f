"""``gem3d-bench inspect``: the column list with shapes and dtypes, per-stage timings with their maximum, and the
split-list entries without a model on disk as one count (issue #12 item 6)."""
import json

import numpy as np
import pytest

import gem3d_bench
from gem3d_bench.cli import main
from gem3d_bench.pipelines import run_preprocess


@pytest.fixture(scope="module")
def mug_run(shared_data, tmp_path_factory):
    sh = shared_data / "shapenet"
    out = tmp_path_factory.mktemp("inspect") / "ds"
    raw = {"dataset": {"kind": "shapenet", "root": str(sh / "ShapeNetCore.v2"), "splits": str(sh / "splits"),
                       "categories": ["mug"]},
           "stages": {"load": {}, "normalize": {}, "surface": {"num_points": 64, "dense_points": 2000}},
           "runner": {"workers": 1, "executor": "inline", "progress": False}}
    summary = run_preprocess(raw, out)
    return out, summary


def test_run_summary_has_the_per_stage_maximum(mug_run):
    out, summary = mug_run
    ds = gem3d_bench.open_dataset(out)
    assert set(summary.seconds_by_stage) == {"load", "normalize", "surface"}
    for stage, v in summary.seconds_by_stage.items():
        stored = ds.shapes(columns=[f"seconds_{stage}"])[f"seconds_{stage}"].to_numpy(np.float64)
        assert v["max"] == pytest.approx(stored.max()) and v["max"] >= v["median"] and v["n"] == len(ds)


def test_inspect_json_lists_columns_and_stage_maxima(mug_run, capsys):
    out, _ = mug_run
    ds = gem3d_bench.open_dataset(out)
    assert main(["inspect", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    cols = {c["name"]: c for c in rep["columns"]}
    assert list(cols) == ds.columns  # every stored column once, in the stored order
    assert cols["surface_points"]["dtype"] == "float32" and cols["surface_points"]["shape"] == [64, 3]
    assert cols["center"]["shape"] == [3] and cols["center"]["dtype"] == "float64"
    assert cols["shape_id"]["shape"] is None and cols["genus"]["dtype"].startswith("int")
    assert all(c["doc"] for c in rep["columns"] if c["name"] in ("surface_points", "seconds_surface"))
    # one timing column per stage, and its maximum computed from the stored values (naive reference)
    assert sorted(c for c in ds.columns if c.startswith("seconds_")) == \
        sorted(f"seconds_{s}" for s in ("load", "normalize", "surface", "total"))
    df = ds.shapes(columns=["seconds_load", "seconds_surface"])
    for stage in ("load", "surface"):
        v, ref = rep["seconds_by_stage"][stage], sorted(df[f"seconds_{stage}"].tolist())
        assert v["max"] == ref[-1] and v["n"] == len(ref) and v["total"] == pytest.approx(sum(ref))
        assert v["median"] == pytest.approx(float(np.median(ref)))
    assert sum(rep["missing_from_disk"].values()) > 0  # the JSON keeps the per-split numbers


def test_inspect_text_shows_missing_entries_once_as_a_count(mug_run, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "240")  # rich tables: no folded cells
    out, _ = mug_run
    rep_missing = gem3d_bench.open_dataset(out).manifest["listing"]["missing_from_disk"]
    total = sum(rep_missing.values())
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    lines = [ln for ln in text.splitlines() if "no model on disk" in ln]
    assert lines == [f"split entries with no model on disk: {total} (not fatal; --verbose shows them per split)"]
    assert "surface_points" not in text and "max" in text  # the timing table has a max column
    assert main(["inspect", str(out), "--verbose"]) == 0
    text = capsys.readouterr().out
    per = ", ".join(f"{k} {v}" for k, v in sorted(rep_missing.items()))
    assert f"split entries with no model on disk: {total} ({per}; not fatal)" in text
    assert "surface_points" in text and "(64, 3)" in text and "float32" in text
