"""``import-released``: a released GEM3D ``.pth`` -> a run folder that ``sample`` and ``reconstruct`` accept.

The folder is a training run's (``common.runfolder.RunFolder`` kind ``train``, the same owned names, lock,
marker and overwrite rule as ``train``'s):

* ``config.json`` — the ``paper`` run config of the kind (``tiny`` for small test files) (network, train, data), the conditioning
  vocabulary (skeleton / latent: the 55 ShapeNet synset ids in sorted order, the released ``category_ids``),
  the frame (``unit_cube``, GEM3D's [−0.5, 0.5]³) and ``released``: the provenance (source file name,
  its SHA-256 and size, the file's layout, and for the training-dict layout its ``epoch`` and ``args``);
* ``model.safetensors`` + ``model.json`` — the mapped weights (:func:`.released.load_released`), verified
  on every later load like a trained run's;
* ``autoencoder/`` (``--kind latent`` only) — a copy of the autoencoder run given with ``autoencoder=``
  (``sample`` decodes the latents with it; the released latent diffusion was trained on the
  ``..._1200.pth`` autoencoder).

The ``.pth`` is opened with ``torch.load(weights_only=True)`` (``argparse.Namespace`` allow-listed for the
``args`` entry), never unpickled freely. An imported run has no resume fingerprint: ``train --resume`` on it
is refused; ``--overwrite`` replaces it.
"""
from __future__ import annotations

import time
from pathlib import Path

from ..common.atomic import file_sha256, write_json_atomic
from ..common.errors import UserError
from ..common.machine import machine_errors
from ..common.version import core_versions
from . import checkpoints as ck
from .resume import run_folder

KINDS = ("autoencoder", "skeleton", "latent", "skeleton_predictor")
CONDITIONAL = ("skeleton", "latent")


def _vocabulary(kind: str):
    if kind not in CONDITIONAL:
        return None
    from ..datasets.synsets import SYNSETS

    return sorted(SYNSETS)  # the released category_ids: the 55 synsets, index = sorted position


def import_released(kind: str, pth, out, *, autoencoder=None, config: str = "paper", overwrite: bool = False,
                    log=None) -> dict:
    """Write the run folder ``out`` for the released checkpoint ``pth`` of network ``kind``.

    kind : "autoencoder" | "skeleton" | "latent" | "skeleton_predictor"; autoencoder : a run folder
    (``import-released --kind autoencoder`` or ``train autoencoder``) required for ``latent``, refused for
    the others; config : the preset whose network the file fits (``paper`` for the released files; ``tiny``
    for small test files). Returns the summary (also the ``released`` entry of ``config.json``). A file that is not a
    released checkpoint of that kind is one UserError naming every tensor that does not fit.
    """
    import torch

    from .released import load_released, read_released
    from .runconfig import resolve_run_config

    if kind not in KINDS:
        raise UserError(f"unknown --kind {kind!r}; expected one of {list(KINDS)}")
    pth = Path(pth)
    if not pth.is_file():
        raise UserError(f"--pth {pth}: no such file")
    if kind == "latent" and autoencoder is None:
        raise UserError("import-released --kind latent needs --autoencoder RUN (the imported or trained "
                        "autoencoder whose latents it diffuses; sample decodes with it)")
    if kind != "latent" and autoencoder is not None:
        raise UserError(f"--autoencoder is only for --kind latent, not --kind {kind}")
    ae_src = None
    if autoencoder is not None:
        ae_cfg = ck.read_run_config(autoencoder)
        if ae_cfg.get("kind") != "autoencoder":
            raise UserError(f"--autoencoder {autoencoder} is a {ae_cfg.get('kind')!r} run, expected an "
                            "'autoencoder' run")
        ae_src = ck.trained_weights(Path(autoencoder))
    if config not in ("paper", "tiny"):
        raise UserError(f"--config must be paper or tiny, got {config!r}")
    spec = resolve_run_config(kind, config)
    t0 = time.monotonic()
    # check the file fully before the folder is touched: a wrong file leaves no half-made run
    state, meta = read_released(pth)
    del state
    model = load_released(pth, kind, spec.network.to_dict())
    digest = file_sha256(pth)
    released = {"file": pth.name, "sha256": digest, "bytes": pth.stat().st_size, "layout": meta["layout"],
                "epoch": meta["epoch"], "args": meta["args"], "kind": kind}
    inputs = (pth,) + ((Path(autoencoder),) if autoencoder is not None else ())
    run = run_folder(out, inputs=inputs, log=log).open(overwrite=overwrite)
    try:
        out = Path(out)
        leftover = [n for n in ("config.json", "model.safetensors", "checkpoints") if (out / n).exists()]
        if leftover:
            raise UserError(f"{out} already holds a run ({', '.join(leftover)}); use --overwrite to replace it "
                            "or another --out")
        ae_record = None
        if ae_src is not None:
            path, sha = ae_src
            with machine_errors(f"copying the autoencoder into {out / 'autoencoder'}"):
                ck.copy_weights(path, sha or file_sha256(path), Path(autoencoder) / "config.json",
                                out / "autoencoder")
            ae_record = {"run": str(Path(autoencoder).resolve()), "weights_sha256": sha or file_sha256(path)}
        record = {**spec.to_dict(), "config_hash": spec.hash(),
                  "dataset": {"path": None, "frame": "unit_cube", "frame_half_extent": 0.5},
                  "vocabulary": _vocabulary(kind), "autoencoder": ae_record, "world_size": 1,
                  "versions": {**core_versions(), "torch": torch.__version__}, "fingerprint": None,
                  "released": released}
        run.verify()
        with machine_errors(f"writing {out}"):
            write_json_atomic(out / "config.json", record)
            ck.save_final(out, ck.model_state(model), record, step=None)
        num = sum(p.numel() for p in model.parameters())
        return {**released, "run": str(out), "num_parameters": num, "seconds_total": time.monotonic() - t0}
    finally:
        run.close()
