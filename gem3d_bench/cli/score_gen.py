"""``gem3d-bench score gen``: MMD / COV / 1-NNA, FID / KID, precision / recall of generated shapes.

Option defaults and checks are :class:`~gem3d_bench.scoring.config.GenConfig`'s (one definition).
``--out`` is the result JSON (never a folder or an input), checked before scoring and written atomically in
the toolkit's one JSON format; a full disk or a read-only output is one line (exit 2) and leaves no partial
or temp file.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from ..common.device import DEVICE_HELP
from ..scoring.config import (CHAMFER_CHOICES, EMD_CHOICES, EMD_ORDER_CHOICES, NORMALIZE_MODES, SAMPLING_CHOICES,
                              GenConfig, default)
from ..scoring.protocols import GEN_PROTOCOLS

# CLI parameter → GenConfig field, for the settings a --protocol preset fills
_PRESET_PARAMS = {"normalize": "normalize", "points": "points", "sampling": "sampling", "chamfer": "chamfer",
                  "emd": "emd", "emd_order": "emd_order", "split": "split"}


def summary_lines(result: dict) -> list[str]:
    """The terminal summary of a ``gen_results`` dict: one line per category (and reference floor), each
    metric with its 95% interval when there is one, then the result's warnings."""
    def fmt(metrics: dict, intervals: dict) -> str:
        parts = []
        for k, v in metrics.items():
            ci = (intervals or {}).get(f"{k}_ci95")
            parts.append(f"{k}={v:.4g}" + (f" [{ci[0]:.4g}, {ci[1]:.4g}]" if ci else ""))
        return ", ".join(parts)

    lines = [f"protocol: {(result.get('protocol') or {}).get('name', 'unrecorded')}"]
    for name, c in result["categories"].items():
        lines.append(f"{name} ({c['counts']['samples']} samples / {c['counts']['references']} refs): "
                     + fmt(c["metrics"], c.get("intervals")))
        for key in ("1nna_cd", "1nna_emd"):
            d = c.get("details", {}).get(f"{key}_from_50")
            if d is not None:
                lines.append(f"  {key}: {d:+.1f} points from the ideal 50%")
        fl = c.get("reference_floor")
        if fl:
            lines.append(f"  reference floor ({fl['split']}, {fl['counts']['samples']} shapes as samples): "
                         + fmt(fl["metrics"], fl.get("intervals")))
    return lines


def register(score_app: typer.Typer) -> None:
    D = GenConfig

    @score_app.command("gen")
    def gen(
        ctx: typer.Context,
        samples: Path = typer.Option(..., "--samples", help="folder of generated meshes / point clouds "
                                     "(per-category subfolders or '<synset>-*' file names for several categories)"),
        ref: Path = typer.Option(..., "--ref", help="preprocessed dataset folder (gem3d-bench preprocess)"),
        category: str = typer.Option(..., "--category", help="category name(s) or synset id(s), comma-separated; "
                                     "'all' pools every sample against every reference of the split"),
        split: str = typer.Option(default(D, "split"), "--split", help="reference split ('all' for every split)"),
        emd: str = typer.Option(default(D, "emd"), "--emd", help=" | ".join(EMD_CHOICES)),
        emd_order: str = typer.Option(default(D, "emd_order"), "--emd-order",
                                      help=" | ".join(EMD_ORDER_CHOICES) + ": argument order of the approximate "
                                           "EMD (pointflow: match(ref, sample) and full self matrices, as "
                                           "PointFlow's tables; sample_ref_triangle: the earlier variant)"),
        chamfer: str = typer.Option(default(D, "chamfer"), "--chamfer",
                                    help="Chamfer convention: " + " | ".join(CHAMFER_CHOICES)),
        features: str = typer.Option(default(D, "features"), "--features", help="default | pointbert | pointe"),
        pointe_ckpt: Optional[str] = typer.Option(None, "--pointe-ckpt", help="local Point-E pointnet checkpoint "
                                                  "(P-FID / P-IS with --features pointe)"),
        pointbert_ckpt: Optional[str] = typer.Option(None, "--pointbert-ckpt", help="local Point-BERT checkpoint"),
        normalize: str = typer.Option(default(D, "normalize"), "--normalize",
                                      help=" | ".join(NORMALIZE_MODES) + ", applied per cloud to both sides "
                                           "(default unit_cube: bbox centred, longest side 1)"),
        method: Optional[str] = typer.Option(None, "--method", help="method name for the results (default: "
                                             "the samples folder's name)"),
        seed: int = typer.Option(default(D, "seed"), "--seed", help="seed of mesh sampling, KID subsets and PRD"),
        dense_points: Optional[int] = typer.Option(default(D, "dense_points"), "--dense-points",
                                                   help="dense surface sample size before FPS (default: the "
                                                        "dataset's surface stage setting)"),
        feature_cache: Optional[Path] = typer.Option(None, "--feature-cache", help="folder caching features"),
        no_1nna: bool = typer.Option(False, "--no-1nna", help="skip 1-NNA (needs the sample-sample matrices)"),
        kid_subset_size: int = typer.Option(default(D, "kid_subset_size"), "--kid-subset-size",
                                            help="rows per KID subset (smaller sets: warned and recorded)"),
        kid_strict: bool = typer.Option(default(D, "kid_strict"), "--kid-strict",
                                        help="refuse when a set is smaller than --kid-subset-size (torch-fidelity)"),
        prd_enforce_balance: bool = typer.Option(
            default(D, "prd_enforce_balance"), "--prd-enforce-balance",
            help="refuse PRD on unequal sample and reference counts (the reference code's enforce_balance; "
                 "default: warn and record)"),
        device: Optional[str] = typer.Option(default(D, "device"), "--device",
                                             help=f"torch device for the pairwise Chamfer matrices: {DEVICE_HELP} "
                                                  "(default: CPU kernels; EMD always runs on the CPU)"),
        executor: str = typer.Option("local", "--executor", help="local | ray: the pairwise CD/EMD matrices "
                                     "as tiles of Ray tasks (same results)"),
        ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster address (with "
                                                  "--executor ray; default: RAY_ADDRESS, else a local cluster)"),
        protocol: Optional[str] = typer.Option(
            None, "--protocol", help=f"named evaluation protocol: {' | '.join(GEN_PROTOCOLS)} (docs/PROTOCOLS.md); "
                                     "options given explicitly override it and are recorded"),
        points: Optional[int] = typer.Option(default(D, "points"), "--points",
                                             help="points per cloud (default: the references' count)"),
        sampling: str = typer.Option(default(D, "sampling"), "--sampling",
                                     help=" | ".join(SAMPLING_CHOICES) + ": how clouds are reduced to --points"),
        bootstrap: int = typer.Option(default(D, "bootstrap"), "--bootstrap",
                                      help="bootstrap replicates of the 95% intervals (0: none)"),
        reference_floor: Optional[str] = typer.Option(
            None, "--reference-floor", help="another split (e.g. train) scored against the references with the "
                                            "same settings: what 'as good as real data' reads"),
        emd_search: str = typer.Option(default(D, "emd_search"), "--emd-search",
                                       help="pruned | brute (full EMD matrices; needed for EMD intervals)"),
        as_json: bool = typer.Option(False, "--json", help="print the result JSON to stdout"),
        out: Optional[Path] = typer.Option(None, "--out", help="write the result JSON here"),
    ) -> None:
        """Score generated shapes of one or more categories against a dataset's references."""
        from ..common.atomic import dumps_json, write_text_atomic
        from ..common.machine import machine_errors
        from ..scoring.gen import score_generation
        from ..scoring.results import check_output_file

        cats = [c.strip() for c in category.split(",") if c.strip()]
        cfg = GenConfig(samples=samples, ref=ref, categories=cats, split=split, chamfer=chamfer, emd=emd,
                        emd_order=emd_order, features=features, pointbert_ckpt=pointbert_ckpt, normalize=normalize,
                        method=method, seed=seed, dense_points=dense_points, feature_cache=feature_cache,
                        with_1nna=not no_1nna, kid_subset_size=kid_subset_size, kid_strict=kid_strict,
                        prd_enforce_balance=prd_enforce_balance, device=device, protocol=protocol, points=points,
                        sampling=sampling, bootstrap=bootstrap, reference_floor=reference_floor,
                        emd_search=emd_search, pointe_ckpt=pointe_ckpt)
        from ..scoring.protocols import apply_protocol, get_protocol

        get_protocol(protocol, "gen")  # an unknown name is one line before anything else
        explicit = {field for param, field in _PRESET_PARAMS.items()
                    if getattr(ctx.get_parameter_source(param), "name", "DEFAULT") not in ("DEFAULT", "DEFAULT_MAP")}
        cfg.protocol_overrides = apply_protocol(cfg, explicit)
        cfg.validate()  # option mistakes first (UserError), before any work
        if out is not None:  # an --out that cannot be written fails now, not after scoring
            check_output_file(out, [samples, ref, feature_cache])
        result = score_generation(cfg, executor=executor, ray_address=ray_address)
        text = dumps_json(result)
        if out is not None:
            with machine_errors(f"writing the results {out}"):
                write_text_atomic(out, text)
        if as_json:
            sys.stdout.write(text)
        # the same summary with or without --out (on stderr under --json, whose stdout is the JSON)
        stream = sys.stderr if as_json else sys.stdout
        for line in summary_lines(result):
            print(line, file=stream)
        if out is not None:
            print(f"results written to {out}", file=stream)
