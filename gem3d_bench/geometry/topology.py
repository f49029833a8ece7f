"""Combinatorial topology of triangle meshes: edges, boundary loops, components, Euler characteristic, genus.

Conventions (what :func:`mesh_topology` reports):

* Vertices at identical positions are merged first (``merge=True``), faces that repeat a
  vertex index are dropped (they have no area and no topology).
* An edge is *boundary* when one face uses it, *non-manifold* when three or more do. The
  mesh is *closed* when every edge has exactly two faces (what trimesh calls watertight).
* Components are sets of faces connected through shared edges (faces touching only at a
  vertex are separate components, as if that pinch vertex were split).
* ``euler`` is V - E + F of the kept faces (referenced vertices, unique edges).
* ``genus`` is the total genus sum_i (2 - chi_i) / 2 over the kept components, where chi_i is
  counted with pinch (non-manifold) vertices split into one vertex per fan of faces, so a closed
  mesh with pinch vertices still gets the genus of the surface it describes. It is -1 when the
  kept part is not closed, or a component is non-orientable (odd chi or no consistent orientation).
* Specks: components whose bounding-box diagonal is below ``speck_size`` are dropped before
  counting (marching cubes leaves such crumbs around tiny or fragmented input parts). The default
  ``speck_size`` is ``speck_rel`` (1/128) times the longest side of the whole mesh's bounding box,
  i.e. two voxels of a 256^3 grid over a mesh that fills the unit cube.
"""
from __future__ import annotations

import numba as nb
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

DEFAULT_SPECK_REL = 1.0 / 128.0


def _as_arrays(mesh_or_vf) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(mesh_or_vf, tuple):
        v, f = mesh_or_vf
    else:
        v, f = mesh_or_vf.vertices, mesh_or_vf.faces
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    if f.size == 0:
        f = f.reshape(0, 3)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be an integer array of shape (F, 3), got {f.shape} {f.dtype}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index vertices outside [0, {len(v)}): range [{f.min()}, {f.max()}]")
    return v, f.astype(np.int64)


def merge_vertices(vertices: np.ndarray, faces: np.ndarray, *, rel_tol: float = 1e-9):
    """Merge vertices that coincide up to ``rel_tol`` times the bounding box's longest side.

    vertices : (V, 3) float ; faces : (F, 3) int ; rel_tol : 0 merges only exact duplicates

    Coordinates are snapped to a grid of that spacing (STL exporters write one float per
    corner, so copies of a vertex differ in the last bits). Returns vertices (V', 3) float64
    (referenced ones only, original positions) and faces (F, 3) int64.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros((0, 3)), f.reshape(0, 3)
    used = np.unique(f)
    vu = v[used]
    if rel_tol > 0:
        lo = vu.min(axis=0)
        step = rel_tol * max(float((vu.max(axis=0) - lo).max()), 1e-300)
        key = np.round((vu - lo) / step).astype(np.int64)
    else:
        key = vu + 0.0  # -0.0 → 0.0
    # one row key (view of 3 int64/float64 as bytes) keeps np.unique 1-d and fast
    kv = np.ascontiguousarray(key).view(np.dtype((np.void, 24))).reshape(-1)
    _, first, inv = np.unique(kv, return_index=True, return_inverse=True)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = inv.reshape(-1)
    return vu[first], remap[f]


def drop_degenerate_faces(faces: np.ndarray) -> np.ndarray:
    """faces : (F, 3) int → faces (F', 3) without the ones that repeat a vertex index."""
    f = np.asarray(faces)
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    return f[keep]


def unique_faces(faces: np.ndarray) -> np.ndarray:
    """faces : (F, 3) int → faces (F', 3): one face per vertex set (duplicates and flipped copies removed)."""
    f = np.asarray(faces)
    if len(f) == 0:
        return f
    s = np.sort(f, axis=1).astype(np.int64)
    n = int(s.max()) + 1
    if n < 2**21:  # one int64 key per face: much faster than np.unique(axis=0)
        _, idx = np.unique((s[:, 0] * n + s[:, 1]) * n + s[:, 2], return_index=True)
    else:
        _, idx = np.unique(s, axis=0, return_index=True)
    return f[np.sort(idx)]


def edge_table(faces: np.ndarray):
    """Unique undirected edges of a triangle list.

    faces : (F, 3) int

    Returns edges (E, 2) int64 (sorted pairs), face_edge (F, 3) int64 (edge of corner k = edge
    (f[k], f[k+1])), counts (E,) int64 (faces per edge), forward (E,) int64 (how many faces
    traverse the edge from its lower to its higher vertex).
    """
    f = np.asarray(faces, dtype=np.int64)
    d = np.stack([f, np.roll(f, -1, axis=1)], axis=2).reshape(-1, 2)  # directed (f[k], f[k+1])
    s = np.sort(d, axis=1)
    if len(s) == 0:
        z = np.zeros(0, np.int64)
        return np.zeros((0, 2), np.int64), np.zeros((0, 3), np.int64), z, z
    n = int(s.max()) + 1
    keys, inv, counts = np.unique(s[:, 0] * n + s[:, 1], return_inverse=True, return_counts=True)
    edges = np.stack([keys // n, keys % n], axis=1)
    inv = inv.reshape(-1)
    forward = np.bincount(inv, weights=(d[:, 0] < d[:, 1]), minlength=len(edges)).astype(np.int64)
    return edges, inv.reshape(-1, 3), counts.astype(np.int64), forward


def face_components(faces: np.ndarray, face_edge: np.ndarray | None = None) -> tuple[int, np.ndarray]:
    """Components of faces connected through shared edges.

    faces : (F, 3) int ; face_edge : (F, 3) int64 from :func:`edge_table` (computed if None)

    Returns (number of components, labels (F,) int64).
    """
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return 0, np.zeros(0, np.int64)
    if face_edge is None:
        _, face_edge, _, _ = edge_table(f)
    n_f, n_e = len(f), int(face_edge.max()) + 1
    # bipartite face–edge graph: faces sharing an edge end up in one component
    rows = np.repeat(np.arange(n_f), 3)
    g = coo_matrix((np.ones(3 * n_f, np.int8), (rows, n_f + face_edge.reshape(-1))), shape=(n_f + n_e,) * 2)
    _, lab = connected_components(g, directed=False)
    _, labels = np.unique(lab[:n_f], return_inverse=True)
    return int(labels.max()) + 1, labels.reshape(-1).astype(np.int64)


def boundary_components(faces: np.ndarray):
    """Groups of boundary edges (edges with exactly one face) connected through shared vertices.

    faces : (F, 3) int (merged vertices; duplicate faces should be removed first)

    Returns a list of (k, 2) int64 arrays of directed boundary edges, as the faces traverse them
    (a simple hole gives one closed loop; holes touching at a vertex form one group).
    """
    f = np.asarray(faces, dtype=np.int64)
    edges, face_edge, counts, _ = edge_table(f)
    bnd = counts == 1
    if not bnd.any():
        return []
    d = np.stack([f, np.roll(f, -1, axis=1)], axis=2).reshape(-1, 2)
    bd = d[bnd[face_edge.reshape(-1)]]
    verts, inv = np.unique(bd, return_inverse=True)
    inv = inv.reshape(-1, 2)
    g = coo_matrix((np.ones(len(bd), np.int8), (inv[:, 0], inv[:, 1])), shape=(len(verts),) * 2)
    _, lab = connected_components(g, directed=False)
    comp = lab[inv[:, 0]]
    order = np.argsort(comp, kind="stable")
    splits = np.flatnonzero(np.diff(comp[order])) + 1
    return [bd[idx] for idx in np.split(order, splits)]


def _vertex_fans(faces: np.ndarray, face_edge: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Fan id per face corner (F, 3): corners of one vertex joined across manifold edges."""
    f = faces
    n_f = len(f)
    corner = np.arange(3 * n_f).reshape(n_f, 3)
    # each manifold edge (two faces) joins the corners of both its vertices across the two faces
    e_flat = face_edge.reshape(-1)
    manifold = counts[e_flat] == 2
    idx = np.flatnonzero(manifold)
    order = idx[np.argsort(e_flat[idx], kind="stable")]
    first, second = order[0::2], order[1::2]
    assert np.all(e_flat[first] == e_flat[second])
    fa, ka = np.divmod(first, 3)
    fb, kb = np.divmod(second, 3)
    va0, va1 = f[fa, ka], f[fa, (ka + 1) % 3]
    # corner of face b holding vertex va0 / va1 (edge of corner kb is (f[kb], f[kb+1]))
    kb0 = np.where(f[fb, kb] == va0, kb, (kb + 1) % 3)
    kb1 = np.where(f[fb, kb] == va1, kb, (kb + 1) % 3)
    r = np.concatenate([corner[fa, ka], corner[fa, (ka + 1) % 3]])
    c = np.concatenate([corner[fb, kb0], corner[fb, kb1]])
    g = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(3 * n_f,) * 2)
    _, lab = connected_components(g, directed=False)
    return lab.reshape(n_f, 3)


def _orientable(faces: np.ndarray, face_edge: np.ndarray, counts: np.ndarray, labels: np.ndarray, n_comp: int):
    """Per-component orientability (n_comp,) bool via the orientation double cover."""
    f = faces
    n_f = len(f)
    e_flat = face_edge.reshape(-1)
    d0 = f.reshape(-1)
    idx = np.flatnonzero(counts[e_flat] == 2)
    order = idx[np.argsort(e_flat[idx], kind="stable")]
    a, b = order[0::2], order[1::2]
    # same start vertex on the shared edge = same direction = inconsistent orientation
    same = d0[a] == d0[b]
    fa, fb = a // 3, b // 3
    # node f = face with its orientation, node f + n_f = face flipped
    r = np.concatenate([fa, fa + n_f])
    c = np.concatenate([np.where(same, fb + n_f, fb), np.where(same, fb, fb + n_f)])
    g = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(2 * n_f,) * 2)
    _, lab = connected_components(g, directed=False)
    # orientable component: its faces and their flips fall into different cover components
    bad = lab[:n_f] == lab[n_f:]
    return np.bincount(labels, weights=bad, minlength=n_comp) == 0


# ---------------------------------------------------------------------------------------------
# numba kernels of mesh_topology: one bucket pass for the edges, union-find for the rest
# ---------------------------------------------------------------------------------------------
@nb.njit(cache=True, inline="always")
def _find(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]  # path halving
        x = parent[x]
    return x


@nb.njit(cache=True, inline="always")
def _union(parent, a, b):
    ra = _find(parent, a)
    rb = _find(parent, b)
    if ra != rb:
        if ra < rb:
            parent[rb] = ra
        else:
            parent[ra] = rb


@nb.njit(cache=True)
def _edge_groups(f, n_v):
    """Group the face corners by undirected edge (corner c = 3 * face + k holds edge (f[k], f[k+1])).

    f : (F, 3) int64 with values < n_v. Returns slot (3F,) corners ordered by edge, estart (E + 1,)
    (edge e's corners are slot[estart[e]:estart[e + 1]], in increasing corner order), face_edge (3F,)
    edge per corner. Edges are numbered in (lower vertex, higher vertex) order, as ``edge_table``.
    """
    n_c = 3 * f.shape[0]
    start = np.zeros(n_v + 1, np.int64)
    for c in range(n_c):
        a, b = f[c // 3, c % 3], f[c // 3, (c % 3 + 1) % 3]
        start[min(a, b) + 1] += 1
    for i in range(n_v):
        start[i + 1] += start[i]
    fill = start[:-1].copy()
    slot = np.empty(n_c, np.int64)
    other = np.empty(n_c, np.int64)
    for c in range(n_c):  # increasing c: every bucket starts in corner order
        a, b = f[c // 3, c % 3], f[c // 3, (c % 3 + 1) % 3]
        lo = min(a, b)
        slot[fill[lo]] = c
        other[fill[lo]] = max(a, b)
        fill[lo] += 1
    for lo in range(n_v):  # stable sort of each bucket by the higher vertex
        s0, s1 = start[lo], start[lo + 1]
        if s1 - s0 <= 32:
            for i in range(s0 + 1, s1):
                c, o = slot[i], other[i]
                j = i - 1
                while j >= s0 and other[j] > o:
                    slot[j + 1], other[j + 1] = slot[j], other[j]
                    j -= 1
                slot[j + 1], other[j + 1] = c, o
        else:
            order = np.argsort(other[s0:s1], kind="mergesort")
            slot[s0:s1] = slot[s0:s1][order]
            other[s0:s1] = other[s0:s1][order]
    estart = np.empty(n_c + 1, np.int64)
    face_edge = np.empty(n_c, np.int64)
    e = -1
    for lo in range(n_v):
        for s in range(start[lo], start[lo + 1]):
            if s == start[lo] or other[s] != other[s - 1]:
                e += 1
                estart[e] = s
            face_edge[slot[s]] = e
    estart[e + 1] = n_c
    return slot, estart[:e + 2].copy(), face_edge


@nb.njit(cache=True)
def _compact_labels(parent):
    """Union-find forest (N,) → (count, labels (N,) int64 numbered in order of each set's first element)."""
    n_all = parent.shape[0]
    labels = np.empty(n_all, np.int64)
    root_label = np.full(n_all, -1, np.int64)
    n = 0
    for i in range(n_all):
        r = _find(parent, i)
        if root_label[r] < 0:
            root_label[r] = n
            n += 1
        labels[i] = root_label[r]
    return n, labels


@nb.njit(cache=True)
def _face_labels(n_f, slot, estart):
    """Components of faces joined through shared edges: (count, labels (F,) int64 in order of first face)."""
    parent = np.arange(n_f)
    for e in range(estart.shape[0] - 1):
        f0 = slot[estart[e]] // 3
        for s in range(estart[e] + 1, estart[e + 1]):
            _union(parent, f0, slot[s] // 3)
    return _compact_labels(parent)


@nb.njit(cache=True)
def _component_diagonals(v, f, labels, n_comp):
    """Bounding-box diagonal (n_comp,) of each face component."""
    lo = np.full((n_comp, 3), np.inf)
    hi = np.full((n_comp, 3), -np.inf)
    for i in range(f.shape[0]):
        c = labels[i]
        for k in range(3):
            for d in range(3):
                x = v[f[i, k], d]
                lo[c, d] = min(lo[c, d], x)
                hi[c, d] = max(hi[c, d], x)
    out = np.empty(n_comp)
    for c in range(n_comp):
        out[c] = np.sqrt((hi[c, 0] - lo[c, 0]) ** 2 + (hi[c, 1] - lo[c, 1]) ** 2 + (hi[c, 2] - lo[c, 2]) ** 2)
    return out


@nb.njit(cache=True)
def _topology_counts(f, n_v, slot, estart, labels, n_comp):
    """Counts behind mesh_topology's dict (see there), from the edge groups of f (F, 3).

    Returns (n_vertices, n_boundary, n_nonmanifold, consistent, n_fans, comp_chi (C,), comp_ok (C,)
    closed & orientable).
    """
    n_f = f.shape[0]
    n_e = estart.shape[0] - 1
    seen = np.zeros(n_v, np.bool_)
    n_verts = 0
    for i in range(n_f):
        for k in range(3):
            if not seen[f[i, k]]:
                seen[f[i, k]] = True
                n_verts += 1
    comp_edges = np.zeros(n_comp, np.int64)
    comp_open = np.zeros(n_comp, np.bool_)
    n_bnd = 0
    n_nm = 0
    consistent = True
    fan = np.arange(3 * n_f)  # corners of one vertex joined across manifold edges
    cover = np.arange(2 * n_f)  # orientation double cover: face i and its flip i + F
    for e in range(n_e):
        s0 = estart[e]
        cnt = estart[e + 1] - s0
        comp = labels[slot[s0] // 3]
        comp_edges[comp] += 1
        if cnt != 2:
            comp_open[comp] = True
            if cnt == 1:
                n_bnd += 1
            else:
                n_nm += 1
            continue
        ca, cb = slot[s0], slot[s0 + 1]
        fa, ka = ca // 3, ca % 3
        fb, kb = cb // 3, cb % 3
        va0 = f[fa, ka]
        same = f[fb, kb] == va0  # both traverse the edge in one direction: inconsistent
        if same:
            consistent = False
            _union(cover, fa, fb + n_f)
            _union(cover, fa + n_f, fb)
        else:
            _union(cover, fa, fb)
            _union(cover, fa + n_f, fb + n_f)
        kb1 = (kb + 1) % 3
        if same:
            _union(fan, 3 * fa + ka, 3 * fb + kb)
            _union(fan, 3 * fa + (ka + 1) % 3, 3 * fb + kb1)
        else:
            _union(fan, 3 * fa + ka, 3 * fb + kb1)
            _union(fan, 3 * fa + (ka + 1) % 3, 3 * fb + kb)
    comp_fans = np.zeros(n_comp, np.int64)
    n_fans = 0
    for c in range(3 * n_f):
        if _find(fan, c) == c:
            n_fans += 1
            comp_fans[labels[c // 3]] += 1
    comp_faces = np.zeros(n_comp, np.int64)
    comp_bad = np.zeros(n_comp, np.bool_)
    for i in range(n_f):
        comp_faces[labels[i]] += 1
        if _find(cover, i) == _find(cover, i + n_f):
            comp_bad[labels[i]] = True
    chi = comp_fans - comp_edges + comp_faces
    ok = ~comp_open & ~comp_bad
    return n_verts, n_e, n_bnd, n_nm, consistent, n_fans, chi, ok


@nb.njit(cache=True)
def _vertex_labels(f, n_v):
    parent = np.arange(n_v)
    for i in range(f.shape[0]):
        _union(parent, f[i, 0], f[i, 1])
        _union(parent, f[i, 1], f[i, 2])
    return _compact_labels(parent)


@nb.njit(cache=True)
def _label_boxes(v, labels, n):
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    for i in range(v.shape[0]):
        c = labels[i]
        for d in range(3):
            lo[c, d] = min(lo[c, d], v[i, d])
            hi[c, d] = max(hi[c, d], v[i, d])
    return lo, hi


def vertex_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Components of the vertex graph of faces (F, 3) int → (count, labels (n_vertices,) int64).

    Union-find; labels are numbered in order of each component's lowest vertex (an unused
    vertex is a component of its own), as scipy's ``connected_components`` numbers them.
    """
    f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(f"faces index vertices outside [0, {n_vertices}): range [{f.min()}, {f.max()}]")
    n, labels = _vertex_labels(f, int(n_vertices))
    return int(n), labels


def drop_small_components(v: np.ndarray, f: np.ndarray, min_diag: float):
    """Remove vertex-connected components whose bounding-box diagonal is below min_diag.

    v : (V, 3) float64 ; f : (F, 3) int64 → (v' (V', 3), f' (F', 3) int64, number dropped); nothing
    is dropped when every component, or none, is that small. The result of the watertighting's
    ``_drop_specks`` (scipy graph + ``np.minimum.at``), bit for bit, without the scipy graph.
    """
    v = np.ascontiguousarray(v, dtype=np.float64)
    n_comp, lab = vertex_components(f, len(v))
    if n_comp <= 1:
        return v, f, 0
    lo, hi = _label_boxes(v, lab, n_comp)
    keep = np.linalg.norm(hi - lo, axis=1) >= min_diag
    if keep.all() or not keep.any():
        return v, f, 0
    f = f[keep[lab[f[:, 0]]]]
    used = np.zeros(len(v), bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return v[used], remap[f], int((~keep).sum())


def mesh_topology(mesh, *, merge: bool = True, speck_size: float | None = None,
                  speck_rel: float = DEFAULT_SPECK_REL) -> dict:
    """Genus, Euler characteristic, components and closedness of a triangle mesh.

    mesh : trimesh.Trimesh (or anything with ``vertices`` (V, 3) and ``faces`` (F, 3)), or a
        ``(vertices, faces)`` tuple
    merge : merge vertices with identical coordinates first (raw files repeat them per face)
    speck_size : absolute bounding-box diagonal below which a component is dropped as a speck
        (None → ``speck_rel`` × the longest side of the mesh's bounding box; 0 keeps all)

    Returns a dict of python scalars: ``genus`` (total; -1 when not closed or non-orientable),
    ``num_components`` and ``euler`` (of the kept components), ``num_specks``, ``is_watertight``
    (every kept edge has exactly two faces), ``is_edge_manifold``, ``is_vertex_manifold``,
    ``is_winding_consistent``, ``num_boundary_edges``, ``num_nonmanifold_edges``,
    ``num_vertices``, ``num_faces``, ``component_genus`` (tuple, -1 per open component; sorted).

    numba kernels (edges bucketed by their lower vertex, union-find for components, vertex fans
    and the orientation double cover): the results of :func:`mesh_topology_reference`, ~10x faster
    on 200k faces (``bench/profile_stages.py``).
    """
    v, f = _as_arrays(mesh)
    if speck_size is not None and speck_size < 0:
        raise ValueError(f"speck_size must be >= 0, got {speck_size}")
    if merge and len(f):
        v, f = merge_vertices(v, f)
    f = np.ascontiguousarray(drop_degenerate_faces(f))
    out = dict(genus=-1, num_components=0, euler=0, num_specks=0, is_watertight=False, is_edge_manifold=True,
               is_vertex_manifold=True, is_winding_consistent=True, num_boundary_edges=0, num_nonmanifold_edges=0,
               num_vertices=0, num_faces=0, component_genus=())
    if len(f) == 0:
        return out
    n_v = int(f.max()) + 1
    slot, estart, _ = _edge_groups(f, n_v)
    n_comp, labels = _face_labels(len(f), slot, estart)
    diag = _component_diagonals(v, f, labels, n_comp)
    if speck_size is None:
        used = v[np.unique(f)]
        speck_size = speck_rel * float((used.max(0) - used.min(0)).max())
    keep_comp = diag >= speck_size
    out["num_specks"] = int((~keep_comp).sum())
    if not keep_comp.all():
        f = np.ascontiguousarray(f[keep_comp[labels]])
        if len(f) == 0:
            return out
        remap = np.cumsum(keep_comp) - 1
        labels = remap[labels[keep_comp[labels]]]
        n_comp = int(keep_comp.sum())
        slot, estart, _ = _edge_groups(f, n_v)
    n_verts, n_e, n_bnd, n_nm, consistent, n_fans, chi, ok = _topology_counts(f, n_v, slot, estart, labels, n_comp)
    out.update(num_vertices=int(n_verts), num_faces=len(f), num_components=n_comp,
               euler=int(n_verts - n_e + len(f)), num_boundary_edges=int(n_bnd), num_nonmanifold_edges=int(n_nm))
    out["is_edge_manifold"] = n_nm == 0
    out["is_watertight"] = bool(n_bnd == 0 and n_nm == 0)
    out["is_winding_consistent"] = bool(consistent)
    out["is_vertex_manifold"] = bool(n_fans == n_verts) and out["is_edge_manifold"]
    ok = ok & (chi % 2 == 0)
    g = np.where(ok, (2 - chi) // 2, -1)
    out["component_genus"] = tuple(sorted(int(x) for x in g))
    out["genus"] = int(g.sum()) if ok.all() else -1
    return out


def mesh_topology_reference(mesh, *, merge: bool = True, speck_size: float | None = None,
                            speck_rel: float = DEFAULT_SPECK_REL) -> dict:
    """The numpy/scipy implementation of :func:`mesh_topology` (same results; the test and
    bench baseline of the numba kernels)."""
    v, f = _as_arrays(mesh)
    if speck_size is not None and speck_size < 0:
        raise ValueError(f"speck_size must be >= 0, got {speck_size}")
    if merge and len(f):
        v, f = merge_vertices(v, f)
    f = drop_degenerate_faces(f)
    out = dict(genus=-1, num_components=0, euler=0, num_specks=0, is_watertight=False, is_edge_manifold=True,
               is_vertex_manifold=True, is_winding_consistent=True, num_boundary_edges=0, num_nonmanifold_edges=0,
               num_vertices=0, num_faces=0, component_genus=())
    if len(f) == 0:
        return out
    n_comp, labels = face_components(f)
    # bounding-box diagonal per component, vectorised over faces
    tri = v[f]
    lo = np.full((n_comp, 3), np.inf)
    hi = np.full((n_comp, 3), -np.inf)
    np.minimum.at(lo, labels, tri.min(axis=1))
    np.maximum.at(hi, labels, tri.max(axis=1))
    diag = np.linalg.norm(hi - lo, axis=1)
    if speck_size is None:
        speck_size = speck_rel * float((v[f].reshape(-1, 3).max(0) - v[f].reshape(-1, 3).min(0)).max())
    keep_comp = diag >= speck_size
    out["num_specks"] = int((~keep_comp).sum())
    if not keep_comp.all():
        f = f[keep_comp[labels]]
        _, labels = np.unique(labels[keep_comp[labels]], return_inverse=True)
        labels = labels.reshape(-1)
        n_comp = int(keep_comp.sum())
    if len(f) == 0:
        return out
    edges, face_edge, counts, forward = edge_table(f)
    n_v = len(np.unique(f))
    out.update(num_vertices=n_v, num_faces=len(f), num_components=n_comp,
               euler=int(n_v - len(edges) + len(f)),
               num_boundary_edges=int((counts == 1).sum()), num_nonmanifold_edges=int((counts > 2).sum()))
    out["is_edge_manifold"] = out["num_nonmanifold_edges"] == 0
    out["is_watertight"] = bool(np.all(counts == 2))
    two = counts == 2
    out["is_winding_consistent"] = bool(np.all(forward[two] == 1))
    fans = _vertex_fans(f, face_edge, counts)
    fan_ids, fan_first = np.unique(fans.reshape(-1), return_index=True)
    n_fans = len(fan_ids)
    out["is_vertex_manifold"] = bool(n_fans == n_v) and out["is_edge_manifold"]
    # per-component chi with pinch vertices split: fans - edges + faces
    comp_faces = np.bincount(labels, minlength=n_comp)
    edge_comp = np.zeros(len(edges), np.int64)
    edge_comp[face_edge.reshape(-1)] = np.repeat(labels, 3)
    comp_edges = np.bincount(edge_comp, minlength=n_comp)
    comp_fans = np.bincount(np.repeat(labels, 3)[fan_first], minlength=n_comp)
    chi = comp_fans - comp_edges + comp_faces
    comp_closed = np.bincount(edge_comp, weights=(counts != 2), minlength=n_comp) == 0
    orientable = _orientable(f, face_edge, counts, labels, n_comp)
    ok = comp_closed & orientable & (chi % 2 == 0)
    g = np.where(ok, (2 - chi) // 2, -1)
    out["component_genus"] = tuple(sorted(int(x) for x in g))
    out["genus"] = int(g.sum()) if ok.all() else -1
    return out
