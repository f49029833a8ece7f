"""The paper's published numbers (package data) and ``report --published``.

The CSV is checked against the paper's LaTeX: every number printed in the cells of Tables 1-3 and
of the supplement's metric tables is in the CSV exactly once per cell (with its bold flag), and
nothing else is. Matching is checked on small synthetic runs: values appear only where metric,
convention and frame match, with a note otherwise, and never take part in the bold.
"""
from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gem3d_bench.cli import main
from gem3d_bench.reports import formats
from gem3d_bench.reports.build import make_report
from gem3d_bench.reports.published import PAPER_SUFFIX, load_published
from test_report_paper_table3 import CD, COUNTS, F1, PAPER

CSV = Path(__file__).resolve().parents[1] / "gem3d_bench" / "reports" / "published" / "gem3d.csv"
NUM = re.compile(r"^\d+(\.\d+)?$")


def _all_rows() -> pd.DataFrame:
    return pd.read_csv(CSV, dtype=str, keep_default_na=False)


def _tex_cells(tex: str, label: str) -> Counter:
    """(number text, bold) of every numeric cell in the tabular before ``label`` (headers and the
    '# latents' line are not cells of values)."""
    i = tex.index("\\label{" + label)
    s = tex.rfind("\\begin{tabular}", 0, i)
    block = tex[s:tex.index("\\end{tabular}", s)]
    out = Counter()
    for line in block.replace("\n\\\\", "\\\\").splitlines():
        if "&" not in line or "latents" in line:
            continue
        for cell in line.split("\\\\")[0].split("&"):
            bold = "\\textbf" in cell
            text = re.sub(r"\\textbf\{\s*([^}]*?)\s*\}", r"\1", cell).strip()
            if NUM.match(text):
                out[(text, bold)] += 1
    return out


def test_csv_holds_every_number_of_the_paper_tables():
    if not PAPER.exists():
        pytest.skip(f"paper source not found at {PAPER}")
    tex = PAPER.read_text()
    df = _all_rows()
    labels = list(dict.fromkeys(df["table_label"]))
    assert len(labels) == 9  # Tables 1-3, 6 supplement tables (the parameter table has no metric)
    for label in labels:
        sub = df[df["table_label"] == label]
        have = Counter((v, b == "1") for v, b in zip(sub["value"], sub["bold"]))
        if label == "tab:thingi_quant_eval":  # the '# shapes' column: once per printed row
            per_row = sub.drop_duplicates(["metric", "row"])
            have += Counter((n, False) for n in per_row["n_shapes"])
        assert have == _tex_cells(tex, label), label


def test_csv_fields_are_consistent():
    df = _all_rows()
    assert not df.duplicated(["table_label", "metric", "setting", "row", "method"]).any()
    assert set(df["scale"]) <= {"1e2", "1e-2", "1"}
    assert set(df["frame"]) <= {"sym_unit_cube", "unstated"}
    # the original 3DS2VS protocol is unscaled and uses a 128^3 IoU grid; the GEM3D protocol 256^3
    orig = df[df["setting"] == "protocol=3ds2vs"]
    assert set(orig["scale"]) == {"1"} and set(orig["metric"]) == {"chamfer_3ds2vs", "iou@128", "fscore"}
    assert "iou@128" not in set(df.loc[df["setting"] != "protocol=3ds2vs", "metric"])
    assert set(df.loc[df["table_label"] == "tab:generative_eval", "row_kind"]) == {"mean_10"}


def test_table3_rows_equal_the_existing_test_constants():
    pub = load_published("gem3d")
    t3 = pub[pub["table_label"] == "tab:thingi_quant_eval"]
    methods = ["3DILG", "3DS2VS", "GEM3D"]
    for metric, want in (("chamfer_3ds2vs", CD), ("fscore", F1)):
        for b, vals in want.items():
            row = "all" if b == "all" else f"genus ≥ {b}"
            got = t3[(t3["metric"] == metric) & (t3["row"] == row)].set_index("method").loc[methods]
            np.testing.assert_allclose(got["raw"].to_numpy(), np.array(vals) / 100, rtol=1e-12)
            assert set(got["n_shapes"]) == {str(COUNTS[["all", 0, 5, 10, 20].index(b)])}


def test_load_published_settings_and_errors():
    main_rows = load_published("gem3d")
    assert set(main_rows["setting"]) == {"", "latents=2048"}
    low = load_published("gem3d:latents=512")
    assert set(low["setting"]) == {"latents=512"} and len(low) == 90
    # KID is printed at scale 1, FID at 10^-2: raw FID = printed / 1e-2
    fid = main_rows[(main_rows["metric"] == "fid") & (main_rows["row_kind"] == "mean_10")]
    assert fid.set_index("method").loc["GEM3D", "raw"] == pytest.approx(125.0)
    with pytest.raises(ValueError, match=r"unknown source 'gem4d'"):
        load_published("gem4d")
    with pytest.raises(ValueError, match=r"unknown setting 'latents=9' in 'gem3d:latents=9'"):
        load_published("gem3d:latents=9")


# -- matching on synthetic runs -------------------------------------------------------
def _write(path: Path, method: str, df: pd.DataFrame, meta: dict) -> Path:
    t = pa.Table.from_pandas(df, preserve_index=False)
    md = {b"gem3d_bench.kind": b"recon_results", b"gem3d_bench.meta": json.dumps({"method": method, **meta}).encode()}
    pq.write_table(t.replace_schema_metadata(md), path)
    return path


def _thingi(d: Path, meta: dict) -> list[Path]:
    genus = np.array([-1, 0, 3, 6, 12, 25] * 4)
    files = []
    for i, q in enumerate((1.0, 1.3)):
        df = pd.DataFrame({"shape_id": [f"t{j:03d}" for j in range(len(genus))], "dataset": "thingi10k",
                           "category": "thingi10k", "status": "ok", "source_genus": genus,
                           "chamfer_3ds2vs": 0.015 * q + 0.0001 * genus, "fscore": 0.97 - 0.01 * q + 0 * genus})
        files.append(_write(d / f"m{i}.parquet", ["Mine", "Base"][i], df, meta))
    return files


def test_genus_paper_columns_where_frame_matches(tmp_path):
    files = _thingi(tmp_path, {"eval_frame": "sym_unit_cube"})
    tables, _ = make_report(files, tmp_path / "o", by=["genus"], formats_=["md"], published="gem3d")
    t = tables[0]
    assert t.methods == ["Mine", "Base", "3DILG (paper)", "3DS2VS (paper)", "GEM3D (paper)"]
    assert t.paper_methods == t.methods[2:]
    labels = [r.label for r in t.rows]
    g = t.methods.index("GEM3D (paper)")
    for b, vals in CD.items():
        r = labels.index("all" if b == "all" else f"genus ≥ {b}")
        assert t.values[r, 0, g] == pytest.approx(vals[2] / 100)
        assert t.values[r, 1, g] == pytest.approx(F1[b][2] / 100)
    # paper values are better than the run's here but never bold: the best is among Mine/Base
    assert not t.best[:, :, 2:].any() and t.best[:, 0, 0].all()
    assert any("Paper shape counts: all 9997" in n for n in t.notes)
    md = formats.to_markdown(t)
    assert "GEM3D (paper)" in md and "| 1.68 |" in md


@pytest.mark.parametrize("meta, why", [({"eval_frame": "unit_cube"}, "the paper's frame is sym_unit_cube, this "
                                                                       "run's unit_cube"),
                                       ({}, "the run does not record its evaluation frame")])
def test_no_paper_columns_when_frame_differs_or_is_unknown(tmp_path, meta, why):
    files = _thingi(tmp_path, meta)
    tables, _ = make_report(files, tmp_path / "o", by=["genus"], formats_=["md"], published="gem3d")
    t = tables[0]
    assert t.methods == ["Mine", "Base"] and t.paper_methods == []
    assert sum(why in n for n in t.notes) == 2  # CD and F1 each say why


def _shapenet(d: Path, cats: list[str], metrics: dict, meta: dict) -> list[Path]:
    files = []
    for i in range(2):
        ids = [f"{c}{j}" for c in cats for j in range(3)]
        df = pd.DataFrame({"shape_id": ids, "dataset": "shapenet", "category": [c for c in cats for _ in range(3)],
                           "status": "ok", **{m: v * (1 + 0.1 * i) for m, v in metrics.items()}})
        files.append(_write(d / f"s{i}.parquet", f"M{i}", df, meta))
    return files


def test_category_rows_and_means_match_only_their_paper_rows(tmp_path):
    files = _shapenet(tmp_path, ["table", "car", "mug"], {"chamfer_3ds2vs": 0.01, "iou": 0.95},
                      {"eval_frame": "sym_unit_cube"})
    t = make_report(files, tmp_path / "o", formats_=["md"], published="gem3d")[0][0]
    labels = [r.label for r in t.rows]
    g = t.methods.index("GEM3D (paper)")
    assert t.values[labels.index("table"), 0, g] == pytest.approx(0.0099)  # supplement, 2048 latents
    assert t.values[labels.index("car"), 1, g] == pytest.approx(0.957)
    assert np.isnan(t.values[labels.index("mug"), :, g]).all()  # not a paper category
    # "mean (2 of the 10 largest)" is not the paper's 10-category mean; "mean (all)" is, with a note
    assert np.isnan(t.values[labels.index("mean (2 of the 10 largest categories)"), :, g]).all()
    assert t.values[labels.index("mean (all categories)"), 0, g] == pytest.approx(0.0138)
    assert any("over all 55 ShapeNet categories; this run's over 3" in n for n in t.notes)
    # the 3DS2VS-protocol table only on request: its IoU is at 128^3, so column iou does not match
    t2 = make_report(files, tmp_path / "o2", formats_=["md"], published="gem3d:protocol=3ds2vs")[0][0]
    assert "GEM3D (paper)" in t2.methods and "OccNet (paper)" in t2.methods
    g2 = t2.methods.index("GEM3D (paper)")
    assert t2.values[[r.label for r in t2.rows].index("table"), 0, g2] == pytest.approx(0.014)
    assert np.isnan(t2.values[:, 1, g2]).all()
    assert any(n.startswith("IoU ×10²: no published value") for n in t2.notes)


def _gen(d: Path, name: str, features) -> Path:
    doc = {"kind": "gen_results", "schema_version": 1, "method": name,
           "conventions": {"chamfer": "3ds2vs", "frame": "unit_cube"},
           "categories": {c: {"synset": None, "metrics": {"mmd_cd": 0.09, "fid": 130.0},
                              "counts": {"samples": 30, "references": 10}} for c in ("chair", "lamp")}}
    if features:
        doc["features"] = {"name": features, "version": "1"}
    p = d / f"{name}.json"
    p.write_text(json.dumps(doc))
    return p


def test_gen_tables_need_pointbert_features_for_fid(tmp_path):
    files = [_gen(tmp_path, "A", "pointbert-768"), _gen(tmp_path, "B", "pointbert-768")]
    t = make_report(files, tmp_path / "o", formats_=["md"], published="gem3d")[0][0]
    labels = [r.label for r in t.rows]
    g = t.methods.index("GEM3D (paper)")
    assert t.values[labels.index("chair"), 1, g] == pytest.approx(79.0)  # FID 0.79 ×10^-2
    assert t.values[labels.index("lamp"), 0, g] == pytest.approx(0.1532)  # MMD-CD 15.32 ×10^2
    assert any("does not state its distance convention" in n for n in t.notes)
    other = [_gen(tmp_path, "C", "pointnet2"), _gen(tmp_path, "D", "pointnet2")]
    t2 = make_report(other, tmp_path / "o2", formats_=["md"], published="gem3d")[0][0]
    assert np.isnan(t2.values[:, 1, t2.methods.index("GEM3D (paper)")]).all()
    assert any("the paper uses PointBert features, this run 'pointnet2'" in n for n in t2.notes)


def test_cli_published_and_open(tmp_path, capsys, monkeypatch):
    files = _thingi(tmp_path, {"eval_frame": "sym_unit_cube"})
    monkeypatch.setenv("GEM3D_NO_BROWSER", "1")
    out = tmp_path / "rep"
    rc = main(["report", *map(str, files), "--by", "genus", "--out", str(out), "--format", "md,html",
               "--published", "gem3d", "--open", "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert (out / "report.html").resolve().as_uri() in text.splitlines()
    assert "GEM3D (paper)" in (out / "report.md").read_text()
    rc = main(["report", *map(str, files), "--by", "genus", "--out", str(tmp_path / "x"), "--published", "paper"])
    captured = capsys.readouterr()
    assert rc != 0 and "unknown source 'paper'" in captured.err
    assert not (tmp_path / "x").exists()  # refused before anything is written
    rc = main(["report", *map(str, files), "--by", "genus", "--out", str(tmp_path / "y"), "--format", "md",
               "--open", "--quiet"])
    assert rc != 0 and "--open needs the html format" in capsys.readouterr().err
