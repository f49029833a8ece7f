"""``gem3d-bench train {autoencoder,skeleton,latent,skeleton_predictor}``: train a GEM3D network on a
preprocessed dataset.

Multi-GPU / multi-node: run the same command under ``torchrun --nproc_per_node N -m gem3d_bench train ...``.
``--dry-run`` prints the resolved config and the number of training shapes and writes nothing.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer

from ..common.device import DEVICE_HELP, check_device
from ..errors import UserError

# the kinds of model/kinds.py (named here so that the CLI starts without importing torch)
HELP = {"autoencoder": "Train the skeletal-ray autoencoder (encoder + neural envelope).",
        "skeleton": "Train the category-conditioned skeleton diffusion (EDM).",
        "latent": "Train the skeleton-conditioned latent diffusion (EDM) on autoencoder latents.",
        "skeleton_predictor": "Train the surface-points → skeleton predictor (reconstruct --skeleton predicted)."}
NEEDS_AUTOENCODER = ("latent",)


def _dry_run(kind: str, data: Path, config: str, sets: list[str], autoencoder: Optional[Path],
             as_json: bool) -> None:
    from ..model.training import dry_run

    result = dry_run(kind, data, config=config, overrides=sets, autoencoder=autoencoder,
                     log=lambda msg: print(msg, file=sys.stderr, flush=True))
    if as_json:
        print(json.dumps(result, indent=1, default=str))
    else:
        print(f"{result['shapes']} shapes would be trained on ({kind}, config hash {result['config_hash']}); "
              "nothing written")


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
    train_app = typer.Typer(no_args_is_help=True,
                            help="Train a GEM3D network (autoencoder, skeleton, latent, skeleton_predictor).")
    app.add_typer(train_app, name="train")

    def common(kind: str, needs_ae: bool):
        def command(
            data: Path = typer.Option(..., "--data", help="preprocessed dataset folder (gem3d-bench preprocess)"),
            out: Path = typer.Option(..., "--out", help="run folder (config, log.jsonl, checkpoints, weights)"),
            config: str = typer.Option("paper", "--config", help="preset (paper | tiny) or a JSON/TOML file"),
            sets: Optional[List[str]] = typer.Option(None, "--set", help="override, e.g. train.steps=1000"),
            autoencoder: Optional[Path] = typer.Option(None, "--autoencoder", hidden=not needs_ae,
                                                       help="trained autoencoder run whose latents are diffused"),
            resume: bool = typer.Option(False, "--resume", help="continue the run in --out (same inputs and config; "
                                                                "log_every, checkpoint_every, keep_checkpoints "
                                                                "and num_workers may change)"),
            overwrite: bool = typer.Option(False, "--overwrite", help="delete what an earlier run wrote in --out "
                                                                      "and start again (other files stay)"),
            device: str = typer.Option("auto", "--device", help=DEVICE_HELP),
            dry_run: bool = typer.Option(False, "--dry-run", help="print the resolved config and the number of "
                                                                  "shapes, write nothing"),
            as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
        ) -> None:
            if needs_ae and autoencoder is None:
                raise UserError(f"train {kind} needs --autoencoder RUN (a trained autoencoder run folder)")
            if not needs_ae and autoencoder is not None:
                raise UserError(f"--autoencoder is only for train latent, not train {kind}")
            check_device(device)
            if dry_run:
                _dry_run(kind, data, config, sets or [], autoencoder, as_json)
                return
            _train(kind, data, out, config, sets or [], autoencoder, resume, overwrite, device, as_json)

        command.__doc__ = HELP[kind]
        return command

    for kind in HELP:
        train_app.command(kind)(common(kind, kind in NEEDS_AUTOENCODER))
