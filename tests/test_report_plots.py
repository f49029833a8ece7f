"""Report plots read honestly: bars from zero or dots with the axis range stated, genus small
multiples in a grid with one legend, user strings as plain text (never mathtext)."""
from __future__ import annotations

import numpy as np
import pytest
from matplotlib.patches import Rectangle

from gem3d_bench.reports import plots
from gem3d_bench.reports.tables import MEAN_ALL, MetricSpec, Row, Table


def _table(values: np.ndarray, metrics: list[str], by: str = "category", methods=None, paper=()) -> Table:
    R, K, M = values.shape
    if by == "genus":
        rows = [Row("all", "all", 10)] + [Row(f"genus ≥ {b}", "item", 5) for b in range(R - 1)]
    else:
        rows = [Row(f"cat{r}", "item", 3) for r in range(R - 1)] + [Row(MEAN_ALL, "summary", 9)]
    methods = methods or [f"m{m}" for m in range(M)]
    return Table("T", by, by, "#", list(methods), [MetricSpec.of(c) for c in metrics], rows, values,
                 np.full((R, K), 3, np.int64), paper_methods=list(paper))


def test_use_dots_only_for_small_relative_spread():
    assert plots.use_dots([1.30, 1.40, 1.45])  # CD by category: 10 % spread
    assert plots.use_dots([93.0, 97.5])
    assert not plots.use_dots([0.5, 1.4])
    assert not plots.use_dots([-1.0, -1.1])  # signed values: bars
    assert not plots.use_dots([np.nan, 1.0])  # one value: nothing to compare


def _bars(ax) -> list[Rectangle]:
    return [p for p in ax.patches if isinstance(p, Rectangle) and p.get_width() < 1]


def test_bars_start_at_zero_and_missing_values_draw_nothing():
    v = np.array([[[0.010, 0.004]], [[0.020, np.nan]], [[0.015, 0.004]]])  # (R=3, K=1, M=2), ×10² display
    fig, note = plots.category_figure(_table(v, ["chamfer_3ds2vs"]), 0)
    ax = fig.axes[0]
    assert ax.get_ylim()[0] == 0.0 and note == "bars start at zero"
    bars = _bars(ax)
    assert len(bars) == 5  # 6 cells, one NaN: no zero-height bar for it
    assert sorted(round(b.get_height(), 6) for b in bars) == [0.4, 0.4, 1.0, 1.5, 2.0]


def test_small_differences_get_a_dot_plot_with_the_range_stated():
    v = np.array([[[0.0135, 0.0140]], [[0.0150, 0.0148]], [[0.0142, 0.0144]]])
    fig, note = plots.category_figure(_table(v, ["chamfer_3ds2vs"]), 0)
    ax = fig.axes[0]
    lo, hi = ax.get_ylim()
    assert _bars(ax) == [] and lo > 1.0 and hi < 1.7
    assert note.startswith("dot plot: the axis spans") and f"{lo:.3g} to {hi:.3g}" in note and "not from zero" in note
    caps = [c for c, _ in plots.table_plots(_table(v, ["chamfer_3ds2vs"]))]
    assert "not from zero" in caps[0]


def test_paper_columns_are_hollow():
    v = np.array([[[0.0135, 0.0140]], [[0.0150, 0.0148]], [[0.0142, 0.0144]]])
    t = _table(v, ["chamfer_3ds2vs"], methods=["Mine", "GEM3D (paper)"], paper=["GEM3D (paper)"])
    fig, _ = plots.category_figure(t, 0)
    lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines() if not ln.get_label().startswith("_")}
    assert lines["GEM3D (paper)"].get_markerfacecolor() == "white"
    assert lines["Mine"].get_markerfacecolor() != "white"


def test_genus_small_multiples_grid_and_one_legend():
    metrics = ["chamfer_3ds2vs", "chamfer_onet_l1", "chamfer_pointflow", "fscore", "precision", "recall", "iou",
               "normal_consistency"]
    rng = np.random.default_rng(0)
    t = _table(rng.uniform(0.5, 1.0, (5, 8, 3)) / 100, metrics, by="genus")
    fig = plots.genus_figure(t)
    assert len(fig.axes) == 8
    cols = {round(ax.get_position().x0, 3) for ax in fig.axes}
    rows = {round(ax.get_position().y0, 3) for ax in fig.axes}
    assert len(cols) == 3 and len(rows) == 3  # 3 a row, readable at 1400 px
    assert len(fig.legends) == 1 and all(ax.get_legend() is None for ax in fig.axes)
    assert fig.get_size_inches()[0] <= 13.5
    for n, want in ((1, 1), (2, 2), (4, 2), (3, 3)):
        f = plots.genus_figure(_table(rng.uniform(size=(5, n, 2)), metrics[:n], by="genus"))
        assert len({round(ax.get_position().x0, 3) for ax in f.axes}) == want


@pytest.mark.parametrize("name", ["$\\frac{$", "a_b^c $x$", "50% of $5"])
def test_user_strings_are_plain_text_in_plots(name):
    v = np.array([[[0.01, 0.02]], [[0.015, 0.012]], [[0.02, 0.01]]])
    t = _table(v, ["chamfer_3ds2vs"], methods=[name, "B"])
    t.rows[0].label = name
    png, _ = plots.category_plot(t, 0)  # unescaped, "$\frac{$" would fail in the mathtext parser
    assert png[:4] == b"\x89PNG"
    fig, _ = plots.category_figure(t, 0)
    texts = [tl.get_text() for tl in fig.axes[0].get_xticklabels()] + [
        tx.get_text() for tx in fig.axes[0].get_legend().get_texts()]
    assert texts.count(plots.plain(name)) == 2  # tick label and legend entry
    assert plots.plain("$x$ \\ y\nz") == "\\$x\\$ \\ y z"
