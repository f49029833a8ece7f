"""The GEM3D paper's published numbers beside a run: ``report --published gem3d``.

``published/gem3d.csv`` holds the values of the paper's Tables 1-3 and of the supplement's
tables with metric numbers, one value per line: source table, metric (our result column),
the paper's metric name and display scale, convention, frame, protocol, setting (e.g.
``latents=2048``), dataset, row (category, mean or genus bin), method, printed value, bold.

:func:`add_published` appends ``"<method> (paper)"`` columns to a :class:`Table`, filled only
where the metric, its convention and the frame match the run's; every (metric) that does not
match gets a note saying why. Paper columns never take part in the best-value bolding.
"""
from __future__ import annotations

import json
from dataclasses import replace
from importlib import resources

import numpy as np
import pandas as pd

from gem3d_bench.reports.load import GenResults, ReconResults
from gem3d_bench.reports.tables import MEAN_10, MEAN_ALL, TEN_LARGEST, Table

SOURCES = ("gem3d",)
# The settings of the paper's main tables (2048 latent codes, GEM3D protocol); others on request.
DEFAULT_SETTINGS = ("", "latents=2048")
SETTINGS = ("latents=2048", "latents=512", "protocol=3ds2vs", "ablation")
# The seven categories of the 3DS2VS-protocol table ("mean (selected)").
SELECTED_7 = frozenset({"table", "car", "chair", "airplane", "sofa", "rifle", "lamp"})
PAPER_SUFFIX = " (paper)"
COLUMNS = ("source_table", "table_label", "metric", "paper_metric", "scale", "convention", "frame", "protocol",
           "setting", "dataset", "row", "row_kind", "n_shapes", "method", "value", "bold")


def load_published(spec: str = "gem3d") -> pd.DataFrame:
    """The published values selected by ``spec``: ``gem3d`` (the main tables' setting) or
    ``gem3d:<setting>`` with a setting of :data:`SETTINGS`.

    Returns one row per value with the CSV's columns plus ``raw`` (float64, the value in the
    result files' units: printed value / the paper's display scale).
    """
    name, _, setting = str(spec).partition(":")
    if name not in SOURCES:
        raise ValueError(f"--published: unknown source {spec!r} (known: {', '.join(SOURCES)}; "
                         f"settings: {', '.join(f'{name or SOURCES[0]}:{s}' for s in SETTINGS)})")
    if setting and setting not in SETTINGS:
        raise ValueError(f"--published: unknown setting {setting!r} in {spec!r} (known: {', '.join(SETTINGS)})")
    text = resources.files("gem3d_bench.reports").joinpath("published", f"{name}.csv").read_text(encoding="utf-8")
    from io import StringIO

    df = pd.read_csv(StringIO(text), dtype=str, keep_default_na=False)
    assert tuple(df.columns) == COLUMNS, list(df.columns)
    want = (setting,) if setting else DEFAULT_SETTINGS
    df = df[df["setting"].isin(want)].copy()
    df["raw"] = df["value"].astype(np.float64) / df["scale"].astype(np.float64)
    return df.reset_index(drop=True)


# -- what the run used ---------------------------------------------------------------
def _one(values: list) -> object:
    """The common value of all methods, None when unrecorded anywhere, ``"mixed"`` when they differ."""
    vals = {json.dumps(v, sort_keys=True, default=str) for v in values}
    if len(vals) > 1:
        return "mixed"
    return values[0] if values else None


def run_frame(results: list) -> object:
    """The evaluation frame recorded in the results' metadata (recon: ``eval_frame``; gen:
    ``conventions.frame``), None when not recorded, ``"mixed"`` when methods differ."""
    out = []
    for r in results:
        m = r.meta or {}
        if isinstance(r, GenResults):
            out.append((m.get("conventions") or {}).get("frame"))
        else:
            out.append(m.get("eval_frame") or m.get("frame"))
    return _one(out)


def run_features(results: list) -> object:
    """The feature extractor's name of gen results (for FID/KID/PRD), as :func:`run_frame`."""
    out = []
    for r in results:
        f = (r.meta or {}).get("features")
        out.append(f.get("name") if isinstance(f, dict) else f)
    return _one(out)


def run_dataset(results: list) -> object:
    """The dataset of recon results (their ``dataset`` column), None when absent."""
    names = set()
    for r in results:
        if isinstance(r, ReconResults) and "dataset" in r.frame.columns:
            names |= {str(x).lower() for x in r.frame["dataset"].dropna().unique()}
    if not names:
        return None
    return names.pop() if len(names) == 1 else "mixed"


def _row_key(table: Table, r: int) -> tuple[str, str] | None:
    """(row_kind, row) of the published data that a table row corresponds to, or None."""
    row = table.rows[r]
    if table.by == "genus":
        return ("genus_all", "all") if row.label == "all" else ("genus_ge", row.label) \
            if row.label.startswith("genus ≥ ") else None
    if row.kind == "item":
        return ("category", row.label)
    members = frozenset(row.members)
    if row.label == MEAN_10 and members == {n for n, _ in TEN_LARGEST}:
        return ("mean_10", MEAN_10)
    if members == SELECTED_7:
        return ("mean_selected", "mean (7 selected categories)")
    if row.label == MEAN_ALL:
        return ("mean_all", "mean (all 55 categories)")
    return None


def _check(pub: pd.DataFrame, column: str, frame, features, dataset, by: str) -> tuple[bool, str]:
    """(usable, note) for the published rows of one metric column."""
    paper_frames = set(pub["frame"])
    conv = "; ".join(sorted(set(pub["convention"])))
    notes = []
    if "unstated" not in paper_frames:
        pf = ", ".join(sorted(paper_frames))
        if frame is None:
            return False, f"not shown: the run does not record its evaluation frame (the paper's: {pf})"
        if frame == "mixed":
            return False, "not shown: the methods were scored in different frames"
        if frame not in paper_frames:
            return False, f"not shown: the paper's frame is {pf}, this run's {frame}"
    else:
        notes.append("the paper does not state the frame")
    if "features: pointbert" in conv:
        if features is None or "pointbert" not in str(features).lower():
            return False, (f"not shown: the paper uses PointBert features, this run "
                           f"{'records none' if features is None else repr(str(features))}")
    if "unstated" in conv:
        notes.append("the paper does not state its distance convention")
    dsets = set(pub["dataset"])
    if dataset not in (None, "mixed") and not any(dataset.startswith(d.split("_")[0]) for d in dsets):
        return False, f"not shown: the paper's values are on {', '.join(sorted(dsets))}, this run's on {dataset}"
    if dataset is None and by == "genus":
        notes.append("the run records no dataset; the paper's genus values are on Thingi10K")
    return True, "; ".join(notes)


def add_published(table: Table, results: list, spec: str = "gem3d") -> Table:
    """A copy of ``table`` with one ``"<method> (paper)"`` column per published method that has a
    matching value, and notes naming what was (not) matched."""
    pub = load_published(spec)
    frame, features, dataset = run_frame(results), run_features(results), run_dataset(results)
    wanted = {_row_key(table, r): r for r in range(len(table.rows))}
    wanted.pop(None, None)
    if table.by == "genus":
        pub = pub[pub["row_kind"].isin(["genus_all", "genus_ge"])]
    else:
        pub = pub[~pub["row_kind"].isin(["genus_all", "genus_ge"])]
    found: dict[tuple[int, int, str], float] = {}
    notes, shown, counts_note = [], [], []
    for k, spec_k in enumerate(table.metrics):
        sub = pub[pub["metric"] == spec_k.column]
        if sub.empty:
            what = "genus-binned value" if table.by == "genus" else "value"
            notes.append(f"{spec_k.label}: no published {what} of this metric{_where(spec)}.")
            continue
        ok, why = _check(sub, spec_k.column, frame, features, dataset, table.by)
        srcs = ", ".join(dict.fromkeys(sub["source_table"]))
        if not ok:
            notes.append(f"{spec_k.label} (paper, {srcs}): {why}.")
            continue
        hits = 0
        for _, p in sub.iterrows():
            r = wanted.get((p["row_kind"], p["row"]))
            if r is not None:
                found[(r, k, p["method"])] = float(p["raw"])
                hits += 1
        if hits:
            shown.append(spec_k.label)
            extra = f" ({why})" if why else ""
            notes.append(f"{spec_k.label}: paper values from {srcs}{extra}.")
            if table.by == "genus":
                n = {p["row"]: p["n_shapes"] for _, p in sub.iterrows() if p["n_shapes"]}
                counts_note = [f"Paper shape counts: " + ", ".join(f"{row} {c}" for row, c in n.items()) + "."]
        else:
            notes.append(f"{spec_k.label} (paper, {srcs}): no row of this table is one of the paper's rows.")
    if table.by == "category" and any(r.label == MEAN_ALL for r in table.rows) and found:
        n_all = next(len(r.members) for r in table.rows if r.label == MEAN_ALL)
        if n_all != 55:
            notes.append(f"The paper's 'mean (all)' is over all 55 ShapeNet categories; this run's over {n_all}.")
    methods = list(dict.fromkeys(m for (_, _, m) in found))
    if not methods:
        return replace(table, notes=list(table.notes) + notes)
    R, K, M = table.values.shape
    extra = np.full((R, K, len(methods)), np.nan)
    for (r, k, m), v in found.items():
        extra[r, k, methods.index(m)] = v
    names = [m + PAPER_SUFFIX for m in methods]
    clash = set(names) & set(table.methods)
    if clash:
        raise ValueError(f"--published: method name {sorted(clash)[0]!r} is already a column of the run")
    return Table(table.title, table.by, table.row_header, table.count_header, list(table.methods) + names,
                 list(table.metrics), list(table.rows), np.concatenate([table.values, extra], axis=2),
                 table.counts.copy(), list(table.notes) + notes + counts_note, table.layout, None, None,
                 list(table.paper_methods) + names,
                 np.concatenate([table.ci, np.full(extra.shape + (2,), np.nan)], axis=2))


def _where(spec: str) -> str:
    return f" in {spec!r}"
