"""Read the result files that ``score recon`` and ``score gen`` write (docs/CONTRACTS.md).

* recon: Parquet (or CSV without metadata), one row per reference shape, key-value metadata
  ``gem3d_bench.kind = recon_results`` and ``gem3d_bench.meta`` (JSON).
* gen: JSON ``{"kind": "gen_results", "categories": {name: {"synset", "metrics", "counts"}}, ...}``.

The kind is detected from the file's own metadata, never from its name. Every problem with a
file is one ``ValueError`` line that names the file and the problem.

Schema versions (``schema_version``; a file without one is version 1). A version this module does not
know — written by a newer gem3d-bench — is refused with a :class:`~gem3d_bench.common.errors.UserError`
naming the file, its version and the versions read here, instead of being misread silently:

* recon (:data:`RECON_VERSIONS`), in ``gem3d_bench.meta`` of the Parquet file or in the CSV's
  ``<file>.meta.json``: 1 — one row per reference shape, the columns of CONTRACTS.md.
* gen (:data:`GEN_VERSIONS`), the JSON's top-level key: 1 — the first layout; 2 — timing keys named
  ``seconds_<what>``, ``normalize`` spelled ``unit_cube`` / ``unit_sphere`` (the metrics read here are the same).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from gem3d_bench.common.errors import UserError
from gem3d_bench.metrics import registry

RECON_KIND = "recon_results"
GEN_KIND = "gen_results"
KIND_KEY = b"gem3d_bench.kind"
META_KEY = b"gem3d_bench.meta"
# the schema versions read here (module docstring); scoring writes the newest of each
RECON_VERSIONS = (1,)
GEN_VERSIONS = (1, 2)

# Non-metric columns of a recon results file (CONTRACTS.md); everything else is a metric candidate.
BASE_COLUMNS = ("shape_id", "dataset", "category", "synset", "split", "genus", "source_genus", "status", "reason")
REQUIRED_RECON = ("shape_id", "status")


@dataclass
class ReconResults:
    """Per-shape results of one method.

    frame : DataFrame indexed by ``shape_id`` (unique) with the base columns present in the file
        and one float64 column per metric in ``metrics``
    metrics : metric column names found in the file, in file order (registered names only)
    ignored : numeric columns that are neither base columns nor registered metrics
    """

    path: Path
    method: str
    frame: pd.DataFrame
    metrics: list[str]
    meta: dict = field(default_factory=dict)
    ignored: list[str] = field(default_factory=list)
    kind: str = RECON_KIND


@dataclass
class GenResults:
    """Per-category set metrics of one method.

    categories : ``{name: {"synset": str | None, "metrics": {metric: float}, "counts": {...}}}``
    metrics : metric names found in any category, in first-seen order (registered names only)
    """

    path: Path
    method: str
    categories: dict[str, dict]
    metrics: list[str]
    meta: dict = field(default_factory=dict)
    ignored: list[str] = field(default_factory=list)
    kind: str = GEN_KIND


Results = ReconResults | GenResults


def load_results(path: str | Path, name: str | None = None) -> Results:
    """Load one result file, detecting its kind from its metadata.

    path : a ``.parquet`` or ``.csv`` recon file or a ``.json`` gen file
    name : the method's display name; default: the file's metadata ``method``, else the file stem
    """
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: results file not found")
    if p.is_dir():
        raise ValueError(f"{p}: is a folder, expected a results file (.parquet, .csv or .json)")
    suffix = p.suffix.lower()
    if suffix in (".parquet", ".pq"):
        return _load_parquet(p, name)
    if suffix == ".json":
        return _load_json(p, name)
    if suffix == ".csv":
        return _load_csv(p, name)
    raise ValueError(f"{p}: unknown results file type {suffix!r} (expected .parquet, .csv or .json)")


def check_schema_version(p: Path, doc: dict, known: tuple[int, ...], what: str) -> int:
    """The ``schema_version`` of ``doc`` (1 when absent); a UserError naming ``p`` when it is not one of
    ``known``."""
    v = doc.get("schema_version", 1) if isinstance(doc, dict) else 1
    if v in known and not isinstance(v, bool):
        return int(v)
    newest = max(known)
    read = ", ".join(map(str, known))
    if isinstance(v, int) and not isinstance(v, bool) and v > newest:
        raise UserError(f"{p}: {what} schema_version {v} is newer than this gem3d-bench reads ({read}); "
                        "upgrade gem3d-bench to report it")
    raise UserError(f"{p}: {what} schema_version {v!r} is not one this gem3d-bench reads ({read})")


def _load_parquet(p: Path, name: str | None) -> ReconResults:
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(p)
    except Exception as e:  # pyarrow raises several types for broken files
        raise ValueError(f"{p}: not a readable Parquet file ({type(e).__name__}: {_first_line(e)})") from None
    kv = table.schema.metadata or {}
    kind = kv.get(KIND_KEY, b"").decode() or None
    if kind != RECON_KIND:
        got = repr(kind) if kind else "no 'gem3d_bench.kind' metadata"
        raise ValueError(f"{p}: not a recon results file (kind {got}, expected {RECON_KIND!r}; "
                         f"write it with 'gem3d-bench score recon')")
    meta = {}
    if META_KEY in kv:
        try:
            meta = json.loads(kv[META_KEY].decode())
        except json.JSONDecodeError:
            raise ValueError(f"{p}: metadata 'gem3d_bench.meta' is not valid JSON") from None
    check_schema_version(p, meta, RECON_VERSIONS, "recon results")
    return _recon_from_frame(p, table.to_pandas(), meta, name)


def _load_csv(p: Path, name: str | None) -> ReconResults:
    side = p.with_name(p.name + ".meta.json")  # score recon's metadata of a CSV (absent: a hand-made CSV)
    if side.is_file():
        try:
            side_meta = json.loads(side.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{side}: metadata of {p.name} is not valid JSON ({_first_line(e)})") from None
        check_schema_version(side, side_meta, RECON_VERSIONS, "recon results")
    try:
        df = pd.read_csv(p, dtype={"shape_id": str, "category": str, "synset": str, "split": str,
                                   "status": str, "reason": str, "dataset": str})
    except Exception as e:
        raise ValueError(f"{p}: not a readable CSV file ({type(e).__name__}: {_first_line(e)})") from None
    if "shape_id" not in df.columns or "status" not in df.columns:
        raise ValueError(f"{p}: not a recon results CSV (needs columns shape_id and status; "
                         f"has {', '.join(map(str, df.columns[:8]))})")
    return _recon_from_frame(p, df, {}, name)


def _recon_from_frame(p: Path, df: pd.DataFrame, meta: dict, name: str | None) -> ReconResults:
    for col in REQUIRED_RECON:
        if col not in df.columns:
            raise ValueError(f"{p}: recon results lack the required column {col!r}")
    if len(df) == 0:
        raise ValueError(f"{p}: recon results file has no rows")
    df = df.copy()
    df["shape_id"] = df["shape_id"].astype(str)
    dup = df["shape_id"][df["shape_id"].duplicated()]
    if len(dup):
        raise ValueError(f"{p}: shape_id {dup.iloc[0]!r} appears more than once ({dup.nunique()} duplicated ids)")
    df["status"] = df["status"].astype(object).where(df["status"].notna(), "missing").astype(str)
    metrics, ignored = [], []
    for col in df.columns:
        if col in BASE_COLUMNS:
            continue
        if registry.is_metric(col):
            info = registry.lookup(col)
            if info.kind != "recon":
                raise ValueError(f"{p}: column {col!r} is a {info.kind} metric, not a per-shape recon metric")
            try:
                df[col] = pd.to_numeric(df[col], errors="raise").astype(np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{p}: metric column {col!r} is not numeric") from None
            metrics.append(col)
        else:
            ignored.append(col)  # e.g. timings a scorer may add; never a table column
    if not metrics:
        raise ValueError(f"{p}: recon results have no metric column (known metrics: "
                         f"{', '.join(_known('recon'))})")
    for col in ("genus", "source_genus"):
        if col in df.columns:
            df[col] = pd.to_numeric(df[col], errors="coerce").astype(np.float64)
    method = name or str(meta.get("method") or p.stem)
    return ReconResults(path=p, method=method, frame=df.set_index("shape_id", drop=False),
                        metrics=metrics, meta=meta, ignored=ignored)


def _load_json(p: Path, name: str | None) -> GenResults:
    try:
        doc = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{p}: not valid JSON ({_first_line(e)})") from None
    kind = doc.get("kind") if isinstance(doc, dict) else None
    if kind != GEN_KIND:
        got = repr(kind) if kind else "no 'kind' key"
        raise ValueError(f"{p}: not a gen results file (kind {got}, expected {GEN_KIND!r}; "
                         f"write it with 'gem3d-bench score gen')")
    check_schema_version(p, doc, GEN_VERSIONS, "gen results")
    cats = doc.get("categories")
    if not isinstance(cats, dict) or not cats:
        raise ValueError(f"{p}: gen results have no 'categories' (expected a non-empty object)")
    metrics, ignored, out = [], [], {}
    for cat, entry in cats.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("metrics"), dict):
            raise ValueError(f"{p}: category {cat!r} has no 'metrics' object")
        vals = {}
        for key, v in entry["metrics"].items():
            if not registry.is_metric(key):
                if key not in ignored:
                    ignored.append(key)
                continue
            info = registry.lookup(key)
            if info.kind != "gen":
                raise ValueError(f"{p}: metric {key!r} of category {cat!r} is a {info.kind} metric, "
                                 f"not a set metric")
            if v is not None and not isinstance(v, (int, float)):
                raise ValueError(f"{p}: metric {key!r} of category {cat!r} is not a number ({v!r})")
            vals[key] = np.nan if v is None else float(v)
            if key not in metrics:
                metrics.append(key)
        out[str(cat)] = {"synset": entry.get("synset"), "metrics": vals, "counts": dict(entry.get("counts") or {}),
                         "intervals": dict(entry.get("intervals") or {})}
    if not metrics:
        raise ValueError(f"{p}: gen results have no known metric (known: {', '.join(_known('gen'))})")
    meta = {k: v for k, v in doc.items() if k != "categories"}
    method = name or str(doc.get("method") or p.stem)
    return GenResults(path=p, method=method, categories=out, metrics=metrics, meta=meta, ignored=ignored)


def protocol_label(r: "Results") -> str:
    """The evaluation protocol a result was scored under: the preset name (``+overrides`` when settings
    were changed), ``custom`` (no preset), or ``unrecorded`` (written before protocols were recorded)."""
    p = r.meta.get("protocol") if isinstance(r.meta, dict) else None
    if not isinstance(p, dict):
        return "unrecorded"
    name = str(p.get("name") or "custom")
    over = p.get("overrides") or []
    return name + ("+" + ",".join(str(o) for o in over) if over else "")


def check_protocols(results: list["Results"], mixed: str = "refuse") -> list[str]:
    """Refuse (``mixed="refuse"``, ValueError naming each file's protocol) or mark (``"mark"``: each method
    name gets `` [<protocol>]``, returns a note) results of different protocols in one table."""
    if mixed not in ("refuse", "mark"):
        raise ValueError(f"--mixed-protocols must be refuse or mark, got {mixed!r}")
    labels = [protocol_label(r) for r in results]
    if len(set(labels)) <= 1:
        return [f"Evaluation protocol: {labels[0]}."] if labels and labels[0] != "unrecorded" else []
    desc = ", ".join(f"{r.path} ({r.method}): {lab}" for r, lab in zip(results, labels))
    if mixed == "refuse":
        raise ValueError(f"the results were scored under different evaluation protocols ({desc}); their numbers "
                         f"are not comparable in one table: re-score under one --protocol, or pass "
                         f"--mixed-protocols mark to show them side by side with the protocol in each column")
    for r, lab in zip(results, labels):
        r.method = f"{r.method} [{lab}]"
    return [f"Columns were scored under different evaluation protocols ({', '.join(sorted(set(labels)))}); each "
            f"column names its own: compare numbers only within one protocol (docs/PROTOCOLS.md)."]


def check_unique_methods(results: list["Results"]) -> None:
    """ValueError when two results have one method name (their columns would be indistinguishable)."""
    seen: dict[str, Path] = {}
    for r in results:
        if r.method in seen:
            raise ValueError(f"{r.path}: method name {r.method!r} is also the name of {seen[r.method]}; "
                             f"give distinct names with --names")
        seen[r.method] = r.path


def load_many(paths: list[str | Path], names: list[str] | None = None, *, unique: bool = True) -> list[Results]:
    """Load several result files of one kind, one per method.

    names : display names in the order of ``paths`` (same length), or None for the files' own
    unique : refuse two files with one method name (``False``: the caller checks after marking protocols)
    """
    if not paths:
        raise ValueError("no results files given")
    if names is not None and len(names) != len(paths):
        raise ValueError(f"--names has {len(names)} names for {len(paths)} results files")
    loaded = [load_results(p, None if names is None else names[i]) for i, p in enumerate(paths)]
    first = loaded[0]
    for r in loaded[1:]:
        if r.kind != first.kind:
            raise ValueError(f"{r.path}: is {r.kind} but {first.path} is {first.kind}; "
                             f"report one kind of results at a time")
    if unique:
        check_unique_methods(loaded)
    return loaded


def select_metrics(results: list[Results], requested: list[str] | None) -> tuple[list[str], list[str]]:
    """The metric columns to report, and notes about metrics left out.

    requested : explicit names (each must be registered and present in every file), or None for
        the metrics present in every file, in registry order
    """
    if requested:
        for m in requested:
            registry.lookup(m)  # unknown names: ValueError listing the known ones
            info = registry.lookup(m)
            if info.kind != results[0].kind.split("_")[0]:
                raise ValueError(f"metric {m!r} is a {info.kind} metric; {results[0].path} holds "
                                 f"{results[0].kind}")
        for r in results:
            for m in requested:
                if m not in r.metrics:
                    raise ValueError(f"{r.path}: has no metric {m!r} (it has: {', '.join(r.metrics)})")
        return list(requested), []
    common = [m for m in results[0].metrics if all(m in r.metrics for r in results[1:])]
    if not common:
        raise ValueError("the results files share no metric: "
                         + "; ".join(f"{r.path}: {', '.join(r.metrics)}" for r in results))
    order = list(registry.all_metrics())
    common.sort(key=lambda m: (order.index(m.split("@", 1)[0]), m))
    notes = []
    for r in results:
        extra = [m for m in r.metrics if m not in common]
        if extra:
            notes.append(f"{r.method}: metrics not in every file, left out: {', '.join(extra)}")
    return common, notes


def _known(kind: str) -> list[str]:
    return sorted(n for n, i in registry.all_metrics().items() if i.kind == kind)


def _first_line(e: BaseException) -> str:
    s = str(e).strip().splitlines()
    return s[0] if s else type(e).__name__
