"""Issue 11 item 13: user names in report cells and plot labels stay plain text."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

from gem3d_bench.reports.formats import md_escape  # noqa: E402
from gem3d_bench.reports.plots import plain  # noqa: E402


def test_markdown_cells_escape_html_pipes_and_newlines():
    cell = md_escape("<img src=x onerror=alert(1)>|a\nb")
    assert "\n" not in cell and "\\<img" in cell and "<" not in cell.replace("\\<", "") and "\\|" in cell
    row = f"| {cell} | 1 |"
    # unescaped pipes are exactly the three borders: the row keeps its two cells
    assert sum(1 for i, c in enumerate(row) if c == "|" and (i == 0 or row[i - 1] != "\\")) == 3


def test_plot_labels_never_start_mathtext():
    import matplotlib.pyplot as plt

    label = plain("$\\frac{a}{$ Mugs\nx")
    fig, ax = plt.subplots()
    ax.set_title(label)
    ax.bar([label, plain("mugs")], [1, 2])
    fig.canvas.draw()  # a mathtext parse error would raise here
    assert ax.get_title() == "\\$\\frac{a}{\\$ Mugs x" and [t.get_text() for t in ax.get_xticklabels()][1] == "mugs"
    plt.close(fig)
