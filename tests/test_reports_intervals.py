"""Reports: bootstrap intervals (± in md/tex, HTML, error bars) and the one-protocol-per-table rule."""
import json

import numpy as np
import pytest

from gem3d_bench.reports import formats
from gem3d_bench.reports.build import make_report
from gem3d_bench.reports.load import check_protocols, load_many
from gem3d_bench.reports.tables import category_table, gen_category_table

from test_reports import recon_frame, write_gen, write_recon


def _recon(tmp_path, name, protocol=None, cd=None):
    ids = [f"{i}" for i in range(8)]
    cats = ["chair"] * 4 + ["airplane"] * 4
    cd = cd if cd is not None else [.010, .012, .014, .016, .020, .024, .028, .032]
    p = write_recon(tmp_path / f"{name}.parquet", recon_frame(ids, cats, cd=cd), method=name)
    if protocol is not None:  # rewrite the metadata with a protocol record
        import pyarrow.parquet as pq

        t = pq.read_table(p)
        meta = {b"gem3d_bench.kind": b"recon_results",
                b"gem3d_bench.meta": json.dumps({"method": name, "protocol": protocol}).encode()}
        pq.write_table(t.replace_schema_metadata(meta), p)
    return p


def test_recon_rows_get_bootstrap_intervals_shown_as_plus_minus(tmp_path):
    t = category_table(load_many([_recon(tmp_path, "A")]), ["chamfer_3ds2vs"])
    r = [row.label for row in t.rows].index("airplane")
    lo, hi = t.ci[r, 0, 0]
    # four shapes 0.020 … 0.032, mean 0.026: the interval lies inside the values' range and holds the mean
    assert 0.020 <= lo < 0.026 < hi <= 0.032
    md = formats.to_markdown(t)
    assert f"| airplane | 4 | 2.60 ± {(hi - lo) / 2 * 100:.2f} |" in md
    assert "± is half the width of the 95% percentile bootstrap interval" in md
    assert "$\\pm$" in formats.to_latex(t)
    summary = [row.kind for row in t.rows].index("summary")
    assert np.isnan(t.ci[summary]).all()  # means over categories: no interval
    d = t.to_dict()["rows"][r]["cells"]["chamfer_3ds2vs"]["methods"]["A"]["ci95"]
    assert d == pytest.approx([lo, hi])


def test_html_cells_and_plots_show_intervals(tmp_path):
    from matplotlib.container import ErrorbarContainer

    from gem3d_bench.reports.html import table_html
    from gem3d_bench.reports.plots import category_figure

    t = category_table(load_many([_recon(tmp_path, "A")]), ["chamfer_3ds2vs"])
    html = table_html(t)
    assert '<span class="ci" title="95% interval [' in html and " ± " in html
    fig, _ = category_figure(t, 0)
    assert any(isinstance(c, ErrorbarContainer) for c in fig.axes[0].containers)


def test_gen_tables_take_the_result_files_intervals(tmp_path):
    p = write_gen(tmp_path / "g.json", "G", {"chair": ("03001627", {"mmd_cd": 0.004, "cov_cd": 0.5}, 10)})
    doc = json.loads(p.read_text())
    doc["categories"]["chair"]["intervals"] = {"mmd_cd_ci95": [0.003, 0.006], "cov_cd_ci95": None}
    p.write_text(json.dumps(doc))
    t = gen_category_table(load_many([p]), ["mmd_cd", "cov_cd"])
    assert t.ci[0, 0, 0].tolist() == [0.003, 0.006] and np.isnan(t.ci[0, 1, 0]).all()
    assert "4.00 ± 1.50" in formats.to_markdown(t)  # MMD-CD ×10³, half-width 0.0015


def test_mixed_protocols_are_refused_or_marked(tmp_path):
    a = _recon(tmp_path, "A", {"name": "gem3d", "overrides": []})
    b = _recon(tmp_path, "B", {"name": "3ds2vs", "overrides": ["points"]})
    with pytest.raises(ValueError, match=r"different evaluation protocols .*A\): gem3d, .*B\): 3ds2vs\+points"):
        make_report([a, b], tmp_path / "r", formats_=["md"])
    tables, _ = make_report([a, b], tmp_path / "r2", formats_=["md"], mixed_protocols="mark")
    assert tables[0].methods == ["A [gem3d]", "B [3ds2vs+points]"]
    assert not tables[0].best.any()  # never bold across protocols
    assert any("different evaluation protocols" in n for n in tables[0].notes)
    same = check_protocols(load_many([a, _recon(tmp_path, "C", {"name": "gem3d", "overrides": []})]))
    assert same == ["Evaluation protocol: gem3d."]
    with pytest.raises(ValueError, match="--mixed-protocols must be refuse or mark, got 'merge'"):
        check_protocols(load_many([a]), "merge")


def test_cli_refusal_is_one_line(tmp_path, capsys):
    from gem3d_bench.cli import main

    a = _recon(tmp_path, "A", {"name": "gem3d", "overrides": []})
    b = _recon(tmp_path, "B")  # written before protocols were recorded
    rc = main(["report", str(a), str(b), "--out", str(tmp_path / "o"), "--format", "md", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "unrecorded" in err and "--mixed-protocols mark" in err


def test_one_method_under_two_protocols_becomes_two_marked_columns(tmp_path):
    a = write_gen(tmp_path / "a.json", "GEM3D", {"chair": ("03001627", {"mmd_cd": 0.004}, 10)})
    b = write_gen(tmp_path / "b.json", "GEM3D", {"chair": ("03001627", {"mmd_cd": 0.016}, 10)})
    for p, name in ((a, "gem3d"), (b, "lion")):
        doc = json.loads(p.read_text())
        doc["protocol"] = {"name": name, "overrides": []}
        p.write_text(json.dumps(doc))
    tables, _ = make_report([a, b], tmp_path / "r", formats_=["md"], mixed_protocols="mark")
    assert tables[0].methods == ["GEM3D [gem3d]", "GEM3D [lion]"]
    with pytest.raises(ValueError, match="method name 'GEM3D' is also the name of"):
        make_report([a, a], tmp_path / "r2", formats_=["md"])
