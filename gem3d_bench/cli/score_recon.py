"""``gem3d-bench score recon``: CD / F1 / IoU (/ EMD) of reconstructions against a dataset.

Option defaults and checks are :class:`~gem3d_bench.scoring.config.ReconConfig`'s (one definition).
``--out`` is a results file (never a folder or an input), checked before scoring and written atomically;
a full disk or a read-only output is one line (exit 2) and leaves no partial or temp file.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from ..common.device import DEVICE_HELP
from ..scoring.config import EMD_CHOICES, PRED_FRAMES, SAMPLING_CHOICES, ReconConfig, default
from ..scoring.protocols import RECON_PROTOCOLS

# CLI parameter → ReconConfig field, for the settings a --protocol preset fills
_PRESET_PARAMS = {"points": "points", "eval_frame": "eval_frame", "threshold": "fscore_threshold",
                  "iou_resolution": "iou_resolution", "emd": "emd", "sampling": "sampling"}


def _print_table(summary: dict, names: list[str], console) -> None:
    from rich.markup import escape as esc  # method, categories, ids and file names are the user's
    from rich.table import Table

    from ..metrics.registry import lookup

    t = Table(title=f"score recon: {esc(str(summary['method']))} (means over ok shapes)")
    t.add_column("category")
    t.add_column("n", justify="right")
    for m in names:
        t.add_column(lookup(m).label + " " + lookup(m).arrow, justify="right")

    def fmt(v, m):
        return "-" if v is None else f"{v * lookup(m).display_scale:.2f}"

    for cat, d in sorted(summary["categories"].items()):
        t.add_row(esc(str(cat)), str(d["n"]), *[fmt(d[m], m) for m in names])
    ok = summary["counts"].get("ok", 0)
    t.add_row("[bold]all[/bold]", str(ok), *[fmt(summary["means"][m], m) for m in names])
    console.print(t)
    iv = summary.get("intervals") or {}
    cis = [f"{lookup(m).label} [{fmt(iv[m + '_ci95'][0], m)}, {fmt(iv[m + '_ci95'][1], m)}]" for m in names
           if iv.get(m + "_ci95")]
    if cis:
        boot = summary.get("bootstrap") or {}
        console.print(f"95% bootstrap intervals of the means ({boot.get('replicates')} replicates over shapes): "
                      + esc("; ".join(cis)))
    if summary.get("scope_note"):
        console.print(esc(summary["scope_note"]))
    counts = ", ".join(f"{k} {v}" for k, v in sorted(summary["counts"].items()))
    console.print(f"{summary['references']} reference shapes: {counts} (coverage {summary['coverage'] * 100:.1f}%; "
                  "non-ok shapes are excluded from the means)")
    for r in summary["not_ok"][:20]:
        console.print(f"  [yellow]{esc(r['status'])}[/yellow] {esc(r['shape_id'])}: {esc(str(r['reason']))}")
    if len(summary["not_ok"]) > 20:
        console.print(f"  … and {len(summary['not_ok']) - 20} more (see the output file)")
    if summary["unmatched_predictions"]:
        u = summary["unmatched_predictions"]
        console.print(f"{len(u)} prediction file(s) match no reference shape: " + esc(", ".join(u[:20]))
                      + (" …" if len(u) > 20 else ""))
    if summary["duplicate_predictions"]:
        console.print(f"ignored duplicate predictions: {esc(', '.join(summary['duplicate_predictions'][:20]))}")


def _csv(text: str | None) -> list[str] | None:
    return [c.strip() for c in text.split(",") if c.strip()] if text else None


def register(score_app: typer.Typer) -> None:
    D = ReconConfig

    @score_app.command("recon")
    def recon(
        ctx: typer.Context,
        pred: Path = typer.Option(..., "--pred", help="folder of reconstructions: meshes (ply/obj/off/stl/glb) or "
                                  "point clouds (npy/npz/xyz/ply), named by shape_id (see scoring.predictions)"),
        ref: Path = typer.Option(..., "--ref", help="preprocessed reference dataset (gem3d-bench preprocess)"),
        points: int = typer.Option(default(D, "points"), "--points", help="surface samples per shape and side"),
        out: Path = typer.Option(Path("results/recon.parquet"), "--out", help="per-shape results (.parquet or .csv)"),
        pred_frame: Optional[str] = typer.Option(default(D, "pred_frame"), "--pred-frame",
                                                 help=f"frame of the predictions: {' | '.join(PRED_FRAMES)} "
                                                      "(default: the dataset's frame)"),
        eval_frame: str = typer.Option(default(D, "eval_frame"), "--eval-frame",
                                       help="frame metrics are computed in (default [-1,1]^3 as GEM3D Tables 2-3)"),
        threshold: Optional[float] = typer.Option(
            default(D, "fscore_threshold"), "--fscore-threshold",
            help="F-score threshold in the eval frame (default: the paper's 0.02 x half extent)"),
        iou_resolution: int = typer.Option(default(D, "iou_resolution"), "--iou-resolution",
                                           help="IoU grid resolution"),
        emd: str = typer.Option(default(D, "emd"), "--emd",
                                help=f"EMD on FPS-2048 samples: {' | '.join(EMD_CHOICES)} "
                                     "(approx = Fan et al., as PointFlow; approx_f32 = the same with float32 weights, within "
                                     "5e-6 relative, ~1.6x faster)"),
        method: Optional[str] = typer.Option(None, "--method", help="method name (default: the --pred folder name)"),
        seed: int = typer.Option(default(D, "seed"), "--seed", help="seed of surface sampling"),
        category: Optional[str] = typer.Option(None, "--category", help="only these categories (comma-separated)"),
        split: Optional[str] = typer.Option(None, "--split", help="only these splits (comma-separated)"),
        match: Optional[str] = typer.Option(
            default(D, "match"), "--match",
            help="regex with a named group 'id' searched in each file's relative path without suffix, e.g. "
                 "'(?P<id>[0-9]+)_rec' (replaces the naming rules)"),
        min_coverage: float = typer.Option(
            default(D, "min_coverage"), "--min-coverage",
            help="refuse (exit 2) when fewer than this share of the selected references has a file"),
        protocol: Optional[str] = typer.Option(
            None, "--protocol", help=f"named evaluation protocol: {' | '.join(RECON_PROTOCOLS)} (docs/PROTOCOLS.md); "
                                     "options given explicitly override it and are recorded"),
        sampling: str = typer.Option(default(D, "sampling"), "--sampling",
                                     help=f"surface samples: {' | '.join(SAMPLING_CHOICES)} (fps: FPS of a uniform "
                                          "sample of 2x the points, GEM3D's protocol)"),
        bootstrap: int = typer.Option(default(D, "bootstrap"), "--bootstrap",
                                      help="bootstrap replicates of the 95% intervals of the means (0: none)"),
        device: Optional[str] = typer.Option(default(D, "device"), "--device",
                                             help=f"torch device for the nearest neighbours: {DEVICE_HELP} "
                                                  "(default: CPU kernels; same numbers)"),
        as_json: bool = typer.Option(False, "--json", help="print a machine-readable summary on stdout"),
    ) -> None:
        """Score a method's reconstructions shape by shape against a dataset (CD, F1, IoU, EMD)."""
        from rich.console import Console
        from rich.markup import escape as esc

        from ..common.atomic import dumps_json
        from ..common.machine import machine_errors
        from ..store.reader import open_dataset
        from ..scoring.recon import BASE, score_recon
        from ..scoring.results import check_output_file, metadata, sidecars, write_results

        cfg = ReconConfig(pred=str(pred), ref=str(ref), points=points, eval_frame=eval_frame, pred_frame=pred_frame,
                          fscore_threshold=threshold, iou_resolution=iou_resolution, emd=emd, seed=seed,
                          method=method, categories=_csv(category), splits=_csv(split), match=match,
                          min_coverage=min_coverage, protocol=protocol, sampling=sampling, bootstrap=bootstrap,
                          device=device)
        from ..scoring.protocols import apply_protocol, get_protocol

        get_protocol(protocol, "recon")  # an unknown name is one line before anything else
        explicit = {field for param, field in _PRESET_PARAMS.items()
                    if getattr(ctx.get_parameter_source(param), "name", "DEFAULT") not in ("DEFAULT", "DEFAULT_MAP")}
        cfg.protocol_overrides = apply_protocol(cfg, explicit)
        cfg.validate()  # before opening the dataset: option mistakes first
        console = Console(stderr=True) if as_json else Console()
        ds = open_dataset(ref)
        # an --out that cannot be written fails now, not after scoring every shape
        check_output_file(out, [pred, ref], also=sidecars(out)[1:])
        with console.status("scoring…"):
            df, summary = score_recon(cfg, ds)
        with machine_errors(f"writing the results {out}"):
            written = write_results(df, out, metadata(cfg, summary))
        summary["out"] = str(written)
        names = [c for c in df.columns if c not in ("pred_file", "seconds_total") and c not in BASE]
        _print_table(summary, names, console)
        console.print(f"per-shape results written to [bold]{esc(str(written))}[/bold]")
        if as_json:
            sys.stdout.write(dumps_json(summary))
