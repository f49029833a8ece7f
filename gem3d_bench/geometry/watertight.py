"""Watertighting: any triangle soup → a solid, closed, edge-manifold, outward-oriented mesh.

Method (chosen by measurement, see ``bench/watertight.py``):

1. Merge vertices, drop degenerate and duplicate faces, and patch small boundary loops
   (holes of at most ``hole_max_edges`` edges whose fan patch has at most
   ``hole_max_area_fraction`` of the area of the component around it). Patches only feed the
   distance field below; they close holes left by missing faces (Thingi10K defects), which a
   distance band alone closes only when they are narrower than a voxel.
2. Unsigned distance to the triangles on a grid of voxel size ``2 * half_extent / resolution``,
   cropped to the mesh's bounding box, evaluated exactly (point–triangle) only in a narrow band
   of ``offset + 1`` voxels around the surface (numba kernel, one pass over the triangles; per
   triangle only the grid columns along its dominant normal axis that the band can reach). The
   same pass marks the grid edges that cross a triangle.
3. Flood fill from the grid border through nodes farther than ``offset`` (half a voxel by
   default: then no 6-connected path of free nodes can cross a surface between grid points)
   and through edges that cross no triangle. Everything the fill does not reach is solid:
   closed parts become their volume, thin sheets become solids ``2 * offset`` thick, internal
   faces vanish, real handles stay open (down to about two voxels wide at the default offset).
4. Marching cubes (scikit-image, Lewiner) of the field "distance - offset" (negative on the
   solid side), so the surface is the outer boundary of the offset solid: closed and
   manifold, at most ``offset`` away from closed inputs.
5. Drop specks (components with a bounding-box diagonal below ``speck_voxels`` voxels), orient
   outward (positive volume) and, above ``max_faces``, decimate with a numba quadric edge
   collapse that keeps the topology (link condition), closedness and orientation (normal test);
   it is 5-10x faster than pymeshlab's filter on these meshes (``bench/watertight.py``).

Offsets below half a voxel are experimental: see :func:`make_watertight`.
"""
from __future__ import annotations

import time
import warnings

import numba as nb
import numpy as np

from .topology import (boundary_components, drop_degenerate_faces, face_components, merge_vertices,
                       unique_faces)

DEFAULT_RESOLUTION = 256


# ---------------------------------------------------------------------------------------------
# exact point–triangle distance (numba)
# ---------------------------------------------------------------------------------------------
@nb.njit(cache=True, inline="always")
def _seg_sq(px, py, pz, ax, ay, az, bx, by, bz):
    """Squared distance from p to segment ab."""
    ux, uy, uz = bx - ax, by - ay, bz - az
    wx, wy, wz = px - ax, py - ay, pz - az
    uu = ux * ux + uy * uy + uz * uz
    t = 0.0
    if uu > 0.0:
        t = (wx * ux + wy * uy + wz * uz) / uu
        t = min(max(t, 0.0), 1.0)
    dx, dy, dz = wx - t * ux, wy - t * uy, wz - t * uz
    return dx * dx + dy * dy + dz * dz


@nb.njit(cache=True)
def point_triangle_sq(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Squared distance from point p to triangle abc (float64 scalars), degenerate triangles included.

    Classifies p by the triangle's Voronoi regions (vertices, edges, face) from the dot products
    of p - a, p - b, p - c with the edge vectors ab, ac.
    """
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    nx = aby * acz - abz * acy
    ny = abz * acx - abx * acz
    nz = abx * acy - aby * acx
    nn = nx * nx + ny * ny + nz * nz
    ll = abx * abx + aby * aby + abz * abz + acx * acx + acy * acy + acz * acz
    if nn <= 1e-24 * ll * ll or nn == 0.0:  # (near) zero area: nearest of the three edges
        d = _seg_sq(px, py, pz, ax, ay, az, bx, by, bz)
        d = min(d, _seg_sq(px, py, pz, bx, by, bz, cx, cy, cz))
        return min(d, _seg_sq(px, py, pz, cx, cy, cz, ax, ay, az))
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        qx, qy, qz = ax, ay, az
    else:
        bpx, bpy, bpz = px - bx, py - by, pz - bz
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        cpx, cpy, cpz = px - cx, py - cy, pz - cz
        d5 = abx * cpx + aby * cpy + abz * cpz
        d6 = acx * cpx + acy * cpy + acz * cpz
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            qx, qy, qz = bx, by, bz
        elif d6 >= 0.0 and d5 <= d6:
            qx, qy, qz = cx, cy, cz
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            v = d1 / (d1 - d3)
            qx, qy, qz = ax + v * abx, ay + v * aby, az + v * abz
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            w = d2 / (d2 - d6)
            qx, qy, qz = ax + w * acx, ay + w * acy, az + w * acz
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            qx, qy, qz = bx + w * (cx - bx), by + w * (cy - by), bz + w * (cz - bz)
        else:
            inv = 1.0 / (va + vb + vc)
            v = vb * inv
            w = vc * inv
            qx, qy, qz = ax + v * abx + w * acx, ay + v * aby + w * acy, az + v * abz + w * acz
    dx, dy, dz = px - qx, py - qy, pz - qz
    return dx * dx + dy * dy + dz * dz


@nb.njit(cache=True)
def points_triangles_sq(points, tris):
    """Brute-force squared distance from each point to the nearest triangle.

    points : (P, 3) float64 ; tris : (T, 3, 3) float64 → (P,) float64 (for tests and small inputs)
    """
    out = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        best = np.inf
        for t in range(tris.shape[0]):
            d = point_triangle_sq(points[i, 0], points[i, 1], points[i, 2],
                                  tris[t, 0, 0], tris[t, 0, 1], tris[t, 0, 2],
                                  tris[t, 1, 0], tris[t, 1, 1], tris[t, 1, 2],
                                  tris[t, 2, 0], tris[t, 2, 1], tris[t, 2, 2])
            best = min(best, d)
        out[i] = best
    return out


@nb.njit(cache=True, inline="always")
def _edge_hits(q0, q1, q2, k, a, b, c, nrm):
    """Whether the grid edge from node q to q + e_k meets triangle abc (boundary inclusive)."""
    if nrm[k] == 0.0:
        return False  # edge parallel to the plane: it cannot cross the surface
    q = (q0, q1, q2)
    t = (nrm[0] * (a[0] - q0) + nrm[1] * (a[1] - q1) + nrm[2] * (a[2] - q2)) / nrm[k]
    if t < -1e-9 or t > 1.0 + 1e-9:
        return False
    u = (k + 1) % 3
    v = (k + 2) % 3
    pu, pv = q[u], q[v]  # the edge's (u, v) are constant
    # signed areas in the (u, v) projection, all of one sign (or zero) ⇔ inside
    w0 = (b[u] - a[u]) * (pv - a[v]) - (b[v] - a[v]) * (pu - a[u])
    w1 = (c[u] - b[u]) * (pv - b[v]) - (c[v] - b[v]) * (pu - b[u])
    w2 = (a[u] - c[u]) * (pv - c[v]) - (a[v] - c[v]) * (pu - c[u])
    tol = 1e-9 * (abs(nrm[k]) + 1e-300)
    return (w0 >= -tol and w1 >= -tol and w2 >= -tol) or (w0 <= tol and w1 <= tol and w2 <= tol)


@nb.njit(cache=True)
def _band_sq_kernel(tris, radius, out, blocked, want_blocked):
    """Min squared distance (grid units) to the triangles, written where it is below radius².

    tris : (T, 3, 3) float64 in grid-index coordinates; out : (n0, n1, n2) float32, pre-filled
    with radius² (anything farther stays there); blocked : (n0, n1, n2) uint8, bit k set when
    the edge from the node to its +k neighbour crosses a triangle.
    """
    n = out.shape
    r2 = radius * radius
    q = np.empty(3, np.int64)
    for t in range(tris.shape[0]):
        a = tris[t, 0]
        b = tris[t, 1]
        c = tris[t, 2]
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        for k in range(3):
            mn = min(a[k], b[k], c[k]) - radius
            mx = max(a[k], b[k], c[k]) + radius
            lo[k] = max(0, int(np.ceil(mn)))
            hi[k] = min(n[k] - 1, int(np.floor(mx)))
        if lo[0] > hi[0] or lo[1] > hi[1] or lo[2] > hi[2]:
            continue
        ex = np.array([b[0] - a[0], b[1] - a[1], b[2] - a[2]])
        ey = np.array([c[0] - a[0], c[1] - a[1], c[2] - a[2]])
        nrm = np.array([ex[1] * ey[2] - ex[2] * ey[1], ex[2] * ey[0] - ex[0] * ey[2], ex[0] * ey[1] - ex[1] * ey[0]])
        nl = np.sqrt(nrm[0] ** 2 + nrm[1] ** 2 + nrm[2] ** 2)
        # dominant normal axis k: along it the band is a short interval per (u, v) column
        k = 0
        if abs(nrm[1]) > abs(nrm[k]):
            k = 1
        if abs(nrm[2]) > abs(nrm[k]):
            k = 2
        u = (k + 1) % 3
        v = (k + 2) % 3
        use_plane = nl > 1e-9 * (ex @ ex + ey @ ey) and nl > 0.0
        if use_plane:
            nk = nrm[k] / nl
            nu = nrm[u] / nl
            nv = nrm[v] / nl
            half = radius / abs(nk)
        for iu in range(lo[u], hi[u] + 1):
            for iv in range(lo[v], hi[v] + 1):
                k0, k1 = lo[k], hi[k]
                if use_plane:
                    zc = a[k] - (nu * (iu - a[u]) + nv * (iv - a[v])) / nk
                    k0 = max(k0, int(np.ceil(zc - half)))
                    k1 = min(k1, int(np.floor(zc + half)))
                q[u] = iu
                q[v] = iv
                for ik in range(k0, k1 + 1):
                    q[k] = ik
                    d = point_triangle_sq(q[0] * 1.0, q[1] * 1.0, q[2] * 1.0, a[0], a[1], a[2],
                                          b[0], b[1], b[2], c[0], c[1], c[2])
                    if d < r2 and d < out[q[0], q[1], q[2]]:
                        out[q[0], q[1], q[2]] = d
                    if want_blocked and d <= 1.0 and use_plane:  # only nodes within an edge length
                        for e in range(3):
                            if q[e] + 1 < n[e] and _edge_hits(q[0] * 1.0, q[1] * 1.0, q[2] * 1.0, e, a, b, c, nrm):
                                blocked[q[0], q[1], q[2]] |= np.uint8(1 << e)


def band_distance(tris_grid: np.ndarray, shape: tuple[int, int, int], radius: float, *,
                  return_blocked: bool = False):
    """Unsigned distance (grid units) to triangles, exact below ``radius``, ``radius`` elsewhere.

    tris_grid : (T, 3, 3) float64 triangles in grid-index coordinates
    shape : grid shape (n0, n1, n2); node (i, j, k) sits at index coordinates (i, j, k)

    Returns (n0, n1, n2) float32, and with ``return_blocked`` also (n0, n1, n2) uint8 whose bit k
    says that the grid edge from the node to its +k neighbour crosses a triangle (zero-area
    triangles are ignored there).
    """
    out = np.full(shape, np.float32(radius * radius), dtype=np.float32)
    blocked = np.zeros(shape if return_blocked else (1, 1, 1), np.uint8)
    _band_sq_kernel(np.ascontiguousarray(tris_grid, dtype=np.float64), float(radius), out, blocked,
                    bool(return_blocked))
    np.sqrt(out, out=out)
    return (out, blocked) if return_blocked else out


# ---------------------------------------------------------------------------------------------
# preprocessing: clean faces, patch small holes
# ---------------------------------------------------------------------------------------------
def _hole_patches(v: np.ndarray, f: np.ndarray, max_edges: int, max_area_fraction: float):
    """Fan patches (centroid + boundary edges) for the small boundary groups of a cleaned mesh.

    v : (V, 3) float64 ; f : (F, 3) int64 (merged, unique faces)

    Returns patch triangles (P, 3, 3) float64 and the number of patched groups.
    """
    if max_edges < 3 or len(f) == 0:
        return np.zeros((0, 3, 3)), 0
    groups = [g for g in boundary_components(f) if len(g) <= max_edges]
    if not groups:
        return np.zeros((0, 3, 3)), 0
    n_comp, labels = face_components(f)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    comp_area = np.bincount(labels, weights=area, minlength=n_comp)
    # component of each boundary vertex (any face using it)
    vert_comp = np.full(len(v), -1, np.int64)
    vert_comp[f.reshape(-1)] = np.repeat(labels, 3)
    patches = []
    for g in groups:
        c = v[np.unique(g)].mean(axis=0)
        p = np.empty((len(g), 3, 3))
        p[:, 0] = c
        p[:, 1] = v[g[:, 1]]  # reversed edge direction orients the patch like the surrounding faces
        p[:, 2] = v[g[:, 0]]
        pa = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
        ca = comp_area[np.unique(vert_comp[g.reshape(-1)])].sum()
        if pa <= max_area_fraction * ca:
            patches.append(p)
    if not patches:
        return np.zeros((0, 3, 3)), 0
    return np.concatenate(patches), len(patches)


def _clean(vertices: np.ndarray, faces: np.ndarray):
    v, f = merge_vertices(vertices, faces)
    f = unique_faces(drop_degenerate_faces(f))
    return v, f


# ---------------------------------------------------------------------------------------------
# field → surface
# ---------------------------------------------------------------------------------------------
def _outside_label(free: np.ndarray) -> np.ndarray:
    """Nodes of ``free`` (bool grid) 6-connected to the grid border (scipy labelling)."""
    from scipy import ndimage

    lab, _ = ndimage.label(free)
    border = np.unique(np.concatenate([
        lab[0].ravel(), lab[-1].ravel(), lab[:, 0].ravel(), lab[:, -1].ravel(), lab[:, :, 0].ravel(),
        lab[:, :, -1].ravel()]))
    border = border[border > 0]
    return lab == border[0] if len(border) == 1 else np.isin(lab, border)


@nb.njit(cache=True)
def _flood_outside(free, blocked):
    """Nodes reachable from the grid border through free nodes and edges that cross no triangle.

    free : (n0, n1, n2) bool ; blocked : (n0, n1, n2) uint8 (bit k: edge to the +k neighbour crosses)
    Returns (n0, n1, n2) bool.
    """
    n0, n1, n2 = free.shape
    out = np.zeros(free.shape, np.bool_)
    stack = np.empty(n0 * n1 * n2, np.int64)  # each node is pushed at most once
    top = 0
    for i in range(n0):
        for j in range(n1):
            for k in range(n2):
                if (i == 0 or j == 0 or k == 0 or i == n0 - 1 or j == n1 - 1 or k == n2 - 1) and free[i, j, k]:
                    out[i, j, k] = True
                    stack[top] = (i * n1 + j) * n2 + k
                    top += 1
    while top > 0:
        top -= 1
        idx = stack[top]
        k = idx % n2
        j = (idx // n2) % n1
        i = idx // (n1 * n2)
        bl = blocked[i, j, k]
        for d in range(6):
            ii, jj, kk = i, j, k
            if d == 0:
                if i + 1 >= n0 or bl & 1:
                    continue
                ii += 1
            elif d == 1:
                if i == 0 or blocked[i - 1, j, k] & 1:
                    continue
                ii -= 1
            elif d == 2:
                if j + 1 >= n1 or bl & 2:
                    continue
                jj += 1
            elif d == 3:
                if j == 0 or blocked[i, j - 1, k] & 2:
                    continue
                jj -= 1
            elif d == 4:
                if k + 1 >= n2 or bl & 4:
                    continue
                kk += 1
            else:
                if k == 0 or blocked[i, j, k - 1] & 4:
                    continue
                kk -= 1
            if free[ii, jj, kk] and not out[ii, jj, kk]:
                out[ii, jj, kk] = True
                stack[top] = (ii * n1 + jj) * n2 + kk
                top += 1
    return out


def _sheet_nodes(outside: np.ndarray, udf: np.ndarray, blocked: np.ndarray):
    """Outside nodes that belong to a sheet: within half a voxel of a surface seen from both sides.

    A crossed grid edge whose two ends are both outside is a sheet (or a wall thinner than a
    voxel); its nearer end and, around it, every outside node within half a voxel of the
    surface become solid, which rebuilds the closed half-voxel band there (every edge that
    crosses the sheet then has a solid end) while the walls of closed parts keep a thinner offset.
    """
    from scipy import ndimage

    seed = np.zeros_like(outside)
    for k in range(3):
        sl0 = [slice(None)] * 3
        sl1 = [slice(None)] * 3
        sl0[k] = slice(0, -1)
        sl1[k] = slice(1, None)
        a, b = tuple(sl0), tuple(sl1)
        both = outside[a] & outside[b] & ((blocked[a] >> k) & 1).astype(bool)
        if not both.any():
            continue
        first = udf[a] <= udf[b]
        seed[a] |= both & first
        seed[b] |= both & ~first
    if not seed.any():
        return seed, seed
    # the zone where the half-voxel offset applies: two 26-neighbourhoods around the seeds, so
    # that every marching cube touching a sheet node sees one continuous field (mixing offsets
    # inside one cube changes its saddle decisions and punches tunnels into the sheet)
    zone = ndimage.binary_dilation(seed, structure=np.ones((3, 3, 3), bool), iterations=2)
    return seed | (zone & outside & (udf <= 0.5)), zone


def _marching_cubes(phi: np.ndarray):
    """Level 0 of phi (positive outside); returns vertices in grid units (M, 3) float64, faces (K, 3) int64."""
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(phi, level=0.0, allow_degenerate=False)
    return verts.astype(np.float64), faces.astype(np.int64)


def _vertex_components(f: np.ndarray, n_v: int) -> tuple[int, np.ndarray]:
    """Components of the vertex graph of faces f (F, 3) → (count, labels (n_v,))."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    r = np.concatenate([f[:, 0], f[:, 1]])
    c = np.concatenate([f[:, 1], f[:, 2]])
    g = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(n_v, n_v))
    return connected_components(g, directed=False)


def _drop_specks(v: np.ndarray, f: np.ndarray, min_diag: float):
    """Remove components (vertex-connected) with a bounding-box diagonal below min_diag."""
    n_comp, lab = _vertex_components(f, len(v))
    if n_comp <= 1:
        return v, f, 0
    lo = np.full((n_comp, 3), np.inf)
    hi = np.full((n_comp, 3), -np.inf)
    np.minimum.at(lo, lab, v)
    np.maximum.at(hi, lab, v)
    keep = np.linalg.norm(hi - lo, axis=1) >= min_diag
    if keep.all() or not keep.any():
        return v, f, 0
    f = f[keep[lab[f[:, 0]]]]
    used = np.zeros(len(v), bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return v[used], remap[f], int((~keep).sum())


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def _is_closed_consistent(f: np.ndarray) -> bool:
    """Closed, edge-manifold and consistently oriented ⇔ each directed edge occurs once, and so does its reverse."""
    if len(f) == 0:
        return False
    f = np.asarray(f, dtype=np.int64)
    n = int(f.max()) + 1
    a, b = f.reshape(-1), np.roll(f, -1, axis=1).reshape(-1)
    key = np.sort(a * n + b)
    rkey = np.sort(b * n + a)
    return bool(np.all(key[1:] != key[:-1]) and np.array_equal(key, rkey))


# ---------------------------------------------------------------------------------------------
# decimation: quadric edge collapse for closed manifold meshes (numba)
# ---------------------------------------------------------------------------------------------
@nb.njit(cache=True)
def _collapse_cost(Q, V, u, v, w_len):
    """Quadric cost and position of collapsing edge (u, v); regularised towards the midpoint.

    ``w_len * length²`` is added so that flat regions (zero quadric error) collapse short edges
    first instead of piling up fans of high valence.
    """
    q = np.empty(10)
    for i in range(10):
        q[i] = Q[u, i] + Q[v, i]
    # q: (10,) upper triangle of the 4x4 quadric: a2 ab ac ad b2 bc bd c2 cd d2
    mx, my, mz = 0.5 * (V[u, 0] + V[v, 0]), 0.5 * (V[u, 1] + V[v, 1]), 0.5 * (V[u, 2] + V[v, 2])
    lam = 1e-3 * (q[0] + q[4] + q[7]) / 3.0 + 1e-300
    a00, a01, a02, a11, a12, a22 = q[0] + lam, q[1], q[2], q[4] + lam, q[5], q[7] + lam
    r0, r1, r2 = -q[3] + lam * mx, -q[6] + lam * my, -q[8] + lam * mz
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det > 0.0:
        c11 = a00 * a22 - a02 * a02
        c12 = a01 * a02 - a00 * a12
        c22 = a00 * a11 - a01 * a01
        px = (c00 * r0 + c01 * r1 + c02 * r2) / det
        py = (c01 * r0 + c11 * r1 + c12 * r2) / det
        pz = (c02 * r0 + c12 * r1 + c22 * r2) / det
    else:
        px, py, pz = mx, my, mz
    cost = (q[0] * px * px + 2 * q[1] * px * py + 2 * q[2] * px * pz + 2 * q[3] * px + q[4] * py * py
            + 2 * q[5] * py * pz + 2 * q[6] * py + q[7] * pz * pz + 2 * q[8] * pz + q[9])
    ex, ey, ez = V[u, 0] - V[v, 0], V[u, 1] - V[v, 1], V[u, 2] - V[v, 2]
    return max(cost, 0.0) + w_len * (ex * ex + ey * ey + ez * ez), px, py, pz


@nb.njit(cache=True)
def _gather(x, vhead, cnext, falive, buf):
    """Live corners of vertex x into buf (dead ones are unlinked); -1 when buf is too small."""
    cnt = 0
    prev = -1
    c = vhead[x]
    while c != -1:
        nxt = cnext[c]
        if falive[c // 3]:
            if cnt == buf.shape[0]:
                return -1
            buf[cnt] = c
            cnt += 1
            prev = c
        elif prev == -1:
            vhead[x] = nxt
        else:
            cnext[prev] = nxt
        c = nxt
    return cnt


@nb.njit(cache=True)
def _normal_ok(V, F, f, k, px, py, pz, min_cos):
    """Whether moving corner k of face f to p keeps the face's normal within min_cos of the old one."""
    a = F[f, k]
    b = F[f, (k + 1) % 3]
    c = F[f, (k + 2) % 3]
    bx, by, bz = V[b, 0], V[b, 1], V[b, 2]
    e2x, e2y, e2z = V[c, 0] - bx, V[c, 1] - by, V[c, 2] - bz
    e1x, e1y, e1z = V[a, 0] - bx, V[a, 1] - by, V[a, 2] - bz  # old corner, relative to b
    g1x, g1y, g1z = px - bx, py - by, pz - bz  # new corner
    n0x, n0y, n0z = e2y * e1z - e2z * e1y, e2z * e1x - e2x * e1z, e2x * e1y - e2y * e1x
    n1x, n1y, n1z = e2y * g1z - e2z * g1y, e2z * g1x - e2x * g1z, e2x * g1y - e2y * g1x
    dot = n0x * n1x + n0y * n1y + n0z * n1z
    return dot > min_cos * np.sqrt((n0x * n0x + n0y * n0y + n0z * n0z) * (n1x * n1x + n1y * n1y + n1z * n1z))


@nb.njit(cache=True)
def _qem_decimate(V, F, target, min_cos):
    """Collapse edges (cheapest quadric error first) of a closed manifold mesh until target faces.

    V : (n, 3) float64 (modified) ; F : (m, 3) int64 (modified). Returns falive (m,) bool, valive (n,) bool.
    Topology is kept by the link condition (the two edge endpoints share exactly the two
    opposite vertices, which must keep valence >= 3) and fold-overs are refused by a normal test.
    """
    n, m = V.shape[0], F.shape[0]
    Q = np.zeros((n, 10))
    total_area = 0.0
    for f in range(m):
        i0, i1, i2 = F[f, 0], F[f, 1], F[f, 2]
        e1x, e1y, e1z = V[i1, 0] - V[i0, 0], V[i1, 1] - V[i0, 1], V[i1, 2] - V[i0, 2]
        e2x, e2y, e2z = V[i2, 0] - V[i0, 0], V[i2, 1] - V[i0, 1], V[i2, 2] - V[i0, 2]
        nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        ln = np.sqrt(nx * nx + ny * ny + nz * nz)
        if ln == 0.0:
            continue
        a, b, c = nx / ln, ny / ln, nz / ln
        d = -(a * V[i0, 0] + b * V[i0, 1] + c * V[i0, 2])
        w = 0.5 * ln  # area weight
        total_area += w
        for k in range(3):
            x = F[f, k]
            Q[x, 0] += w * a * a
            Q[x, 1] += w * a * b
            Q[x, 2] += w * a * c
            Q[x, 3] += w * a * d
            Q[x, 4] += w * b * b
            Q[x, 5] += w * b * c
            Q[x, 6] += w * b * d
            Q[x, 7] += w * c * c
            Q[x, 8] += w * c * d
            Q[x, 9] += w * d * d
    w_len = 0.01 * total_area / max(m, 1)
    vhead = np.full(n, -1, np.int64)
    cnext = np.full(3 * m, -1, np.int64)
    val = np.zeros(n, np.int64)
    for c in range(3 * m):
        x = F[c // 3, c % 3]
        cnext[c] = vhead[x]
        vhead[x] = c
        val[x] += 1
    falive = np.ones(m, np.bool_)
    valive = val > 0
    stamp = np.zeros(n, np.int64)
    mark = np.zeros(n, np.int64)
    mark2 = np.zeros(n, np.int64)
    token = 0
    # heap of (cost, key), key = u << 40 | v << 16 | (stamp[u] + stamp[v]) & 0xFFFF: a stale key
    # that happens to pass the stamp test only costs a collapse whose cost is recomputed anyway
    cap = 2 * m + 64
    hc = np.empty(cap)
    hi = np.empty(cap, np.int64)
    nh = 0
    # initial edges: each directed edge (a, b) with a < b appears once in a closed oriented mesh
    for f in range(m):
        for k in range(3):
            a, b = F[f, k], F[f, (k + 1) % 3]
            if a < b:
                cost, _, _, _ = _collapse_cost(Q, V, a, b, w_len)
                hc[nh], hi[nh] = cost, (a << 40) | (b << 16)
                nh += 1
    for i in range(nh // 2 - 1, -1, -1):  # heapify
        j = i
        while True:
            l = 2 * j + 1
            if l >= nh:
                break
            r = l + 1
            s = r if r < nh and hc[r] < hc[l] else l
            if hc[s] >= hc[j]:
                break
            hc[j], hc[s] = hc[s], hc[j]
            hi[j], hi[s] = hi[s], hi[j]
            j = s
    bufu = np.empty(256, np.int64)
    bufv = np.empty(256, np.int64)
    shared = np.empty(2, np.int64)
    nf = m
    while nf > target and nh > 0:
        e = hi[0]
        nh -= 1
        hc[0], hi[0] = hc[nh], hi[nh]
        j = 0
        while True:  # sift down
            l = 2 * j + 1
            if l >= nh:
                break
            r = l + 1
            s = r if r < nh and hc[r] < hc[l] else l
            if hc[s] >= hc[j]:
                break
            hc[j], hc[s] = hc[s], hc[j]
            hi[j], hi[s] = hi[s], hi[j]
            j = s
        u, v = e >> 40, (e >> 16) & 0xFFFFFF
        if not (valive[u] and valive[v]) or ((stamp[u] + stamp[v]) & 0xFFFF) != (e & 0xFFFF):
            continue  # stale entry
        cu = _gather(u, vhead, cnext, falive, bufu)
        cv = _gather(v, vhead, cnext, falive, bufv)
        if cu < 0 or cv < 0:
            continue
        token += 1
        for i in range(cu):
            f = bufu[i] // 3
            for k in range(3):
                mark[F[f, k]] = token
        ns = 0
        common = 0
        ok = True
        for i in range(cv):
            f = bufv[i] // 3
            if F[f, 0] == u or F[f, 1] == u or F[f, 2] == u:
                if ns == 2:
                    ok = False
                    break
                shared[ns] = f
                ns += 1
            for k in range(3):
                w = F[f, k]
                if w != u and w != v and mark[w] == token and mark2[w] != token:
                    mark2[w] = token
                    common += 1
                    if val[w] <= 3:
                        ok = False
        if not ok or ns != 2 or common != 2:
            continue
        cost, px, py, pz = _collapse_cost(Q, V, u, v, w_len)
        for i in range(cu):
            f = bufu[i] // 3
            if f != shared[0] and f != shared[1] and not _normal_ok(V, F, f, bufu[i] % 3, px, py, pz, min_cos):
                ok = False
                break
        if ok:
            for i in range(cv):
                f = bufv[i] // 3
                if f != shared[0] and f != shared[1] and not _normal_ok(V, F, f, bufv[i] % 3, px, py, pz, min_cos):
                    ok = False
                    break
        if not ok:
            continue
        # collapse v into u at p
        for s_ in range(2):
            f = shared[s_]
            falive[f] = False
            for k in range(3):
                val[F[f, k]] -= 1
        nf -= 2
        last = -1
        for i in range(cv):
            c = bufv[i]
            F[c // 3, c % 3] = u
        c = vhead[v]
        while c != -1:
            last = c
            c = cnext[c]
        if last != -1:
            cnext[last] = vhead[u]
            vhead[u] = vhead[v]
        vhead[v] = -1
        val[u] += val[v]
        val[v] = 0
        valive[v] = False
        V[u, 0], V[u, 1], V[u, 2] = px, py, pz
        Q[u] += Q[v]
        stamp[u] += 1
        # new costs for the edges around u
        cu = _gather(u, vhead, cnext, falive, bufu)
        if cu < 0:
            continue
        if nh + cu + 2 > cap:  # grow the heap
            cap = 2 * cap
            hc2, hi2 = np.empty(cap), np.empty(cap, np.int64)
            hc2[:nh], hi2[:nh] = hc[:nh], hi[:nh]
            hc, hi = hc2, hi2
        token += 1
        for i in range(cu):
            f = bufu[i] // 3
            w = F[f, (bufu[i] % 3 + 1) % 3]  # each neighbour follows u in exactly one face
            if mark[w] == token:
                continue
            mark[w] = token
            cost, _, _, _ = _collapse_cost(Q, V, u, w, w_len)
            j = nh
            hc[j], hi[j] = cost, (u << 40) | (w << 16) | ((stamp[u] + stamp[w]) & 0xFFFF)
            nh += 1
            while j > 0:  # sift up
                p = (j - 1) // 2
                if hc[p] <= hc[j]:
                    break
                hc[j], hc[p] = hc[p], hc[j]
                hi[j], hi[p] = hi[p], hi[j]
                j = p
    return falive, valive


def decimate(v: np.ndarray, f: np.ndarray, max_faces: int, *, min_cos: float = 0.2):
    """Quadric edge collapse to at most ``max_faces``, keeping topology, closedness and orientation.

    v : (V, 3) float64 ; f : (F, 3) int64, closed, edge-manifold and consistently oriented

    Returns vertices (V', 3) float64, faces (F', 3) int64 and a status: ``ok``, ``partial`` (no
    more valid collapses before the target) or ``skipped`` (input not closed/consistent).
    """
    if not _is_closed_consistent(f) or len(v) >= 2**24:
        return v, f, "skipped"
    V = np.array(v, dtype=np.float64, order="C")
    F = np.array(f, dtype=np.int64, order="C")
    falive, _ = _qem_decimate(V, F, int(max_faces), float(min_cos))
    F = F[falive]
    used = np.zeros(len(V), bool)
    used[F.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    F = remap[F]
    assert _is_closed_consistent(F)
    return V[used], F, "ok" if len(F) <= max_faces else "partial"


# ---------------------------------------------------------------------------------------------
# the kernel
# ---------------------------------------------------------------------------------------------
def _validate(mesh):
    try:
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces)
    except AttributeError:
        raise ValueError(f"mesh must have vertices and faces, got {type(mesh).__name__}") from None
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"mesh.vertices must have shape (V, 3) with V > 0, got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"mesh.faces must be a non-empty integer array of shape (F, 3), got {f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"mesh.faces index vertices outside [0, {len(v)}): range [{f.min()}, {f.max()}]")
    if not np.isfinite(v[np.unique(f)]).all():
        raise ValueError("mesh.vertices has non-finite coordinates on used vertices")
    return v, f.astype(np.int64)


def make_watertight(mesh, *, resolution: int = DEFAULT_RESOLUTION, half_extent: float = 0.5,
                    offset_voxels: float = 0.5, hole_max_edges: int = 16, hole_max_area_fraction: float = 0.1,
                    max_faces: int | None = 200_000, speck_voxels: float = 2.0, max_grid_nodes: int = 80_000_000):
    """Solid watertight version of a mesh (see the module docstring for the method).

    mesh : trimesh.Trimesh (or anything with ``vertices`` (V, 3) and ``faces`` (F, 3) int)
    resolution : grid cells across the frame's cube side (voxel = 2 * half_extent / resolution)
    half_extent : half side of the frame's cube (0.5 for [-0.5, 0.5]^3, 1.0 for [-1, 1]^3); only
        fixes the voxel size and grid alignment, the grid itself is cropped to the mesh
    offset_voxels : surface offset in voxels, in [0.1, 2]. At 0.5 (default) and above every grid
        edge that crosses the surface has an end inside the band, so the result is the plain
        flood fill of the band. Below 0.5 (experimental) the fill is also stopped by the edges
        that cross a triangle: closed parts keep holes down to about one voxel, sheets (both
        sides outside) keep a half-voxel band; open shells (e.g. a closed mesh with a hole too
        big to patch) can then get spurious handles — measured in bench/watertight.py.
    hole_max_edges / hole_max_area_fraction : which boundary loops get patched (0 edges = none)
    max_faces : decimate above this many faces (None = never)
    speck_voxels : drop output components whose bounding-box diagonal is below this many voxels

    Returns (trimesh.Trimesh with float64 vertices / int64 faces, info dict with timings in
    seconds and counts). Raises ValueError for invalid input or an empty result.
    """
    import trimesh

    if int(resolution) < 8:
        raise ValueError(f"resolution must be >= 8, got {resolution}")
    if not 0.1 <= offset_voxels <= 2.0:
        raise ValueError(f"offset_voxels must be in [0.1, 2], got {offset_voxels}")
    if not half_extent > 0:
        raise ValueError(f"half_extent must be > 0, got {half_extent}")
    if max_faces is not None and max_faces < 4:
        raise ValueError(f"max_faces must be >= 4 or None, got {max_faces}")
    v_in, f_in = _validate(mesh)
    info: dict = {}
    t0 = time.perf_counter()
    v, f = _clean(v_in, f_in)
    if len(f) == 0:
        raise ValueError("mesh has no non-degenerate faces")
    patch, n_patched = _hole_patches(v, f, hole_max_edges, hole_max_area_fraction)
    info["holes_patched"] = n_patched
    h = 2.0 * half_extent / int(resolution)
    eps = offset_voxels  # grid units from here on
    radius = eps + 1.0 + 1e-3  # exact distances where a level crossing can involve the voxel
    pad = int(np.ceil(radius)) + 2
    lo_b, hi_b = v[np.unique(f)].min(0), v[np.unique(f)].max(0)
    i_lo = np.floor((lo_b + half_extent) / h).astype(np.int64) - pad
    i_hi = np.ceil((hi_b + half_extent) / h).astype(np.int64) + pad
    shape = tuple(int(x) for x in (i_hi - i_lo + 1))
    if int(np.prod(shape, dtype=np.int64)) > max_grid_nodes:
        raise ValueError(f"grid of {shape} nodes exceeds max_grid_nodes={max_grid_nodes} "
                         "(mesh not normalised to the frame?)")
    origin = -half_extent + i_lo * h
    tris = v[f]
    if len(patch):
        tris = np.concatenate([tris, patch])
    tris_grid = (tris - origin) / h
    info["t_prepare"] = time.perf_counter() - t0

    t = time.perf_counter()
    # at offsets >= 0.5 voxel every crossed edge has an end in the band: the edge marks change nothing
    thin = eps < 0.5
    udf, blocked = band_distance(tris_grid, shape, radius, return_blocked=True) if thin else (
        band_distance(tris_grid, shape, radius), None)
    info["t_distance"] = time.perf_counter() - t

    t = time.perf_counter()
    info["sheet_nodes"] = 0
    if thin:
        outside = _flood_outside(udf > eps, blocked)
        sheet, zone = _sheet_nodes(outside, udf, blocked)
        outside &= ~sheet
        info["sheet_nodes"] = int(sheet.sum())
    else:
        outside = _outside_label(udf > eps)
    # phi > 0 exactly on the outside; the solid side is < 0 (never exactly 0: no vertices on nodes)
    phi = udf - np.float32(eps)
    if thin:  # around sheets the offset is half a voxel: a closed layer of solid nodes on both sides
        phi[zone] = udf[zone] - np.float32(0.5)
    np.minimum(phi, np.float32(-1e-3), out=phi, where=~outside)
    info["t_flood"] = time.perf_counter() - t
    info["grid_shape"] = shape

    t = time.perf_counter()
    mv, mf = _marching_cubes(phi)
    if len(mf) == 0:
        raise ValueError("marching cubes found no surface (mesh smaller than a voxel?)")
    mv = mv * h + origin
    mv, mf, n_specks = _drop_specks(mv, mf, speck_voxels * h)
    info["specks_dropped"] = n_specks
    if _signed_volume(mv, mf) < 0:
        mf = mf[:, ::-1].copy()
    info["t_marching_cubes"] = time.perf_counter() - t
    info["faces_marching_cubes"] = int(len(mf))

    t = time.perf_counter()
    info["decimation"] = "none"
    if max_faces is not None and len(mf) > max_faces:
        mv, mf, info["decimation"] = decimate(mv, mf, max_faces)
    info["t_decimate"] = time.perf_counter() - t
    info["t_total"] = time.perf_counter() - t0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = trimesh.Trimesh(mv, mf, process=False, validate=False)
    return out, info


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
