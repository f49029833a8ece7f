"""Synthetic mesh defects for watertighting tests and benches (not part of the package)."""
from __future__ import annotations

import numpy as np


def damage_mesh(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, *, delete: float = 0.03,
                flip: float = 0.03, duplicate: float = 0.03):
    """Typical Thingi10K defects, for evaluating watertighting: holes, flipped and duplicated faces.

    vertices : (V, 3) float ; faces : (F, 3) int ; delete / flip / duplicate : fractions of the
    faces (each at least one face when > 0), chosen at random with ``rng``.

    Returns vertices (V, 3) float64 (unchanged), faces (F', 3) int64.
    """
    f = np.array(faces, dtype=np.int64)
    n = len(f)

    def count(frac):
        return 0 if frac <= 0 else min(n - 1, max(1, int(round(frac * n))))

    keep = np.ones(n, bool)
    keep[rng.choice(n, count(delete), replace=False)] = False
    f = f[keep]
    fl = rng.choice(len(f), count(flip), replace=False)
    f[fl] = f[fl][:, ::-1]
    dup = f[rng.choice(len(f), count(duplicate), replace=False)]
    return np.asarray(vertices, dtype=np.float64), np.concatenate([f, dup])


def cracked_tub(gap: float):
    """An open box (5 single-sheet walls, in the frame [-0.5, 0.5]^3) built from separate panels with
    slits ``gap`` (frame units) wide between them: the bottom is two halves, and each wall stops that far
    short of the bottom. A person sees one cup, genus 0. Returns a trimesh.Trimesh (unmerged panels)."""
    import trimesh

    a, z0, z1 = 0.45, -0.25, 0.25

    def quad(p0, p1, p2, p3):
        return trimesh.Trimesh([p0, p1, p2, p3], [[0, 1, 2], [0, 2, 3]], process=False)

    parts = [quad((-a, -a, z0), (-gap / 2, -a, z0), (-gap / 2, a, z0), (-a, a, z0)),
             quad((gap / 2, -a, z0), (a, -a, z0), (a, a, z0), (gap / 2, a, z0))]
    for x in (-a, a):
        parts.append(quad((x, -a, z0 + gap), (x, a, z0 + gap), (x, a, z1), (x, -a, z1)))
    for y in (-a, a):
        parts.append(quad((-a, y, z0 + gap), (a, y, z0 + gap), (a, y, z1), (-a, y, z1)))
    return trimesh.util.concatenate(parts)
