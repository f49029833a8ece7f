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
  ``score recon``'s first rule, and ``<out>/reconstruct.json``; with ``--skeleton predicted`` also the
  predicted skeleton ``<out>/<shape_id>.skeleton.npy`` ((N, 3) float32, the medial points the mesh was
  decoded from; written before the mesh, also for a shape whose meshing fails; named in
  ``reconstruct.json``'s ``skeleton_file``); a re-run resumes: a file that is a whole mesh
  is kept, one that a killed run left empty or truncated is redone (``redone_incomplete``), and a shape that
  fails (e.g. an envelope without a zero crossing) is listed in ``failures`` and skipped.

Both take their settings as :class:`~.generate_settings.SampleSettings` /
:class:`~.generate_settings.ReconstructSettings` or as keyword arguments, validated before any work (a bad
value is a UserError naming the option). ``--out`` is a :class:`~gem3d_bench.common.runfolder.RunFolder`
(kind ``samples`` / ``reconstruct``): locked while the command runs, never one of the command's inputs.
Every file is written atomically; a machine error (disk full, read-only, ``ulimit -f``) stops the run with
one line and leaves no partial file.

Meshes are in the dataset's frame (GEM3D's [−0.5, 0.5]³).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path, PurePosixPath

import torch

from ..common.atomic import remove_stale_temps
from ..common.device import pick_device
from ..common.errors import UserError
from ..common.machine import machine_errors
from ..common.progress import Progress
from ..common.runfolder import RunFolder
from ..common.seeds import derive_seed
from . import checkpoints as ck
from .diffusion import EDMSettings, heun_sample
from .generate_settings import SEEDS_LISTED, ReconstructSettings, SampleSettings, resolve
from .mesh_files import export_mesh, mesh_file_complete, save_npy, save_summary

SKELETON_SUFFIX = ".skeleton.npy"  # reconstruct --skeleton predicted: <out>/<shape_id>.skeleton.npy, (N, 3) float32

__all__ = ["SKELETON_SUFFIX", "ReconstructSettings", "SampleSettings", "decode_mesh", "radius_function", "reconstruct",
           "sample"]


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
                half_extent: float = 0.5, meshing: str = "default", use: str = "reconstruct", **mesh_options):
    """medial (N, 3), latents (N, C) → a ``trimesh.Trimesh`` of the envelope's zero level set.

    meshing : "default" (:func:`.meshing.mesh_envelope`, today's rule), "cpu"
    (:func:`.meshing_cpu.mesh_envelope_cpu`: today's mesh in fewer radius evaluations) or "released"
    (:func:`.meshing_released.mesh_envelope_released` with the settings of the released script ``use``:
    "reconstruct" or "generate"); ``num_dirs`` is the only mesh option the released rule takes.
    """
    fn = radius_function(decoder, medial, latents)
    if meshing == "cpu":
        from .meshing_cpu import mesh_envelope_cpu

        return mesh_envelope_cpu(fn, medial, resolution=resolution, half_extent=half_extent, **mesh_options)
    if meshing == "released":
        from .meshing_released import mesh_envelope_released

        return mesh_envelope_released(fn, medial, resolution=resolution, half_extent=half_extent, use=use,
                                      num_dirs=mesh_options.get("num_dirs", 1000))
    from .meshing import mesh_envelope

    return mesh_envelope(fn, medial, resolution=resolution, half_extent=half_extent, **mesh_options)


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


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _decode_or_reason(decoder, medial, latents, resolution, half_extent, bound_dirs, meshing="default",
                      use="reconstruct", candidates="3"):
    """(mesh, None), or (None, reason) when the field has no surface: that item fails, the run goes on.
    ``candidates`` "exact" (settings: with meshing "default" only) meshes with ``exact=True``."""
    extra = {"exact": True} if candidates == "exact" else {}
    try:
        return decode_mesh(decoder, medial, latents, resolution=resolution, half_extent=half_extent,
                           num_dirs=bound_dirs, meshing=meshing, use=use, **extra), None
    except UserError:  # a UserError is a ValueError too, but it stops the run
        raise
    except ValueError as e:
        return None, str(e)


def sample(skeleton_run, latent_run, category: str, num: int | None = None, out=None, *,
           settings: SampleSettings | None = None, progress: bool = True, log=None, **options) -> dict:
    """Generate shapes of ``category``: skeleton diffusion, latent diffusion, envelope meshing.

    settings : a :class:`SampleSettings`; ``num`` and keyword ``options`` (its field names: ``seed``,
        ``seeds``, ``per_skeleton``, ``num_points``, ``skeleton_steps``, ``latent_steps``, ``resolution``,
        ``bound_dirs``, ``batch_size``, ``device``) override it. Returns the summary (``samples.json``).
    """
    if num is not None:
        options["num"] = num
    st = resolve(SampleSettings, settings, options)  # before anything is loaded or created
    if out is None:
        raise TypeError("sample() needs an output folder (out)")
    log = log or _stderr
    dev = pick_device(st.device)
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
    cat_dir = cat_name.replace("/", "_")
    run = RunFolder(out, "samples", command="sample", owned=(cat_dir,), inputs=(skeleton_run, latent_run),
                    legacy=lambda p: (p / cat_dir / "samples.json").is_file(), log=log).open()
    try:
        with machine_errors(f"preparing {Path(out) / cat_dir}"):
            (Path(out) / cat_dir).mkdir(exist_ok=True)
            remove_stale_temps(out, ("", cat_dir))  # temps of a killed run: we hold the lock, nobody owns them
        return _sample_locked(st, run, skel, lat, ae, skel_cfg, lat_cfg, cat_idx, file_key, cat_name,
                              Path(out) / cat_dir, dev, skeleton_run, latent_run, progress)
    finally:
        run.close()


def _sample_locked(st, run, skel, lat, ae, skel_cfg, lat_cfg, cat_idx, file_key, cat_name, folder, dev,
                   skeleton_run, latent_run, progress) -> dict:
    seeds = st.seed_sequence()  # a range for --seed/--num: sliced batch by batch, never listed whole
    half = float(lat_cfg.get("dataset", {}).get("frame_half_extent", 0.5))
    scale = float(skel_cfg["data"].get("scale", 1.0))
    s_set = EDMSettings(sigma_data=float(getattr(skel, "sigma_data", 1.0)), num_steps=st.skeleton_steps)
    l_set = EDMSettings(sigma_data=float(getattr(lat, "sigma_data", 1.0)), num_steps=st.latent_steps)
    latent_dim = int(lat.model.proj_in.in_features)
    written, failures, clipped = 0, [], {}
    t0 = time.monotonic()
    sprog = Progress(len(seeds), label="skeletons", enabled=progress)
    prog = Progress(len(seeds) * st.per_skeleton, label="meshes", enabled=progress)
    try:
        for b0 in range(0, len(seeds), st.batch_size):
            run.verify()  # stop, rather than race, when another run took the folder
            chunk = [int(s) for s in seeds[b0:b0 + st.batch_size]]
            noise = torch.stack([torch.randn(st.num_points, 3, generator=torch.Generator().manual_seed(
                derive_seed(s, file_key, "skeleton"))) for s in chunk])
            cats = torch.full((len(chunk),), cat_idx, dtype=torch.long, device=dev)
            with torch.no_grad():
                skels = heun_sample(_stepping(skel, sprog, f"seeds {chunk[0]}..{chunk[-1]}", s_set.num_steps),
                                    noise.shape, s_set, noise=noise.to(dev), category=cats) / scale
            sprog.update(n=len(chunk), extra="")
            if st.clip_skeleton:
                skels, counts = clip_to_frame(skels, half)
                clipped.update({s: c for s, c in zip(chunk, counts) if c})
            for k in range(st.per_skeleton):
                lnoise = torch.stack([torch.randn(st.num_points, latent_dim, generator=torch.Generator().manual_seed(
                    derive_seed(s, file_key, f"latent:{k}"))) for s in chunk])
                with torch.no_grad():
                    zs = heun_sample(_stepping(lat, prog, f"latents of seeds {chunk[0]}..{chunk[-1]}, k={k}",
                                               l_set.num_steps),
                                     lnoise.shape, l_set, noise=lnoise.to(dev), category=cats, skeleton=skels)
                    z = lat.latent_encoder.decode(zs)
                for j, s in enumerate(chunk):
                    prog.update(n=0, extra=f"meshing seed {s}, k={k}")
                    mesh, reason = _decode_or_reason(ae.decoder, skels[j], z[j], st.resolution, half, st.bound_dirs,
                                                     st.meshing, "generate", st.candidates)
                    path = folder / f"{file_key}-{s}-{k}.ply"
                    if mesh is None:  # no surface in the field: record, go on
                        failures.append({"seed": s, "k": k, "reason": reason})
                        with machine_errors("removing an earlier run's mesh"):
                            path.unlink(missing_ok=True)  # else score would read a mesh this run did not make
                    else:
                        export_mesh(mesh, path)
                        written += 1
                    prog.update(mesh is not None)
            for j, s in enumerate(chunk):
                save_npy(skels[j].float().cpu().numpy(), folder / f"{file_key}_gen_skel_seed_{s}.npy")
    finally:
        sprog.close()
        prog.close()
    if clipped:
        _stderr(f"[skeletons] clipped {sum(clipped.values())} skeleton point(s) of {len(clipped)} skeleton(s) into "
                f"the frame [-{half}, {half}]^3")
    listed = len(seeds) <= SEEDS_LISTED or st.seeds is not None
    summary = {"category": cat_name, "synset": file_key, "category_index": cat_idx,
               "seeds": [int(s) for s in seeds] if listed else None, "seed_count": len(seeds),
               "seed_range": [st.seed, st.seed + st.num] if st.seeds is None else None,
               "per_skeleton": st.per_skeleton, "num_points": st.num_points, "skeleton_steps": st.skeleton_steps,
               "latent_steps": st.latent_steps, "resolution": st.resolution, "bound_dirs": st.bound_dirs,
               "batch_size": st.batch_size, "meshing": st.meshing, "candidates": st.candidates,
               "clip_skeleton": st.clip_skeleton,
               "skeleton_points_clipped": sum(clipped.values()),
               "skeleton_points_clipped_by_seed": {str(s): c for s, c in clipped.items()},
               "device": str(dev), "skeleton_run": str(Path(skeleton_run).resolve()),
               "latent_run": str(Path(latent_run).resolve()), "meshes": written, "failures": failures,
               "seconds_total": time.monotonic() - t0, "folder": str(folder)}
    run.verify()
    save_summary(folder / "samples.json", summary)
    return summary


def clip_to_frame(points: torch.Tensor, half: float) -> tuple[torch.Tensor, list[int]]:
    """points (B, N, 3) → (points clamped into [−half, half]³, per-item count of points that had a
    coordinate outside)."""
    outside = (points.abs() > half).any(dim=-1).sum(dim=1)
    return points.clamp(-half, half), [int(c) for c in outside.tolist()]


def _stepping(denoiser, prog: Progress, what: str, num_steps: int):
    """The denoiser, counting its calls into ``prog``'s status text (a line at most every few seconds)."""
    calls = 2 * num_steps - 1
    count = [0]

    def call(*args, **kwargs):
        count[0] += 1
        prog.update(n=0, extra=f"{what}: denoiser call {count[0]}/{calls}")
        return denoiser(*args, **kwargs)

    return call


def _unsafe_shape_id(sid: str) -> bool:
    """A shape id that would not name a file inside ``--out`` (absolute, ``..``, empty parts)."""
    p = PurePosixPath(sid)
    return not sid or p.is_absolute() or "\\" in sid or any(part in ("", ".", "..") for part in sid.split("/"))


def reconstruct(autoencoder_run, data, out=None, *, settings: ReconstructSettings | None = None,
                skeleton_run=None, progress: bool = True, log=None, **options) -> dict:
    """Encode each shape's surface points with its skeleton, decode and mesh it.

    The skeleton (``settings.skeleton``): ``predicted`` — the skeleton-predictor run ``skeleton_run`` maps
    the surface points to skeleton points (the paper's protocol, Tables 2-3; released aggregation: the
    median of each point's candidates), the default once ``skeleton_run`` is given; ``stored`` — the
    dataset's extracted medial points (an oracle skeleton), the default without one. ``reconstruct.json``
    records which was used.

    settings : a :class:`ReconstructSettings`; keyword ``options`` (its field names: ``split``,
        ``categories``, ``resolution``, ``num_surface``, ``num_medial``, ``bound_dirs``, ``device``,
        ``limit``, ``skeleton``, ``meshing``) override it. num_medial : use the first ``num_medial`` stored medial points (an FPS prefix;
        None = every distinct one, 2048 as in the paper's evaluation); bound_dirs : Fibonacci directions per
        medial point for the bound radii (released 1000). Both trade accuracy for speed on CPU.
    """
    from ..store.reader import open_dataset
    from .data import ShapeDataset, column_shape, require_columns

    st = resolve(ReconstructSettings, settings, options)  # before anything is loaded or created
    if out is None:
        raise TypeError("reconstruct() needs an output folder (out)")
    log = log or _stderr
    which = st.skeleton or ("predicted" if skeleton_run is not None else "stored")
    if which == "predicted" and skeleton_run is None:
        raise UserError("--skeleton predicted needs --skeleton-run RUN (a skeleton_predictor run: train "
                        "skeleton_predictor or import-released --kind skeleton_predictor)")
    dev = pick_device(st.device)
    ae, cfg = ck.load_trained(autoencoder_run, "autoencoder", dev)
    predictor = ck.load_trained(skeleton_run, "skeleton_predictor", dev)[0] if which == "predicted" else None
    try:
        ds = data if hasattr(data, "manifest") else open_dataset(data)
    except ValueError as e:
        raise UserError(str(e)) from None
    require_columns(ds, "latent")
    cats = list(st.categories) if st.categories is not None else None
    items = ShapeDataset(ds, "latent", split=st.split, categories=cats, seed=int(cfg["train"]["seed"]),
                         num_medial=column_shape(ds, "medial_points")[0],
                         num_surface=min(st.num_surface, column_shape(ds, "surface_points")[0]))
    out = Path(out)
    n = len(items) if st.limit is None else min(st.limit, len(items))
    ids = items.shape_ids[:n]
    safe = [sid for sid in ids if not _unsafe_shape_id(sid)]
    exts = (".ply", SKELETON_SUFFIX) if which == "predicted" else (".ply",)
    owned = sorted({"reconstruct.json"} | {sid.split("/")[0] + ("" if "/" in sid else ext) for sid in safe
                                           for ext in exts})
    inputs = (autoencoder_run, ds.path) + ((skeleton_run,) if skeleton_run is not None else ())
    run = RunFolder(out, "reconstruct", command="reconstruct", owned=owned, inputs=inputs,
                    legacy=lambda p: (p / "reconstruct.json").is_file(), log=log).open()
    try:
        return _reconstruct_locked(st, run, out, ae, items, ids, ds, dev, autoencoder_run, progress, log,
                                   (which, predictor, skeleton_run))
    finally:
        run.close()


def predicted_skeleton(predictor, surface: torch.Tensor, num_medial: int | None = None) -> torch.Tensor:
    """surface (K, 3) → the predictor's skeleton (K', 3) float32: the median of each surface point's
    candidates (released ``--disp_aggregation=median``), then the first ``num_medial`` points of a farthest
    point sampling of it (the released FPS to 2048, with K = 2048 a reordering) when fewer are asked for."""
    pred = predictor.predict(surface[None].float())[0]
    if num_medial is not None and num_medial < pred.shape[0]:
        from ..geometry.sampling import farthest_point_sample

        idx = farthest_point_sample(pred.cpu().numpy().astype("float64"), int(num_medial), start=0)
        pred = pred[torch.as_tensor(idx, dtype=torch.long, device=pred.device)]
    return pred


def _check_same_skeleton(summary_path: Path, which: str, meshing: str, candidates: str = "3") -> None:
    """A resumed reconstruct keeps finished meshes: refuse when they were made with another skeleton or
    meshing rule than this run's (one line naming both)."""
    import json

    try:
        old = json.loads(summary_path.read_text())
    except (OSError, ValueError):
        return
    if not isinstance(old, dict):
        return
    was = (old.get("skeleton", "stored"), old.get("meshing", "default"))
    if was != (which, meshing):
        raise UserError(f"{summary_path.parent} holds reconstructions made with --skeleton {was[0]} --meshing "
                        f"{was[1]}; this run uses --skeleton {which} --meshing {meshing}: use another --out "
                        "(or delete the folder)")
    old_candidates = str(old.get("candidates", "3"))  # folders made before --candidates: the 3-candidate rule
    if old_candidates != candidates:
        raise UserError(f"{summary_path.parent} holds reconstructions made with --candidates {old_candidates}; "
                        f"this run uses --candidates {candidates}: use another --out (or delete the folder)")


def _reconstruct_locked(st, run, out, ae, items, ids, ds, dev, autoencoder_run, progress, log, skel) -> dict:
    which, predictor, skeleton_run = skel
    _check_same_skeleton(out / "reconstruct.json", which, st.meshing, st.candidates)
    t0 = time.monotonic()
    failures, todo, kept, incomplete, skeleton_only = [], [], 0, 0, []
    with machine_errors(f"preparing {out}"):
        subs = {""} | {str(PurePosixPath(sid).parent) for sid in ids if "/" in sid and not _unsafe_shape_id(sid)}
        remove_stale_temps(out, sorted(subs))  # temps of a killed run: we hold the lock, nobody owns them
    for i, sid in enumerate(ids):
        if _unsafe_shape_id(sid):
            failures.append({"shape_id": sid, "reason": "the shape id does not name a file inside --out"})
            continue
        path = out / f"{sid}.ply"
        if mesh_file_complete(path):
            kept += 1
            if which == "predicted" and not (out / f"{sid}{SKELETON_SUFFIX}").is_file():
                skeleton_only.append(i)  # kept from a run that saved no skeleton: predict it again
        else:
            # a file a killed run left empty or truncated (or no file): (re)do it
            incomplete += path.exists() or path.is_symlink()
            todo.append(i)
    if incomplete:
        log(f"[reconstruct] redoing {incomplete} incomplete mesh file(s) left by an interrupted run")
    written, skeletons = 0, 0
    for i in skeleton_only:
        item = items[i]
        save_npy(predicted_skeleton(predictor, item["surface"].to(dev), st.num_medial).detach().float().cpu().numpy(),
                 out / f"{item['shape_id']}{SKELETON_SUFFIX}")
        skeletons += 1
    prog = Progress(len(ids), already=kept, label="shapes", enabled=progress)
    try:
        if failures:
            prog.update(False, n=len(failures))
        for i in todo:
            run.verify()  # stop, rather than race, when another run took the folder
            item = items[i]
            sid = item["shape_id"]
            surface = item["surface"].to(dev)
            if predictor is not None:
                medial = predicted_skeleton(predictor, surface, st.num_medial)
                # beside the reconstruction, before it (a kept mesh then has its skeleton), failed or not
                save_npy(medial.detach().float().cpu().numpy(), out / f"{sid}{SKELETON_SUFFIX}")
                skeletons += 1
            else:
                medial = item["medial"][item["medial_valid"]]
                medial = (medial if st.num_medial is None else medial[:st.num_medial]).to(dev)
            with torch.no_grad():
                z = ae.encode(surface[None], medial[None])[0]
            mesh, reason = _decode_or_reason(ae.decoder, medial, z, st.resolution, ds.frame_half_extent,
                                             st.bound_dirs, st.meshing, "reconstruct", st.candidates)
            if mesh is None:
                failures.append({"shape_id": sid, "reason": reason})
            else:
                export_mesh(mesh, out / f"{sid}.ply")
                written += 1
            prog.update(mesh is not None)
    finally:
        prog.close()
    summary = {"autoencoder_run": str(Path(autoencoder_run).resolve()), "dataset": str(Path(ds.path).resolve()),
               "split": st.split, "categories": list(st.categories) if st.categories is not None else None,
               "resolution": st.resolution, "shapes": len(ids), "num_medial": st.num_medial,
               "num_surface": st.num_surface, "bound_dirs": st.bound_dirs, "skeleton": which,
               "skeleton_run": str(Path(skeleton_run).resolve()) if which == "predicted" else None,
               "meshing": st.meshing, "candidates": st.candidates,
               "skeleton_file": f"<shape_id>{SKELETON_SUFFIX}" if which == "predicted" else None,
               "skeletons_written": skeletons,
               "written": written, "kept_existing": kept, "redone_incomplete": incomplete, "failures": failures,
               "frame": ds.frame, "seconds_total": time.monotonic() - t0, "device": str(dev)}
    run.verify()
    save_summary(out / "reconstruct.json", summary)
    return summary
