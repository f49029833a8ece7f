"""The attribution list of the shapes a report shows (``report --attribution``).

CC-BY and similar licences ask whoever shows a shape to credit it: title, author, source and licence
(TASL). The shapes a report shows are the reference shapes of its ``score recon`` results (their
``shape_id`` rows); ``score gen`` results have no per-shape rows, so there the dataset's shapes are listed.
The credits come from the preprocessed dataset's ``license``, ``source_title``, ``source_author`` and
``source_url`` columns (Objaverse metadata or a glTF's ``asset.extras``; null where the dataset does not say).

``attribution_markdown`` renders one Markdown list item per shape; every value comes from user files and
is escaped (:func:`gem3d_bench.reports.formats.md_escape`).
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from .formats import md_escape
from .load import RECON_KIND, load_results

CREDIT_COLUMNS = ("license", "source_title", "source_author", "source_url")


def shown_shape_ids(results) -> list[str] | None:
    """Shape ids in the recon results (sorted, once each); None when no result has per-shape rows."""
    ids: set[str] = set()
    per_shape = False
    for r in results:
        if r.kind == RECON_KIND and "shape_id" in r.frame:
            per_shape = True
            ids.update(str(s) for s in r.frame["shape_id"].dropna())
    return sorted(ids) if per_shape else None


def attribution_rows(dataset: str | Path, shape_ids: list[str] | None = None) -> list[dict]:
    """Rows ``{shape_id, license, source_title, source_author, source_url}`` (None where unknown) for
    ``shape_ids`` (all of the dataset's shapes when None), in shape-id order; shapes not in the dataset are
    listed with no credits. Raises ValueError naming the path when it is not a dataset."""
    from gem3d_bench.store.reader import open_dataset

    try:
        ds = open_dataset(dataset)
    except (OSError, ValueError) as e:
        raise ValueError(f"--dataset {dataset}: cannot be read for the attribution list ({e})") from None
    cols = ["shape_id"] + [c for c in CREDIT_COLUMNS if c in ds.columns]
    df = ds.shapes(columns=cols) if len(ds) else pd.DataFrame(columns=cols)
    by_id = {str(r["shape_id"]): r for r in df.to_dict("records")}
    ids = sorted(by_id) if shape_ids is None else shape_ids
    out = []
    for sid in ids:
        r = by_id.get(sid, {})
        out.append({"shape_id": sid, **{c: _clean(r.get(c)) for c in CREDIT_COLUMNS}})
    return out


def _clean(v) -> str | None:
    if v is None or (isinstance(v, float) and v != v):
        return None
    s = str(v).strip()
    return s or None


def attribution_markdown(rows: list[dict]) -> str:
    """``## Attribution`` and one list item per shape: title, author, source, licence (unknown ones said)."""
    lines = ["## Attribution", ""]
    if not rows:
        return "\n".join(lines + ["(no shapes)", ""])
    for r in rows:
        title = md_escape(r["source_title"]) if r["source_title"] else "(untitled)"
        parts = [f"**{title}** (`{md_escape(r['shape_id'])}`)"]
        parts.append(f"by {md_escape(r['source_author'])}" if r["source_author"] else "author unknown")
        if r["source_url"]:
            parts.append(md_escape(r["source_url"]))
        parts.append(f"licence {md_escape(r['license'])}" if r["license"] else "licence unknown")
        lines.append("- " + ", ".join(parts))
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["license"] or "unknown"] = counts.get(r["license"] or "unknown", 0) + 1
    lines += ["", "Licences: " + ", ".join(f"{md_escape(k)} {v}" for k, v in sorted(counts.items())), ""]
    return "\n".join(lines)


def attribution_for_report(files, dataset) -> str:
    """The Markdown attribution list for the results ``files`` of a report, credits from ``dataset``."""
    results = [load_results(f) for f in files]
    return attribution_markdown(attribution_rows(dataset, shown_shape_ids(results)))
