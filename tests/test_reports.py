"""Report layer: loading result files, alignment, per-category and genus tables, best cells, formats."""
from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gem3d_bench.cli import main
from gem3d_bench.reports import formats
from gem3d_bench.reports.build import make_report
from gem3d_bench.reports.load import load_many, load_results, select_metrics
from gem3d_bench.reports.tables import (MEAN_10, MEAN_ALL, MetricSpec, Row, Table, auto_decimals,
                                        canonical_category, category_table, gen_category_table, genus_table)


def write_recon(path: Path, df: pd.DataFrame, method: str | None = "M", kind: bytes | None = b"recon_results"):
    t = pa.Table.from_pandas(df, preserve_index=False)
    meta = {}
    if kind is not None:
        meta[b"gem3d_bench.kind"] = kind
    if method is not None:
        meta[b"gem3d_bench.meta"] = json.dumps({"method": method}).encode()
    pq.write_table(t.replace_schema_metadata(meta or None), path)
    return path


def recon_frame(ids, cats, synsets=None, genus=None, cd=None, f1=None, status=None):
    n = len(ids)
    return pd.DataFrame({
        "shape_id": list(ids), "dataset": "shapenet", "category": list(cats),
        "synset": list(synsets) if synsets is not None else [None] * n, "split": "test",
        "genus": list(genus) if genus is not None else [0] * n,
        "source_genus": list(genus) if genus is not None else [0] * n,
        "status": list(status) if status is not None else ["ok"] * n, "reason": None,
        "chamfer_3ds2vs": np.asarray(cd if cd is not None else np.full(n, 0.01), np.float64),
        "fscore": np.asarray(f1 if f1 is not None else np.full(n, 0.9), np.float64)})


def write_gen(path: Path, method: str, cats: dict, kind="gen_results"):
    doc = {"kind": kind, "schema_version": 1, "method": method,
           "categories": {c: {"synset": s, "metrics": m, "counts": {"samples": 3 * r, "references": r}}
                          for c, (s, m, r) in cats.items()},
           "conventions": {"chamfer": "pointflow"}, "features": {"name": "rff", "version": 1, "hash": "x"},
           "seeds": {}, "timing": {}}
    path.write_text(json.dumps(doc))
    return path


def one_line_error(capsys, argv) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    return err


# -- loading -------------------------------------------------------------------------
def test_load_detects_kind_and_method(tmp_path):
    p = write_recon(tmp_path / "a.parquet", recon_frame(["1", "2"], ["chair", "chair"]), method="Ours")
    r = load_results(p)
    assert r.kind == "recon_results" and r.method == "Ours" and r.metrics == ["chamfer_3ds2vs", "fscore"]
    assert load_results(p, "Mine").method == "Mine"
    p2 = write_recon(tmp_path / "b.parquet", recon_frame(["1"], ["chair"]), method=None)
    assert load_results(p2).method == "b"
    g = write_gen(tmp_path / "g.json", "G", {"chair": ("03001627", {"mmd_cd": 1e-3, "cov_cd": 0.5}, 10)})
    rg = load_results(g)
    assert rg.kind == "gen_results" and rg.metrics == ["mmd_cd", "cov_cd"] and rg.method == "G"


def test_load_errors_name_the_file_and_problem(tmp_path):
    wrong = write_recon(tmp_path / "wrong.parquet", recon_frame(["1"], ["chair"]), kind=b"shapes")
    with pytest.raises(ValueError, match=r"wrong\.parquet: not a recon results file \(kind 'shapes'"):
        load_results(wrong)
    nokind = write_recon(tmp_path / "nokind.parquet", recon_frame(["1"], ["chair"]), kind=None, method=None)
    with pytest.raises(ValueError, match=r"nokind\.parquet: .*no 'gem3d_bench.kind' metadata"):
        load_results(nokind)
    gj = tmp_path / "recon.json"
    gj.write_text(json.dumps({"kind": "recon_results"}))
    with pytest.raises(ValueError, match=r"recon\.json: not a gen results file \(kind 'recon_results'"):
        load_results(gj)
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"not parquet")
    with pytest.raises(ValueError, match=r"bad\.parquet: not a readable Parquet file"):
        load_results(bad)
    with pytest.raises(ValueError, match=r"nothere\.parquet: results file not found"):
        load_results(tmp_path / "nothere.parquet")
    with pytest.raises(ValueError, match=r"x\.txt: unknown results file type '\.txt'"):
        (tmp_path / "x.txt").write_text("")
        load_results(tmp_path / "x.txt")
    dup = write_recon(tmp_path / "dup.parquet", recon_frame(["1", "1"], ["chair", "chair"]))
    with pytest.raises(ValueError, match=r"dup\.parquet: shape_id '1' appears more than once"):
        load_results(dup)
    nom = recon_frame(["1"], ["chair"]).drop(columns=["chamfer_3ds2vs", "fscore"])
    with pytest.raises(ValueError, match=r"nom\.parquet: recon results have no metric column"):
        load_results(write_recon(tmp_path / "nom.parquet", nom))
    gm = recon_frame(["1"], ["chair"]).assign(mmd_cd=0.1)
    with pytest.raises(ValueError, match=r"gm\.parquet: column 'mmd_cd' is a gen metric"):
        load_results(write_recon(tmp_path / "gm.parquet", gm))


def test_load_csv_results(tmp_path):
    p = tmp_path / "r.csv"
    recon_frame(["01", "2"], ["chair", "lamp"], cd=[0.01, 0.02]).to_csv(p, index=False)
    r = load_results(p, "C")
    assert r.kind == "recon_results" and list(r.frame["shape_id"]) == ["01", "2"]  # ids stay strings
    assert r.metrics == ["chamfer_3ds2vs", "fscore"]
    q = tmp_path / "q.csv"
    q.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match=r"q\.csv: not a recon results CSV \(needs columns shape_id and status"):
        load_results(q)


def test_unregistered_columns_are_ignored_not_tabled(tmp_path):
    df = recon_frame(["1"], ["chair"]).assign(seconds=1.5)
    r = load_results(write_recon(tmp_path / "a.parquet", df))
    assert r.ignored == ["seconds"] and "seconds" not in r.metrics


def test_select_metrics(tmp_path):
    a = write_recon(tmp_path / "a.parquet", recon_frame(["1"], ["chair"]).assign(iou=0.9), method="A")
    b = write_recon(tmp_path / "b.parquet", recon_frame(["1"], ["chair"]), method="B")
    rs = load_many([a, b])
    chosen, notes = select_metrics(rs, None)
    assert chosen == ["chamfer_3ds2vs", "fscore"] and "iou" in notes[0]
    with pytest.raises(ValueError, match=r"unknown metric 'cdx'; known metrics: "):
        select_metrics(rs, ["cdx"])
    with pytest.raises(ValueError, match=r"b\.parquet: has no metric 'iou'"):
        select_metrics(rs, ["iou"])
    with pytest.raises(ValueError, match=r"metric 'mmd_cd' is a gen metric"):
        select_metrics(rs, ["mmd_cd"])
    assert select_metrics(rs, ["fscore"]) == (["fscore"], [])


def test_load_many_rejects_mixed_kinds_and_duplicate_names(tmp_path):
    a = write_recon(tmp_path / "a.parquet", recon_frame(["1"], ["chair"]), method="A")
    g = write_gen(tmp_path / "g.json", "G", {"chair": (None, {"mmd_cd": 1.0}, 1)})
    with pytest.raises(ValueError, match=r"g\.json: is gen_results but .*a\.parquet is recon_results"):
        load_many([a, g])
    b = write_recon(tmp_path / "b.parquet", recon_frame(["1"], ["chair"]), method="A")
    with pytest.raises(ValueError, match=r"b\.parquet: method name 'A' is also the name of"):
        load_many([a, b])
    with pytest.raises(ValueError, match=r"--names has 1 names for 2 results files"):
        load_many([a, b], ["X"])


# -- categories ------------------------------------------------------------------------
def test_canonical_category():
    assert canonical_category("vessel,watercraft", "04530566") == "watercraft"
    assert canonical_category("whatever", "03691459") == "speaker"
    assert canonical_category("airplane,aeroplane,plane") == "airplane"
    assert canonical_category("plane") == "airplane"
    assert canonical_category("mug") == "mug"
    assert canonical_category(None) == "(none)"


def test_category_table_means_alignment_and_summary_rows(tmp_path):
    # A: 6 shapes; B lacks shape 5 and failed shape 1 -> common ok set = {0, 2, 3, 4}
    ids = [str(i) for i in range(6)]
    cats = ["chair", "chair", "lamp", "mug", "mug", "chair"]
    syn = ["03001627", "03001627", "03636649", None, None, "03001627"]
    cd_a = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]) * 1e-2
    cd_b = np.array([1.5, 9.0, 2.0, 4.5, 5.5]) * 1e-2
    a = write_recon(tmp_path / "a.parquet", recon_frame(ids, cats, syn, cd=cd_a), method="A")
    b = write_recon(tmp_path / "b.parquet", recon_frame(ids[:5], cats[:5], syn[:5], cd=cd_b,
                                                         status=["ok", "empty", "ok", "ok", "ok"]), method="B")
    t = category_table(load_many([a, b]), ["chamfer_3ds2vs"])
    labels = [r.label for r in t.rows]
    assert labels == ["chair", "lamp", "mug", "mean (2 of the 10 largest categories)", MEAN_ALL]
    assert [r.n for r in t.rows] == [1, 1, 2, 2, 4]
    v = t.values[:, 0, :]  # (R, M) raw
    np.testing.assert_allclose(v[0], [0.01, 0.015])
    np.testing.assert_allclose(v[1], [0.03, 0.02])
    np.testing.assert_allclose(v[2], [0.045, 0.05])
    np.testing.assert_allclose(v[3], [(0.01 + 0.03) / 2, (0.015 + 0.02) / 2])  # mean of category means
    np.testing.assert_allclose(v[4], [(0.01 + 0.03 + 0.045) / 3, (0.015 + 0.02 + 0.05) / 3])
    assert [t.rows[i].kind for i in range(5)] == ["item"] * 3 + ["summary"] * 2
    assert t.rows[3].members == ("chair", "lamp")
    notes = " ".join(t.notes)
    assert "4 shapes present in all 2 results files" in notes
    assert "A: 1 of its 6 shapes missing from another file" in notes
    assert "B: not ok: 1 empty" in notes
    # best: lower CD is better
    assert t.best[0, 0].tolist() == [True, False] and t.best[1, 0].tolist() == [False, True]


def test_ten_largest_order_and_label(tmp_path):
    from gem3d_bench.reports.tables import TEN_LARGEST

    names = [n for n, _ in TEN_LARGEST][::-1] + ["bathtub"]
    syn = [s for _, s in TEN_LARGEST][::-1] + ["02808440"]
    ids = [f"s{i}" for i in range(len(names))]
    a = write_recon(tmp_path / "a.parquet", recon_frame(ids, names, syn, cd=np.arange(1, 12) * 1e-3), method="A")
    t = category_table(load_many([a]), ["chamfer_3ds2vs"])
    assert [r.label for r in t.rows] == [n for n, _ in TEN_LARGEST] + ["bathtub", MEAN_10, MEAN_ALL]
    np.testing.assert_allclose(t.values[11, 0, 0], np.mean(np.arange(1, 11) * 1e-3))
    np.testing.assert_allclose(t.values[12, 0, 0], np.mean(np.arange(1, 12) * 1e-3))
    assert not t.best.any()  # a single method is never bold


def test_no_common_shapes_and_nothing_ok(tmp_path, capsys):
    a = write_recon(tmp_path / "a.parquet", recon_frame(["1", "2"], ["chair"] * 2), method="A")
    b = write_recon(tmp_path / "b.parquet", recon_frame(["3"], ["chair"]), method="B")
    with pytest.raises(ValueError, match=r"no shape_id in common: .*a\.parquet \(A, 2 shapes\), .*b\.parquet"):
        category_table(load_many([a, b]), ["fscore"])
    err = one_line_error(capsys, ["report", str(a), str(b), "--out", str(tmp_path / "o"), "--format", "md"])
    assert "no shape_id in common" in err and "a.parquet" in err
    c = write_recon(tmp_path / "c.parquet", recon_frame(["1", "2"], ["chair"] * 2, status=["missing"] * 2),
                    method="C")
    with pytest.raises(ValueError, match=r"no shape is scored 'ok' by every method"):
        category_table(load_many([a, c]), ["fscore"])


def test_nan_metric_values_leave_the_metric_for_every_method(tmp_path):
    a = write_recon(tmp_path / "a.parquet", recon_frame(["1", "2", "3"], ["chair"] * 3, f1=[0.9, np.nan, 0.7]),
                    method="A")
    b = write_recon(tmp_path / "b.parquet", recon_frame(["1", "2", "3"], ["chair"] * 3, f1=[0.8, 0.5, 0.6]),
                    method="B")
    t = category_table(load_many([a, b]), ["chamfer_3ds2vs", "fscore"])
    np.testing.assert_allclose(t.values[0, 1], [0.8, 0.7])
    assert t.counts[0].tolist() == [3, 2]
    assert any("1 shapes without a finite value (A 1)" in n for n in t.notes)


# -- genus ------------------------------------------------------------------------------
def _genus_inputs(tmp_path):
    genus = [-1, 0, 1, 5, 7, 12, 25, -1]
    ids = [str(i) for i in range(8)]
    cd_a = np.arange(1, 9) * 1e-3
    cd_b = cd_a[::-1].copy()
    a = write_recon(tmp_path / "a.parquet", recon_frame(ids, ["x"] * 8, genus=genus, cd=cd_a), method="A")
    b = write_recon(tmp_path / "b.parquet", recon_frame(ids, ["x"] * 8, genus=genus, cd=cd_b), method="B")
    return load_many([a, b]), genus, cd_a, cd_b


def test_genus_table_cumulative_bins_with_undefined_only_in_all(tmp_path):
    rs, genus, cd_a, cd_b = _genus_inputs(tmp_path)
    t = genus_table(rs, ["chamfer_3ds2vs"], bins=(0, 5, 10, 20))
    assert [r.label for r in t.rows] == ["all", "genus ≥ 0", "genus ≥ 5", "genus ≥ 10", "genus ≥ 20"]
    g = np.array(genus)
    masks = [np.ones(8, bool), g >= 0, g >= 5, g >= 10, g >= 20]
    assert [r.n for r in t.rows] == [int(m.sum()) for m in masks] == [8, 6, 4, 2, 1]
    for r, m in enumerate(masks):
        np.testing.assert_allclose(t.values[r, 0], [cd_a[m].mean(), cd_b[m].mean()])
    assert t.layout == "stacked"
    assert any("2 shapes with undefined genus count only under 'all'" in n for n in t.notes)


def test_genus_table_interval_bins_and_bad_bins(tmp_path):
    rs, genus, cd_a, _ = _genus_inputs(tmp_path)
    t = genus_table(rs, ["chamfer_3ds2vs"], bins=(0, 5, 10), mode="interval")
    assert [r.label for r in t.rows] == ["all", "genus 0–4", "genus 5–9", "genus ≥ 10"]
    assert [r.n for r in t.rows] == [8, 2, 2, 2]
    np.testing.assert_allclose(t.values[1, 0, 0], cd_a[[1, 2]].mean())
    with pytest.raises(ValueError, match="thresholds must be >= 0"):
        genus_table(rs, ["chamfer_3ds2vs"], bins=(-1, 5))
    with pytest.raises(ValueError, match="bin mode must be"):
        genus_table(rs, ["chamfer_3ds2vs"], mode="log")


def test_genus_column_option(tmp_path):
    df = recon_frame(["1", "2"], ["x", "x"], genus=[3, 3])
    df["source_genus"] = [-1, -1]
    a = write_recon(tmp_path / "a.parquet", df)
    rs = load_many([a])
    assert genus_table(rs, ["fscore"], bins=(0,)).rows[1].n == 0
    assert genus_table(rs, ["fscore"], bins=(0,), genus_column="genus").rows[1].n == 2
    with pytest.raises(ValueError, match=r"a\.parquet: recon results have no 'gnus' column"):
        genus_table(rs, ["fscore"], genus_column="gnus")


# -- best cells, decimals --------------------------------------------------------------
def _table(values, metrics=("chamfer_3ds2vs",), methods=("A", "B", "C")):
    values = np.asarray(values, np.float64)
    rows = [Row(f"r{i}", "item", 1) for i in range(values.shape[0])]
    return Table("t", "category", "category", "# shapes", list(methods), [MetricSpec.of(m) for m in metrics],
                 rows, values, np.ones(values.shape[:2], np.int64))


def test_best_by_direction_with_ties_on_printed_values():
    cd = _table([[[0.0161, 0.01612, 0.0170]]])  # prints 1.61, 1.61, 1.70: tie, both bold
    assert cd.best[0, 0].tolist() == [True, True, False]
    f1 = _table([[[0.974, 0.9741, 0.96]]], metrics=("fscore",))  # 97.4 97.4 96.0 (higher better)
    assert f1.best[0, 0].tolist() == [True, True, False]
    nan = _table([[[np.nan, 0.02, 0.03]]])
    assert nan.best[0, 0].tolist() == [False, True, False] and nan.text(0, 0, 0) == "–"
    alone = _table([[[np.nan, 0.02, np.nan]]])
    assert not alone.best.any()


def test_auto_decimals():
    assert auto_decimals(np.array([1.68, 3.67])) == 2
    assert auto_decimals(np.array([97.4, 82.6])) == 1
    assert auto_decimals(np.array([100.0, 99.9])) == 1
    assert auto_decimals(np.array([0.015, 0.012])) == 4
    assert auto_decimals(np.array([np.nan])) == 2


# -- formats -------------------------------------------------------------------------
@pytest.fixture
def two_method_table(tmp_path):
    ids = [f"{i}" for i in range(6)]
    cats = ["chair", "chair", "airplane", "airplane", "mug", "mug"]
    a = write_recon(tmp_path / "a.parquet", recon_frame(ids, cats, cd=[.01, .012, .02, .022, .03, .031],
                                                        f1=[.9, .91, .95, .96, .8, .82]), method="A_1")
    b = write_recon(tmp_path / "b.parquet", recon_frame(ids, cats, cd=[.011, .013, .018, .02, .03, .032],
                                                        f1=[.92, .93, .95, .96, .81, .79]), method="B&C")
    return category_table(load_many([a, b]), ["chamfer_3ds2vs", "fscore"])


def test_markdown_wide_and_stacked(two_method_table):
    t = two_method_table
    md = formats.to_markdown(t)
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    assert head[:2] == ["category", "# shapes"] and len(head) == 6
    assert head[2] == "CD (3DS2VS) ×10² ↓ · A\\_1"  # "_" escaped in Markdown
    body = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]}
    # airplane CD: A 2.10, B 1.90 -> B bold; F1 tie 95.5 both bold; each with "± half-width" of its interval
    assert [re.sub(r" ± [0-9.]+$", "", c) for c in body["airplane"][2:]] == ["2.10", "**1.90**", "**95.5**",
                                                                             "**95.5**"]
    assert all(" ± " in c for c in body["airplane"][2:])
    assert "*mean (all categories)*" in body
    st = formats.to_markdown(t, "stacked")
    assert "| CD (3DS2VS) ×10² ↓ | chair | 2 | **1.10** ± 0.10 | 1.20 ± 0.10 |" in st
    t.show_ci = False  # report --no-intervals: the values alone
    assert "| CD (3DS2VS) ×10² ↓ | chair | 2 | **1.10** | 1.20 |" in formats.to_markdown(t, "stacked")
    t.show_ci = True


def test_csv_holds_raw_numbers(two_method_table):
    t = two_method_table
    rows = list(csv.DictReader(io.StringIO(formats.to_csv(t))))
    assert [r["row"] for r in rows] == ["chair", "airplane", "mug", "mean (2 of the 10 largest categories)",
                                        MEAN_ALL]
    assert float(rows[0]["chamfer_3ds2vs[A_1]"]) == pytest.approx(0.011, abs=0)
    assert rows[0]["chamfer_3ds2vs[shapes]"] == "2" and rows[0]["count"] == "2"
    assert all("*" not in v for r in rows for v in r.values())


def _tex_columns(spec: str) -> int:
    return len(re.sub(r"[^lrc]", "", spec))


def test_latex_fragment_is_balanced_and_escaped(two_method_table):
    t = two_method_table
    for layout in ("wide", "stacked"):
        tex = formats.to_latex(t, layout)
        body = [ln for ln in tex.splitlines() if not ln.startswith("%")]
        spec = re.match(r"\\begin\{tabular\}\{(.*)\}$", body[0]).group(1)
        ncol = _tex_columns(spec)
        assert body[1] == "\\toprule" and body[-2] == "\\bottomrule" and body[-1] == "\\end{tabular}"
        for ln in body:
            if ln.endswith("\\\\") and "multicolumn" not in ln:
                assert len(re.findall(r"(?<!\\)&", ln)) == ncol - 1, ln
        assert tex.count("{") == tex.count("}")
        assert "B\\&C" in tex and "A\\_1" in tex and "B&C" not in tex.replace("B\\&C", "")
        assert "($\\times 10^{2}$) ($\\downarrow$)" in tex
    wide = formats.to_latex(t, "wide")
    assert "\\multicolumn{2}{c}{F1 ($\\times 10^{2}$) ($\\uparrow$)}" in wide
    assert "\\cmidrule(lr){3-4} \\cmidrule(lr){5-6}" in wide
    assert "airplane & 2 & 2.10$\\pm$0.10 & \\textbf{1.90}$\\pm$0.10 & \\textbf{95.5}$\\pm$0.5" in wide
    # the summary block starts after a rule
    lines = wide.splitlines()
    i = next(i for i, ln in enumerate(lines) if ln.startswith("mean ("))
    assert lines[i - 1] == "\\midrule"


def test_tex_metric_label_percent():
    t = _table([[[0.5, 0.6, 0.7]]], metrics=("cov_cd",))
    assert formats.tex_metric_label(t, 0) == "COV-CD (\\%) ($\\uparrow$)"


def test_json_roundtrip(two_method_table):
    doc = json.loads(formats.to_json([two_method_table], [{"path": "a", "method": "A_1"}]))
    assert doc["kind"] == "report" and doc["schema_version"] == 1
    row = doc["tables"][0]["rows"][1]
    assert row["label"] == "airplane" and row["count"] == 2
    cd = row["cells"]["chamfer_3ds2vs"]["methods"]
    assert cd["B&C"] == {"value": pytest.approx(0.019), "display": "1.90", "best": True,
                         "ci95": pytest.approx([0.018, 0.020])}  # bootstrap over the two shapes 0.018, 0.020
    assert doc["tables"][0]["metrics"][0]["higher_is_better"] is False


# -- gen results -----------------------------------------------------------------------
def test_gen_category_table(tmp_path):
    a = write_gen(tmp_path / "a.json", "A", {
        "chair": ("03001627", {"mmd_cd": 2e-3, "cov_cd": 0.5, "foo": 1}, 10),
        "vessel,watercraft": ("04530566", {"mmd_cd": 4e-3, "cov_cd": 0.4}, 20),
        "mug": (None, {"mmd_cd": 1e-3, "cov_cd": 0.6}, 5)})
    b = write_gen(tmp_path / "b.json", "B", {
        "chair": ("03001627", {"mmd_cd": 3e-3, "cov_cd": 0.55}, 10),
        "watercraft": ("04530566", {"mmd_cd": 3e-3, "cov_cd": 0.45}, 20)})
    rs = load_many([a, b])
    assert rs[0].ignored == ["foo"]
    metrics, _ = select_metrics(rs, None)
    t = gen_category_table(rs, metrics)
    assert [r.label for r in t.rows] == ["chair", "watercraft", "mean (2 of the 10 largest categories)", MEAN_ALL]
    assert [r.n for r in t.rows] == [10, 20, 30, 30] and t.count_header == "# refs"
    np.testing.assert_allclose(t.values[2, 0], [3e-3, 3e-3])
    assert t.best[0, 0].tolist() == [True, False] and t.best[0, 1].tolist() == [False, True]
    assert t.best[2, 0].tolist() == [True, True]  # tie
    assert any("A: categories not scored by every method, left out: mug" in n for n in t.notes)
    c = write_gen(tmp_path / "c.json", "C", {"lamp": (None, {"mmd_cd": 1.0}, 1)})
    with pytest.raises(ValueError, match=r"no category in common: .*a\.json \(A: chair, mug, watercraft\)"):
        gen_category_table(load_many([a, c]), ["mmd_cd"])


def test_gen_by_genus_is_refused(tmp_path, capsys):
    a = write_gen(tmp_path / "a.json", "A", {"chair": (None, {"mmd_cd": 1.0}, 1)})
    err = one_line_error(capsys, ["report", str(a), "--by", "genus", "--out", str(tmp_path / "o")])
    assert "a.json: gen results are per category; --by genus needs per-shape recon results" in err


# -- CLI -----------------------------------------------------------------------------
def test_cli_writes_every_format(tmp_path, capsys):
    ids = [str(i) for i in range(4)]
    a = write_recon(tmp_path / "a.parquet", recon_frame(ids, ["chair", "chair", "lamp", "lamp"], genus=[0, 1, 5, -1]))
    b = write_recon(tmp_path / "b.parquet", recon_frame(ids, ["chair", "chair", "lamp", "lamp"], genus=[0, 1, 5, -1],
                                                        cd=[.02, .02, .02, .02]))
    out = tmp_path / "rep"
    rc = main(["report", str(a), str(b), "--names", "Ours,Base", "--by", "category,genus", "--bins", "0,5",
               "--out", str(out), "--format", "md,csv,tex,json", "--metrics", "chamfer_3ds2vs"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "Reconstruction by category" in printed and "wrote tex:" in printed
    # (the run folder's marker .gem3d-bench.json is hidden; the lock is gone after the run)
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        "category.csv", "category.tex", "genus.csv", "genus.tex", "report.json", "report.md"]
    md = (out / "report.md").read_text()
    assert "· Ours" in md and "· Base" in md and "F1" not in md
    doc = json.loads((out / "report.json").read_text())
    assert [t["by"] for t in doc["tables"]] == ["category", "genus"]
    assert [i["method"] for i in doc["inputs"]] == ["Ours", "Base"]


def test_cli_user_errors_are_one_line(tmp_path, capsys):
    a = write_recon(tmp_path / "a.parquet", recon_frame(["1"], ["chair"]))
    o = str(tmp_path / "o")
    assert "unknown metric 'cd'" in one_line_error(capsys, ["report", str(a), "--metrics", "cd", "--out", o])
    assert "--by must be category or genus" in one_line_error(capsys, ["report", str(a), "--by", "x", "--out", o])
    assert "--bins must be integers" in one_line_error(capsys, ["report", str(a), "--by", "genus", "--bins",
                                                                "a,b", "--out", o])
    assert "unknown format 'pdf'" in one_line_error(capsys, ["report", str(a), "--format", "pdf", "--out", o])
    wrong = write_recon(tmp_path / "w.parquet", recon_frame(["1"], ["chair"]), kind=b"shapes")
    err = one_line_error(capsys, ["report", str(a), str(wrong), "--out", o])
    assert "w.parquet: not a recon results file" in err


def test_make_report_title_and_layout(tmp_path):
    a = write_recon(tmp_path / "a.parquet", recon_frame(["1", "2"], ["chair", "lamp"]), method="A")
    tables, written = make_report([a], tmp_path / "o", formats_=["md"], layout="stacked", title="Demo")
    assert tables[0].title == "Demo: Reconstruction by category"
    assert "| metric | category | # shapes | A |" in written["md"].read_text()
    with pytest.raises(ValueError, match="--layout must be"):
        make_report([a], tmp_path / "o", layout="tall")


def test_summary_rows_only_give_the_paper_table2_form(two_method_table, tmp_path):
    t = two_method_table.select_rows("summary")
    assert [r.label for r in t.rows] == ["mean (2 of the 10 largest categories)", MEAN_ALL]
    np.testing.assert_array_equal(t.values, two_method_table.values[3:])
    np.testing.assert_array_equal(t.best, two_method_table.best[3:])
    tex = formats.to_latex(t, "stacked")
    assert "\\cmidrule" not in tex and tex.count("\\midrule") == 2  # one block per metric
    items = two_method_table.select_rows("items")
    assert [r.label for r in items.rows] == ["chair", "airplane", "mug"]
    full = formats.to_latex(two_method_table, "stacked")
    assert full.count("\\cmidrule(lr){2-5}") == 2  # before the means, in each metric block
    with pytest.raises(ValueError, match="rows must be all, summary or items"):
        two_method_table.select_rows("some")


def test_bad_dataset_path_fails_before_writing(tmp_path, capsys):
    a = write_recon(tmp_path / "a.parquet", recon_frame(["1"], ["chair"]))
    (tmp_path / "notds").mkdir()
    out = tmp_path / "o"
    err = one_line_error(capsys, ["report", str(a), "--dataset", str(tmp_path / "notds"), "--out", str(out)])
    assert "notds" in err and not out.exists()
