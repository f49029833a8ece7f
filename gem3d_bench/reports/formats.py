"""Render :class:`~gem3d_bench.reports.tables.Table` as Markdown, CSV, LaTeX (booktabs) and JSON.

Two layouts, as in the GEM3D paper:

* ``wide`` — one row per category, one column per metric × method (supplement tables);
* ``stacked`` — one block of rows per metric, one column per method, with the row's shape count
  (Table 3: "CD ↓ / all, genus ≥ 0, …").

Best cells are bold in every format except CSV, which holds raw (unscaled, unrounded) numbers.
"""
from __future__ import annotations

import csv
import io
import json
import math
import re

from gem3d_bench.reports.tables import Table

LAYOUTS = ("wide", "stacked")


def _layout(table: Table, layout: str | None) -> str:
    lay = layout or table.layout
    if lay not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {lay!r}")
    return lay


def metric_header(table: Table, k: int) -> str:
    spec = table.metrics[k]
    return f"{spec.label} {spec.info.arrow}"


# -- Markdown ------------------------------------------------------------------------
_MD_SPECIAL = set("\\`*_[]<>|$~")


def md_escape(s: object) -> str:
    """A user string as literal Markdown table text: line breaks become spaces and the characters
    that start emphasis, code, links, HTML, math or a cell border get a backslash (CommonMark)."""
    text = " ".join(str(s).splitlines())
    return "".join("\\" + c if c in _MD_SPECIAL else c for c in text)


_md_escape = md_escape


def _md_cell(table: Table, r: int, k: int, m: int) -> str:
    t = table.text(r, k, m)
    t = f"**{t}**" if table.is_best(r, k, m) else t
    h = table.ci_text(r, k, m)
    return f"{t} ± {h}" if h else t


def _md_label(table: Table, r: int) -> str:
    row = table.rows[r]
    return f"*{_md_escape(row.label)}*" if row.kind == "summary" else _md_escape(row.label)


def _count(n) -> str:
    return "" if n is None else str(int(n))


def to_markdown(table: Table, layout: str | None = None, *, heading_level: int = 3) -> str:
    """A GitHub-flavoured Markdown table with the title as a heading and the notes below."""
    lay = _layout(table, layout)
    lines = [f"{'#' * heading_level} {md_escape(table.title)}", ""]
    if lay == "wide":
        head = [table.row_header, table.count_header] + [
            f"{metric_header(table, k)} · {meth}" for k in range(len(table.metrics)) for meth in table.methods]
        lines.append("| " + " | ".join(_md_escape(h) for h in head) + " |")
        lines.append("|" + "|".join([":--", "--:"] + ["--:"] * (len(head) - 2)) + "|")
        for r in range(len(table.rows)):
            cells = [_md_label(table, r), _count(table.rows[r].n)] + [
                _md_cell(table, r, k, m) for k in range(len(table.metrics)) for m in range(len(table.methods))]
            lines.append("| " + " | ".join(cells) + " |")
    else:
        head = ["metric", table.row_header, table.count_header] + list(table.methods)
        lines.append("| " + " | ".join(_md_escape(h) for h in head) + " |")
        lines.append("|" + "|".join([":--", ":--", "--:"] + ["--:"] * len(table.methods)) + "|")
        for k in range(len(table.metrics)):
            for r in range(len(table.rows)):
                first = _md_escape(metric_header(table, k)) if r == 0 else ""
                cells = [first, _md_label(table, r), _count(table.counts[r, k])] + [
                    _md_cell(table, r, k, m) for m in range(len(table.methods))]
                lines.append("| " + " | ".join(cells) + " |")
    if table.notes:
        lines.append("")
        lines += [f"- {md_escape(n)}" for n in table.notes]
    return "\n".join(lines) + "\n"


# -- CSV -----------------------------------------------------------------------------
def _raw(v: float) -> str:
    return repr(float(v)) if math.isfinite(float(v)) else ""


def to_csv(table: Table) -> str:
    """Raw numbers (unscaled means, full precision; empty = not available), one row per table row,
    columns ``row, kind, count`` then ``<metric>[<method>]`` and ``<metric>[shapes]``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = ["row", "kind", "count"]
    for spec in table.metrics:
        head += [f"{spec.column}[{meth}]" for meth in table.methods] + [f"{spec.column}[shapes]"]
    w.writerow(head)
    for r, row in enumerate(table.rows):
        line = [row.label, row.kind, _count(row.n)]
        for k in range(len(table.metrics)):
            line += [_raw(table.values[r, k, m]) for m in range(len(table.methods))] + [str(int(table.counts[r, k]))]
        w.writerow(line)
    return buf.getvalue()


# -- LaTeX ---------------------------------------------------------------------------
_SUP = str.maketrans("⁰¹²³⁴⁵⁶⁷⁸⁹⁻", "0123456789-")
_TEX_CHARS = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
              "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
              "≥": r"$\geq$", "≤": r"$\leq$", "–": "--", "—": "---", "×": r"$\times$", "·": r"$\cdot$",
              "↓": r"$\downarrow$", "↑": r"$\uparrow$", "²": r"$^{2}$", "³": r"$^{3}$",
              "<": r"\textless{}", ">": r"\textgreater{}", "|": r"\textbar{}", "\n": " ", "\r": " "}


def tex_escape(s: str) -> str:
    """Escape LaTeX specials and map the Unicode signs used in labels to math mode."""
    return "".join(_TEX_CHARS.get(c, c) for c in s)


def tex_metric_label(table: Table, k: int) -> str:
    """``CD (3DS2VS) ×10²`` → ``CD (3DS2VS) ($\\times 10^{2}$) ($\\downarrow$)`` (paper style)."""
    spec = table.metrics[k]
    label = spec.label
    parts, pos = [], 0
    for mt in re.finditer(r"×\s*10([⁰¹²³⁴⁵⁶⁷⁸⁹⁻]+)", label):
        parts.append(tex_escape(label[pos:mt.start()]))
        parts.append(f"($\\times 10^{{{mt.group(1).translate(_SUP)}}}$)")
        pos = mt.end()
    parts.append(tex_escape(label[pos:]))
    text = "".join(parts).replace(r" \%", r" (\%)")
    return f"{text} ({tex_escape(spec.info.arrow)})"


def _tex_cell(table: Table, r: int, k: int, m: int) -> str:
    t = table.text(r, k, m)
    t = "--" if t == "–" else t
    t = f"\\textbf{{{t}}}" if table.is_best(r, k, m) else t
    h = table.ci_text(r, k, m)
    return f"{t}$\\pm${h}" if h else t


def to_latex(table: Table, layout: str | None = None) -> str:
    """A booktabs ``tabular`` fragment (needs ``\\usepackage{booktabs}``), best cells in ``\\textbf``."""
    lay = _layout(table, layout)
    K, M = len(table.metrics), len(table.methods)
    # comment lines: a newline in a title or note would end the comment and leak into the table
    out = [f"% {' '.join(table.title.splitlines())} (gem3d-bench report)"] + [
        f"% {' '.join(n.splitlines())}" for n in table.notes]
    if lay == "wide":
        out.append("\\begin{tabular}{lr" + "".join("|" + "c" * M if k else "c" * M for k in range(K)) + "}")
        out.append("\\toprule")
        groups = " & ".join(f"\\multicolumn{{{M}}}{{c}}{{{tex_metric_label(table, k)}}}" for k in range(K))
        out.append(f" &  & {groups} \\\\")
        out.append(" ".join(f"\\cmidrule(lr){{{3 + k * M}-{2 + (k + 1) * M}}}" for k in range(K)))
        heads = " & ".join(tex_escape(m) for _ in range(K) for m in table.methods)
        out.append(f"{tex_escape(table.row_header)} & {tex_escape(table.count_header)} & {heads} \\\\")
        out.append("\\midrule")
        prev = None
        for r, row in enumerate(table.rows):
            if prev is not None and row.kind != prev:
                out.append("\\midrule")
            prev = row.kind
            cells = [_tex_cell(table, r, k, m) for k in range(K) for m in range(M)]
            out.append(" & ".join([tex_escape(row.label), _count(row.n)] + cells) + " \\\\")
    else:
        out.append("\\begin{tabular}{llr" + "c" * M + "}")
        out.append("\\toprule")
        heads = " & ".join(tex_escape(m) for m in table.methods)
        out.append(f"Metric & {tex_escape(table.row_header)} & {tex_escape(table.count_header)} & {heads} \\\\")
        for k in range(K):
            out.append("\\midrule")
            for r, row in enumerate(table.rows):
                if r > 0 and row.kind == "summary" and table.rows[r - 1].kind != "summary":  # as the paper
                    out.append(f"\\cmidrule(lr){{2-{3 + M}}}")
                first = tex_metric_label(table, k) if r == 0 else ""
                cells = [_tex_cell(table, r, k, m) for m in range(M)]
                out.append(" & ".join([first, tex_escape(row.label), _count(table.counts[r, k])] + cells) + " \\\\")
    out.append("\\bottomrule")
    out.append("\\end{tabular}")
    return "\n".join(out) + "\n"


# -- JSON ----------------------------------------------------------------------------
def to_json(tables: list[Table], inputs: list[dict] | None = None) -> str:
    """``{"kind": "report", "schema_version": 1, "tables": [...], "inputs": [...]}``."""
    doc = {"kind": "report", "schema_version": 1, "tables": [t.to_dict() for t in tables],
           "inputs": _finite(inputs or [])}
    return json.dumps(doc, indent=2, ensure_ascii=False, allow_nan=False, default=str) + "\n"


def _finite(x):
    """NaN/inf (possible in input metadata) → None, so the output is strict JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x
