"""One call from result files to the report files (used by ``gem3d-bench report`` and the demo).

The output folder is a :class:`~gem3d_bench.common.runfolder.RunFolder` of kind ``report``: locked while
the report is written, refused when it holds another kind of output (a dataset, a training run) or report
files the toolkit did not write, never one of the inputs. Each file is written atomically
(:func:`gem3d_bench.common.atomic.atomic_file`), all of them renamed into place together once every one is
written: a full disk or a read-only folder stops with one line
(:class:`~gem3d_bench.common.errors.MachineError`) and leaves the previous report as it was, and no temp file.
Re-running a report into its folder replaces it: report files of the earlier run that this one does not
write (another ``--format`` or ``--by``) are removed, other files in the folder are kept.
"""
from __future__ import annotations

import json
import os
from contextlib import ExitStack
from pathlib import Path

from gem3d_bench.common.atomic import atomic_file, dumps_json
from gem3d_bench.common.machine import machine_errors
from gem3d_bench.common.runfolder import RunFolder
from gem3d_bench.reports import formats
from gem3d_bench.reports.load import check_protocols, check_unique_methods, load_many, select_metrics
from gem3d_bench.reports.tables import DEFAULT_BINS, Table, build_tables

FORMATS = ("md", "csv", "tex", "html", "json")
TABLE_BYS = ("category", "genus")  # the tables' ``by``: one csv/tex file each
# every name a report writes into its folder (what a re-run may replace or remove)
OWNED = ("report.md", "report.json", "report.html", *(f"{b}.{f}" for b in TABLE_BYS for f in ("csv", "tex")))


def is_legacy_report(folder: Path) -> bool:
    """A report folder written before run-folder markers (it has a report.json)."""
    return (Path(folder) / "report.json").is_file()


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
                published: str | None = None, mixed_protocols: str = "refuse",
                intervals: bool = True) -> tuple[list[Table], dict[str, Path]]:
    """Load, align, build the tables and write every requested format into ``out``.

    rows : ``all``, ``summary`` (only the means: the paper's Tables 1-2) or ``items``
    published : e.g. ``gem3d`` — add the paper's values as "(paper)" columns where metric,
        convention and frame match (:func:`gem3d_bench.reports.published.add_published`)
    mixed_protocols : ``refuse`` (ValueError when the files were scored under different evaluation
        protocols) or ``mark`` (each column names its protocol; :func:`~gem3d_bench.reports.load.check_protocols`)
    intervals : print ``value ± half-width`` of the 95% bootstrap intervals (False: values only, as a paper's
        table; the JSON keeps the intervals either way)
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
    dataset_path = dataset  # an input: never the output folder
    if dataset is not None and "html" in formats_ and gallery > 0:
        from gem3d_bench.reports.html import open_gallery_dataset

        dataset = open_gallery_dataset(dataset)  # a bad path fails before anything is written
    results = load_many(list(files), names, unique=False)
    proto_notes = check_protocols(results, mixed_protocols)  # "mark" names each column's protocol
    check_unique_methods(results)  # one method under two protocols is two distinct columns
    chosen, notes = select_metrics(results, metrics)
    notes = list(notes) + proto_notes
    tables = build_tables(results, chosen, by, bins=bins, bin_mode=bin_mode, genus_column=genus_column,
                          extra_notes=notes)
    tables = [t.select_rows(rows) for t in tables]
    if published is not None:
        from gem3d_bench.reports.published import add_published

        tables = [add_published(t, results, published) for t in tables]
    if title:
        for t in tables:
            t.title = f"{title}: {t.title}"
    for t in tables:
        t.show_ci = bool(intervals)
        if len(proto_notes) == 1 and proto_notes[0].startswith("Columns were scored under different"):
            t.best[:] = False  # numbers of different protocols are not ranked against each other
    out = Path(out)
    inputs = [{"path": str(r.path), "method": r.method, "kind": r.kind, "meta": r.meta} for r in results]
    if published is not None:
        inputs.append({"published": published})
    read = [*files, *([dataset_path] if isinstance(dataset_path, (str, os.PathLike)) else [])]
    folder = RunFolder(out, "report", command="report", owned=OWNED, inputs=read, legacy=is_legacy_report).open()
    try:
        texts = _render(tables, results, inputs, formats_, layout, dataset, gallery, genus_column)
        folder.verify()  # the lock is still ours: no other report writes here
        written: dict[str, Path] = {}
        with machine_errors(f"writing the report into {out}"), ExitStack() as stack:
            # every file to a temp first, renamed together at the end: a failed write leaves the previous
            # report as it was (and no temp file), never a mix of this run's files and the last one's
            for name, (fmt, doc) in texts.items():
                p = out / name
                tmp = stack.enter_context(atomic_file(p))
                with machine_errors(f"writing the report file {p}"):
                    _write_synced(tmp, dumps_json(doc) if name.endswith(".json") else doc)
                written.setdefault(fmt, p)  # csv/tex: the first table's file
        if texts:  # (no format asked: the tables were only printed, the folder is left as it was)
            with machine_errors(f"removing report files of an earlier run from {out}"):
                # an earlier report here may have had other formats or tables: they would not match these inputs
                folder.clear([n for n in OWNED if n not in texts])
    finally:
        folder.close()
    return tables, written


def _write_synced(path: Path, text: str) -> None:
    with open(path, "wb") as f:
        f.write(text.encode("utf-8"))
        f.flush()
        os.fsync(f.fileno())


def _render(tables, results, inputs, formats_, layout, dataset, gallery, genus_column) -> dict[str, tuple]:
    """``{file name: (format, text or JSON document)}`` of every requested format, in writing order."""
    texts: dict[str, tuple] = {}
    if "md" in formats_:
        texts["report.md"] = ("md", "\n".join(formats.to_markdown(t, layout) for t in tables))
    for fmt, fn in (("csv", formats.to_csv), ("tex", lambda t: formats.to_latex(t, layout))):
        if fmt in formats_:
            for t in tables:
                assert t.by in TABLE_BYS, t.by  # OWNED lists every file a report may write
                texts[f"{t.by}.{fmt}"] = (fmt, fn(t))
    if "json" in formats_:
        # to_json checks the document is strict JSON (no NaN); the file is written in the one JSON format
        texts["report.json"] = ("json", json.loads(formats.to_json(tables, inputs)))
    if "html" in formats_:
        from gem3d_bench.reports.html import to_html

        texts["report.html"] = ("html", to_html(tables, results, dataset=dataset, gallery=gallery, layout=layout,
                                                genus_column=genus_column))
    return texts
