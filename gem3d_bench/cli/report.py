"""``gem3d-bench report``: per-category or genus-binned tables comparing methods.

    gem3d-bench report ours.parquet 3ds2vs.parquet --names Ours,3DS2VS --by category \\
        --out reports/recon --format md,csv,tex,html
    gem3d-bench report a_thingi.parquet b_thingi.parquet --by genus --bins 0,5,10,20 --out reports/thingi

``--out`` is a run folder of kind ``report`` (:class:`gem3d_bench.common.runfolder.RunFolder`, opened by
:func:`gem3d_bench.reports.build.make_report`); every file is written atomically, a full disk or a read-only
folder is one line (exit 2).
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("report")
    def report(
        files: List[Path] = typer.Argument(..., help="results files of one kind, one per method: "
                                                     "'score recon' Parquet/CSV or 'score gen' JSON"),
        out: Path = typer.Option(..., "--out", help="folder for the report files (a report folder: locked while "
                                                    "written, re-run into it to update; never a dataset's or "
                                                    "another command's folder)"),
        names: Optional[str] = typer.Option(None, "--names", help="method names, comma separated, in file order "
                                                                 "(default: each file's method)"),
        by: str = typer.Option("category", "--by", help="category, genus, or both: category,genus"),
        bins: Optional[str] = typer.Option(None, "--bins", help="genus thresholds (default 0,5,10,20)"),
        bin_mode: str = typer.Option("cumulative", "--bin-mode",
                                     help="cumulative ('genus ≥ k', the paper's) or interval ('genus a–b')"),
        genus_column: str = typer.Option("source_genus", "--genus-column",
                                         help="source_genus (dataset metadata, the paper's proxy) or genus "
                                              "(of the processed mesh)"),
        metrics: Optional[str] = typer.Option(None, "--metrics", help="metric columns, comma separated "
                                                                     "(default: those in every file)"),
        dataset: Optional[Path] = typer.Option(None, "--dataset", help="preprocessed dataset for the HTML gallery"),
        fmt: str = typer.Option("md,csv,tex,html,json", "--format", help="any of md,csv,tex,html,json"),
        layout: str = typer.Option("auto", "--layout", help="auto (category: wide, genus: stacked), wide, stacked"),
        rows: str = typer.Option("all", "--rows", help="all, summary (only the means over categories, as the "
                                                      "paper's Tables 1-2) or items"),
        gallery: int = typer.Option(6, "--gallery", help="shapes in the HTML gallery (0: none)"),
        title: Optional[str] = typer.Option(None, "--title", help="prefix of the table titles"),
        quiet: bool = typer.Option(False, "--quiet", help="do not print the Markdown tables"),
        published: Optional[str] = typer.Option(None, "--published",
                                                help="add a paper's published values as '(paper)' columns where "
                                                     "metric, convention and frame match: gem3d (main tables), "
                                                     "gem3d:latents=512, gem3d:protocol=3ds2vs, gem3d:ablation"),
        mixed_protocols: str = typer.Option("refuse", "--mixed-protocols",
                                            help="refuse (default) results scored under different evaluation "
                                                 "protocols in one table, or mark: each column names its protocol"),
        intervals: bool = typer.Option(True, "--intervals/--no-intervals",
                                       help="print 'value ± half-width' of the 95% bootstrap intervals (default) "
                                            "or the values only, as a paper's table"),
        open_: bool = typer.Option(False, "--open", help="print the HTML report's file:// URL and open it in a "
                                                         "browser where one exists"),
        attribution: bool = typer.Option(False, "--attribution",
                                         help="also print the attribution list (title, author, source, licence) "
                                              "of the shapes shown; needs --dataset"),
    ) -> None:
        """Build tables comparing methods (best per row in bold) in Markdown, CSV, LaTeX, HTML and JSON."""
        from gem3d_bench.errors import UserError
        from gem3d_bench.reports import formats
        from gem3d_bench.reports.build import make_report, parse_bins, parse_list

        by_list = parse_list(by, "--by") or ["category"]
        for b in by_list:
            if b not in ("category", "genus"):
                raise UserError(f"--by must be category or genus (or category,genus), got {b!r}")
        if gallery < 0:
            raise UserError(f"--gallery must be >= 0, got {gallery}")
        if dataset is not None and not dataset.exists():
            raise UserError(f"--dataset {dataset}: not found")
        if attribution and dataset is None:
            raise UserError("--attribution needs --dataset (the preprocessed dataset holds the licences)")
        try:  # the report layer raises ValueError only for the user's mistakes (invariants assert)
            tables, written = make_report(
                files, out, names=parse_list(names, "--names"), by=by_list, bins=parse_bins(bins),
                bin_mode=bin_mode, genus_column=genus_column, metrics=parse_list(metrics, "--metrics"),
                formats_=parse_list(fmt, "--format") or [], layout=layout, dataset=dataset, gallery=gallery,
                title=title, rows=rows, published=published, mixed_protocols=mixed_protocols,
                intervals=intervals)
        except UserError:
            raise
        except ValueError as e:
            raise UserError(str(e)) from None
        if not quiet:
            for t in tables:
                typer.echo(formats.to_markdown(t, None if layout == "auto" else layout))
        for f, p in written.items():
            typer.echo(f"wrote {f}: {p}")
        if attribution:
            from gem3d_bench.reports.attribution import attribution_for_report

            try:
                typer.echo(attribution_for_report(files, dataset))
            except ValueError as e:
                raise UserError(str(e)) from None
        if open_:
            if "html" not in written:
                raise UserError("--open needs the html format (add html to --format)")
            from gem3d_bench.reports.browser import open_in_browser

            url, opened = open_in_browser(written["html"])
            typer.echo(url)
            if not opened:
                typer.echo("(no browser found to open it; open the URL above)", err=True)
