"""Occupancy grids of watertight meshes and volume IoU (GEM3D: 256^3; 3DShape2VecSet: 128^3).

Grid: ``resolution^3`` cells over an axis-aligned box; a cell is occupied when its *centre*
is inside the mesh: ``occ[i, j, k]`` ↔ centre ``lo + (i + 0.5, j + 0.5, k + 0.5) * (hi - lo) / R``.
The default box is the unit_cube frame [-0.5, 0.5]^3 grown by ``DEFAULT_PADDING`` (5%) of
the half extent on each side, [-0.525, 0.525]^3, so reconstructions that overshoot the frame a
little are still counted; cells outside both shapes do not affect IoU. Pass
``bounds=1.0 * (1 + DEFAULT_PADDING)`` (see :func:`frame_bounds`) for the [-1, 1]^3 frame.

Inside test: ray parity along grid lines. For every line of cell centres parallel to x
(R^2 lines), the crossings with the surface are found by rasterising each triangle's
projection onto the (y, z) plane; each crossing toggles the cells beyond it, and a prefix
XOR along x gives the occupancy. This needs one pass over the triangles plus R^3 byte
operations, far fewer operations than a ray or winding query per cell. The 2-D edge tests are
evaluated on canonically ordered edges (lower vertex index first) with a symbolic
perturbation for exact zeros, so two triangles sharing an edge never both claim (or both
miss) a line through it: every line crosses a closed surface an even number of times, and
lines through vertices or along edges are handled consistently.

Meshes must be watertight (every edge shared by exactly two faces, after merging vertices with
identical coordinates and dropping faces with repeated indices); otherwise ``ValueError``.
"""
from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np

DEFAULT_PADDING = 0.05
DEFAULT_RESOLUTION = 256


def frame_bounds(half_extent: float = 0.5, padding: float = DEFAULT_PADDING) -> tuple[np.ndarray, np.ndarray]:
    """The cube [-h (1 + padding), h (1 + padding)]^3 as (lo (3,), hi (3,)) float64."""
    h = float(half_extent) * (1.0 + float(padding))
    return np.full(3, -h), np.full(3, h)


def _as_bounds(bounds: Any) -> tuple[np.ndarray, np.ndarray]:
    if bounds is None:
        return frame_bounds(0.5)
    if np.isscalar(bounds):
        h = float(bounds)
        if not np.isfinite(h) or h <= 0:
            raise ValueError(f"bounds as a half extent must be a positive number, got {bounds!r}")
        return np.full(3, -h), np.full(3, h)
    try:
        b = np.asarray(bounds, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"bounds must be a half extent or (lo, hi) 3-vectors, got {bounds!r}") from None
    if b.shape == (2,):
        b = np.repeat(b[:, None], 3, axis=1)
    if b.shape != (2, 3) or not np.isfinite(b).all() or np.any(b[1] <= b[0]):
        raise ValueError(f"bounds must be a half extent or (lo, hi) with lo < hi (3-vectors), got shape "
                         f"{b.shape}: {b.tolist()}")
    return b[0].copy(), b[1].copy()


def mesh_arrays(mesh: Any, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """trimesh.Trimesh or (vertices (V, 3), faces (F, 3)) → float64 vertices, int64 faces (validated)."""
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        v, f = mesh.vertices, mesh.faces
    elif isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        v, f = mesh
    else:
        raise ValueError(f"{name} must be a trimesh.Trimesh or a (vertices, faces) pair, got {type(mesh).__name__}")
    v = np.asarray(v)
    f = np.asarray(f)
    if v.ndim != 2 or v.shape[1] != 3 or not np.issubdtype(v.dtype, np.number):
        raise ValueError(f"{name} vertices must have shape (V, 3), got shape {v.shape}, dtype {v.dtype}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name} faces must be integers of shape (F, 3), got shape {f.shape}, dtype {f.dtype}")
    if len(f) == 0:
        raise ValueError(f"{name} has no faces (vertices shape {v.shape}, faces shape {f.shape})")
    v = np.ascontiguousarray(v, dtype=np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"{name} vertices contain NaN or inf (shape {v.shape}, dtype {v.dtype})")
    f = np.ascontiguousarray(f, dtype=np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"{name} faces index outside [0, {len(v)}) (min {f.min()}, max {f.max()})")
    return v, f


def _edges_paired(f: np.ndarray, nv: int) -> bool:
    # watertight ⇔ the sorted undirected edge keys come in exact pairs: k0 = k1 != k2 = k3 != ...
    g = np.roll(f, -1, axis=1)
    key = np.sort((np.minimum(f, g) * np.int64(nv) + np.maximum(f, g)).ravel())
    return bool(np.array_equal(key[0::2], key[1::2]) and not np.any(key[2::2] == key[1:-1:2]))


def prepare_watertight(mesh: Any, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Validate, drop index-degenerate faces, require watertightness (merging identical vertices if needed).

    Returns vertices (V', 3) float64 and faces (F', 3) int64. Raises ValueError naming ``name``.
    """
    v, f = mesh_arrays(mesh, name)
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    if not keep.all():
        f = f[keep]
    if len(f) == 0:
        raise ValueError(f"{name} has only degenerate faces")
    if _edges_paired(f, len(v)):
        return v, f
    # meshes stored with split vertices (STL, some PLY writers): merge exact duplicates and retry
    uniq, inv = np.unique(v + 0.0, axis=0, return_inverse=True)  # + 0.0 folds -0.0 into 0.0
    if len(uniq) < len(v):
        v, f = uniq, inv.reshape(-1)[f]
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        f = f[keep]
        if len(f) and _edges_paired(f, len(v)):
            return v, f
    g = np.roll(f, -1, axis=1)
    _, counts = np.unique(np.minimum(f, g) * np.int64(len(v)) + np.maximum(f, g), return_counts=True)
    bad = int(np.sum(counts != 2))
    raise ValueError(f"{name} is not watertight: {bad} of {len(counts)} edges are not shared by exactly two "
                     f"faces (mesh with {len(v)} vertices, {len(f)} faces)")


@nb.njit(cache=True, nogil=True, inline="always")
def _edge(au, av, bu, bv, pu, pv):
    # orientation of p against the edge a→b (a = lower vertex index), with a symbolic
    # perturbation p + (eps, eps^2) for exact zeros: the sign depends on the edge alone
    d = (bu - au) * (pv - av) - (bv - av) * (pu - au)
    if d != 0.0:
        return d, 1.0 if d > 0 else -1.0
    if bv != av:
        return d, 1.0 if av > bv else -1.0
    if bu != au:
        return d, 1.0 if bu > au else -1.0
    return d, 0.0


@nb.njit(cache=True, nogil=True)
def _rasterize(u, f, res, par):
    """u : (V, 3) vertices in grid units (cell centres at integers); toggles par[i, j, k] (uint8,
    (R + 1, R, R)) for each crossing of line (j, k) at x-index i = ceil(crossing)."""
    for t in range(f.shape[0]):
        ia = f[t, 0]
        ib = f[t, 1]
        ic = f[t, 2]
        ay = u[ia, 1]
        az = u[ia, 2]
        by = u[ib, 1]
        bz = u[ib, 2]
        cy = u[ic, 1]
        cz = u[ic, 2]
        j0 = max(0, int(np.ceil(min(ay, by, cy))))
        j1 = min(res - 1, int(np.floor(max(ay, by, cy))))
        k0 = max(0, int(np.ceil(min(az, bz, cz))))
        k1 = min(res - 1, int(np.floor(max(az, bz, cz))))
        if j0 > j1 or k0 > k1:
            continue
        for j in range(j0, j1 + 1):
            pj = float(j)
            for k in range(k0, k1 + 1):
                pk = float(k)
                # edge a→b, b→c, c→a, each evaluated in canonical (lower index first) order
                if ia < ib:
                    d0, s0 = _edge(ay, az, by, bz, pj, pk)
                else:
                    d0, s0 = _edge(by, bz, ay, az, pj, pk)
                    d0 = -d0
                    s0 = -s0
                if ib < ic:
                    d1, s1 = _edge(by, bz, cy, cz, pj, pk)
                else:
                    d1, s1 = _edge(cy, cz, by, bz, pj, pk)
                    d1 = -d1
                    s1 = -s1
                if s0 == 0.0 or s0 != s1:
                    continue
                if ic < ia:
                    d2, s2 = _edge(cy, cz, ay, az, pj, pk)
                else:
                    d2, s2 = _edge(ay, az, cy, cz, pj, pk)
                    d2 = -d2
                    s2 = -s2
                if s2 != s0:
                    continue
                # barycentric weights: d1 ~ vertex a (opposite edge b→c), d2 ~ b, d0 ~ c
                tot = d0 + d1 + d2
                if tot == 0.0:
                    x = (u[ia, 0] + u[ib, 0] + u[ic, 0]) / 3.0
                else:
                    x = (d1 * u[ia, 0] + d2 * u[ib, 0] + d0 * u[ic, 0]) / tot
                i = int(np.ceil(x))
                if i < 0:
                    i = 0
                if i > res:
                    i = res
                par[i, j, k] ^= 1


@nb.njit(cache=True, parallel=True)
def _prefix_xor(par, res, out):
    for j in nb.prange(res):
        for k in range(res):
            out[0, j, k] = par[0, j, k]
        for i in range(1, res):
            for k in range(res):
                out[i, j, k] = out[i - 1, j, k] ^ par[i, j, k]


def _grid(v: np.ndarray, f: np.ndarray, resolution: int, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    h = (hi - lo) / resolution
    u = (v - lo) / h - 0.5  # cell centres at integer coordinates
    par = np.zeros((resolution + 1, resolution, resolution), np.uint8)
    _rasterize(np.ascontiguousarray(u), f, resolution, par)
    out = np.empty((resolution, resolution, resolution), np.uint8)
    _prefix_xor(par, resolution, out)
    return out.view(bool)


def _check_resolution(resolution: Any) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or not 1 <= resolution <= 2048:
        raise ValueError(f"resolution must be an integer in [1, 2048], got {resolution!r}")
    return int(resolution)


def occupancy_grid(mesh: Any, resolution: int = DEFAULT_RESOLUTION, bounds: Any = None) -> np.ndarray:
    """Occupancy of a watertight mesh at the cell centres of a regular grid.

    mesh : trimesh.Trimesh or (vertices (V, 3), faces (F, 3))
    resolution : R, cells per axis
    bounds : None (the padded unit cube, see module docstring), a half extent h (cube [-h, h]^3),
        or (lo, hi) 3-vectors

    Returns occ (R, R, R) bool, ``occ[i, j, k]`` for centre ``lo + (i + 0.5, j + 0.5, k + 0.5) * (hi - lo) / R``.
    Raises ValueError for bad input or a non-watertight mesh.
    """
    r = _check_resolution(resolution)
    lo, hi = _as_bounds(bounds)
    v, f = prepare_watertight(mesh, "mesh")
    return _grid(v, f, r, lo, hi)


def volume_iou(mesh_a: Any, mesh_b: Any, *, resolution: int = DEFAULT_RESOLUTION, bounds: Any = None) -> float:
    """Volume IoU |A ∧ B| / |A ∨ B| of two watertight meshes on one resolution^3 cell-centre grid.

    mesh_a, mesh_b : trimesh.Trimesh or (vertices, faces); resolution, bounds : as in occupancy_grid

    Returns a float in [0, 1]; 1.0 when both grids are empty (identical, if degenerate).
    """
    r = _check_resolution(resolution)
    lo, hi = _as_bounds(bounds)
    va, fa = prepare_watertight(mesh_a, "mesh_a")
    vb, fb = prepare_watertight(mesh_b, "mesh_b")
    a = _grid(va, fa, r, lo, hi)
    b = _grid(vb, fb, r, lo, hi)
    inter = int(np.count_nonzero(a & b))
    union = int(np.count_nonzero(a | b))
    return 1.0 if union == 0 else inter / union
