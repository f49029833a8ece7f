"""The GEM3D paper's Table 3 (Thingi10K CD and F1 by genus bin) through the whole report layer.

Per-shape Parquet files are built for the three methods so that the bin means are exactly the
paper's numbers (constant per disjoint genus interval plus zero-mean noise); the report command
must then reproduce the paper's values, counts and bold cells — ties bold twice, as the paper's
F1 genus ≥ 0 (97.4) — in Markdown and LaTeX.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gem3d_bench.cli import main

PAPER = Path(__file__).resolve().parents[1].parent / "shared" / "paper" / "GEM3D.tex"
METHODS = ["3DILG", "3DS2VS", "Ours"]
BINS = ["all", 0, 5, 10, 20]
COUNTS = [9997, 5608, 1037, 489, 229]
# Table 3 of GEM3D.tex, (metric, bin) -> value per method (display scale ×10²)
CD = {"all": [2.12, 1.74, 1.68], 0: [1.93, 1.62, 1.61], 5: [2.41, 1.96, 1.78], 10: [2.88, 2.30, 1.98],
      20: [3.67, 2.91, 2.32]}
F1 = {"all": [93.6, 96.4, 96.7], 0: [95.3, 97.4, 97.4], 5: [91.1, 94.8, 95.9], 10: [87.5, 92.3, 93.7],
      20: [82.6, 88.0, 90.4]}
BOLD = {("CD", b): {"Ours"} for b in BINS} | {("F1", b): {"Ours"} for b in BINS}
BOLD[("F1", 0)] = {"3DS2VS", "Ours"}


def _parse_paper_table3(tex: str) -> dict:
    """{(metric, bin): [(text, bold), ...]} from the paper's LaTeX."""
    start = tex.index("tab:thingi_quant_eval")
    block = tex[tex.rfind("\\begin{tabular}", 0, start):start]
    out, metric = {}, "CD"
    for line in block.splitlines():
        if "F1" in line:
            metric = "F1"
        if "&" not in line or ("genus" not in line and " all " not in line):
            continue
        cells = [c.strip() for c in line.split("\\\\")[0].split("&")]
        label = next(c for c in cells if "genus" in c or c == "all")
        i = cells.index(label)
        key = "all" if label == "all" else int(re.search(r"\d+", label).group())
        vals = cells[i + 2:i + 5]
        out[(metric, key)] = ([v.replace("\\textbf{", "").replace("}", "").strip() for v in vals],
                              [m for m, v in zip(METHODS, vals) if "textbf" in v], int(cells[i + 1]))
        if "multirow" in line and "CD" in line:
            metric = "F1"  # the CD block's last row carries its multirow label
    return out


def test_constants_match_the_paper_source():
    if not PAPER.exists():
        pytest.skip(f"paper source not found at {PAPER}")
    parsed = _parse_paper_table3(PAPER.read_text())
    assert len(parsed) == 10
    for (metric, b), (vals, bold, n) in parsed.items():
        want = (CD if metric == "CD" else F1)[b]
        assert [float(v) for v in vals] == want, (metric, b)
        assert set(bold) == BOLD[(metric, b)], (metric, b)
        assert n == COUNTS[BINS.index(b)]


def _disjoint_groups():
    """(genus values, group sizes): undefined, [0,5), [5,10), [10,20), [20, 40]."""
    sizes = [COUNTS[0] - COUNTS[1]] + [COUNTS[i] - COUNTS[i + 1] for i in range(1, 4)] + [COUNTS[4]]
    return sizes


def _group_values(table: dict, method_idx: int) -> list[float]:
    """Mean per disjoint group so that cumulative means equal the table's values."""
    means = [table[b][method_idx] for b in BINS]
    sums = [n * m for n, m in zip(COUNTS, means)]
    sizes = _disjoint_groups()
    vals = [(sums[0] - sums[1]) / sizes[0]]
    for i in range(1, 4):
        vals.append((sums[i] - sums[i + 1]) / sizes[i])
    vals.append(means[4])
    return vals


def _write_method(path: Path, method_idx: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    sizes = _disjoint_groups()
    ranges = [None, (0, 4), (5, 9), (10, 19), (20, 40)]
    genus, cd, f1 = [], [], []
    for g, (n, rg) in enumerate(zip(sizes, ranges)):
        genus += [-1] * n if rg is None else list(np.arange(n) % (rg[1] - rg[0] + 1) + rg[0])
        for col, table in ((cd, CD), (f1, F1)):
            base = _group_values(table, method_idx)[g] / 100.0  # display scale ×10²
            noise = rng.normal(0, 1e-4, n)
            col += list(base + noise - noise.mean())  # exact group mean, realistic spread
    n = len(genus)
    ids = [f"{i:05d}" for i in range(n)]
    order = rng.permutation(n)  # row order must not matter
    df = pd.DataFrame({"shape_id": ids, "dataset": "thingi10k", "category": "thingi10k", "synset": None,
                       "split": "test", "genus": np.array(genus, np.int64), "source_genus": np.array(genus, np.int64),
                       "status": "ok", "reason": None, "chamfer_3ds2vs": cd, "fscore": f1}).iloc[order]
    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = {b"gem3d_bench.kind": b"recon_results",
            b"gem3d_bench.meta": json.dumps({"method": METHODS[method_idx]}).encode()}
    pq.write_table(table.replace_schema_metadata(meta), path)


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("table3")
    files = []
    for i, m in enumerate(METHODS):
        p = d / f"{m.lower()}_thingi.parquet"
        _write_method(p, i, seed=i)
        files.append(str(p))
    out = d / "report"
    rc = main(["report", *files, "--by", "genus", "--bins", "0,5,10,20", "--out", str(out),
               "--format", "md,tex,csv,json", "--quiet", "--no-intervals"])  # the paper's table has no ±
    assert rc == 0
    return out


def _check(parsed: dict) -> None:
    assert set(parsed) == {(m, b) for m in ("CD", "F1") for b in BINS}
    for (metric, b), (vals, bold, n) in parsed.items():
        want = (CD if metric == "CD" else F1)[b]
        fmt = "{:.2f}" if metric == "CD" else "{:.1f}"
        assert vals == [fmt.format(v) for v in want], (metric, b, vals)
        assert set(bold) == BOLD[(metric, b)], (metric, b, bold)
        assert n == COUNTS[BINS.index(b)], (metric, b, n)


def _key(label: str):
    label = label.strip().strip("*")
    if label == "all":
        return "all"
    m = re.fullmatch(r"genus (?:≥|\$\\geq\$) (\d+)", label)
    assert m, label
    return int(m.group(1))


def test_markdown_reproduces_table3(report_dir):
    md = (report_dir / "report.md").read_text()
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header[-3:] == METHODS and header[2] == "# shapes"
    parsed, metric = {}, None
    for ln in lines[2:]:
        cells = [c.strip() for c in ln.strip().strip("|").split("|")]
        if cells[0]:
            metric = "CD" if cells[0].startswith("CD") else "F1" if cells[0].startswith("F1") else cells[0]
            assert cells[0].endswith("↓" if metric == "CD" else "↑")
        vals = cells[3:]
        parsed[(metric, _key(cells[1]))] = ([v.strip("*") for v in vals],
                                            [m for m, v in zip(METHODS, vals) if v.startswith("**")],
                                            int(cells[2]))
    _check(parsed)


def test_latex_reproduces_table3(report_dir):
    tex = (report_dir / "genus.tex").read_text()
    body = [ln for ln in tex.splitlines() if not ln.startswith("%")]
    assert body[0].startswith("\\begin{tabular}") and body[-1] == "\\end{tabular}"
    assert "\\toprule" in body and "\\bottomrule" in body
    assert tex.count("{") == tex.count("}")
    parsed, metric = {}, None
    rows = [ln for ln in body if ln.endswith("\\\\")]
    assert rows[0].split("&")[-3:] == [" 3DILG ", " 3DS2VS ", " Ours \\\\"]
    for ln in rows[1:]:
        cells = [c.strip() for c in ln[:-2].split("&")]
        assert len(cells) == 6, ln
        if cells[0]:
            metric = "CD" if cells[0].startswith("CD") else "F1"
            assert ("$\\downarrow$" if metric == "CD" else "$\\uparrow$") in cells[0]
        vals = cells[3:]
        parsed[(metric, _key(cells[1]))] = ([re.sub(r"\\textbf\{(.*)\}", r"\1", v) for v in vals],
                                            [m for m, v in zip(METHODS, vals) if v.startswith("\\textbf{")],
                                            int(cells[2]))
    _check(parsed)


def test_csv_and_json_hold_raw_means(report_dir):
    df = pd.read_csv(report_dir / "genus.csv")
    assert list(df["row"]) == ["all", "genus ≥ 0", "genus ≥ 5", "genus ≥ 10", "genus ≥ 20"]
    assert list(df["count"]) == COUNTS
    for i, m in enumerate(METHODS):
        np.testing.assert_allclose(df[f"chamfer_3ds2vs[{m}]"], [CD[b][i] / 100 for b in BINS], rtol=1e-12)
        np.testing.assert_allclose(df[f"fscore[{m}]"], [F1[b][i] / 100 for b in BINS], rtol=1e-12)
    doc = json.loads((report_dir / "report.json").read_text())
    t = doc["tables"][0]
    cell = t["rows"][1]["cells"]["fscore"]["methods"]
    assert [cell[m]["best"] for m in METHODS] == [False, True, True]
    assert t["rows"][0]["count"] == 9997
