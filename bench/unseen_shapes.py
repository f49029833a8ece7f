"""Procedural shapes of kinds the fixtures do not have (thin shells, handles, slats, bowls), built from SDFs.

Used by ``bench/envelope_ceiling.py --sets unseen`` to check the medial selection on shapes it was not tuned on.
Each builder returns a closed, outward-oriented ``trimesh.Trimesh`` in the unit-cube frame (longest side 1,
centred), from marching cubes of a signed distance function at ``res³`` (default 160: walls of 1–2 voxels of
a 128³ grid are resolved by more than two samples). Dimensions are in the unit-cube frame.
"""
from __future__ import annotations

import numpy as np


def _box(p, c, h):
    q = np.abs(p - np.asarray(c)) - np.asarray(h)
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)


def _sphere(p, c, r):
    return np.linalg.norm(p - np.asarray(c), axis=-1) - r


def _torus_x(p, c, big, small):
    """Torus with its axis along x (ring in the y–z plane), ring radius ``big``, tube radius ``small``."""
    q = p - np.asarray(c)
    ring = np.sqrt(q[..., 1] ** 2 + q[..., 2] ** 2) - big
    return np.sqrt(ring ** 2 + q[..., 0] ** 2) - small


def _cyl_z(p, c, r, h):
    q = p - np.asarray(c)
    d = np.stack([np.sqrt(q[..., 0] ** 2 + q[..., 1] ** 2) - r, np.abs(q[..., 2]) - h], axis=-1)
    return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(axis=-1), 0)


def shell_sphere(p):
    """Hollow sphere, wall 0.012, with a round opening on top (a thin open shell)."""
    wall = np.abs(_sphere(p, (0, 0, 0), 0.47)) - 0.006
    return np.maximum(wall, -_cyl_z(p, (0, 0, 0.45), 0.18, 0.2))


def mug_handle(p):
    """Thin-walled cup (wall 0.016, bottom 0.03) with a torus handle."""
    outer = _cyl_z(p, (0, 0, 0), 0.28, 0.4)
    inner = _cyl_z(p, (0, 0, 0.03), 0.264, 0.4)
    cup = np.maximum(outer, -inner)
    handle = np.maximum(_torus_x(p, (0.0, 0.33, 0.0), 0.17, 0.025), -outer)
    return np.minimum(cup, handle)


def slat_bench(p):
    """A bench: six thin slats (0.012 thick) on two legs, gaps of ~0.02 between slats."""
    d = np.full(p.shape[:-1], np.inf)
    for i in range(6):
        d = np.minimum(d, _box(p, (0, -0.2 + i * 0.08, 0.1), (0.48, 0.03, 0.006)))
    for x in (-0.4, 0.4):
        d = np.minimum(d, _box(p, (x, 0, -0.15), (0.015, 0.22, 0.25)))
    return d


def bowl(p):
    """Hemispherical bowl, wall 0.014, with a flat foot."""
    s = np.abs(_sphere(p, (0, 0, 0.2), 0.45)) - 0.007
    s = np.maximum(s, p[..., 2] - 0.2)
    return np.minimum(s, _cyl_z(p, (0, 0, -0.255), 0.15, 0.012))


def crate(p):
    """An open crate: floor and four walls 0.02 thick, one wall of slats with gaps."""
    floor = _box(p, (0, 0, -0.3), (0.45, 0.35, 0.01))
    walls = [_box(p, (0, y, 0), (0.45, 0.01, 0.3)) for y in (-0.35, 0.35)] + [_box(p, (-0.45, 0, 0), (0.01, 0.35, 0.3))]
    slats = [_box(p, (0.45, 0, -0.25 + 0.1 * i), (0.01, 0.35, 0.025)) for i in range(6)]
    return np.minimum.reduce([floor, *walls, *slats])


BUILDERS = {"shell_sphere": shell_sphere, "mug_handle": mug_handle, "slat_bench": slat_bench, "bowl": bowl,
            "crate": crate}


def build(name: str, res: int = 160):
    """The named shape as a closed trimesh in the unit-cube frame (marching cubes of its SDF at ``res³``)."""
    import trimesh
    from skimage.measure import marching_cubes

    if name not in BUILDERS:
        raise ValueError(f"unknown shape {name!r}; expected one of {sorted(BUILDERS)}")
    xs = np.linspace(-0.55, 0.55, res)
    grid = np.stack(np.meshgrid(xs, xs, xs, indexing="ij"), axis=-1)
    sdf = BUILDERS[name](grid)
    step = xs[1] - xs[0]
    v, f, _, _ = marching_cubes(sdf, 0.0, spacing=(step, step, step), gradient_direction="ascent")
    mesh = trimesh.Trimesh(v - 0.55, f, process=True)
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / float((hi - lo).max()))
    if mesh.volume < 0:
        mesh.invert()
    return mesh
