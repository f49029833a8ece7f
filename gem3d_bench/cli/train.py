"""``gem3d-bench train {autoencoder,skeleton,latent}``: train a GEM3D network on a preprocessed dataset.

Multi-GPU / multi-node: run the same command under ``torchrun --nproc_per_node N -m gem3d_bench train ...``.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from ..errors import UserError


def _train(kind: str, data: Path, out: Path, config: str, sets: list[str], autoencoder: Optional[Path],
           resume: bool, overwrite: bool, device: str, as_json: bool) -> None:
    from ..model.training import train

    summary = train(kind, data, out, config=config, overrides=sets or (), autoencoder=autoencoder, resume=resume,
                    overwrite=overwrite, device=device, progress=True)
    if as_json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        first, last = summary["first"] or {}, summary["last"] or {}
        print(f"{kind}: {summary['steps']} steps on {summary['device']}, loss {first.get('loss', float('nan')):.4g}"
              f" → {last.get('loss', float('nan')):.4g}; {summary['num_parameters']:,} parameters; "
              f"weights {summary['model'] or '(checkpoint only)'}")


def register(app: typer.Typer) -> None:
    train_app = typer.Typer(no_args_is_help=True, help="Train a GEM3D network (autoencoder, skeleton, latent).")
    app.add_typer(train_app, name="train")

    def common(kind: str, needs_ae: bool):
        def command(
            data: Path = typer.Option(..., "--data", help="preprocessed dataset folder (gem3d-bench preprocess)"),
            out: Path = typer.Option(..., "--out", help="run folder (config, log.jsonl, checkpoints, weights)"),
            config: str = typer.Option("paper", "--config", help="preset (paper | tiny) or a JSON/TOML file"),
            sets: Optional[List[str]] = typer.Option(None, "--set", help="override, e.g. train.steps=1000"),
            autoencoder: Optional[Path] = typer.Option(None, "--autoencoder", hidden=not needs_ae,
                                                       help="trained autoencoder run whose latents are diffused"),
            resume: bool = typer.Option(False, "--resume", help="continue the run in --out"),
            overwrite: bool = typer.Option(False, "--overwrite", help="delete --out and start again"),
            device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
            as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
        ) -> None:
            if needs_ae and autoencoder is None:
                raise UserError("train latent needs --autoencoder RUN (a trained autoencoder run folder)")
            if not needs_ae and autoencoder is not None:
                raise UserError(f"--autoencoder is only for train latent, not train {kind}")
            _train(kind, data, out, config, sets or [], autoencoder, resume, overwrite, device, as_json)

        command.__doc__ = {"autoencoder": "Train the skeletal-ray autoencoder (encoder + neural envelope).",
                           "skeleton": "Train the category-conditioned skeleton diffusion (EDM).",
                           "latent": "Train the skeleton-conditioned latent diffusion (EDM) on autoencoder "
                                     "latents."}[kind]
        return command

    for kind in ("autoencoder", "skeleton", "latent"):
        train_app.command(kind)(common(kind, kind == "latent"))
