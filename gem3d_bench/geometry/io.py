"""Robust mesh loading: every failure becomes a :class:`MeshLoadError` with a readable reason.

Real datasets contain empty files, truncated files, out-of-range or negative
indices, NaN attributes, point clouds without faces and multi-object scenes.
``load_mesh`` returns one triangle mesh (scenes are flattened, polygons are
triangulated by trimesh) or raises; it never returns an empty mesh. ``.gltf`` / ``.glb`` files go
through the scene loader of :mod:`.gltf` (node transforms, instancing, sparse accessors, quantisation,
Draco, meshopt), never through trimesh's.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from ..common.atomic import file_sha256  # noqa: F401 (re-exported: the load stage's source_sha256)

MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")
GLTF_SUFFIXES = (".glb", ".gltf")


class MeshLoadError(Exception):
    """The file could not be turned into a usable triangle mesh (reason in the message)."""


def load_mesh(path: str | os.PathLike, *, max_faces: int | None = None, max_bytes: int | None = None):
    """Load a mesh file as one ``trimesh.Trimesh`` (vertices (V, 3) float64, faces (F, 3) int64).

    Faces touching a non-finite (NaN/inf) vertex are dropped, and those vertices with them (indices
    renumbered); ``mesh.metadata`` records ``num_dropped_faces`` and ``num_dropped_vertices``.

    path : a mesh file (obj, off, ply, stl, glb, gltf)
    max_faces : refuse meshes with more faces (a per-shape memory cap)
    max_bytes : refuse files larger than this before parsing

    Raises MeshLoadError with the reason (missing, empty, unparsable, no faces,
    non-finite vertices, out-of-range indices, too large).
    """
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise MeshLoadError(f"file not found: {p}")
    size = p.stat().st_size
    if size == 0:
        raise MeshLoadError("empty file (0 bytes)")
    if max_bytes is not None and size > max_bytes:
        raise MeshLoadError(f"file is {size / 2**20:.1f} MiB, over the limit of {max_bytes / 2**20:.1f} MiB")
    suffix = p.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshLoadError(f"unsupported file type {suffix!r}")
    if suffix in GLTF_SUFFIXES:
        return _load_gltf(p, max_faces)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # process=False: keep the file's vertices/faces as they are; merging happens in later stages
            loaded = trimesh.load(str(p), force="mesh", process=False, skip_materials=True)
    except MeshLoadError:
        raise
    except Exception as e:  # parsers raise anything from IndexError to struct.error on bad files
        raise MeshLoadError(f"could not parse {suffix} file: {type(e).__name__}: {e}".strip()) from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise MeshLoadError("file contains no triangle geometry")
        loaded = trimesh.util.concatenate(geoms)
    if isinstance(loaded, trimesh.PointCloud) or not hasattr(loaded, "faces"):
        raise MeshLoadError("file has no faces (a point cloud, not a mesh)")
    return _checked_mesh(np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces), max_faces)


def _load_gltf(p: Path, max_faces: int | None):
    """A glTF scene as one mesh; ``metadata`` adds the scene counts, dropped primitives and ``asset.extras``."""
    from .gltf import GltfError, load_gltf

    try:
        scene = load_gltf(p, max_faces=max_faces)
    except GltfError as e:
        raise MeshLoadError(f"glTF: {e}") from None
    except OSError as e:
        if e.errno is not None and e.errno in _machine_errnos():
            raise  # the machine's fault (disk, memory), not the shape's
        raise MeshLoadError(f"could not read {p.name}: {e.strerror or type(e).__name__}") from None
    except (ValueError, TypeError, KeyError, IndexError, AttributeError) as e:  # a malformed JSON field
        raise MeshLoadError(f"glTF: malformed document ({type(e).__name__}: {e})") from None
    if len(scene.faces) == 0:
        what = (f"only {', '.join(scene.dropped_by_mode)} primitives (dropped)" if scene.dropped_primitives
                else "no triangle primitives")
        raise MeshLoadError(f"glTF scene has {what}: no triangle geometry")
    mesh = _checked_mesh(scene.vertices, scene.faces, max_faces)
    mesh.metadata.update({"num_dropped_primitives": scene.dropped_primitives,
                          "dropped_by_mode": scene.dropped_by_mode, "scene_nodes": scene.num_nodes,
                          "scene_meshes": scene.num_meshes, "scene_placements": scene.num_placements,
                          "gltf_extras": scene.extras, "gltf_notes": scene.notes})
    return mesh


def _machine_errnos():
    from ..common.machine import MACHINE_ERRNOS

    return MACHINE_ERRNOS


def _checked_mesh(v: np.ndarray, f: np.ndarray, max_faces: int | None):
    """The shared checks (sizes, index range, non-finite vertices, area) → ``trimesh.Trimesh``."""
    import trimesh

    if v.size == 0:
        raise MeshLoadError("mesh has no vertices and no faces")
    if f.size == 0 or len(f) == 0:
        raise MeshLoadError(f"file has {len(v)} vertices but no faces (a point cloud, not a mesh)")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshLoadError(f"faces have shape {f.shape}, expected (F, 3)")
    if max_faces is not None and len(f) > max_faces:
        raise MeshLoadError(f"mesh has {len(f)} faces, over the limit of {max_faces}")
    if f.min() < 0 or f.max() >= len(v):
        raise MeshLoadError(f"face indices out of range [0, {len(v)}): min {f.min()}, max {f.max()}")
    finite = np.isfinite(v).all(axis=1)
    dropped = 0
    if not finite.all():
        # drop faces touching non-finite vertices rather than failing a mostly good mesh, and the
        # non-finite vertices themselves (a NaN left in the vertex array would spoil the bounding box)
        bad = ~finite[f].all(axis=1)
        dropped = int(bad.sum())
        f = f[~bad]
        if len(f) == 0:
            raise MeshLoadError("all faces touch non-finite (NaN/inf) vertices")
        new_index = np.cumsum(finite) - 1
        v, f = v[finite], new_index[f]
    mesh = trimesh.Trimesh(vertices=v, faces=f.astype(np.int64), process=False, validate=False)
    mesh.metadata["num_dropped_faces"] = dropped
    mesh.metadata["num_dropped_vertices"] = int((~finite).sum())
    area = float(mesh.area)
    if not np.isfinite(area) or area <= 0:
        raise MeshLoadError("mesh has zero surface area (all faces degenerate)")
    return mesh
