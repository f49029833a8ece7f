"""``gem3d-bench sample`` and ``gem3d-bench reconstruct``: run trained GEM3D networks, write meshes."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ..errors import UserError


def register(app: typer.Typer) -> None:
    @app.command()
    def sample(
        skeleton: Path = typer.Option(..., "--skeleton", help="trained skeleton-diffusion run"),
        latent: Path = typer.Option(..., "--latent", help="trained latent-diffusion run"),
        category: str = typer.Option(..., "--category", help="category name or synset id"),
        num: int = typer.Option(1, "--num", help="number of skeletons (seeds seed .. seed+num-1)"),
        out: Path = typer.Option(..., "--out", help="output folder (<out>/<category>/...)"),
        seed: int = typer.Option(0, "--seed", help="first seed"),
        seeds: Optional[str] = typer.Option(None, "--seeds", help="explicit comma-separated seeds (overrides --num)"),
        per_skeleton: int = typer.Option(1, "--per-skeleton", help="surfaces per skeleton (the k in <synset>-<seed>-<k>)"),
        num_points: int = typer.Option(2048, "--num-points", help="medial points per skeleton"),
        skeleton_steps: int = typer.Option(100, "--skeleton-steps", help="Heun steps of the skeleton sampler"),
        latent_steps: int = typer.Option(50, "--latent-steps", help="Heun steps of the latent sampler"),
        resolution: int = typer.Option(128, "--resolution", help="marching-cubes grid (128 or 256)"),
        bound_dirs: int = typer.Option(1000, "--bound-dirs", help="directions per medial point for the bound radii"),
        batch_size: int = typer.Option(8, "--batch-size", help="skeletons sampled together"),
        device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
        as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
    ) -> None:
        """Generate shapes of a category: skeleton → latents → envelope mesh."""
        from ..model.generate import sample as run_sample

        try:
            seed_list = [int(s) for s in seeds.split(",") if s.strip()] if seeds else None
        except ValueError:
            raise UserError(f"--seeds must be comma-separated integers, got {seeds!r}") from None
        if resolution < 8 or batch_size < 1 or per_skeleton < 1 or num_points < 1:
            raise UserError("--resolution must be >= 8 and --batch-size, --per-skeleton, --num-points >= 1")
        s = run_sample(skeleton, latent, category, num, out, seed=seed, seeds=seed_list, per_skeleton=per_skeleton,
                       num_points=num_points, skeleton_steps=skeleton_steps, latent_steps=latent_steps,
                       resolution=resolution, bound_dirs=bound_dirs, batch_size=batch_size, device=device)
        print(json.dumps(s, indent=2, default=str) if as_json else
              f"{s['meshes']} meshes of {s['category']} in {s['folder']} ({len(s['failures'])} failed, "
              f"{s['seconds_total']:.1f} s)")

    @app.command()
    def reconstruct(
        autoencoder: Path = typer.Option(..., "--autoencoder", help="trained autoencoder run"),
        data: Path = typer.Option(..., "--data", help="preprocessed dataset folder"),
        out: Path = typer.Option(..., "--out", help="output folder (<out>/<shape_id>.ply)"),
        split: str = typer.Option("test", "--split", help="split to reconstruct ('all' for every split)"),
        category: Optional[str] = typer.Option(None, "--category", help="comma-separated categories"),
        resolution: int = typer.Option(128, "--resolution", help="marching-cubes grid (128 or 256)"),
        limit: Optional[int] = typer.Option(None, "--limit", help="at most this many shapes"),
        num_medial: Optional[int] = typer.Option(None, "--num-medial", help="first N stored medial points "
                                                 "(an FPS prefix; default all, 2048 as in the paper)"),
        bound_dirs: int = typer.Option(1000, "--bound-dirs", help="directions per medial point for the bound radii"),
        device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
        as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
    ) -> None:
        """Auto-encode each shape (surface points + its medial points) and mesh the envelope."""
        from ..model.generate import reconstruct as run_reconstruct

        if resolution < 8 or bound_dirs < 1 or (num_medial is not None and num_medial < 1):
            raise UserError(f"--resolution must be >= 8, --bound-dirs and --num-medial >= 1, got {resolution}, "
                            f"{bound_dirs}, {num_medial}")
        cats = [c.strip() for c in category.split(",") if c.strip()] if category else None
        s = run_reconstruct(autoencoder, data, out, split=None if split == "all" else split, categories=cats,
                            resolution=resolution, num_medial=num_medial, bound_dirs=bound_dirs, device=device,
                            limit=limit)
        print(json.dumps(s, indent=2, default=str) if as_json else
              f"{s['written']} reconstructions in {out} ({s['kept_existing']} kept, {len(s['failures'])} failed, "
              f"{s['seconds_total']:.1f} s)")
