"""One self-contained HTML report: tables (best bold), matplotlib plots and a shape gallery.

Everything is inline — CSS in a ``<style>`` element, images as ``data:image/png;base64`` — so
the file can be mailed, attached to a PR or opened offline; it references nothing outside itself.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html as _html
import json
from pathlib import Path

import numpy as np
import pandas as pd

from gem3d_bench.reports import plots, viewer
from gem3d_bench.reports.formats import metric_header
from gem3d_bench.reports.load import GenResults, ReconResults
from gem3d_bench.reports.tables import Table, align_recon, canonical_category

GALLERY_COLUMNS = ("mesh_vertices", "mesh_faces", "surface_points", "medial_points")
_CSS = """
:root { --fg:#1d2330; --muted:#5f6b7a; --line:#d9dee5; --head:#f3f5f8; --best:#e6f2e6; --acc:#2b5fad; }
* { box-sizing: border-box; }
body { font: 14px/1.45 -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif; color: var(--fg);
       margin: 0; background: #fafbfc; }
main { max-width: 1320px; margin: 0 auto; padding: 24px 32px 48px; }
h1 { font-size: 24px; margin: 0 0 4px; } h2 { font-size: 19px; margin: 36px 0 10px; border-bottom: 1px solid
var(--line); padding-bottom: 4px; } h3 { font-size: 15px; margin: 20px 0 8px; color: var(--muted); }
.sub { color: var(--muted); margin: 0 0 16px; }
nav a { color: var(--acc); margin-right: 14px; text-decoration: none; } nav a:hover { text-decoration: underline; }
.scroll { display: block; width: fit-content; max-width: 100%; overflow-x: auto; background: #fff;
          border: 1px solid var(--line); border-radius: 6px; }
table.results .stick { position: sticky; left: 0; z-index: 1; background: #fff; box-shadow: 1px 0 0 var(--line); }
table.results thead th.stick { background: var(--head); z-index: 2; }
table.results tr.summary td.stick { background: #f7f8fa; }
table.results th.paper, table.results td.paper { color: #4a5566; background: #f6f3ea; }
table.results { border-collapse: collapse; font-variant-numeric: tabular-nums; white-space: nowrap; width: auto; }
table.results th, table.results td { padding: 5px 11px; border-bottom: 1px solid var(--line); }
table.results thead th { background: var(--head); font-weight: 600; text-align: center;
                         border-bottom: 2px solid #b9c1cc; }
table.results thead th.grp { border-left: 1px solid var(--line); }
table.results td.num { text-align: right; } table.results td.lab { text-align: left; font-weight: 500; }
table.results td.cnt { text-align: right; color: var(--muted); }
table.results td.first { border-left: 1px solid var(--line); }
table.results td.best { background: var(--best); font-weight: 700; }
table.results span.ci { color: #5b6472; font-weight: 400; font-size: 0.85em; white-space: nowrap; }
table.results tr.summary td { background: #f7f8fa; font-style: italic; }
table.results tr.summary td.best { background: var(--best); }
table.results tr.summary.top td { border-top: 2px solid #b9c1cc; }
table.results tr.block td { border-top: 2px solid #b9c1cc; }
table.results td.metric { font-weight: 600; vertical-align: top; background: #fff; }
ul.notes { color: var(--muted); font-size: 12.5px; margin: 8px 0 0; padding-left: 18px; }
.plots { display: flex; flex-wrap: wrap; gap: 14px; margin-top: 14px; }
.plots figure { max-width: 100%; }
figure { margin: 0; background: #fff; border: 1px solid var(--line); border-radius: 6px; padding: 8px; }
figure img { display: block; max-width: 100%; height: auto; }
figcaption { color: var(--muted); font-size: 12px; margin-top: 4px; }
.gallery { display: grid; grid-template-columns: repeat(auto-fill, minmax(380px, 1fr)); gap: 14px; }
.gallery figcaption b { color: var(--fg); }
.gallery figure img { margin: 0 auto; }
table.inputs { border-collapse: collapse; font-size: 12.5px; background: #fff; }
table.inputs td, table.inputs th { border: 1px solid var(--line); padding: 4px 8px; text-align: left;
                                   vertical-align: top; }
table.inputs code { font-size: 11.5px; word-break: break-all; }
table.inputs { max-width: 100%; } details pre { white-space: pre-wrap; word-break: break-all; max-height: 320px;
overflow: auto; font-size: 11.5px; background: #f7f8fa; padding: 6px; margin: 4px 0 0; }
footer { color: var(--muted); font-size: 12px; margin-top: 40px; }
"""


def _e(s: object) -> str:
    return _html.escape(str(s), quote=True)


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'


def _cell(table: Table, r: int, k: int, m: int, first: bool) -> str:
    cls = (["num"] + (["first"] if first else []) + (["best"] if table.is_best(r, k, m) else [])
           + (["paper"] if table.methods[m] in table.paper_methods else []))
    h = table.ci_text(r, k, m)
    lo, hi = table.ci[r, k, m] * table.metrics[k].scale
    ci = (f'<span class="ci" title="95% interval [{lo:.{table.decimals[k]}f}, {hi:.{table.decimals[k]}f}]">'
          f' ± {_e(h)}</span>') if h else ""
    return f'<td class="{" ".join(cls)}">{_e(table.text(r, k, m))}{ci}</td>'


def _th_cls(table: Table, m: int) -> str:
    return " ".join((["grp"] if m == 0 else []) + (["paper"] if table.methods[m] in table.paper_methods else []))


def table_html(table: Table, layout: str | None = None) -> str:
    """The table as an HTML ``<table>`` with grouped headers; best cells bold (class ``best``)."""
    lay = layout or table.layout
    K, M = len(table.metrics), len(table.methods)
    out = ['<div class="scroll"><table class="results">', "<thead>"]
    if lay == "wide":
        out.append(f'<tr><th class="stick" rowspan="2">{_e(table.row_header)}</th><th rowspan="2">{_e(table.count_header)}</th>'
                   + "".join(f'<th class="grp" colspan="{M}">{_e(metric_header(table, k))}</th>' for k in range(K))
                   + "</tr>")
        out.append("<tr>" + "".join(f'<th class="{_th_cls(table, m)}">{_e(meth)}</th>'
                                    for _ in range(K) for m, meth in enumerate(table.methods)) + "</tr>")
        out.append("</thead><tbody>")
        prev = None
        for r, row in enumerate(table.rows):
            cls = []
            if row.kind == "summary":
                cls.append("summary")
                if prev != "summary":
                    cls.append("top")
            prev = row.kind
            cnt = "" if row.n is None else str(row.n)
            cells = "".join(_cell(table, r, k, m, m == 0) for k in range(K) for m in range(M))
            out.append(f'<tr class="{" ".join(cls)}"><td class="lab stick">{_e(row.label)}</td>'
                       f'<td class="cnt">{cnt}</td>{cells}</tr>')
    else:
        out.append(f'<tr><th class="stick">Metric</th><th>{_e(table.row_header)}</th><th>{_e(table.count_header)}</th>'
                   + "".join(f'<th class="{_th_cls(table, m)}">{_e(meth)}</th>' for m, meth in enumerate(table.methods))
                   + "</tr>")
        out.append("</thead><tbody>")
        R = len(table.rows)
        for k in range(K):
            for r, row in enumerate(table.rows):
                head = (f'<td class="metric stick" rowspan="{R}">{_e(metric_header(table, k))}</td>' if r == 0 else "")
                cells = "".join(_cell(table, r, k, m, False) for m in range(M))
                cls = " ".join((["block"] if r == 0 and k > 0 else []) + (["summary"] if row.kind == "summary" else [])
                               + (["top"] if row.kind == "summary" and table.rows[r - 1].kind != "summary" else []))
                out.append(f'<tr class="{cls}">{head}<td class="lab">{_e(row.label)}</td>'
                           f'<td class="cnt">{table.counts[r, k]}</td>{cells}</tr>')
    out.append("</tbody></table></div>")
    if table.notes:
        out.append('<ul class="notes">' + "".join(f"<li>{_e(n)}</li>" for n in table.notes) + "</ul>")
    return "\n".join(out)


def _short(v: object, limit: int = 160) -> str:
    text = v if isinstance(v, str) else json.dumps(v, ensure_ascii=False, default=str, sort_keys=True)
    return text if len(text) <= limit else text[:limit] + " …"


def _inputs_html(results: list) -> str:
    """One row per results file with its fields (method, file, kind, frame, conventions, counts);
    the full metadata JSON behind a ``<details>`` toggle."""
    from gem3d_bench.reports.published import run_frame

    rows = []
    for r in results:
        meta = {k: v for k, v in r.meta.items() if k not in ("method", "kind")}
        frame = run_frame([r])
        conv = meta.get("conventions") or {}
        conv_text = "; ".join(f"{k}: {_short(v, 80)}" for k, v in conv.items()) if isinstance(conv, dict) else \
            _short(conv)
        if isinstance(r, ReconResults):
            st = r.frame["status"].astype(str).value_counts()
            counts = f"{len(r.frame)} shapes ({int(st.get('ok', 0))} ok); {len(r.metrics)} metrics"
        else:
            counts = f"{len(r.categories)} categories; {len(r.metrics)} metrics"
        full = json.dumps(meta, ensure_ascii=False, default=str, sort_keys=True, indent=1)
        details = (f"<details><summary>metadata JSON ({len(full)} chars)</summary><pre>{_e(full)}</pre></details>"
                   if meta else "—")
        rows.append(f"<tr><td><b>{_e(r.method)}</b></td><td><code>{_e(r.path)}</code></td><td>{_e(r.kind)}</td>"
                    f"<td>{_e(frame if frame is not None else 'not recorded')}</td><td>{_e(conv_text or '—')}</td>"
                    f"<td>{_e(counts)}</td><td>{details}</td></tr>")
    return ('<div class="scroll"><table class="inputs"><tr><th>method</th><th>file</th><th>kind</th><th>frame</th>'
            '<th>conventions</th><th>counts</th><th>metadata</th></tr>' + "".join(rows) + "</table></div>")


# -- gallery -------------------------------------------------------------------------
def open_gallery_dataset(dataset):
    """A dataset object with ``.shapes(columns=...)``: returned as is, or opened from a path."""
    if dataset is None or hasattr(dataset, "shapes"):
        return dataset
    from gem3d_bench.store.reader import open_dataset

    return open_dataset(Path(dataset))


def _pick(cands: pd.DataFrame, n: int, by: str, genus_column: str) -> list[str]:
    """Deterministic choice of ``n`` shape ids: round-robin over categories, or a spread over
    genus (highest first) for genus reports."""
    if len(cands) <= n:
        return list(cands["shape_id"])
    if by == "genus" and genus_column in cands:
        g = pd.to_numeric(cands[genus_column], errors="coerce").fillna(-1).to_numpy()
        order = np.lexsort((cands["shape_id"].to_numpy(), -g))
        idx = np.unique(np.linspace(0, len(order) - 1, n).round().astype(int))
        return list(cands["shape_id"].to_numpy()[order[idx]])
    per = {}
    for sid, cat in sorted(zip(cands["shape_id"], cands["_cat"])):
        per.setdefault(cat, []).append(sid)
    picked, i = [], 0
    cats = sorted(per)
    while len(picked) < n:
        for c in cats:
            if i < len(per[c]) and len(picked) < n:
                picked.append(per[c][i])
        i += 1
    return picked


def _load_rows(ds, ids: list[str], columns: list[str], categories: list[str] | None = None) -> pd.DataFrame:
    """The chosen shapes' columns; streams through ``iter_shapes`` (only the shards' rows of the
    chosen categories) when the dataset has it, so only the chosen meshes stay in memory."""
    want = set(ids)
    if hasattr(ds, "iter_shapes"):
        if categories:  # the filter column is read too (the reader filters each batch on it)
            it = ds.iter_shapes(columns=list(dict.fromkeys([*columns, "category"])), categories=categories)
        else:
            it = ds.iter_shapes(columns=columns)
        recs = [rec for rec in it if str(rec["shape_id"]) in want]
        rows = pd.DataFrame.from_records(recs, columns=columns) if recs else pd.DataFrame(columns=columns)
    else:
        rows = ds.shapes(columns=columns)
    rows = rows.assign(shape_id=rows["shape_id"].astype(str))
    return rows[rows["shape_id"].isin(want)].set_index("shape_id", drop=False)


def _unstored_mesh_note(ds, available: list[str]) -> str:
    """A sentence when the dataset's watertight stage ran without storing its mesh (a training store)."""
    from ..pipelines.process import unstored_columns

    config = getattr(ds, "config", None)
    stages = config.get("stages") if isinstance(config, dict) else None
    if not isinstance(stages, dict) or "mesh_faces" in available or "mesh_faces" not in unstored_columns(stages):
        return ""
    return (" The dataset does not store the watertight mesh (stages.watertight.store_mesh=false), so no mesh is "
            "drawn.")


def gallery_html(dataset, tables: list[Table], results: list, n: int = 6, genus_column: str = "source_genus") -> str:
    """Renders of ``n`` shapes of ``dataset`` (a path or an object with ``.shapes(columns=...)``),
    preferring shapes in the compared results, with their per-method values of the first metric."""
    ds = open_gallery_dataset(dataset)
    available = list(getattr(ds, "columns", None) or ds.shapes().columns)
    if "shape_id" not in available:
        return '<p class="sub">The dataset has no shape_id column; no gallery.</p>'
    draw = [c for c in GALLERY_COLUMNS if c in available]
    unstored = _unstored_mesh_note(ds, available)
    if not draw:
        return ('<p class="sub">The dataset has none of the columns '
                f'{", ".join(GALLERY_COLUMNS)}; no gallery.</p>')
    scal = [c for c in ("shape_id", "category", "synset", "dataset", "genus", "source_genus") if c in available]
    info = ds.shapes(columns=scal).copy()
    info["shape_id"] = info["shape_id"].astype(str)
    info["_cat"] = [canonical_category(c, s) for c, s in
                    zip(info.get("category", [None] * len(info)), info.get("synset", [None] * len(info)))]
    values, spec, note = {}, None, ""
    if isinstance(results[0], ReconResults):
        al = align_recon(results, [tables[0].metrics[0].column])
        spec = tables[0].metrics[0]
        inside = info[info["shape_id"].isin(al.info.index)]
        if len(inside):
            info = inside
            v = al.values[spec.column]
            pos = {sid: i for i, sid in enumerate(al.info.index)}
            values = {sid: v[pos[sid]] for sid in info["shape_id"]}
        else:
            note = " None of the compared shapes is in this dataset; showing dataset shapes instead."
    elif isinstance(results[0], GenResults):
        cats = {r.label for t in tables for r in t.rows}
        inside = info[info["_cat"].isin(cats)]
        info = inside if len(inside) else info
    by = tables[0].by
    ids = _pick(info, n, by, genus_column)
    picked_cats = info.loc[info["shape_id"].isin(ids), "category"] if "category" in info else None
    raw_cats = (sorted({str(c) for c in picked_cats})
                if picked_cats is not None and not picked_cats.isna().any() else None)
    rows = _load_rows(ds, ids, ["shape_id"] + draw, raw_cats)
    meta = info.set_index("shape_id")
    figs = []
    for sid in ids:
        if sid not in rows.index:
            continue
        rec = rows.loc[sid]
        if isinstance(rec, pd.DataFrame):
            rec = rec.iloc[0]
        get = lambda c: None if c not in rec.index or rec[c] is None else np.asarray(rec[c])  # noqa: E731
        up = "y" if str(meta.loc[sid].get("dataset", "")).startswith("shapenet") else "z"
        arrays = dict(vertices=get("mesh_vertices"), faces=get("mesh_faces"), surface=get("surface_points"),
                      medial=get("medial_points"), up=up)
        try:
            png = plots.render_shape(**arrays)
            payload = viewer.shape_payload(sid, **arrays)
        except ValueError:
            continue
        m = meta.loc[sid]
        bits = [f"<b>{_e(sid)}</b>", _e(m["_cat"])]
        g = m.get(genus_column, m.get("genus"))
        if g is not None and not pd.isna(g):
            bits.append("genus undefined" if float(g) < 0 else f"genus {int(g)}")
        if sid in values and spec is not None:
            vals = " · ".join(f"{_e(meth)} {v * spec.scale:.{tables[0].decimals[0]}f}"
                              for meth, v in zip(al.methods, values[sid]))
            line2 = f"<br>{_e(spec.label)} {spec.info.arrow}: {vals}"
        else:
            line2 = ""
        i = len(figs)
        figs.append(f'<figure class="shape" data-shape="{i}" tabindex="0" role="button" '
                    f'title="click for an interactive 3D view">{_img(png, f"shape {sid}")}'
                    f"<figcaption>{' · '.join(bits)}{line2}</figcaption>{viewer.payload_script(i, payload)}</figure>")
    if not figs:
        return '<p class="sub">No shape of the dataset could be rendered.</p>'
    drawn = ", ".join(c for c in draw)
    what = []
    if "mesh_faces" in draw and "mesh_vertices" in draw:
        what.append("the mesh (decimated for display)" + (", or the surface points where a shape has none"
                                                          if "surface_points" in draw else ""))
    elif "surface_points" in draw:
        what.append("the surface points")
    if "medial_points" in draw:
        what.append("the medial points over a faint surface" if what else "the medial points")
    has_mesh = "mesh_faces" in draw and "mesh_vertices" in draw
    shown = ["(decimated) mesh" if has_mesh else "surface points" if "surface_points" in draw else ""]
    shown += ["medial points"] if "medial_points" in draw else []
    viewed = " and ".join(x for x in shown if x) or "points"  # what the viewer can show: only stored columns
    sides = ("left: " + what[0] + "; right: " + what[1]) if len(what) == 2 else what[0] if what else ""
    return (f'<p class="sub">{len(figs)} shapes from the dataset (columns drawn: {_e(drawn)}); {_e(sides)}.'
            f'{_e(note)}{_e(unstored)} Click a shape for an interactive 3D view of its {viewed}.</p>'
            f'<div class="gallery">{"".join(figs)}</div>{viewer.DIALOG}')


def to_html(tables: list[Table], results: list, *, dataset=None, gallery: int = 6, layout: str | None = None,
            genus_column: str = "source_genus", title: str = "gem3d-bench report") -> str:
    """The whole report page as a string."""
    from gem3d_bench.common.version import __version__

    sections, nav = [], []
    for i, t in enumerate(tables):
        sid = f"table-{i}-{t.by}"
        nav.append(f'<a href="#{sid}">{_e(t.title)}</a>')
        plot_html = "".join(f"<figure>{_img(png, cap)}<figcaption>{_e(cap)}</figcaption></figure>"
                            for cap, png in plots.table_plots(t))
        if t.paper_methods:
            plot_html += ('<p class="sub">Published (paper) values: hollow markers, hatched bars, dashed lines; '
                          'never bold in the table.</p>')
        sections.append(f'<section id="{sid}"><h2>{_e(t.title)}</h2>{table_html(t, layout)}'
                        f'<h3>Plots</h3><div class="plots">{plot_html}</div></section>')
    if dataset is not None and gallery > 0:
        nav.append('<a href="#gallery">Gallery</a>')
        sections.append(f'<section id="gallery"><h2>Gallery</h2>'
                        f'{gallery_html(dataset, tables, results, gallery, genus_column)}</section>')
    nav.append('<a href="#inputs">Inputs</a>')
    sections.append(f'<section id="inputs"><h2>Inputs</h2>{_inputs_html(results)}</section>')
    methods = ", ".join(r.method for r in results)
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    body = "\n".join(sections)
    has_viewer = 'id="viewer"' in body
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{_e(title)}</title>"
            f"<style>{_CSS}{viewer.CSS if has_viewer else ''}</style></head><body><main>"
            f"<h1>{_e(title)}</h1><p class=\"sub\">Methods: {_e(methods)}. Best value per row in bold "
            f"(ties all bold); ↓ lower is better, ↑ higher is better; values at the display scale in each "
            f"header.</p><nav>{''.join(nav)}</nav>" + body
            + f"<footer>gem3d-bench {__version__} · {stamp} · this file: @SIZE@ (self-contained: inline CSS, "
              f"images{', WebGL viewer and decimated shape data' if has_viewer else ''}; no network)</footer>"
              f"</main>{'<script>' + viewer.JS + '</script>' if has_viewer else ''}</body></html>\n")
    return page.replace("@SIZE@", _size_text(len(page.encode("utf-8"))))


def _size_text(n: int) -> str:
    """Size for the footer; the placeholder's few bytes do not change the rounded figure."""
    return f"{n / 1e6:.1f} MB" if n >= 1e6 else f"{n / 1e3:.0f} kB"
