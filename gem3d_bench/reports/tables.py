"""A format-independent table model and the builders of the paper's table kinds.

A :class:`Table` holds raw (unscaled) means ``values (R, K, M)`` for R rows, K metrics and M
methods, the number of shapes behind every (row, metric), the display scale and decimals of each
metric, and the best method(s) of each (row, metric). Formats (``formats.py``, ``html.py``) only
render it.

Builders:

* :func:`category_table` — per-shape recon results, one row per category plus
  "mean (10 largest categories)" and "mean (all categories)" (GEM3D Table 2, supplement);
* :func:`gen_category_table` — per-category set metrics (GEM3D Table 1, supplement);
* :func:`genus_table` — per-shape recon results by genus: "all" then "genus ≥ k" (GEM3D Table 3).

Recon methods are aligned by ``shape_id``: only shapes present in every file and scored ``ok``
by every method enter the means (so every method is averaged over the same shapes); what was
left out is counted in the table's notes. Summary rows are unweighted means of the category
means, as the paper's 10-category and all-category averages.

Uncertainty: ``Table.ci (R, K, M, 2)`` holds 95% intervals (NaN = none). Recon rows of shapes get a
percentile bootstrap over their shapes (:data:`REPORT_BOOTSTRAP` replicates, seeded by
``derive_seed(0, "<row>/<metric>/<method>", "report_bootstrap")``); the means over categories get none. Gen
rows take the ``intervals`` of the result files (``<metric>_ci95``). Formats show ``value ± half-width``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from gem3d_bench.metrics import registry
from gem3d_bench.metrics.registry import MetricInfo
from gem3d_bench.reports.load import GenResults, ReconResults

# The 10 largest ShapeNet categories in the paper's order (GEM3D Table 1/2, supplement).
TEN_LARGEST: tuple[tuple[str, str], ...] = (
    ("table", "04379243"), ("car", "02958343"), ("chair", "03001627"), ("airplane", "02691156"),
    ("sofa", "04256520"), ("rifle", "04090263"), ("lamp", "03636649"), ("watercraft", "04530566"),
    ("bench", "02828884"), ("speaker", "03691459"),
)
_SYNSET_NAME = {s: n for n, s in TEN_LARGEST}
_ALIASES = {"plane": "airplane", "aeroplane": "airplane", "vessel": "watercraft", "w-craft": "watercraft",
            "ship": "watercraft", "boat": "watercraft", "loudspeaker": "speaker", "couch": "sofa",
            "lounge": "sofa", "tables": "table", "cars": "car", "chairs": "chair", "airplanes": "airplane",
            "sofas": "sofa", "rifles": "rifle", "lamps": "lamp", "watercrafts": "watercraft",
            "benches": "bench", "speakers": "speaker"}
REPORT_BOOTSTRAP = 1000
CI_NOTE = ("± is half the width of the 95% percentile bootstrap interval of the mean over the row's shapes "
           f"({REPORT_BOOTSTRAP} replicates, seeded); the means over categories have none.")
MEAN_10 = "mean (10 largest categories)"
MEAN_ALL = "mean (all categories)"
DEFAULT_BINS = (0, 5, 10, 20)


def canonical_category(category: object, synset: object = None) -> str:
    """The short ShapeNet name of a category (``"vessel,watercraft"``/``04530566`` → ``watercraft``).

    Categories outside the 10 largest keep their first comma-separated name.
    """
    if synset is not None and not _isna(synset) and str(synset).zfill(8) in _SYNSET_NAME:
        return _SYNSET_NAME[str(synset).zfill(8)]
    if category is None or _isna(category):
        return "(none)"
    names = [s.strip() for s in str(category).split(",") if s.strip()]
    for n in names:  # case-insensitive only for the known ShapeNet names; others keep their case
        key = _ALIASES.get(n.lower(), n.lower())
        if key in _SYNSET_NAME.values():
            return key
    return names[0] if names else "(none)"


def _isna(x: object) -> bool:
    try:
        return bool(pd.isna(x))
    except (TypeError, ValueError):
        return False


@dataclass(frozen=True)
class MetricSpec:
    """One metric column of a table: the result column name and its registry info."""

    column: str
    info: MetricInfo

    @classmethod
    def of(cls, column: str) -> "MetricSpec":
        return cls(column, registry.lookup(column))

    @property
    def suffix(self) -> str | None:
        return self.column.split("@", 1)[1] if "@" in self.column else None

    @property
    def label(self) -> str:
        """Short label with the display scale, e.g. ``CD (3DS2VS) ×10²`` or ``F1 ×10² @0.01``."""
        return self.info.label + (f" @{self.suffix}" if self.suffix else "")

    @property
    def higher_is_better(self) -> bool:
        return self.info.higher_is_better

    @property
    def scale(self) -> float:
        return self.info.display_scale


@dataclass
class Row:
    """label : shown in the first column; kind : ``item`` (a category or bin), ``summary`` (a mean
    over categories) or ``all``; n : shapes (recon) or references (gen) behind the row."""

    label: str
    kind: str = "item"
    n: int | None = None
    members: tuple[str, ...] = ()


@dataclass
class Table:
    """values : (R, K, M) float64 raw means (NaN = not available); counts : (R, K) int64, the
    shapes behind each (row, metric), the same for every method (the common set)."""

    title: str
    by: str
    row_header: str
    count_header: str
    methods: list[str]
    metrics: list[MetricSpec]
    rows: list[Row]
    values: np.ndarray
    counts: np.ndarray
    notes: list[str] = field(default_factory=list)
    layout: str = "wide"
    decimals: list[int] | None = None
    best: np.ndarray | None = None
    paper_methods: list[str] = field(default_factory=list)  # published columns: shown, never bold
    ci: np.ndarray | None = None  # (R, K, M, 2) raw 95% interval bounds, NaN = none
    show_ci: bool = True  # formats print "value ± half-width" where there is an interval

    def __post_init__(self):
        R, K, M = len(self.rows), len(self.metrics), len(self.methods)
        assert self.values.shape == (R, K, M), (self.values.shape, (R, K, M))
        if self.ci is None:
            self.ci = np.full((R, K, M, 2), np.nan)
        assert self.ci.shape == (R, K, M, 2), (self.ci.shape, (R, K, M, 2))
        assert self.counts.shape == (R, K), (self.counts.shape, (R, K))
        if self.decimals is None:
            self.decimals = [auto_decimals(self.values[:, k, :] * m.scale) for k, m in enumerate(self.metrics)]
        if self.best is None:
            self.best = self._best()

    # -- values as shown --------------------------------------------------------------
    def scaled(self, r: int, k: int, m: int) -> float:
        return float(self.values[r, k, m] * self.metrics[k].scale)

    def text(self, r: int, k: int, m: int) -> str:
        v = self.scaled(r, k, m)
        return "–" if not math.isfinite(v) else f"{v:.{self.decimals[k]}f}"

    def half_width(self, r: int, k: int, m: int) -> float:
        """Half the width of the 95% interval in display units (NaN when there is none)."""
        lo, hi = self.ci[r, k, m]
        return float((hi - lo) / 2 * self.metrics[k].scale)

    def ci_text(self, r: int, k: int, m: int) -> str:
        """``"0.12"`` — the half-width at the metric's decimals — or "" without an interval."""
        h = self.half_width(r, k, m)
        return "" if not self.show_ci or not math.isfinite(h) or not math.isfinite(self.scaled(r, k, m)) else f"{h:.{self.decimals[k]}f}"

    def is_best(self, r: int, k: int, m: int) -> bool:
        return bool(self.best[r, k, m])

    def _best(self) -> np.ndarray:
        """Best per (row, metric) on the rounded display values, so ties are all bold (paper style);
        nothing is bold when fewer than two methods have a value. Published (paper) columns are
        references, not competitors: they are never bold and never compared."""
        best = np.zeros(self.values.shape, bool)
        run = np.array([m not in self.paper_methods for m in self.methods], bool)
        for k, spec in enumerate(self.metrics):
            # compare what is printed (string rounding), so equal printed values tie
            shown = np.array([[float(self.text(r, k, m)) if self.text(r, k, m) != "–" else np.nan
                               for m in range(len(self.methods))] for r in range(len(self.rows))])
            for r in range(len(self.rows)):
                v = shown[r]
                ok = np.isfinite(v) & run
                if ok.sum() < 2:
                    continue
                target = v[ok].max() if spec.higher_is_better else v[ok].min()
                best[r, k] = ok & (v == target)
        return best

    def select_rows(self, which: str) -> "Table":
        """A copy with only some rows: ``all``, ``summary`` (the means over categories, or "all" for
        genus tables — the form of the paper's Tables 1-2) or ``items`` (categories / bins)."""
        if which == "all":
            return self
        if which not in ("summary", "items"):
            raise ValueError(f"rows must be all, summary or items, got {which!r}")
        keep = [i for i, r in enumerate(self.rows) if (r.kind != "item") == (which == "summary")]
        if not keep:
            raise ValueError(f"table {self.title!r} has no {which} rows")
        return Table(self.title, self.by, self.row_header, self.count_header, list(self.methods),
                     list(self.metrics), [self.rows[i] for i in keep], self.values[keep], self.counts[keep],
                     list(self.notes), self.layout, list(self.decimals), self.best[keep], list(self.paper_methods),
                     self.ci[keep], self.show_ci)

    def to_dict(self) -> dict:
        """Plain-JSON form (raw values, display strings, best flags, counts)."""
        rows = []
        for r, row in enumerate(self.rows):
            cells = {}
            for k, spec in enumerate(self.metrics):
                cells[spec.column] = {
                    "shapes": int(self.counts[r, k]),
                    "methods": {meth: {"value": _json_float(self.values[r, k, m]), "display": self.text(r, k, m),
                                       "best": self.is_best(r, k, m),
                                       "ci95": ([_json_float(x) for x in self.ci[r, k, m]]
                                                if np.isfinite(self.ci[r, k, m]).all() else None)}
                                for m, meth in enumerate(self.methods)},
                }
            rows.append({"label": row.label, "kind": row.kind, "count": row.n, "members": list(row.members),
                         "cells": cells})
        return {
            "title": self.title, "by": self.by, "row_header": self.row_header, "count_header": self.count_header,
            "methods": list(self.methods), "paper_methods": list(self.paper_methods),
            "metrics": [{"column": s.column, "label": s.label, "higher_is_better": s.higher_is_better,
                         "display_scale": s.scale, "decimals": d} for s, d in zip(self.metrics, self.decimals)],
            "rows": rows, "notes": list(self.notes),
        }


def _json_float(v: float) -> float | None:
    return float(v) if math.isfinite(float(v)) else None


def auto_decimals(scaled: np.ndarray) -> int:
    """Decimals that show three significant digits of the largest value (1.68, 97.4, 100.0), 1–4."""
    a = np.abs(np.asarray(scaled, np.float64))
    a = a[np.isfinite(a) & (a > 0)]
    if a.size == 0:
        return 2
    return int(np.clip(2 - math.floor(math.log10(a.max())), 1, 4))


# -- recon alignment -------------------------------------------------------------------
@dataclass
class Alignment:
    """Methods aligned on their common shapes.

    info : DataFrame indexed by shape_id (common, ok for every method) with the non-metric columns
    values : {metric: (n, M) float64}, rows in ``info`` order
    """

    methods: list[str]
    info: pd.DataFrame
    values: dict[str, np.ndarray]
    notes: list[str]
    counts: dict


def align_recon(results: list[ReconResults], metrics: list[str]) -> Alignment:
    """Align per-shape results of several methods on the shapes every one of them scored ``ok``."""
    assert results and all(isinstance(r, ReconResults) for r in results)
    ids = [pd.Index(r.frame.index) for r in results]
    common = ids[0]
    for ix in ids[1:]:
        common = common.intersection(ix, sort=False)
    if len(common) == 0:
        desc = ", ".join(f"{r.path} ({r.method}, {len(r.frame)} shapes)" for r in results)
        raise ValueError(f"the methods have no shape_id in common: {desc}")
    ok = np.ones(len(common), bool)
    per_method = {}
    for r in results:
        st = r.frame.loc[common, "status"].astype(str).to_numpy()
        bad = st != "ok"
        ok &= ~bad
        per_method[r.method] = {
            "rows": int(len(r.frame)),
            "not_in_common": int(len(r.frame) - len(common)),
            "not_ok": {s: int(c) for s, c in zip(*np.unique(st[bad], return_counts=True))},
        }
    keep = common[ok]
    if len(keep) == 0:
        raise ValueError(f"no shape is scored 'ok' by every method among the {len(common)} common shapes "
                         f"({', '.join(str(r.path) for r in results)})")
    info_cols = [c for c in ("dataset", "category", "synset", "split", "genus", "source_genus")]
    info = pd.DataFrame(index=pd.Index(keep, name="shape_id"))
    for c in info_cols:
        src = next((r for r in results if c in r.frame.columns), None)
        if src is not None:
            info[c] = src.frame.loc[keep, c].to_numpy()
    values = {m: np.stack([r.frame.loc[keep, m].to_numpy(np.float64) for r in results], axis=1) for m in metrics}
    notes = [f"Means over the {len(keep)} shapes present in all {len(results)} results files and scored ok by "
             f"every method." if len(results) > 1 else
             f"Means over the {len(keep)} shapes scored ok."]
    for r in results:
        pm = per_method[r.method]
        parts = []
        if pm["not_in_common"]:
            parts.append(f"{pm['not_in_common']} of its {pm['rows']} shapes missing from another file")
        if pm["not_ok"]:
            parts.append("not ok: " + ", ".join(f"{c} {s}" for s, c in sorted(pm["not_ok"].items())))
        if parts:
            notes.append(f"{r.method}: " + "; ".join(parts) + " (excluded for every method).")
    for m in metrics:
        nonfinite = ~np.isfinite(values[m])
        if nonfinite.any():
            per = ", ".join(f"{meth} {int(c)}" for meth, c in zip([r.method for r in results], nonfinite.sum(0))
                            if c)
            notes.append(f"{registry.lookup(m).label}: {int(nonfinite.any(1).sum())} shapes without a finite value "
                         f"({per}) left out of this metric for every method.")
    counts = {"common": int(len(common)), "compared": int(len(keep)), "methods": per_method}
    return Alignment([r.method for r in results], info, values, notes, counts)


def _group_means(al: Alignment, metrics: list[str], mask: np.ndarray, label: str = ""
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, M) means, (K,) counts and (K, M, 2) bootstrap 95% intervals over the shapes in ``mask`` with a
    finite value for every method."""
    from gem3d_bench.common.seeds import derive_seed
    from gem3d_bench.metrics.bootstrap import bootstrap_mean_ci

    K, M = len(metrics), len(al.methods)
    out, cnt = np.full((K, M), np.nan), np.zeros(K, np.int64)
    ci = np.full((K, M, 2), np.nan)
    for k, m in enumerate(metrics):
        v = al.values[m][mask]
        fin = np.isfinite(v).all(axis=1)
        cnt[k] = int(fin.sum())
        if cnt[k]:
            out[k] = v[fin].mean(axis=0, dtype=np.float64)
            for j, meth in enumerate(al.methods):
                ci[k, j] = bootstrap_mean_ci(v[fin, j], n_boot=REPORT_BOOTSTRAP,
                                             seed=derive_seed(0, f"{label}/{m}/{meth}", "report_bootstrap"))
    return out, cnt, ci


def _category_order(names: list[str]) -> list[str]:
    ten = [n for n, _ in TEN_LARGEST]
    return [n for n in ten if n in names] + sorted(n for n in names if n not in ten)


def _summary_rows(item_rows: list[Row], vals: list[np.ndarray], cnts: list[np.ndarray]):
    """The "mean (10 largest)" and "mean (all)" rows: unweighted means of the category means."""
    ten = {n for n, _ in TEN_LARGEST}
    out = []
    groups = [(MEAN_10, [i for i, r in enumerate(item_rows) if r.label in ten]),
              (MEAN_ALL, list(range(len(item_rows))))]
    for label, idx in groups:
        if not idx:
            continue
        if label == MEAN_10 and len(idx) < len(ten):
            label = f"mean ({len(idx)} of the 10 largest categories)"
        v = np.stack([vals[i] for i in idx])  # (G, K, M)
        c = np.stack([cnts[i] for i in idx])  # (G, K)
        has = np.isfinite(v).all(axis=2)  # (G, K): categories with a value for every method
        mean = np.full(v.shape[1:], np.nan)
        for k in range(v.shape[1]):
            if has[:, k].any():
                mean[k] = v[has[:, k], k].mean(axis=0)
        n = sum(item_rows[i].n or 0 for i in idx)
        out.append((Row(label, "summary", n, tuple(item_rows[i].label for i in idx)), mean, (c * has).sum(0)))
    return out


def category_table(results: list[ReconResults], metrics: list[str], *, title: str | None = None,
                   extra_notes: list[str] = ()) -> Table:
    """One row per category (paper order for the 10 largest, then by name) plus the two means."""
    for r in results:
        if "category" not in r.frame.columns:
            raise ValueError(f"{r.path}: recon results have no 'category' column, needed for --by category")
    al = align_recon(results, metrics)
    syn = al.info["synset"] if "synset" in al.info else pd.Series(None, index=al.info.index)
    cats = np.array([canonical_category(c, s) for c, s in zip(al.info["category"], syn)], dtype=object)
    item_rows, vals, cnts, cis = [], [], [], []
    for name in _category_order(sorted(set(cats))):
        mask = cats == name
        v, c, ci = _group_means(al, metrics, mask, name)
        item_rows.append(Row(name, "item", int(mask.sum())))
        vals.append(v)
        cnts.append(c)
        cis.append(ci)
    rows, allv, allc = list(item_rows), list(vals), list(cnts)
    for row, v, c in _summary_rows(item_rows, vals, cnts):
        rows.append(row)
        allv.append(v)
        allc.append(c)
        cis.append(np.full(v.shape + (2,), np.nan))
    notes = al.notes + ["Category means are unweighted means of the per-category means.", CI_NOTE] + list(extra_notes)
    return Table(title or "Reconstruction by category", "category", "category", "# shapes", al.methods,
                 [MetricSpec.of(m) for m in metrics], rows, np.stack(allv), np.stack(allc), notes, "wide",
                 ci=np.stack(cis))


def genus_table(results: list[ReconResults], metrics: list[str], *, bins: tuple[int, ...] = DEFAULT_BINS,
                mode: str = "cumulative", genus_column: str = "source_genus", title: str | None = None,
                extra_notes: list[str] = ()) -> Table:
    """Rows "all" then "genus ≥ k" per threshold (``cumulative``, the paper's Table 3) or
    "genus a–b" intervals with a last "genus ≥ k" (``interval``). Shapes with undefined genus
    (negative or null) count only under "all"."""
    if mode not in ("cumulative", "interval"):
        raise ValueError(f"bin mode must be 'cumulative' or 'interval', got {mode!r}")
    bins = tuple(sorted(set(int(b) for b in bins)))
    if not bins:
        raise ValueError("--bins needs at least one threshold, e.g. 0,5,10,20")
    if bins[0] < 0:
        raise ValueError(f"--bins thresholds must be >= 0 (undefined genus is -1), got {bins[0]}")
    for r in results:
        if genus_column not in r.frame.columns:
            raise ValueError(f"{r.path}: recon results have no {genus_column!r} column, needed for --by genus")
    al = align_recon(results, metrics)
    g = al.info[genus_column].to_numpy(np.float64)
    defined = np.isfinite(g) & (g >= 0)
    specs = [("all", "all", np.ones(len(g), bool))]
    for i, b in enumerate(bins):
        if mode == "cumulative" or i == len(bins) - 1:
            specs.append((f"genus ≥ {b}", "item", defined & (g >= b)))
        else:
            hi = bins[i + 1] - 1
            lab = f"genus {b}" if hi == b else f"genus {b}–{hi}"
            specs.append((lab, "item", defined & (g >= b) & (g <= hi)))
    rows, vals, cnts, cis = [], [], [], []
    for label, kind, mask in specs:
        v, c, ci = _group_means(al, metrics, mask, label)
        rows.append(Row(label, kind, int(mask.sum())))
        vals.append(v)
        cnts.append(c)
        cis.append(ci)
    n_undef = int((~defined).sum())
    notes = list(al.notes)
    notes.append(f"Genus from column '{genus_column}'; {n_undef} shapes with undefined genus count only under 'all'.")
    datasets = al.info["dataset"].dropna().unique() if "dataset" in al.info else []
    header = _dataset_label(datasets[0]) if len(datasets) == 1 else "genus"  # paper: "Thingi10K"
    return Table(title or f"Reconstruction by genus ({genus_column})", "genus", header, "# shapes", al.methods,
                 [MetricSpec.of(m) for m in metrics], rows, np.stack(vals), np.stack(cnts),
                 notes + [CI_NOTE] + list(extra_notes), "stacked", ci=np.stack(cis))


def _dataset_label(name: object) -> str:
    known = {"thingi10k": "Thingi10K", "shapenet": "ShapeNet", "shapenet_v1": "ShapeNet v1",
             "shapenet_v2": "ShapeNet v2"}
    return known.get(str(name).lower(), "genus")


def gen_category_table(results: list[GenResults], metrics: list[str], *, title: str | None = None,
                       extra_notes: list[str] = ()) -> Table:
    """Set metrics of several methods aligned by category; categories missing for one method are
    left out and named in the notes."""
    assert results and all(isinstance(r, GenResults) for r in results)
    canon = []
    for r in results:
        m = {}
        for name, entry in r.categories.items():
            c = canonical_category(name, entry.get("synset"))
            if c in m:
                raise ValueError(f"{r.path}: categories {m[c][0]!r} and {name!r} are both {c!r}")
            m[c] = (name, entry)
        canon.append(m)
    common = set(canon[0])
    for m in canon[1:]:
        common &= set(m)
    if not common:
        desc = ", ".join(f"{r.path} ({r.method}: {', '.join(sorted(m))})" for r, m in zip(results, canon))
        raise ValueError(f"the methods have no category in common: {desc}")
    notes = []
    for r, m in zip(results, canon):
        extra = sorted(set(m) - common)
        if extra:
            notes.append(f"{r.method}: categories not scored by every method, left out: {', '.join(extra)}.")
    item_rows, vals, cnts, cis = [], [], [], []
    for cat in _category_order(sorted(common)):
        v = np.array([[canon[i][cat][1]["metrics"].get(k, np.nan) for i in range(len(results))] for k in metrics],
                     np.float64)
        cis.append(np.array([[_interval(canon[i][cat][1], k) for i in range(len(results))] for k in metrics],
                            np.float64))
        refs = [canon[i][cat][1]["counts"].get("references") for i in range(len(results))]
        samples = [canon[i][cat][1]["counts"].get("samples") for i in range(len(results))]
        n = refs[0] if refs[0] is not None else None
        if len({x for x in refs if x is not None}) > 1:
            notes.append(f"{cat}: reference counts differ between methods ({', '.join(map(str, refs))}).")
        if any(s is not None for s in samples):
            notes_s = ", ".join(f"{meth} {s}" for meth, s in zip([r.method for r in results], samples)
                                if s is not None)
            notes.append(f"{cat}: samples {notes_s}; references {n}.")
        item_rows.append(Row(cat, "item", None if n is None else int(n)))
        vals.append(v)
        cnts.append(np.full(len(metrics), 0 if n is None else int(n), np.int64))
    rows, allv, allc = list(item_rows), list(vals), list(cnts)
    for row, v, c in _summary_rows(item_rows, vals, cnts):
        rows.append(row)
        allv.append(v)
        allc.append(c)
        cis.append(np.full(v.shape + (2,), np.nan))
    notes.append("Category means are unweighted means of the per-category values.")
    if np.isfinite(np.stack(cis)).any():
        notes.append("± is half the width of the result files' 95% bootstrap intervals (samples and references "
                     "resampled); the means over categories have none.")
    return Table(title or "Generation by category", "category", "category", "# refs", [r.method for r in results],
                 [MetricSpec.of(m) for m in metrics], rows, np.stack(allv), np.stack(allc),
                 notes + list(extra_notes), "wide", ci=np.stack(cis))


def _interval(entry: dict, key: str) -> list[float]:
    """[low, high] of ``key`` from a gen category entry's ``intervals`` ([nan, nan] when absent)."""
    iv = (entry.get("intervals") or {}).get(f"{key}_ci95")
    if isinstance(iv, (list, tuple)) and len(iv) == 2 and all(isinstance(x, (int, float)) for x in iv):
        return [float(iv[0]), float(iv[1])]
    return [np.nan, np.nan]


def build_tables(results: list, metrics: list[str], by: list[str], *, bins=DEFAULT_BINS, bin_mode="cumulative",
                 genus_column="source_genus", extra_notes: list[str] = ()) -> list[Table]:
    """The tables of one report, one per entry of ``by`` (``category`` / ``genus``)."""
    tables = []
    for b in by:
        if b == "category":
            if isinstance(results[0], GenResults):
                tables.append(gen_category_table(results, metrics, extra_notes=extra_notes))
            else:
                tables.append(category_table(results, metrics, extra_notes=extra_notes))
        elif b == "genus":
            if isinstance(results[0], GenResults):
                raise ValueError(f"{results[0].path}: gen results are per category; --by genus needs per-shape "
                                 f"recon results")
            tables.append(genus_table(results, metrics, bins=bins, mode=bin_mode, genus_column=genus_column,
                                      extra_notes=extra_notes))
        else:
            raise ValueError(f"--by must be 'category' or 'genus', got {b!r}")
    return tables
