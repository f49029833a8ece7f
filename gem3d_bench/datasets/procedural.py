"""Procedural shapes of known genus: the embedded demo dataset (no downloads, no ../shared).

* ``plate_with_holes(k)`` — an extruded grid plate with k square through-holes: genus k,
  closed and manifold by construction (built face by face, so no boolean engine is needed).
* ``torus`` — trimesh's torus: genus 1.
* ``capsule`` — trimesh's capsule: genus 0.
* ``box_chair(back_hole)`` — a chair as an overlapping *soup* of boxes (seat, legs, back),
  like real ShapeNet models: not a manifold input, but the solid it bounds has a known genus
  (0, or 1 when the back is a frame with an opening).
* ``double_torus`` — two overlapping tori as a soup: the solid union has genus 2.

Each generator is deterministic given its arguments and a numpy Generator (small jitter of
proportions, so shapes of a category are not identical).
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import trimesh

from ..common.atomic import atomic_file


def plate_with_holes(holes: int, *, cells: tuple[int, int] | None = None, thickness: float = 0.15,
                     rng: np.random.Generator | None = None) -> trimesh.Trimesh:
    """A rectangular plate of grid cells with ``holes`` one-cell through-holes (genus = holes).

    Holes sit on a lattice with at least one solid cell between them and the border, so
    the result is a closed 2-manifold.
    """
    rng = rng or np.random.default_rng(0)
    n_h = max(holes, 1)
    nx, ny = cells or (2 * n_h + 1, 3)
    solid = np.ones((nx, ny), bool)
    for h in range(holes):
        solid[1 + 2 * h, 1] = False
    s = 1.0 + 0.1 * rng.random()
    return _extrude_cells(solid, cell=s, thickness=thickness * s)


def _extrude_cells(solid: np.ndarray, cell: float, thickness: float) -> trimesh.Trimesh:
    nx, ny = solid.shape
    verts: dict[tuple[int, int, int], int] = {}
    faces: list[tuple[int, int, int]] = []

    def vid(i, j, k):
        key = (i, j, k)
        if key not in verts:
            verts[key] = len(verts)
        return verts[key]

    def quad(a, b, c, d):  # counter-clockwise seen from outside
        faces.append((a, b, c))
        faces.append((a, c, d))

    for i in range(nx):
        for j in range(ny):
            if not solid[i, j]:
                continue
            quad(vid(i, j, 1), vid(i + 1, j, 1), vid(i + 1, j + 1, 1), vid(i, j + 1, 1))  # top (+z)
            quad(vid(i, j, 0), vid(i, j + 1, 0), vid(i + 1, j + 1, 0), vid(i + 1, j, 0))  # bottom (-z)
            # side walls where the neighbour is empty or outside
            if i == 0 or not solid[i - 1, j]:
                quad(vid(i, j, 0), vid(i, j, 1), vid(i, j + 1, 1), vid(i, j + 1, 0))
            if i == nx - 1 or not solid[i + 1, j]:
                quad(vid(i + 1, j, 0), vid(i + 1, j + 1, 0), vid(i + 1, j + 1, 1), vid(i + 1, j, 1))
            if j == 0 or not solid[i, j - 1]:
                quad(vid(i, j, 0), vid(i + 1, j, 0), vid(i + 1, j, 1), vid(i, j, 1))
            if j == ny - 1 or not solid[i, j + 1]:
                quad(vid(i, j + 1, 0), vid(i, j + 1, 1), vid(i + 1, j + 1, 1), vid(i + 1, j + 1, 0))
    v = np.zeros((len(verts), 3))
    for (i, j, k), idx in verts.items():
        v[idx] = (i * cell, j * cell, k * thickness)
    mesh = trimesh.Trimesh(v, np.asarray(faces, np.int64), process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    return mesh


def torus(rng: np.random.Generator | None = None) -> trimesh.Trimesh:
    rng = rng or np.random.default_rng(0)
    return trimesh.creation.torus(major_radius=0.3, minor_radius=0.07 + 0.03 * rng.random(),
                                  major_sections=64, minor_sections=24)


def capsule(rng: np.random.Generator | None = None) -> trimesh.Trimesh:
    rng = rng or np.random.default_rng(0)
    return trimesh.creation.capsule(height=0.5 + 0.3 * rng.random(), radius=0.15, count=[24, 24])


def _box(extents, center) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def box_chair(back_hole: bool, rng: np.random.Generator | None = None) -> trimesh.Trimesh:
    """Seat + 4 legs + back as overlapping boxes (a soup). Solid genus: 1 with a framed back, else 0."""
    rng = rng or np.random.default_rng(0)
    w = 0.5 + 0.1 * rng.random()
    leg = 0.06
    h_leg = 0.45
    parts = [_box([w, w, 0.06], [0, 0, h_leg])]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_box([leg, leg, h_leg + 0.02], [sx * (w - leg) / 2, sy * (w - leg) / 2, h_leg / 2]))
    back_h = 0.5
    y = (w - leg) / 2
    if back_hole:
        for sx in (-1, 1):  # two posts and a top rail, overlapping the seat: one opening
            parts.append(_box([leg, leg, back_h + 0.04], [sx * (w - leg) / 2, y, h_leg + back_h / 2]))
        parts.append(_box([w, leg, 0.08], [0, y, h_leg + back_h]))
    else:
        parts.append(_box([w, leg, back_h], [0, y, h_leg + back_h / 2]))
    return trimesh.util.concatenate(parts)


def double_torus(rng: np.random.Generator | None = None) -> trimesh.Trimesh:
    rng = rng or np.random.default_rng(0)
    a = torus(rng)
    b = torus(rng)
    b.apply_translation([0.45, 0, 0])
    return trimesh.util.concatenate([a, b])


def demo_specs() -> list[tuple[str, str, int, str]]:
    """(category, name, solid genus, split) of every demo shape."""
    specs = [("plate", f"plate_{k}holes", k, "train" if k % 2 == 0 else "test") for k in range(0, 6)]
    specs += [("torus", "torus_a", 1, "train"), ("torus", "torus_b", 1, "test"),
              ("torus", "double_torus", 2, "train"),
              ("capsule", "capsule_a", 0, "train"), ("capsule", "capsule_b", 0, "test"),
              ("chair", "chair_solid_back", 0, "train"), ("chair", "chair_framed_back", 1, "test")]
    return specs


def make_demo_shapes(folder: str | Path, seed: int = 0) -> Path:
    """Write the demo meshes as ``<folder>/<category>/<name>.ply`` plus ``metadata.csv``.

    Returns the folder; the ``folder`` dataset reader picks up genus and split from the CSV.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for cat, name, genus, split in demo_specs():
        rng = _name_seed(seed, name)
        if cat == "plate":
            mesh = plate_with_holes(genus, rng=rng)
        elif name == "double_torus":
            mesh = double_torus(rng)
        elif cat == "torus":
            mesh = torus(rng)
        elif cat == "capsule":
            mesh = capsule(rng)
        else:
            mesh = box_chair(back_hole=genus == 1, rng=rng)
        path = folder / cat / f"{name}.ply"
        with atomic_file(path) as tmp:
            mesh.export(tmp, file_type="ply")
        rows.append({"shape_id": f"{cat}/{name}", "genus": genus, "category": cat, "split": split})
    with open(folder / "metadata.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["shape_id", "genus", "category", "split"])
        w.writeheader()
        w.writerows(rows)
    return folder


def _name_seed(seed: int, name: str) -> np.random.Generator:
    import hashlib

    h = int.from_bytes(hashlib.blake2b(f"{seed}:{name}".encode(), digest_size=8).digest(), "little")
    return np.random.default_rng(h)
