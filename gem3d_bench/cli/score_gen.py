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
from ..scoring.config import CHAMFER_CHOICES, EMD_CHOICES, EMD_ORDER_CHOICES, NORMALIZE_MODES, GenConfig, default


def register(score_app: typer.Typer) -> None:
    D = GenConfig

    @score_app.command("gen")
    def gen(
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
        features: str = typer.Option(default(D, "features"), "--features", help="default | pointbert"),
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
                        prd_enforce_balance=prd_enforce_balance, device=device)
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
        elif out is None:
            for name, c in result["categories"].items():
                vals = ", ".join(f"{k}={v:.4g}" for k, v in c["metrics"].items())
                print(f"{name} ({c['counts']['samples']} samples / {c['counts']['references']} refs): {vals}")
