"""``gem3d-bench import-released``: turn a released GEM3D ``.pth`` into a run folder for ``sample`` / ``reconstruct``.

See :mod:`gem3d_bench.model.released_run` for what the folder holds (config, safetensors weights,
provenance: the source file's name and SHA-256).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ..errors import UserError

KINDS = ("autoencoder", "skeleton", "latent", "skeleton_predictor")


def register(app: typer.Typer) -> None:
    @app.command("import-released")
    def import_released(
        kind: str = typer.Option(..., "--kind", help="autoencoder | skeleton | latent | skeleton_predictor"),
        pth: Path = typer.Option(..., "--pth", help="released checkpoint (.pth), opened with weights_only=True"),
        out: Path = typer.Option(..., "--out", help="run folder to write (config.json, model.safetensors)"),
        autoencoder: Optional[Path] = typer.Option(None, "--autoencoder",
                                                   help="--kind latent: the autoencoder run it decodes with"),
        config: str = typer.Option("paper", "--config", help="network preset the file fits: paper (the released "
                                                             "files) or tiny (small test files)"),
        overwrite: bool = typer.Option(False, "--overwrite", help="replace an earlier run in --out"),
        as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
    ) -> None:
        """Import a released GEM3D checkpoint as a run folder (usable by sample and reconstruct)."""
        if kind not in KINDS:
            raise UserError(f"--kind must be one of {', '.join(KINDS)}, got {kind!r}")
        from ..model.released_run import import_released as run_import  # torch loads only now

        s = run_import(kind, pth, out, autoencoder=autoencoder, config=config, overwrite=overwrite)
        print(json.dumps(s, indent=2, default=str) if as_json else
              f"{kind}: {s['file']} (sha256 {s['sha256'][:12]}…, {s['num_parameters']:,} parameters) → {s['run']}")
