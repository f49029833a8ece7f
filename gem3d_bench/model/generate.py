"""Running trained GEM3D networks: ``sample`` (category → skeleton → latents → mesh) and ``reconstruct``.

Output naming follows what ``score`` reads:

* ``sample`` writes ``<out>/<category>/<synset>-<seed>-<k>.ply`` (surface ``k`` of skeleton ``seed``) and
  ``<out>/<category>/<synset>_gen_skel_seed_<seed>.npy`` ((N, 3) float32), GEM3D's published naming, plus
  ``<out>/<category>/samples.json`` with every seed and setting: the same command (same seeds, batch size and
  device) regenerates every file bit for bit; ``--seeds S`` alone regenerates seed S up to float rounding
  (batched matrix products round differently for other batch compositions).
  Skeleton noise of seed ``s`` comes from ``derive_seed(s, synset, "skeleton")``, latent noise of surface
  ``k`` from ``derive_seed(s, synset, f"latent:{k}")``: a seed's sample does not depend on the others.
* ``reconstruct`` writes ``<out>/<shape_id>.ply`` (ShapeNet: ``<synset>/<model_id>.ply``), matched by
  ``score recon``'s first rule, and ``<out>/reconstruct.json``; existing files are kept (a re-run resumes),
  and a shape that fails (e.g. an envelope without a zero crossing) is listed in ``failures`` and skipped.

Meshes are in the dataset's frame (GEM3D's [−0.5, 0.5]³).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ..errors import UserError
from ..common.seeds import derive_seed
from ..store.writer import atomic_file
from . import checkpoints as ck
from .diffusion import EDMSettings, heun_sample


def radius_function(decoder, medial: torch.Tensor, latents: torch.Tensor):
    """The radius function of one shape for :mod:`meshing`.

    medial : (N, 3) float32; latents : (N, C) float32 → ``fn(index (Q,) int64, dirs (Q, 3)) -> r (Q,)``.
    The decoder's transformer runs once here; each call runs only the per-ray MLP.
    """
    with torch.no_grad():
        feats = decoder.contextualize(medial[None], latents[None])

    @torch.no_grad()
    def fn(index: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        return decoder.radius(feats, index[None], dirs[None])[0].float()

    return fn


def decode_mesh(decoder, medial: torch.Tensor, latents: torch.Tensor, *, resolution: int = 128,
                half_extent: float = 0.5, **mesh_options):
    """medial (N, 3), latents (N, C) → a ``trimesh.Trimesh`` of the envelope's zero level set."""
    from .meshing import mesh_envelope

    fn = radius_function(decoder, medial, latents)
    return mesh_envelope(fn, medial, resolution=resolution, half_extent=half_extent, **mesh_options)


def _export(mesh, path: Path) -> None:
    with atomic_file(path) as tmp:
        mesh.export(tmp, file_type=path.suffix.lstrip("."))


def _save_npy(arr: np.ndarray, path: Path) -> None:
    with atomic_file(path) as tmp, open(tmp, "wb") as f:  # a file object: np.save adds no suffix
        np.save(f, arr)


def _resolve_category(name: str, vocabulary: list[str]) -> tuple[int, str, str]:
    """(index, synset-or-name used in file names, category folder name) of a category in the vocabulary."""
    from ..datasets.synsets import SYNSETS, resolve_category

    if name in vocabulary:
        idx = vocabulary.index(name)
        return idx, name, SYNSETS.get(name, name)
    try:
        synset, cname = resolve_category(name)
    except Exception:
        synset, cname = None, None
    if synset is not None and synset in vocabulary:
        return vocabulary.index(synset), synset, cname
    shown = [f"{v} ({SYNSETS[v]})" if v in SYNSETS else v for v in vocabulary]
    raise UserError(f"category {name!r} is not among the {len(vocabulary)} categories this model was trained on: "
                    f"{', '.join(shown[:12])}{' …' if len(shown) > 12 else ''}")


def sample(skeleton_run, latent_run, category: str, num: int, out, *, seed: int = 0, seeds=None,
           per_skeleton: int = 1, num_points: int = 2048, skeleton_steps: int = 100, latent_steps: int = 50,
           resolution: int = 128, bound_dirs: int = 1000, batch_size: int = 8, device: str = "auto",
           progress: bool = True, log=None) -> dict:
    """Generate ``num`` shapes of ``category``: skeleton diffusion, latent diffusion, envelope meshing.

    seeds : explicit skeleton seeds (default ``seed, seed+1, …, seed+num-1``). Returns a summary dict.
    """
    from .training import pick_device

    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    dev = pick_device(device)
    skel, skel_cfg = ck.load_trained(skeleton_run, "skeleton", dev)
    lat, lat_cfg = ck.load_trained(latent_run, "latent", dev)
    ae_dir = Path(latent_run) / "autoencoder"
    if not (ae_dir / "config.json").is_file():
        raise UserError(f"{latent_run} has no autoencoder/ folder (the latent run keeps the autoencoder it was "
                        "trained on)")
    ae, ae_cfg = ck.load_trained(ae_dir, "autoencoder", dev)
    vocab_s, vocab_l = skel_cfg.get("vocabulary") or [], lat_cfg.get("vocabulary") or []
    if vocab_s != vocab_l:
        raise UserError(f"the skeleton run ({len(vocab_s)} categories) and the latent run ({len(vocab_l)}) were "
                        "trained with different category vocabularies")
    cat_idx, file_key, cat_name = _resolve_category(category, vocab_s)
    if num < 1 and not seeds:
        raise UserError(f"--num must be >= 1, got {num}")
    seed_list = [int(s) for s in seeds] if seeds else list(range(seed, seed + num))
    half = float(lat_cfg.get("dataset", {}).get("frame_half_extent", 0.5))
    scale = float(skel_cfg["data"].get("scale", 1.0))
    sd_skel = getattr(skel, "sigma_data", 1.0)
    sd_lat = getattr(lat, "sigma_data", 1.0)
    s_set = EDMSettings(sigma_data=float(sd_skel), num_steps=skeleton_steps)
    l_set = EDMSettings(sigma_data=float(sd_lat), num_steps=latent_steps)
    latent_dim = int(lat.model.proj_in.in_features)
    folder = Path(out) / cat_name.replace("/", "_")
    folder.mkdir(parents=True, exist_ok=True)
    written, failures = [], []
    t0 = time.monotonic()
    for b0 in range(0, len(seed_list), batch_size):
        chunk = seed_list[b0:b0 + batch_size]
        noise = torch.stack([torch.randn(num_points, 3, generator=torch.Generator().manual_seed(
            derive_seed(s, file_key, "skeleton"))) for s in chunk])
        cats = torch.full((len(chunk),), cat_idx, dtype=torch.long, device=dev)
        with torch.no_grad():
            skels = heun_sample(skel, noise.shape, s_set, noise=noise.to(dev), category=cats) / scale
        for k in range(per_skeleton):
            lnoise = torch.stack([torch.randn(num_points, latent_dim, generator=torch.Generator().manual_seed(
                derive_seed(s, file_key, f"latent:{k}"))) for s in chunk])
            with torch.no_grad():
                zs = heun_sample(lat, lnoise.shape, l_set, noise=lnoise.to(dev), category=cats, skeleton=skels)
                z = lat.latent_encoder.decode(zs)
            for j, s in enumerate(chunk):
                path = folder / f"{file_key}-{s}-{k}.ply"
                try:
                    mesh = decode_mesh(ae.decoder, skels[j], z[j], resolution=resolution, half_extent=half,
                                       num_dirs=bound_dirs)
                    _export(mesh, path)
                    written.append(path.name)
                except ValueError as e:  # no surface in the field: record, go on
                    failures.append({"seed": s, "k": k, "reason": str(e)})
        for j, s in enumerate(chunk):
            _save_npy(skels[j].float().cpu().numpy(), folder / f"{file_key}_gen_skel_seed_{s}.npy")
        if progress:
            done = min(b0 + batch_size, len(seed_list))
            rate = done / max(time.monotonic() - t0, 1e-9)
            log(f"[sample] {done}/{len(seed_list)} skeletons, {rate:.2f}/s, ETA {(len(seed_list) - done) / rate:.0f}s")
    summary = {"category": cat_name, "synset": file_key, "category_index": cat_idx, "seeds": seed_list,
               "per_skeleton": per_skeleton, "num_points": num_points, "skeleton_steps": skeleton_steps,
               "latent_steps": latent_steps, "resolution": resolution, "bound_dirs": bound_dirs,
               "batch_size": batch_size,
               "device": str(dev), "skeleton_run": str(Path(skeleton_run).resolve()),
               "latent_run": str(Path(latent_run).resolve()), "meshes": len(written), "failures": failures,
               "seconds_total": time.monotonic() - t0, "folder": str(folder)}
    ck.atomic_write_json(folder / "samples.json", summary)
    return summary


def reconstruct(autoencoder_run, data, out, *, split: str | None = "test", categories=None, resolution: int = 128,
                num_surface: int = 2048, num_medial: int | None = None, bound_dirs: int = 1000,
                device: str = "auto", limit: int | None = None, progress: bool = True, log=None) -> dict:
    """Encode each shape's surface points with its stored medial points, decode and mesh it.

    num_medial : use the first ``num_medial`` stored medial points (an FPS prefix; None = every distinct one,
        2048 as in the paper's evaluation); bound_dirs : Fibonacci directions per medial point for the bound
        radii (released 1000). Both trade accuracy for speed on CPU.
    """
    from ..store.reader import open_dataset
    from .data import ShapeDataset, column_shape, require_columns
    from .training import pick_device

    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    dev = pick_device(device)
    ae, cfg = ck.load_trained(autoencoder_run, "autoencoder", dev)
    try:
        ds = data if hasattr(data, "manifest") else open_dataset(data)
    except ValueError as e:
        raise UserError(str(e)) from None
    require_columns(ds, "latent")
    cats = [categories] if isinstance(categories, str) else (list(categories) if categories else None)
    items = ShapeDataset(ds, "latent", split=split, categories=cats, seed=int(cfg["train"]["seed"]),
                         num_medial=column_shape(ds, "medial_points")[0],
                         num_surface=min(num_surface, column_shape(ds, "surface_points")[0]))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = len(items) if limit is None else min(limit, len(items))
    written, skipped, failures = [], 0, []
    t0 = time.monotonic()
    for i in range(n):
        item = items[i]
        sid = item["shape_id"]
        path = out / f"{sid}.ply"
        if path.is_file():
            skipped += 1
            continue
        valid = item["medial_valid"]
        medial = item["medial"][valid]
        medial = (medial if num_medial is None else medial[:num_medial]).to(dev)
        surface = item["surface"].to(dev)
        try:
            with torch.no_grad():
                z = ae.encode(surface[None], medial[None])[0]
            mesh = decode_mesh(ae.decoder, medial, z, resolution=resolution, half_extent=ds.frame_half_extent,
                               num_dirs=bound_dirs)
            _export(mesh, path)
            written.append(sid)
        except ValueError as e:
            failures.append({"shape_id": sid, "reason": str(e)})
        if progress and ((i + 1) % 10 == 0 or i + 1 == n):
            rate = (i + 1) / max(time.monotonic() - t0, 1e-9)
            log(f"[reconstruct] {i + 1}/{n} shapes, {rate:.2f}/s, ETA {(n - i - 1) / rate:.0f}s")
    summary = {"autoencoder_run": str(Path(autoencoder_run).resolve()), "dataset": str(Path(ds.path).resolve()),
               "split": split, "categories": cats, "resolution": resolution, "shapes": n,
               "num_medial": num_medial, "bound_dirs": bound_dirs,
               "written": len(written), "kept_existing": skipped, "failures": failures,
               "frame": ds.frame, "seconds_total": time.monotonic() - t0, "device": str(dev)}
    ck.atomic_write_json(out / "reconstruct.json", summary)
    return summary
