"""``gem3d-bench score gen``: MMD / COV / 1-NNA, FID / KID, precision / recall of generated shapes.

Option defaults and checks are :class:`~gem3d_bench.scoring.config.GenConfig`'s (one definition).
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Optional

import typer

from ..scoring.config import CHAMFER_CHOICES, EMD_CHOICES, EMD_ORDER_CHOICES, NORMALIZE_MODES, GenConfig, default


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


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
                                             help="torch device for the pairwise Chamfer matrices, e.g. cuda "
                                                  "(default: CPU kernels; EMD always runs on the CPU)"),
        executor: str = typer.Option("local", "--executor", help="local | ray: the pairwise CD/EMD matrices "
                                     "as tiles of Ray tasks (same results)"),
        ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster address (with "
                                                  "--executor ray; default: RAY_ADDRESS, else a local cluster)"),
        as_json: bool = typer.Option(False, "--json", help="print the result JSON to stdout"),
        out: Optional[Path] = typer.Option(None, "--out", help="write the result JSON here"),
    ) -> None:
        """Score generated shapes of one or more categories against a dataset's references."""
        from ..scoring.gen import score_generation

        cats = [c.strip() for c in category.split(",") if c.strip()]
        cfg = GenConfig(samples=samples, ref=ref, categories=cats, split=split, chamfer=chamfer, emd=emd,
                        emd_order=emd_order, features=features, pointbert_ckpt=pointbert_ckpt, normalize=normalize,
                        method=method, seed=seed, dense_points=dense_points, feature_cache=feature_cache,
                        with_1nna=not no_1nna, kid_subset_size=kid_subset_size, kid_strict=kid_strict,
                        prd_enforce_balance=prd_enforce_balance, device=device)
        # validates cfg (UserError) before any work
        result = score_generation(cfg, executor=executor, ray_address=ray_address)
        text = json.dumps(result, indent=2, sort_keys=False)
        if out is not None:
            _write_atomic(out, text + "\n")
        if as_json:
            print(text)
        elif out is None:
            for name, c in result["categories"].items():
                vals = ", ".join(f"{k}={v:.4g}" for k, v in c["metrics"].items())
                print(f"{name} ({c['counts']['samples']} samples / {c['counts']['references']} refs): {vals}")
