"""Frames and surface samples of ``score recon``: predictions and references in the evaluation frame.

A dataset stores ``x_norm = (x_raw - center) * scale`` in its frame (half extent ``ds_half``); the
evaluation frame has half extent ``eval_half`` (``geometry.normalize.FRAMES``). Both sides are
scaled by ``eval_half / frame_half`` so metrics are computed in one frame.
"""
from __future__ import annotations

import numpy as np

from ..geometry.normalize import FRAMES
from .predictions import Prediction


class ReferenceUnusable(Exception):
    """The reference side of a shape cannot be used (its own status, never blamed on the prediction)."""


def dataset_half_extent(dataset) -> float:
    """The half extent of ``dataset``'s frame (``Dataset.frame_half_extent``, else from ``frame``)."""
    half = getattr(dataset, "frame_half_extent", None)
    return float(half) if half is not None else FRAMES[dataset.frame]


def prediction_to_eval(pred: Prediction, pred_frame: str, ds_half: float, eval_half: float,
                       center=None, scale=None) -> Prediction:
    """pred in ``pred_frame`` ("unit_cube", "sym_unit_cube" or "raw" = source coordinates) → evaluation frame.

    center : (3,) float64 and scale : float of the shape's normalisation (needed for "raw")
    """
    if pred_frame == "raw":
        c = np.asarray(center, np.float64)
        factor = float(scale) * eval_half / ds_half
        return pred.transformed(lambda x: (x - c) * factor)
    factor = eval_half / FRAMES[pred_frame]
    return pred.transformed(lambda x: x * factor)


def reference_surface(row: dict, ds_half: float, eval_half: float) -> tuple[Prediction, str | None]:
    """The reference mesh of one dataset row in the evaluation frame, and a note.

    row : with ``mesh_vertices (V, 3)``/``mesh_faces (F, 3)`` (the watertight mesh) or ``source_path``,
        ``center (3,)``, ``scale``
    Returns (mesh, None) for the watertight mesh, (mesh, note) for the normalised source mesh.
    Raises ReferenceUnusable when neither can be loaded.
    """
    factor = eval_half / ds_half
    v, f = row.get("mesh_vertices"), row.get("mesh_faces")
    if v is not None and f is not None and len(f):
        return Prediction(vertices=np.asarray(v, np.float64) * factor, faces=np.asarray(f, np.int64)), None
    from ..geometry.io import MeshLoadError, load_mesh

    src = row.get("source_path")
    if not isinstance(src, str) or row.get("center") is None or row.get("scale") is None:
        raise ReferenceUnusable("the dataset has neither a watertight mesh nor source_path/center/scale")
    try:
        m = load_mesh(src)
    except MeshLoadError as e:
        raise ReferenceUnusable(f"reference source mesh {src}: {e}") from None
    c = np.asarray(row["center"], np.float64)
    s = float(row["scale"]) * factor
    ref = Prediction(vertices=(np.asarray(m.vertices, np.float64) - c) * s, faces=np.asarray(m.faces, np.int64))
    return ref, "reference is the normalised source mesh"


def sample_points(surface: Prediction, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
    """n uniform area-weighted samples of a mesh, or a cloud subsampled to n (as given when smaller).

    Returns points (n', 3) float64 and normals (n', 3) float64 or None (a cloud without normals).
    """
    if surface.is_mesh:
        import trimesh

        from ..geometry.sampling import sample_surface

        m = trimesh.Trimesh(surface.vertices, surface.faces, process=False)
        pts, nrm, _ = sample_surface(m, n, rng)
        return pts, nrm
    pts, nrm = surface.points, surface.normals
    if len(pts) > n:
        idx = np.sort(rng.choice(len(pts), n, replace=False))
        return pts[idx], None if nrm is None else nrm[idx]
    return pts, nrm
