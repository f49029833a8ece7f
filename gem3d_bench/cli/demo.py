"""``gem3d-bench demo``: the embedded default, end to end, without ../shared.

Generates procedural shapes of known genus, preprocesses them through every stage,
prints a per-shape table (genus kept?), scores the inputs against the processed
(watertight) meshes with ``score recon`` — a measure of how much the watertighting moved
the surface —, trains the tiny GEM3D autoencoder on the train split, reconstructs the test
split with it and scores that too ("GEM3D-tiny"), and builds a genus-binned report
(Markdown, LaTeX, CSV, HTML) with both rows.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import typer


def run_demo(out: str, workers: int | None = None, progress: bool = True, model: bool = True) -> dict:
    from ..datasets.procedural import make_demo_shapes
    from ..pipelines import run_preprocess
    from ..store.reader import open_dataset

    out_p = Path(out)
    meshes = make_demo_shapes(out_p / "meshes")
    raw = {"dataset": {"kind": "folder", "root": str(meshes.resolve())}, "shard_size": 8,
           "runner": {"workers": workers or 0}}
    summary = run_preprocess(raw, out_p / "dataset", progress=progress)
    ds = open_dataset(out_p / "dataset")
    cols = [c for c in ("shape_id", "category", "split", "source_genus", "genus", "num_components",
                        "is_watertight", "medial_num_full", "seconds_total") if c in ds.columns]
    df = ds.shapes(columns=cols)
    result = {"dataset": str(out_p / "dataset"), "summary": summary.to_dict(), "shapes": df.to_dict("records"),
              "failures": ds.failures().to_dict("records")}
    if "genus" in df:
        kept = (df["genus"] == df["source_genus"]) & (df["source_genus"] >= 0)
        result["genus_kept"] = int(kept.sum())
        result["genus_known"] = int((df["source_genus"] >= 0).sum())
    if model:
        result["model"] = train_and_reconstruct(out_p, progress=progress)
    result.update(score_and_report(out_p, meshes, recon=out_p / "recon" if model else None))
    return result


def train_and_reconstruct(out_p: Path, progress: bool = True) -> dict:
    """The tiny GEM3D autoencoder trained on the demo's train split, then the test split reconstructed."""
    import torch

    from ..model.generate import reconstruct
    from ..model.training import train

    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, min(2, threads)))
    try:
        # every released training rule (the tiny preset's learning rate keeps the decoder's sigmoid out of
        # saturation on these shapes: docs/MODEL.md, "The tiny preset")
        summary = train("autoencoder", out_p / "dataset", out_p / "runs" / "ae", config="tiny", overwrite=True,
                        device="cpu", progress=progress)
        # CPU-sized decoding: 512 of the 2048 medial points, 250 bound directions, a 96³ grid
        rec = reconstruct(out_p / "runs" / "ae", out_p / "dataset", out_p / "recon", split="test",
                          resolution=96, num_medial=512, bound_dirs=250, device="cpu", progress=progress)
    finally:
        torch.set_num_threads(threads)
    return {"train": {k: summary[k] for k in ("steps", "seconds_total", "first", "last", "num_parameters")},
            "reconstruct": rec}


def score_and_report(out_p: Path, meshes: Path, recon: Path | None = None) -> dict:
    """The raw procedural meshes (and the GEM3D-tiny reconstructions) scored against the dataset, a report."""
    from ..reports import formats, make_report
    from ..scoring.recon import ReconConfig, score_recon
    from ..scoring.results import metadata, write_results

    cfg = ReconConfig(pred=str(meshes), ref=str(out_p / "dataset"), points=20_000, pred_frame="raw",
                      method="inputs-vs-watertight")
    df, summary = score_recon(cfg)
    results = write_results(df, out_p / "results" / "recon.parquet", metadata(cfg, summary))
    inputs, names = [results], ["inputs-vs-watertight"]
    out = {}
    if recon is not None:
        mcfg = ReconConfig(pred=str(recon), ref=str(out_p / "dataset"), points=20_000, splits=["test"],
                           method="GEM3D-tiny")
        mdf, msummary = score_recon(mcfg)
        inputs.append(write_results(mdf, out_p / "results" / "recon_gem3d_tiny.parquet", metadata(mcfg, msummary)))
        names.append("GEM3D-tiny")
        out["gem3d_tiny_results"] = str(inputs[-1])
        out["gem3d_tiny_summary"] = msummary
    tables, files = make_report(inputs, out_p / "report", names=names, by=["genus", "category"],
                                bins=(0, 1, 2, 3, 5), genus_column="source_genus", dataset=out_p / "dataset",
                                formats_=["md", "csv", "tex", "html", "json"], title="gem3d-bench demo")
    # the terminal gets methods as columns and metrics as row blocks (fits TERMINAL_WIDTH); the files keep
    # the paper's wide layout
    terminal = "\n".join(formats.to_markdown(t, "stacked") for t in tables)
    return {"results": str(results), "report": {k: str(v) for k, v in files.items()},
            "report_terminal": terminal, "recon_summary": summary, **out}


TERMINAL_WIDTH = 100  # columns of the summary printed when stdout is not a terminal


def register(app: typer.Typer) -> None:
    @app.command()
    def demo(out: str = typer.Option("demo_out", help="output folder"),
             workers: int = typer.Option(0, help="worker processes (0 = cores)"),
             json_out: bool = typer.Option(False, "--json", help="machine-readable summary on stdout")):
        """Run the whole toolkit on procedural shapes of known genus (works offline, no ../shared)."""
        from rich.console import Console
        from rich.markup import escape as esc  # paths, ids and messages are not markup
        from rich.table import Table

        con = Console(stderr=json_out, width=None if sys.stdout.isatty() else TERMINAL_WIDTH)
        res = run_demo(out, workers)
        t = Table(title=f"demo dataset: {esc(str(res['dataset']))}")
        for c in ("shape", "split", "genus (known)", "genus (processed)", "kept", "watertight", "medial pts",
                  "seconds"):
            t.add_column(c)
        for r in res["shapes"]:
            kept = r.get("genus") == r.get("source_genus")
            t.add_row(esc(r["shape_id"]), esc(str(r.get("split"))), str(r.get("source_genus")), str(r.get("genus", "-")),
                      "yes" if kept else "[red]no[/red]", str(r.get("is_watertight", "-")),
                      str(r.get("medial_num_full", "-")), f"{r.get('seconds_total', 0):.2f}")
        con.print(t)
        if "genus_kept" in res:
            con.print(f"genus kept on {res['genus_kept']}/{res['genus_known']} shapes")
        for f in res["failures"]:
            con.print(f"[red]failed[/red] {esc(f['shape_id'])} {esc('[' + f['stage'] + ']')}: {esc(f['message'])}")
        con.print(res["report_terminal"], markup=False)
        con.print(f"full tables (wide layout, every format): {esc(str(Path(res['report'].get('md', '')).parent))}")
        con.print(f"dataset written to [bold]{esc(str(res['dataset']))}[/bold] — inspect it with "
                  f"`gem3d-bench inspect {esc(str(res['dataset']))}`")
        con.print(f"per-shape scores: {esc(str(res['results']))}")
        con.print("report (HTML with plots and a gallery of medial points): "
                  f"[bold]{esc(str(res['report'].get('html')))}[/bold]")
        if json_out:
            sys.stdout.write(json.dumps(res, indent=1, default=str) + "\n")
