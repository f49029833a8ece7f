"""Loading the released GEM3D ``.pth`` checkpoints into our networks.

The released files (see /work/shared/model_reference/README.md):

* autoencoder: a plain state dict (``encoder.*``, ``decoder.*``);
* skeleton / latent diffusion: ``{"model", "optimizer", "epoch", "scaler", "args"}`` with ``args`` an
  ``argparse.Namespace``; the weights are under ``"model"``;
* skeleton predictor: a plain state dict of the released ``SkelAutoencoder`` with the predictor under
  ``skel_model.*`` (prefix stripped; that class's ``encoder.*`` / ``decoder.*``, if present, skipped).

Our module names equal the released ones, so the mapping is the identity except for

* ``module.`` prefixes (DataParallel / DDP) stripped;
* the ray MLP's old-style weight norm folded: ``X.weight_g (out, 1)``, ``X.weight_v (out, in)`` ->
  ``X.weight = g * v / ||v||`` (norm per output row, computed in float64);
* tensors built by the released classes but never used in a forward pass skipped (``KNOWN_UNUSED``).

Anything else that does not match (a tensor we do not know, a tensor we need that is absent, a shape that
differs) raises ``UserError`` (a ``ValueError``) listing every such tensor with the file's path.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Mapping

import torch

from gem3d_bench.errors import UserError

# prefixes (ending in ".") or exact names, per kind, of released tensors that no forward pass reads
KNOWN_UNUSED: dict[str, tuple[str, ...]] = {
    "autoencoder": ("encoder.layers.", "encoder.proj.", "encoder.mean_fc.", "encoder.logvar_fc.",
                    "encoder.to_outputs.", "decoder.log_sigma"),
    "skeleton": ("point_embed.",),
    "latent": (),
    # the predictor was trained inside the released SkelAutoencoder: its file may hold that class's (unused)
    # autoencoder tensors beside the predictor's ``skel_model.*``
    "skeleton_predictor": ("encoder.", "decoder."),
}
# released name prefix of a kind's tensors, stripped on load (the predictor is ``SkelAutoencoder.skel_model``)
PREFIX: dict[str, str] = {"skeleton_predictor": "skel_model."}

_MAX_LISTED = 25  # per problem kind, so that a wrong-config load still gives a readable message


def _is_known_unused(name: str, kind: str) -> bool:
    return any(name.startswith(p) if p.endswith(".") else name == p for p in KNOWN_UNUSED[kind])


def read_checkpoint(path) -> dict[str, torch.Tensor]:
    """The released state dict of ``path`` (plain or under ``"model"``), ``module.`` prefixes stripped.

    Opened with ``weights_only=True``; only ``argparse.Namespace`` (the ``args`` entry) is allow-listed.
    """
    return read_released(path)[0]


def _plain(value, depth: int = 0):
    """A JSON-safe copy of a released ``args`` value (numbers, strings, lists, dicts; else its repr)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if depth < 4 and isinstance(value, (list, tuple)):
        return [_plain(v, depth + 1) for v in value]
    if depth < 4 and isinstance(value, Mapping):
        return {str(k): _plain(v, depth + 1) for k, v in value.items()}
    return repr(value)[:200]


def read_released(path) -> tuple[dict[str, torch.Tensor], dict]:
    """``(state dict, meta)`` of a released ``.pth``: the state as :func:`read_checkpoint` returns it and
    ``meta = {"layout": "state_dict" | "training_dict", "epoch": int | None, "args": {...} | None}`` (the
    training dict's ``epoch`` and ``vars(args)``, JSON-safe; optimiser and scaler state are not kept).
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"released checkpoint not found: {path}")
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt file or a pickle that needs more than the allow-list
        raise UserError(f"cannot read released checkpoint {path}: {type(exc).__name__}: {exc}") from exc
    meta = {"layout": "state_dict", "epoch": None, "args": None}
    if isinstance(obj, Mapping) and "model" in obj and isinstance(obj["model"], Mapping):
        epoch = obj.get("epoch")
        args = obj.get("args")
        meta = {"layout": "training_dict", "epoch": int(epoch) if isinstance(epoch, int) else None,
                "args": _plain(vars(args)) if isinstance(args, argparse.Namespace) else _plain(args)}
        obj = obj["model"]
    if not isinstance(obj, Mapping):
        raise UserError(f"released checkpoint {path} holds a {type(obj).__name__}, expected a state dict "
                        f"or a dict with a 'model' state dict")
    state: dict[str, torch.Tensor] = {}
    for name, value in obj.items():
        if not isinstance(value, torch.Tensor):
            raise UserError(f"released checkpoint {path}: entry {name!r} is a {type(value).__name__}, "
                            f"not a tensor")
        while name.startswith("module."):
            name = name[len("module."):]
        if name in state:
            raise UserError(f"released checkpoint {path}: tensor {name!r} appears twice (with and without "
                            f"'module.' prefix)")
        state[name] = value
    return state, meta


def fold_weight_norm(g: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """g (out, 1) or (out,), v (out, in...) -> W = g * v / ||v|| with the norm over all but dim 0, float32."""
    assert g.numel() == v.shape[0]
    v64 = v.double()
    norm = v64.flatten(1).norm(dim=1).view(-1, *([1] * (v.dim() - 1)))
    return (g.double().view_as(norm) * v64 / norm).float()


def map_released_state(state: Mapping[str, torch.Tensor], kind: str):
    """Released names -> ours. Returns ``(mapped, skipped, problems)``.

    mapped : {our name: tensor (floating tensors as float32)}; skipped : released names in ``KNOWN_UNUSED``;
    problems : messages about tensors that cannot be mapped (weight-norm halves without their partner or
    with mismatched shapes). Works on ``meta`` tensors too (shape checks without data).
    """
    if kind not in KNOWN_UNUSED:
        raise UserError(f"unknown network kind {kind!r}; expected one of {sorted(KNOWN_UNUSED)}")
    prefix = PREFIX.get(kind)
    if prefix:
        state = {(n[len(prefix):] if n.startswith(prefix) else n): v for n, v in state.items()}
    mapped: dict[str, torch.Tensor] = {}
    skipped: list[str] = []
    problems: list[str] = []
    for name, value in state.items():
        if _is_known_unused(name, kind):
            skipped.append(name)
            continue
        if name.endswith(".weight_v"):
            continue  # handled with its weight_g
        if name.endswith(".weight_g"):
            stem = name[: -len("_g")]
            v = state.get(stem + "_v")
            if v is None:
                problems.append(f"{name} {tuple(value.shape)}: weight-norm g without {stem}_v")
                continue
            if v.dim() < 2 or value.numel() != v.shape[0]:
                problems.append(f"{name} {tuple(value.shape)} does not fit {stem}_v {tuple(v.shape)}")
                continue
            mapped[stem] = fold_weight_norm(value, v)
            continue
        mapped[name] = value.float() if value.is_floating_point() else value
    for name in state:
        if name.endswith(".weight_v") and name[: -len("_v")] + "_g" not in state:
            problems.append(f"{name} {tuple(state[name].shape)}: weight-norm v without "
                            f"{name[: -len('_v')]}_g")
    return mapped, skipped, problems


def check_mapped(expected: Mapping[str, torch.Size], mapped: Mapping[str, torch.Tensor],
                 problems: list[str], source: str) -> None:
    """Raises ``UserError`` listing unmapped, missing and mis-shaped tensors (``expected``: our name -> shape)."""
    unmapped = [f"{n} {tuple(t.shape)}" for n, t in mapped.items() if n not in expected]
    missing = [f"{n} {tuple(s)}" for n, s in expected.items() if n not in mapped]
    misshaped = [f"{n}: expected {tuple(expected[n])}, got {tuple(t.shape)}"
                 for n, t in mapped.items() if n in expected and tuple(t.shape) != tuple(expected[n])]
    sections = [("cannot be mapped", problems), ("unmapped (unknown) tensors", unmapped),
                ("missing tensors", missing), ("mis-shaped tensors", misshaped)]
    lines = []
    for title, items in sections:
        if items:
            shown = items[:_MAX_LISTED]
            more = f" ... and {len(items) - len(shown)} more" if len(items) > len(shown) else ""
            lines.append(f"{len(items)} {title}: " + "; ".join(shown) + more)
    if lines:
        raise UserError(f"released checkpoint {source} does not match the network: " + " | ".join(lines))


def load_released(path, kind: str, config="paper") -> torch.nn.Module:
    """Network ``kind`` ("autoencoder" | "skeleton" | "latent" | "skeleton_predictor") built with ``config``
    and holding the weights
    of the released checkpoint ``path``, on the CPU, float32, in eval mode.

    The network is built on ``meta`` and the mapped tensors are assigned in place (no second copy of the
    weights). Every tensor of the file is either consumed or listed in ``KNOWN_UNUSED``.
    """
    from . import build

    state = read_checkpoint(path)
    mapped, _skipped, problems = map_released_state(state, kind)
    model = build(kind, config, device="meta")
    expected = {n: t.shape for n, t in model.state_dict().items()}
    check_mapped(expected, mapped, problems, str(path))
    model.load_state_dict(mapped, strict=True, assign=True)
    return model.eval()
