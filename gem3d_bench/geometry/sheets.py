"""Double-sided sheets and gaps between loose patches: the mesh-level repairs before the distance field.

Two kinds of input make the watertighting (:mod:`gem3d_bench.geometry.watertight`) read a simple
shape as one full of holes (issue #26):

* **Double layers.** Artists duplicate faces for two-sided rendering. Exact copies (the same
  three vertices after merging, either orientation) are dropped by ``topology.unique_faces`` and
  counted by the watertighting (``input_duplicate_faces``). Copies whose vertices were written
  separately and differ by rounding or by a tiny offset (a zero-thickness double layer: two sheets
  within ``tol`` of each other, vertex by vertex) survive the merge; stitched along their rims they
  make a closed "solid" thinner than a voxel, which switches the watertighting to the quarter
  voxel offset of closed inputs and turns the closing off. :func:`coincident_copies` finds them
  (each face whose three vertices lie within ``tol`` of the three vertices of an earlier face),
  so the layer is kept as one sheet.
* **Fragmented shells.** The cause is the patch gaps narrower than the closing width (about
  ``2 * close_voxels`` voxels), not intersections between components (overlapping, crossing
  patches keep genus 0 with and without this module; ``bench/watertight.py --only sheets``). Two
  ways: (1) where several cracks meet, the hole between the patch corners is wider than any one
  crack (inscribed radius about ``w / sqrt(2)`` for four patches and cracks ``w`` wide, above
  ``close_voxels`` for ``w`` over 1.8 voxels), so the closing's core passes there and each such
  junction is a handle (a sphere of 54 patches with 2.4-voxel cracks: genus 23); (2) once the
  outside reaches the far side of the shell (through a junction, a rim or one crack), the
  closing's growth accepts every crack node next to an already opened stretch of its crack (its
  T6 is 1) and unzips the crack network: closed shells come out hollow, open ones fall apart
  into strips (a cylinder of 105 patches: 9 components). :func:`gap_bridges` spans the cracks
  between *different* patches narrower than the closing width with thin triangles (fed to the
  distance field only, like the hole patches), so neither the core nor the growth passes them;
  a slit inside one connected patch is modelled and gets no bridge.
"""
from __future__ import annotations

import numpy as np

from .topology import boundary_components, edge_table, face_components


# ---------------------------------------------------------------------------------------------
# small holes (make_watertight, step 1)
# ---------------------------------------------------------------------------------------------
def _simple_loops(g: np.ndarray) -> list[np.ndarray]:
    """Split a boundary group (k, 2) int64 of edges into simple closed loops.

    Holes that touch at a vertex form one group; a fan over the whole group would span the gap
    between them (a membrane across the solid or the outside), so each loop gets its own fan.
    Walks the edges undirected (flipped faces make the directions around a hole disagree) and
    cuts off a loop whenever the walk revisits a vertex. Every vertex of a boundary has even
    degree, so every edge ends up in a loop.
    """
    inc: dict[int, list[int]] = {}
    for i, (a, b) in enumerate(g):
        inc.setdefault(int(a), []).append(i)
        inc.setdefault(int(b), []).append(i)
    used = np.zeros(len(g), bool)
    loops = []
    for start in range(len(g)):
        if used[start]:
            continue
        cur = int(g[start, 0])
        path, pos = [], {cur: 0}
        while True:
            while inc[cur] and used[inc[cur][-1]]:
                inc[cur].pop()
            if not inc[cur]:
                break
            e = inc[cur].pop()
            used[e] = True
            path.append(e)
            nxt = int(g[e, 1]) if int(g[e, 0]) == cur else int(g[e, 0])
            if nxt in pos:  # cycle: the edges walked since nxt was first reached
                cut = pos[nxt]
                loops.append(g[path[cut:]])
                for e2 in path[cut:]:
                    pos.pop(int(g[e2, 0]), None)
                    pos.pop(int(g[e2, 1]), None)
                path = path[:cut]
            pos[nxt] = len(path)
            cur = nxt
    return loops


def _hole_patches(v: np.ndarray, f: np.ndarray, max_edges: int, max_area_fraction: float):
    """Fan patches (centroid + boundary edges) for the small boundary loops of a cleaned mesh.

    v : (V, 3) float64 ; f : (F, 3) int64 (merged, unique faces)

    Returns patch triangles (P, 3, 3) float64, the number of patched loops and the number of
    boundary loops (patched or not).
    """
    groups = boundary_components(f) if len(f) else []
    loops = [lp for g in groups for lp in (_simple_loops(g) if len(g) <= max_edges else [g])]
    n_loops = len(loops)
    small = [lp for lp in loops if len(lp) <= max_edges] if max_edges >= 3 else []
    if not small:
        return np.zeros((0, 3, 3)), 0, n_loops
    n_comp, labels = face_components(f)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    comp_area = np.bincount(labels, weights=area, minlength=n_comp)
    # component of each boundary vertex (any face using it)
    vert_comp = np.full(len(v), -1, np.int64)
    vert_comp[f.reshape(-1)] = np.repeat(labels, 3)
    patches = []
    for g in small:
        c = v[g[:, 0]].mean(axis=0)
        p = np.empty((len(g), 3, 3))
        p[:, 0] = c
        p[:, 1] = v[g[:, 1]]  # reversed edge direction orients the patch like the surrounding faces
        p[:, 2] = v[g[:, 0]]
        pa = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
        ca = comp_area[np.unique(vert_comp[g.reshape(-1)])].sum()
        # a three-edge loop is one missing triangle: the patch restores it exactly, whatever its
        # size (unless it would be the whole component's mirror image)
        if pa <= max_area_fraction * ca or (len(g) == 3 and pa < 0.999 * ca):
            patches.append(p)
    if not patches:
        return np.zeros((0, 3, 3)), 0, n_loops
    return np.concatenate(patches), len(patches), n_loops


def _no_odd_interior_edges(f: np.ndarray) -> bool:
    """f : (F, 3) int64 → no edge is used by 3, 5, ... faces (boundary edges, used once, are allowed).

    With every boundary loop patched this means every edge of the patched input has an even
    number of faces: inside and outside are well defined (a closed chain mod 2).
    """
    _, _, counts, _ = edge_table(f)
    return not bool(np.any((counts % 2 == 1) & (counts > 1)))


# ---------------------------------------------------------------------------------------------
# double layers and gaps between patches (issue #26)
# ---------------------------------------------------------------------------------------------
def _validate_vf(v, f, where: str):
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{where}: vertices must have shape (V, 3), got {v.shape}")
    if f.size == 0:
        f = f.reshape(0, 3)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{where}: faces must be an integer array of shape (F, 3), got {f.shape} {f.dtype}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{where}: faces index vertices outside [0, {len(v)}): range [{f.min()}, {f.max()}]")
    return v, f.astype(np.int64)


def coincident_copies(vertices: np.ndarray, faces: np.ndarray, tol: float) -> np.ndarray:
    """Faces that are near copies of an earlier face (a zero-thickness double layer).

    vertices : (V, 3) float64 ; faces : (F, 3) int64, exact duplicates already removed ;
    tol : float, absolute distance (frame units), >= 0

    Vertices within ``tol`` of each other (chains included) form clusters; a face whose three
    vertices lie in three distinct clusters that an earlier face's vertices also occupy is a
    copy. Returns keep (F,) bool: False for the copies. Faces whose vertices share a cluster
    (smaller than ``tol``) are never dropped.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    v, f = _validate_vf(vertices, faces, "coincident_copies")
    if not tol >= 0:
        raise ValueError(f"coincident_copies: tol must be >= 0, got {tol}")
    keep = np.ones(len(f), bool)
    if len(f) < 2 or tol == 0:
        return keep
    used = np.unique(f)
    pairs = cKDTree(v[used]).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return keep
    n = len(used)
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    cluster = np.full(len(v), -1, np.int64)
    cluster[used] = lab
    c = np.sort(cluster[f], axis=1)
    distinct = (c[:, 0] != c[:, 1]) & (c[:, 1] != c[:, 2])
    idx = np.nonzero(distinct)[0]
    if len(idx) < 2:
        return keep
    _, first = np.unique(c[idx], axis=0, return_index=True)
    copy = np.ones(len(idx), bool)
    copy[first] = False
    keep[idx[copy]] = False
    return keep


def coincident_copies_reference(vertices: np.ndarray, faces: np.ndarray, tol: float) -> np.ndarray:
    """:func:`coincident_copies` by brute force over vertex pairs and faces (reference for the tests)."""
    v, f = _validate_vf(vertices, faces, "coincident_copies_reference")
    used = sorted(set(f.reshape(-1).tolist()))
    parent = {i: i for i in used}

    def find(x):
        while parent[x] != x:
            x = parent[x]
        return x

    for a in used:
        for b in used:
            if a < b and np.linalg.norm(v[a] - v[b]) <= tol:
                ra, rb = find(a), find(b)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    keep = np.ones(len(f), bool)
    seen = set()
    for i, t in enumerate(f.tolist()):
        key = tuple(sorted(find(x) for x in t))
        if len(set(key)) < 3:
            continue
        if key in seen:
            keep[i] = False
        seen.add(key)
    return keep


def _boundary_samples(v: np.ndarray, f: np.ndarray, step: float):
    """v : (V, 3) float64, f : (F, 3) int64 → points along the boundary edges, at most ``step`` apart: the
    boundary vertices once, then the points inside the edges.

    Returns points (S, 3) float64, component (S,) int64 (face component of the edge's face) and
    chain_a, chain_b (C,) int64: consecutive samples along an edge (the pairs a bridge quad joins).
    """
    edges, face_edge, counts, _ = edge_table(f)
    bnd = np.nonzero(counts == 1)[0]
    z = np.zeros(0, np.int64)
    if len(bnd) == 0:
        return np.zeros((0, 3)), z, z, z
    _, labels = face_components(f, face_edge)
    comp_of_edge = np.full(len(edges), -1, np.int64)
    comp_of_edge[face_edge.reshape(-1)] = np.repeat(labels, 3)
    ends = edges[bnd]
    bv, inv = np.unique(ends.reshape(-1), return_inverse=True)
    inv = inv.reshape(-1, 2)
    vcomp = np.empty(len(bv), np.int64)
    vcomp[inv.reshape(-1)] = np.repeat(comp_of_edge[bnd], 2)
    a, b = v[ends[:, 0]], v[ends[:, 1]]
    n_seg = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step).astype(np.int64))
    n_in = n_seg - 1  # points strictly inside each edge
    e = np.repeat(np.arange(len(bnd)), n_in)
    first = np.cumsum(n_in) - n_in
    k = np.arange(len(e)) - first[e] + 1
    t = k / n_seg[e]
    inner = a[e] + t[:, None] * (b[e] - a[e])
    pts = np.concatenate([v[bv], inner])
    comp = np.concatenate([vcomp, comp_of_edge[bnd][e]])
    # chain of edge i: inv[i, 0], len(bv) + first[i] .. + n_in[i] - 1, inv[i, 1]
    idx_in = len(bv) + np.arange(len(e))
    prev = np.where(k == 1, inv[e, 0], idx_in - 1)
    last = np.nonzero(n_in > 0)[0]
    chain_a = np.concatenate([prev, len(bv) + first[last] + n_in[last] - 1, inv[n_in == 0, 0]])
    chain_b = np.concatenate([idx_in, inv[last, 1], inv[n_in == 0, 1]])
    return pts, comp, chain_a, chain_b


def _nearest_other(pts: np.ndarray, comp: np.ndarray, width: float, k: int = 16):
    """pts : (S, 3) float64, comp : (S,) int64 → (S,) int64: the nearest point of another component
    within ``width`` (its index), or -1.

    k nearest first; where all k are the point's own component and within width, 8k, then the whole ball.
    """
    from scipy.spatial import cKDTree

    out = np.full(len(pts), -1, np.int64)
    tree = cKDTree(pts)
    todo = np.arange(len(pts))
    for kk in (k, 8 * k):
        kk = min(kk, len(pts))
        if len(todo) == 0 or kk == 0:
            break
        d, j = tree.query(pts[todo], k=kk, distance_upper_bound=width)
        d, j = d.reshape(len(todo), kk), j.reshape(len(todo), kk)
        valid = j < len(pts)
        jj = np.where(valid, j, 0)
        other = valid & (comp[jj] != comp[todo][:, None])
        has = other.any(axis=1)
        pick = np.argmax(other, axis=1)  # the first (nearest) other-component neighbour
        out[todo[has]] = jj[np.nonzero(has)[0], pick[has]]
        todo = todo[~has & valid.all(axis=1)]  # saturated: all kk neighbours are its own, within width
        if kk == len(pts):
            todo = todo[:0]
    for i in todo:
        ball = np.asarray(tree.query_ball_point(pts[i], width), np.int64)
        ball = ball[comp[ball] != comp[i]]
        if len(ball):
            out[i] = ball[np.argmin(np.linalg.norm(pts[ball] - pts[i], axis=1))]
    return out


def _nearest_other_reference(pts: np.ndarray, comp: np.ndarray, width: float):
    """pts : (S, 3), comp : (S,) → (S,) int64: :func:`_nearest_other` by brute force (the reference for the tests)."""
    out = np.full(len(pts), -1, np.int64)
    for i in range(len(pts)):
        d = np.linalg.norm(pts - pts[i], axis=1)
        d[comp == comp[i]] = np.inf
        m = int(np.argmin(d)) if len(d) else -1
        if m >= 0 and d[m] <= width:
            out[i] = m
    return out


def gap_bridges(vertices: np.ndarray, faces: np.ndarray, width: float, step: float) -> tuple[np.ndarray, int]:
    """Thin triangles spanning the cracks narrower than ``width`` between different patches.

    vertices : (V, 3) float64 ; faces : (F, 3) int64 (merged, unique faces) ; width : float, the
    widest crack bridged (frame units, > 0) ; step : float, spacing of the boundary samples (> 0)

    Samples every boundary edge at most ``step`` apart; each sample is matched with the nearest
    boundary sample of another face component within ``width``; two consecutive samples of one
    edge that both have a match span the quad (s0, s1, q1, q0) as two triangles (one where q0 = q1).
    Returns triangles (B, 3, 3) float64 and the number of boundary samples that found a match.
    """
    v, f = _validate_vf(vertices, faces, "gap_bridges")
    if not (width > 0 and step > 0):
        raise ValueError(f"gap_bridges: width and step must be > 0, got {width}, {step}")
    empty = np.zeros((0, 3, 3))
    if len(f) == 0:
        return empty, 0
    pts, comp, s0, s1 = _boundary_samples(v, f, step)
    if len(pts) < 2 or len(np.unique(comp)) < 2:
        return empty, 0
    q = _nearest_other(pts, comp, width)
    pair = (q[s0] >= 0) & (q[s1] >= 0)
    s0, s1 = s0[pair], s1[pair]
    if len(s0) == 0:
        return empty, int((q >= 0).sum())
    p0, p1, q0, q1 = pts[s0], pts[s1], pts[q[s0]], pts[q[s1]]
    two = q[s0] != q[s1]
    tri = np.concatenate([np.stack([p0, p1, q1], 1), np.stack([p0[two], q1[two], q0[two]], 1)])
    # drop triangles with no area (both samples matched the same point and lie on one line with it)
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    tri = tri[area2 > 1e-12 * max(width, 1e-300) ** 2]
    return tri, int((q >= 0).sum())
