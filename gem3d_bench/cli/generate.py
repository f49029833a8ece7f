"""``gem3d-bench sample`` and ``gem3d-bench reconstruct``: run trained GEM3D networks, write meshes.

The option defaults are the settings dataclasses' (one definition); the options become a settings object
that checks every value before anything is loaded (a bad value: one line, exit 2).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ..common.device import DEVICE_HELP
from ..errors import UserError
from ..model.generate_settings import MAX_NUM, RESOLUTION_RANGE, ReconstructSettings as R, SampleSettings as S

_MESHING = ("default (today's rule) | cpu (today's mesh in fewer decoder calls; with --bound-dirs 250 the "
            "CPU path of issue 20) | released (the released scripts' directions, per-candidate band, 2 "
            "candidates for reconstruct / 3 for sample, and grid)")
_CANDIDATES = ("the meshing's candidate rule (--meshing default): 3 (the released rule: the decoder runs for the 3 "
               "medial points of smallest bound) | exact (also every point whose bound is below that value: recovers "
               "thin parts next to thick ones, at many more decoder calls; docs/MODEL.md)")
_RES = f"marching-cubes grid, {RESOLUTION_RANGE[0]}..{RESOLUTION_RANGE[1]} (the paper: 128 or 256)"


def _parse_seeds(text: str | None):
    if text is None or not text.strip():
        return None
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise UserError(f"--seeds must be comma-separated integers, got {text!r}") from None


def register(app: typer.Typer) -> None:
    @app.command()
    def sample(
        skeleton: Path = typer.Option(..., "--skeleton", help="trained skeleton-diffusion run"),
        latent: Path = typer.Option(..., "--latent", help="trained latent-diffusion run"),
        category: str = typer.Option(..., "--category", help="category name or synset id"),
        num: int = typer.Option(S.num, "--num",
                                help=f"number of skeletons (seeds seed .. seed+num-1), 1..{MAX_NUM:,}"),
        out: Path = typer.Option(..., "--out", help="output folder (<out>/<category>/...)"),
        seed: int = typer.Option(S.seed, "--seed", help="first seed (>= 0)"),
        seeds: Optional[str] = typer.Option(S.seeds, "--seeds",
                                            help="explicit comma-separated seeds (overrides --num)"),
        per_skeleton: int = typer.Option(S.per_skeleton, "--per-skeleton",
                                         help="surfaces per skeleton (the k in <synset>-<seed>-<k>)"),
        num_points: int = typer.Option(S.num_points, "--num-points", help="medial points per skeleton"),
        skeleton_steps: int = typer.Option(S.skeleton_steps, "--skeleton-steps",
                                           help="Heun steps of the skeleton sampler"),
        latent_steps: int = typer.Option(S.latent_steps, "--latent-steps", help="Heun steps of the latent sampler"),
        resolution: int = typer.Option(S.resolution, "--resolution", help=_RES),
        bound_dirs: int = typer.Option(S.bound_dirs, "--bound-dirs",
                                       help="directions per medial point for the bound radii"),
        batch_size: int = typer.Option(S.batch_size, "--batch-size", help="skeletons sampled together"),
        meshing: str = typer.Option(S.meshing, "--meshing", help=_MESHING),
        candidates: str = typer.Option(S.candidates, "--candidates", help=_CANDIDATES),
        clip_skeleton: bool = typer.Option(S.clip_skeleton, "--clip-skeleton/--no-clip-skeleton",
                                           help="clip sampled skeleton points into the frame (count reported)"),
        device: str = typer.Option(S.device, "--device", help=DEVICE_HELP),
        as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
    ) -> None:
        """Generate shapes of a category: skeleton → latents → envelope mesh."""
        settings = S(num=num, seed=seed, seeds=_parse_seeds(seeds), per_skeleton=per_skeleton,
                     num_points=num_points, skeleton_steps=skeleton_steps, latent_steps=latent_steps,
                     resolution=resolution, bound_dirs=bound_dirs, batch_size=batch_size, device=device,
                     meshing=meshing, candidates=candidates, clip_skeleton=clip_skeleton)
        from ..model.generate import sample as run_sample  # torch loads only once the options are good

        s = run_sample(skeleton, latent, category, out=out, settings=settings)
        print(json.dumps(s, indent=2, default=str) if as_json else
              f"{s['meshes']} meshes of {s['category']} in {s['folder']} ({len(s['failures'])} failed, "
              f"{s['skeleton_points_clipped']} skeleton points clipped, {s['seconds_total']:.1f} s)")

    @app.command()
    def reconstruct(
        autoencoder: Path = typer.Option(..., "--autoencoder", help="trained autoencoder run"),
        data: Path = typer.Option(..., "--data", help="preprocessed dataset folder"),
        out: Path = typer.Option(..., "--out", help="output folder (<out>/<shape_id>.ply)"),
        split: str = typer.Option(R.split, "--split", help="split to reconstruct ('all' for every split)"),
        category: Optional[str] = typer.Option(None, "--category", help="comma-separated categories"),
        resolution: int = typer.Option(R.resolution, "--resolution", help=_RES),
        limit: Optional[int] = typer.Option(R.limit, "--limit", help="at most this many shapes (>= 1)"),
        num_medial: Optional[int] = typer.Option(R.num_medial, "--num-medial", help="first N stored medial points "
                                                 "(an FPS prefix; default all, 2048 as in the paper)"),
        bound_dirs: int = typer.Option(R.bound_dirs, "--bound-dirs",
                                       help="directions per medial point for the bound radii"),
        skeleton: Optional[str] = typer.Option(None, "--skeleton", help="predicted (the --skeleton-run predictor's, "
                                               "the paper's protocol; default with --skeleton-run) | stored (the "
                                               "dataset's medial points, an oracle; default without)"),
        skeleton_run: Optional[Path] = typer.Option(None, "--skeleton-run", help="skeleton_predictor run "
                                                    "(train skeleton_predictor / import-released)"),
        meshing: str = typer.Option(R.meshing, "--meshing", help=_MESHING),
        candidates: str = typer.Option(R.candidates, "--candidates", help=_CANDIDATES),
        device: str = typer.Option(R.device, "--device", help=DEVICE_HELP),
        as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
    ) -> None:
        """Auto-encode each shape (surface points + its skeleton) and mesh the envelope."""
        cats = [c.strip() for c in category.split(",") if c.strip()] if category is not None else None
        settings = R(split=None if split == "all" else split, categories=cats, resolution=resolution,
                     num_medial=num_medial, bound_dirs=bound_dirs, device=device, limit=limit, skeleton=skeleton,
                     meshing=meshing, candidates=candidates)
        from ..model.generate import reconstruct as run_reconstruct  # torch loads only once the options are good

        s = run_reconstruct(autoencoder, data, out, settings=settings, skeleton_run=skeleton_run)
        print(json.dumps(s, indent=2, default=str) if as_json else
              f"{s['written']} reconstructions in {out} (skeleton {s['skeleton']}, {s['kept_existing']} kept, "
              f"{s['redone_incomplete']} incomplete redone, {len(s['failures'])} failed, {s['seconds_total']:.1f} s)")
