"""``gem3d-bench inspect DATASET``: counts per category/split/genus/licence, failures, columns, timings, config.

The report (``--json`` prints it whole) has ``columns``: one ``{"name", "dtype", "shape", "doc"}`` per
stored column, ``shape`` the per-shape array shape (-1 = varies per shape) or None for a scalar; and
``seconds_by_stage``: ``{stage: {"median", "mean", "max", "total", "n"}}`` from the stored
``seconds_<stage>`` columns (one timing column per stage), accumulated in float64; ``by_license``:
``{licence: shapes}`` (``unknown`` = no licence), largest first; ``worst_quality``: the 10 shapes of lowest
``visibility_coverage`` (ties: highest ``medial_envelope_miss``), each ``{"shape_id", <quality column>: value}``.
"""
from __future__ import annotations

import json
import sys

import numpy as np
import typer


def _columns(ds) -> list[dict]:
    keep = set(ds.columns)  # without columns an older schema wrote and the reader retires
    return [{"name": c["name"], "dtype": c["dtype"], "shape": c.get("shape"), "doc": c.get("doc", "")}
            for c in ds.manifest["columns"] if c["name"] in keep]


def _seconds_by_stage(df) -> dict:
    out = {}
    for c in df.columns:
        if not c.startswith("seconds_"):
            continue
        v = df[c].dropna().to_numpy(np.float64)
        if len(v):
            out[c[len("seconds_"):]] = {"median": float(np.median(v)), "mean": float(v.mean()),
                                        "max": float(v.max()), "total": float(v.sum()), "n": int(len(v))}
    return out


QUALITY = ("visibility_coverage", "medial_envelope_miss")  # per-shape quality columns (issue 21)
WORST = 10


def _worst_quality(df) -> list[dict]:
    """The ``WORST`` shapes by visibility coverage (lowest first; then by envelope miss, highest first)."""
    cols = [c for c in QUALITY if c in df]
    if not cols:
        return []
    key = df.assign(_c=df.get("visibility_coverage", 1.0), _m=-df.get("medial_envelope_miss", 0.0).fillna(0.0))
    worst = key.sort_values(["_c", "_m"], na_position="first").head(WORST)
    return [{"shape_id": r["shape_id"], **{c: (None if r[c] != r[c] else float(r[c])) for c in cols}}
            for _, r in worst.iterrows()]


def dataset_report(path: str) -> dict:
    from ..pipelines.process import unstored_columns
    from ..store.reader import open_dataset

    ds = open_dataset(path)
    scalar = [c for c in ("shape_id", "category", "split", "genus", "source_genus", "is_watertight", "license")
              if c in ds.columns]
    scalar += [c for c in ds.columns if c.startswith("seconds_")]
    scalar += [c for c in QUALITY if c in ds.columns]
    df = ds.shapes(columns=scalar) if len(ds) else None
    fails = ds.failures()
    listing = ds.manifest.get("listing", {})
    rep = {
        "path": str(ds.path), "status": ds.manifest.get("status"), "config_hash": ds.manifest["config_hash"],
        "schema_version": ds.manifest["schema_version"], "toolkit_version": ds.manifest["toolkit_version"],
        "frame": ds.frame, "shapes": len(ds), "failures": int(len(fails)),
        "shards": {"complete": len(ds._shape_files), "planned": ds.manifest["num_shards"]},
        "stages": list(ds.config["stages"]), "config": ds.config,
        # per-stage fingerprints (datasets made before them: none): what a changed config recomputes
        "stage_fingerprints": ds.manifest.get("stage_fingerprints", {}),
        "columns": _columns(ds), "seconds_by_stage": {},
        # columns the storage options left out (a training store: stages.watertight.store_mesh=false ...)
        "not_stored": unstored_columns(ds.config.get("stages", {})),
        "by_category_split": {}, "by_genus": {}, "by_license": {}, "failures_by_stage": {},
        "missing_from_disk": listing.get("missing_from_disk", {}),
        # what the listing left out or decided (absent from datasets written before they were counted)
        "unreadable_folders": listing.get("unreadable_folders", []),
        "broken_links": listing.get("broken_links", []),
        "split_overlaps": listing.get("split_overlaps", {}),
        "split_overlap_models": int(listing.get("split_overlap_models", 0)),
        "split_overlap_examples": listing.get("split_overlap_examples", []),
    }
    if df is not None and len(df):
        g = df.fillna({"split": "(none)"}).groupby(["category", "split"], dropna=False).size()
        rep["by_category_split"] = {f"{c}/{s}": int(n) for (c, s), n in g.items()}
        if "genus" in df:
            rep["by_genus"] = {str(k): int(v) for k, v in df["genus"].value_counts().sort_index().items()}
        if "is_watertight" in df:
            rep["watertight_fraction"] = float(df["is_watertight"].mean())
        if "license" in df:
            from ..datasets.licenses import license_counts

            rep["by_license"] = license_counts(df["license"].where(df["license"].notna(), None).tolist())
        rep["seconds_by_stage"] = _seconds_by_stage(df)
        rep["worst_quality"] = _worst_quality(df)
    if len(fails):
        rep["failures_by_stage"] = {str(k): int(v) for k, v in fails["stage"].value_counts().items()}
        rep["failure_examples"] = [
            {"shape_id": r.shape_id, "stage": r.stage, "message": str(r.message)[:200]}
            for r in fails.head(10).itertuples()]
    return rep


def _count_table(title: str, headers: tuple[str, str], counts: dict, right: bool = False):
    """A two-column rich table: key (escaped: it may come from users' files) → count."""
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=title)
    t.add_column(headers[0], justify="right" if right else "left")
    t.add_column(headers[1], justify="right")
    for k, v in counts.items():
        t.add_row(escape(str(k)), str(v))
    return t


def register(app: typer.Typer) -> None:
    @app.command()
    def inspect(path: str = typer.Argument(..., help="dataset folder made by preprocess"),
                json_out: bool = typer.Option(False, "--json", help="machine-readable output"),
                show_config: bool = typer.Option(False, "--config", help="print the full config"),
                verbose: bool = typer.Option(False, "--verbose", help="also the columns with shapes and dtypes, "
                                             "and split entries with no model on disk per split")):
        """Counts per category/split/genus, failures by stage, timings, columns and the config of a dataset."""
        rep = dataset_report(path)
        if json_out:
            sys.stdout.write(json.dumps(rep, indent=1) + "\n")
            return
        from rich.console import Console
        from rich.markup import escape as esc  # every name below comes from the user's files
        from rich.table import Table

        con = Console()
        con.print(f"[bold]{esc(rep['path'])}[/bold]  status={rep['status']}  shapes={rep['shapes']}  "
                  f"failures={rep['failures']}  shards={rep['shards']['complete']}/{rep['shards']['planned']}  "
                  f"frame={rep['frame']}  config={rep['config_hash']}")
        con.print(f"stages: {esc(', '.join(rep['stages']))}")
        if rep["not_stored"]:
            con.print(f"not stored (storage options; the model does not read them, score recon needs the mesh): "
                      f"{esc(', '.join(rep['not_stored']))}", soft_wrap=True)
        if rep["stage_fingerprints"]:
            con.print("stage fingerprints: " + esc(", ".join(f"{k} {v}" for k, v in rep["stage_fingerprints"].items())),
                      soft_wrap=True)
        t = Table(title="shapes per category / split")
        t.add_column("category")
        t.add_column("split")
        t.add_column("shapes", justify="right")
        for k, v in rep["by_category_split"].items():
            c, s = k.split("/", 1)
            t.add_row(esc(c), esc(s), str(v))
        con.print(t)
        if rep["by_genus"]:
            con.print(_count_table("processed-mesh genus (-1 = not closed)", ("genus", "shapes"), rep["by_genus"],
                                   right=True))
        if rep["by_license"] and set(rep["by_license"]) != {"unknown"}:
            con.print(_count_table("shapes per licence", ("licence", "shapes"), rep["by_license"]))
        if rep["failures_by_stage"]:
            con.print(_count_table("failures by stage", ("stage", "count"), rep["failures_by_stage"]))
            for ex in rep.get("failure_examples", []):
                con.print(f"  {esc(ex['shape_id'])} {esc('[' + ex['stage'] + ']')}: {esc(ex['message'])}")
        if rep["seconds_by_stage"]:
            st = Table(title="seconds per stage")
            for c in ("stage", "median", "mean", "max", "total"):
                st.add_column(c, justify="right" if c != "stage" else "left")
            for k, v in rep["seconds_by_stage"].items():
                st.add_row(esc(k), f"{v['median']:.3f}", f"{v['mean']:.3f}", f"{v['max']:.3f}", f"{v['total']:.1f}")
            con.print(st)
        if rep.get("worst_quality"):
            cols = [c for c in QUALITY if c in rep["worst_quality"][0]]
            wt = Table(title="worst shapes by quality (ShapeDataset(min_coverage=...) skips those below a coverage)")
            wt.add_column("shape")
            for c in cols:
                wt.add_column(c, justify="right")
            for r in rep["worst_quality"]:
                wt.add_row(esc(str(r["shape_id"])), *("-" if r[c] is None else f"{r[c]:.4f}" for c in cols))
            con.print(wt)
        if verbose:
            ct = Table(title="columns")
            for c in ("column", "dtype", "shape", "doc"):
                ct.add_column(c)
            for c in rep["columns"]:
                shape = "scalar" if not c["shape"] else "(" + ", ".join(str(x) for x in c["shape"]) + ")"
                ct.add_row(esc(c["name"]), c["dtype"], shape, esc(c["doc"] or ""))
            con.print(ct)
        if rep["missing_from_disk"]:
            from .preprocess import missing_from_disk_line

            con.print(esc(missing_from_disk_line(rep["missing_from_disk"], verbose)), soft_wrap=True)
        for key, what in (("unreadable_folders", "unreadable folder(s)"), ("broken_links", "broken symlink(s)")):
            if rep[key]:
                shown = rep[key] if verbose else rep[key][:3]
                con.print(esc(f"{len(rep[key])} {what} not listed: "
                              + "; ".join(f"{p} ({why})" for p, why in shown)
                              + ("" if verbose or len(rep[key]) <= 3 else "; …")), soft_wrap=True)
        if rep["split_overlap_models"]:
            from ..datasets.shapenet import split_overlap_line

            con.print(esc(split_overlap_line(rep["split_overlap_models"], rep["split_overlaps"],
                                             rep["split_overlap_examples"])), soft_wrap=True)
        if show_config:
            con.print_json(json.dumps(rep["config"]))
