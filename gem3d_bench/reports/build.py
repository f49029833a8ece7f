"""One call from result files to the report files (used by ``gem3d-bench report`` and the demo)."""
from __future__ import annotations

from pathlib import Path

from gem3d_bench.reports import formats
from gem3d_bench.reports.load import load_many, select_metrics
from gem3d_bench.reports.tables import DEFAULT_BINS, Table, build_tables

FORMATS = ("md", "csv", "tex", "html", "json")


def parse_list(text: str | None, what: str) -> list[str] | None:
    """``"a, b,c"`` → ``["a", "b", "c"]``; None/empty → None; empty items are an error."""
    if text is None or not text.strip():
        return None
    items = [s.strip() for s in text.split(",")]
    if any(not s for s in items):
        raise ValueError(f"{what}: empty item in {text!r}")
    return items


def parse_bins(text: str | None) -> tuple[int, ...]:
    items = parse_list(text, "--bins")
    if items is None:
        return DEFAULT_BINS
    try:
        return tuple(int(s) for s in items)
    except ValueError:
        raise ValueError(f"--bins must be integers separated by commas (e.g. 0,5,10,20), got {text!r}") from None


def make_report(files: list[str | Path], out: str | Path, *, names: list[str] | None = None,
                by: list[str] = ("category",), bins: tuple[int, ...] = DEFAULT_BINS, bin_mode: str = "cumulative",
                genus_column: str = "source_genus", metrics: list[str] | None = None,
                formats_: list[str] = FORMATS, layout: str | None = None, dataset=None, gallery: int = 6,
                title: str | None = None, rows: str = "all",
                published: str | None = None) -> tuple[list[Table], dict[str, Path]]:
    """Load, align, build the tables and write every requested format into ``out``.

    rows : ``all``, ``summary`` (only the means: the paper's Tables 1-2) or ``items``
    published : e.g. ``gem3d`` — add the paper's values as "(paper)" columns where metric,
        convention and frame match (:func:`gem3d_bench.reports.published.add_published`)
    Returns the tables and ``{format: path}`` (csv/tex: the first table's file; one file per table).
    """
    bad = [f for f in formats_ if f not in FORMATS]
    if bad:
        raise ValueError(f"--format: unknown format {bad[0]!r} (choose from {', '.join(FORMATS)})")
    if layout not in (None, "auto", *formats.LAYOUTS):
        raise ValueError(f"--layout must be auto, wide or stacked, got {layout!r}")
    layout = None if layout == "auto" else layout
    if published is not None:
        from gem3d_bench.reports.published import load_published

        load_published(published)  # an unknown source fails before anything is read or written
    by = list(dict.fromkeys(by))
    if dataset is not None and "html" in formats_ and gallery > 0:
        from gem3d_bench.reports.html import open_gallery_dataset

        dataset = open_gallery_dataset(dataset)  # a bad path fails before anything is written
    results = load_many(list(files), names)
    chosen, notes = select_metrics(results, metrics)
    tables = build_tables(results, chosen, by, bins=bins, bin_mode=bin_mode, genus_column=genus_column,
                          extra_notes=notes)
    tables = [t.select_rows(rows) for t in tables]
    if published is not None:
        from gem3d_bench.reports.published import add_published

        tables = [add_published(t, results, published) for t in tables]
    if title:
        for t in tables:
            t.title = f"{title}: {t.title}"
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    inputs = [{"path": str(r.path), "method": r.method, "kind": r.kind, "meta": r.meta} for r in results]
    if published is not None:
        inputs.append({"published": published})
    if "md" in formats_:
        p = out / "report.md"
        p.write_text("\n".join(formats.to_markdown(t, layout) for t in tables))
        written["md"] = p
    for fmt, fn in (("csv", formats.to_csv), ("tex", lambda t: formats.to_latex(t, layout))):
        if fmt in formats_:
            for i, t in enumerate(tables):
                p = out / f"{t.by}.{fmt}"
                p.write_text(fn(t))
                if i == 0:
                    written[fmt] = p
    if "json" in formats_:
        p = out / "report.json"
        p.write_text(formats.to_json(tables, inputs))
        written["json"] = p
    if "html" in formats_:
        from gem3d_bench.reports.html import to_html

        p = out / "report.html"
        p.write_text(to_html(tables, results, dataset=dataset, gallery=gallery, layout=layout,
                             genus_column=genus_column))
        written["html"] = p
    return tables, written
