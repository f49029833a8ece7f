"""Topological closing of the outside of a voxelised shell: seal tunnels narrower than a few voxels.

Where the source surface of a shell has cracks between its patches (ShapeNet models are
assembled from separate pieces), the outside flood fill of :mod:`gem3d_bench.geometry.watertight`
passes through every crack wider than about a voxel, and each one becomes a pin-hole handle of the
solid: plain tubs came out genus 85, a car 360. This module decides, node by node, which free grid
nodes belong to the outside so that

* tunnels of the outside that a flood through nodes farther than ``close_voxels`` from the
  surface cannot pass (cracks and holes narrower than about ``2 * close_voxels`` voxels) are
  sealed by a membrane of solid nodes one node thick, and
* everywhere else the outside is exactly the plain flood fill (the precise surface at the
  current offset): slots, gaps between parts and concavities of any width are still carved out,
  because only a node that would *merge* two separate pieces of the outside around it is refused.

Method (digital topology on the 6-connected outside, 26-connected solid):

1. The *core* is the plain flood fill restricted to nodes with distance ``> close_voxels``. It
   has the tunnels of the shape that are wider than the closing size, and none of the narrow ones.
2. The remaining free nodes are added in order of decreasing distance (a priority queue, so the
   outside grows towards the surface like the distance field) whenever they are 6-adjacent to the
   outside through an edge that crosses no triangle and their *topological number*
   ``T6(x, outside)`` is 1: the outside nodes among the 18 neighbours of x form one 6-connected
   piece touching x. A node with ``T6 >= 2`` would join two pieces that are separate around it:
   adding it opens a new tunnel (or merges two pockets); it is refused and re-examined whenever
   a neighbour joins the outside. Points whose only effect is to cut a solid bridge (``T26`` of the
   solid >= 2, e.g. the gap between two parts that the core glued together) are accepted, so the
   closing never adds handles the plain fill did not have.

The result is a subset of the plain flood fill; the refused nodes (``sealed``) are the membranes.
``handles_closed`` is how much the membranes lower the genus of the solid (the union of closed
voxels at solid nodes, 26-connected): ``Δχ − Δb0``, since genus = b0 − χ for a solid whose
complement is connected.
"""
from __future__ import annotations

import numba as nb
import numpy as np

# the 18 neighbours (6 face + 12 edge) of a node, and the 6-adjacent pairs among them
_N18 = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                 if 0 < abs(a) + abs(b) + abs(c) <= 2], np.int64)
_FACE = np.array([int(np.abs(o).sum() == 1) for o in _N18], np.int64)
_PAIRS = np.array([(i, j) for i in range(18) for j in range(i + 1, 18)
                   if np.abs(_N18[i] - _N18[j]).sum() == 1], np.int64)


@nb.njit(cache=True, inline="always")
def _edge_open(blocked, use_blocked, i, j, k, d):
    """Whether the grid edge from (i, j, k) along axis d (+1) crosses no triangle."""
    return not use_blocked or (blocked[i, j, k] >> d) & 1 == 0


@nb.njit(cache=True)
def _link_open(blocked, use_blocked, a0, a1, a2, b0, b1, b2):
    """Edge between 6-adjacent nodes a and b is open (no triangle crossing)."""
    if a0 != b0:
        return _edge_open(blocked, use_blocked, min(a0, b0), a1, a2, 0)
    if a1 != b1:
        return _edge_open(blocked, use_blocked, a0, min(a1, b1), a2, 1)
    return _edge_open(blocked, use_blocked, a0, a1, min(a2, b2), 2)


@nb.njit(cache=True)
def t6_outside(out, blocked, use_blocked, i, j, k, n18, face, pairs):
    """Topological number T6(x, outside) of node x = (i, j, k) and whether x touches the outside.

    out : (n0, n1, n2) bool — current outside; x itself is not in it. Neighbours outside the grid
    count as not outside. Returns the number of 6-components of outside ∩ N18(x) that contain a
    face neighbour of x reachable through an open edge.
    """
    n0, n1, n2 = out.shape
    inn = np.zeros(18, np.bool_)
    for m in range(18):
        a, b, c = i + n18[m, 0], j + n18[m, 1], k + n18[m, 2]
        if 0 <= a < n0 and 0 <= b < n1 and 0 <= c < n2:
            inn[m] = out[a, b, c]
    parent = np.arange(18)
    for p in range(pairs.shape[0]):
        u, v = pairs[p, 0], pairs[p, 1]
        if inn[u] and inn[v] and _link_open(blocked, use_blocked, i + n18[u, 0], j + n18[u, 1], k + n18[u, 2],
                                             i + n18[v, 0], j + n18[v, 1], k + n18[v, 2]):
            ru = u
            while parent[ru] != ru:
                ru = parent[ru]
            rv = v
            while parent[rv] != rv:
                rv = parent[rv]
            if ru != rv:
                parent[max(ru, rv)] = min(ru, rv)
    seen = np.zeros(18, np.bool_)
    count = 0
    for m in range(18):
        if inn[m] and face[m] and _link_open(blocked, use_blocked, i, j, k, i + n18[m, 0], j + n18[m, 1],
                                             k + n18[m, 2]):
            r = m
            while parent[r] != r:
                r = parent[r]
            if not seen[r]:
                seen[r] = True
                count += 1
    return count


NUM_LEVELS = 128  # distance levels of the growth's bucket queue


@nb.njit(cache=True)
def _t6_table(n18, face, pairs):
    """T6 of every configuration of the 18 neighbours (bit m = neighbour m is outside), no blocked edges."""
    table = np.zeros(1 << 18, np.uint8)
    parent = np.empty(18, np.int64)
    seen = np.zeros(18, np.bool_)
    for mask in range(1 << 18):
        for m in range(18):
            parent[m] = m
        for p in range(pairs.shape[0]):
            u, v = pairs[p, 0], pairs[p, 1]
            if (mask >> u) & 1 and (mask >> v) & 1:
                ru = u
                while parent[ru] != ru:
                    ru = parent[ru]
                rv = v
                while parent[rv] != rv:
                    rv = parent[rv]
                if ru != rv:
                    parent[max(ru, rv)] = min(ru, rv)
        seen[:] = False
        count = 0
        for m in range(18):
            if (mask >> m) & 1 and face[m]:
                r = m
                while parent[r] != r:
                    r = parent[r]
                if not seen[r]:
                    seen[r] = True
                    count += 1
        table[mask] = count
    return table


_T6_TABLE = None


def t6_table() -> np.ndarray:
    """(2**18,) uint8 T6 lookup table (built once per process, ~0.1 s)."""
    global _T6_TABLE
    if _T6_TABLE is None:
        _T6_TABLE = _t6_table(_N18, _FACE, _PAIRS)
    return _T6_TABLE


@nb.njit(cache=True, inline="always")
def _t6_fast(out, table, i, j, k, n18):
    n0, n1, n2 = out.shape
    mask = 0
    for m in range(18):
        a, b, c = i + n18[m, 0], j + n18[m, 1], k + n18[m, 2]
        if 0 <= a < n0 and 0 <= b < n1 and 0 <= c < n2 and out[a, b, c]:
            mask |= 1 << m
    return table[mask]


@nb.njit(cache=True)
def _enqueue(queue, lev, val):
    """Append val to level lev of the bucket queue (head (L,), tail (L,), values, next links, count)."""
    head, tail, vals, nxt, n = queue
    if n == vals.shape[0]:
        v2 = np.empty(2 * n, np.int64)
        x2 = np.empty(2 * n, np.int64)
        v2[:n] = vals
        x2[:n] = nxt
        vals, nxt = v2, x2
    vals[n] = val
    nxt[n] = -1
    if tail[lev] >= 0:
        nxt[tail[lev]] = n
    else:
        head[lev] = n
    tail[lev] = n
    return head, tail, vals, nxt, n + 1


@nb.njit(cache=True)
def _grow(out, free, udf, lo, hi, blocked, use_blocked, table, n18, face, pairs):
    """Grow ``out`` (in place) into ``free`` nodes with T6 == 1, farthest from the surface first.

    A bucket queue over ``NUM_LEVELS`` distance levels between lo and hi, first in first out within a
    level: the growth is a breadth-first wave where the distance is flat (beyond the band the field is
    clamped to one value). An arbitrary order there grows tendrils that fold back on themselves, and
    every node between two folds then has T6 = 2 and is refused for good. A node is queued each time a
    face neighbour joins the outside (at most 6 times); a refused node waits for the next one.
    Returns the number of nodes added.
    """
    n0, n1, n2 = out.shape
    L = NUM_LEVELS
    queue = (np.full(L, -1, np.int64), np.full(L, -1, np.int64), np.empty(1 << 16, np.int64),
             np.empty(1 << 16, np.int64), 0)
    scale = (L - 1) / max(hi - lo, 1e-9)
    # the frontier: free nodes with a face neighbour outside
    for i in range(n0):
        for j in range(n1):
            for k in range(n2):
                if not free[i, j, k] or out[i, j, k]:
                    continue
                if not ((i > 0 and out[i - 1, j, k]) or (i + 1 < n0 and out[i + 1, j, k])
                        or (j > 0 and out[i, j - 1, k]) or (j + 1 < n1 and out[i, j + 1, k])
                        or (k > 0 and out[i, j, k - 1]) or (k + 1 < n2 and out[i, j, k + 1])):
                    continue
                lev = min(L - 1, max(0, int((udf[i, j, k] - lo) * scale)))
                queue = _enqueue(queue, lev, (i * n1 + j) * n2 + k)
    top = L - 1
    added = 0
    while True:
        head, tail, vals, nxt, _ = queue
        while top >= 0 and head[top] < 0:
            top -= 1
        if top < 0:
            break
        e = head[top]
        head[top] = nxt[e]
        if head[top] < 0:
            tail[top] = -1
        idx = vals[e]
        k = idx % n2
        j = (idx // n2) % n1
        i = idx // (n1 * n2)
        if out[i, j, k]:
            continue
        if use_blocked:
            t6 = t6_outside(out, blocked, use_blocked, i, j, k, n18, face, pairs)
        else:
            t6 = _t6_fast(out, table, i, j, k, n18)
        if t6 != 1:
            continue
        out[i, j, k] = True
        added += 1
        for d in range(6):
            a, b, c = i, j, k
            if d == 0:
                a += 1
            elif d == 1:
                a -= 1
            elif d == 2:
                b += 1
            elif d == 3:
                b -= 1
            elif d == 4:
                c += 1
            else:
                c -= 1
            if not (0 <= a < n0 and 0 <= b < n1 and 0 <= c < n2) or out[a, b, c] or not free[a, b, c]:
                continue
            if not _link_open(blocked, use_blocked, i, j, k, a, b, c):
                continue
            # a node above the current level joins the current one (the wave never goes back up)
            lev = min(top, max(0, int((udf[a, b, c] - lo) * scale)))
            queue = _enqueue(queue, lev, (a * n1 + b) * n2 + c)
    return added


@nb.njit(cache=True)
def _euler_gain(solid, sealed):
    """χ(solid ∪ sealed) − χ(solid) for the unions of closed unit voxels centred at the nodes.

    solid, sealed : (n0, n1, n2) bool, disjoint. A cell (vertex, edge, square, cube of the voxel
    complex) is new when none of the nodes whose voxels contain it is solid and one is sealed; it is
    counted once, by the first sealed node in scan order that contains it.
    """
    n0, n1, n2 = solid.shape
    gain = 0
    for i in range(n0):
        for j in range(n1):
            for k in range(n2):
                if not sealed[i, j, k]:
                    continue
                # cells of voxel (i, j, k): offsets (di, dj, dk) ∈ {−1, 0, 1}³ mark a cell whose
                # containing voxels are the nodes (i + a, j + b, k + c) with a ∈ {0, di} etc.
                for di in range(-1, 2):
                    for dj in range(-1, 2):
                        for dk in range(-1, 2):
                            dim = 3 - (di != 0) - (dj != 0) - (dk != 0)  # cube 3, square 2, edge 1, vertex 0
                            ok = True
                            first = True
                            for a in (0, di):
                                for b in (0, dj):
                                    for c in (0, dk):
                                        if (a == 0 and b == 0 and c == 0) or (di == 0 and a != 0) or \
                                                (dj == 0 and b != 0) or (dk == 0 and c != 0):
                                            continue
                                        ii, jj, kk = i + a, j + b, k + c
                                        if not (0 <= ii < n0 and 0 <= jj < n1 and 0 <= kk < n2):
                                            continue
                                        if solid[ii, jj, kk]:
                                            ok = False
                                        elif sealed[ii, jj, kk] and (ii, jj, kk) < (i, j, k):
                                            first = False
                            if ok and first:
                                gain += 1 if dim % 2 == 0 else -1
    return gain


def close_outside(free: np.ndarray, udf: np.ndarray, close_voxels: float, *, blocked: np.ndarray | None = None,
                  flood=None) -> tuple[np.ndarray, dict]:
    """Outside nodes after sealing the tunnels narrower than the closing size (module docstring).

    free : (n0, n1, n2) bool — nodes the plain fill may cross (distance > offset)
    udf : (n0, n1, n2) float32 — unsigned distance to the surface (grid units); exact at least up to
        ``close_voxels`` (the caller's band must reach that far)
    close_voxels : the core is the fill through nodes with ``udf > close_voxels`` (> the offset)
    blocked : optional (n0, n1, n2) uint8 edge marks (bit k: edge to +k crosses a triangle), as in
        :func:`gem3d_bench.geometry.distance.band_distance`; the outside never crosses a marked edge
    flood : callable ``flood(free_mask) -> outside_mask`` (the plain fill used for the core)

    Returns (outside (n0, n1, n2) bool, info with ``core_nodes``, ``grown_nodes`` and, computed
    against the plain fill, ``sealed_nodes``, ``handles_closed`` and ``sealed`` (n0, n1, n2) bool: the
    membrane nodes, free in the plain fill but not outside).
    """
    assert free.shape == udf.shape
    use_blocked = blocked is not None
    bl = blocked if use_blocked else np.zeros((1, 1, 1), np.uint8)
    plain = flood(free)
    core = flood(free & (udf > np.float32(close_voxels)))
    out = core.copy()
    rest = plain & ~core
    lo = float(udf[rest].min()) if rest.any() else 0.0
    grown = _grow(out, plain, udf, lo, float(close_voxels), bl, use_blocked, t6_table(), _N18, _FACE, _PAIRS)
    assert not (out & ~plain).any()
    sealed = plain & ~out
    n_sealed = int(sealed.sum())
    handles = 0
    if n_sealed:
        # handles closed = −Δgenus of the solid = Δχ − Δb0 (genus = b0 − χ for a solid without cavities)
        from scipy import ndimage

        full = np.ones((3, 3, 3), bool)
        merged = ndimage.label(~plain, structure=full)[1] - ndimage.label(~out, structure=full)[1]
        handles = int(_euler_gain(~plain, sealed)) + int(merged)
    return out, {"core_nodes": int(core.sum()), "grown_nodes": int(grown), "sealed_nodes": n_sealed,
                 "handles_closed": handles, "sealed": sealed}


@nb.njit(cache=True)
def separate_diagonal_outside(phi, ratio=0.25):
    """Lower positive values so that marching cubes never joins outside nodes across a face diagonal.

    phi : (n0, n1, n2) float32, positive outside, negative solid; modified in place. On a face whose
    corners alternate in sign (outside a, c on one diagonal, solid b, d on the other) the
    asymptotic decider of marching cubes joins a and c when ``a·c > b·d``; there the larger of a, c
    is scaled so that ``a·c = ratio·b·d``. Lowering positive values only shrinks the outside region
    of the interpolant, so no other face starts joining outside nodes. The outside is then
    6-connected for marching cubes too, as it is for the flood fill and the closing. Returns the
    number of values changed.
    """
    n0, n1, n2 = phi.shape
    changed = 0
    for ax in range(3):
        for i in range(n0 - (ax != 0)):
            for j in range(n1 - (ax != 1)):
                for k in range(n2 - (ax != 2)):
                    # the face spanned by the two axes other than ax, at node (i, j, k)
                    if ax == 0:
                        p00, p10, p01, p11 = (i, j, k), (i, j + 1, k), (i, j, k + 1), (i, j + 1, k + 1)
                    elif ax == 1:
                        p00, p10, p01, p11 = (i, j, k), (i + 1, j, k), (i, j, k + 1), (i + 1, j, k + 1)
                    else:
                        p00, p10, p01, p11 = (i, j, k), (i + 1, j, k), (i, j + 1, k), (i + 1, j + 1, k)
                    v00, v10, v01, v11 = phi[p00], phi[p10], phi[p01], phi[p11]
                    if v00 > 0 and v11 > 0 and v10 < 0 and v01 < 0:
                        a, c, pa, pc = v00, v11, p00, p11
                        bd = v10 * v01
                    elif v10 > 0 and v01 > 0 and v00 < 0 and v11 < 0:
                        a, c, pa, pc = v10, v01, p10, p01
                        bd = v00 * v11
                    else:
                        continue
                    if a * c <= ratio * bd:
                        continue
                    if a >= c:
                        phi[pa] = np.float32(ratio * bd / c)
                    else:
                        phi[pc] = np.float32(ratio * bd / a)
                    changed += 1
    return changed


@nb.njit(cache=True)
def separate_body_diagonal_outside(phi, ratio=0.1):
    """Lower positive values in cubes where two outside corners are opposite ends of a body diagonal
    and not joined along the cube's edges: marching cubes' interior test could join them by a tube.

    phi : (n0, n1, n2) float32, modified in place; every positive corner of such a cube is lowered to
    at most ``ratio`` times the smallest magnitude of its negative corners, which keeps the outside
    part of the trilinear interpolant within the corners' neighbourhoods. Returns the cube count.
    """
    n0, n1, n2 = phi.shape
    changed = 0
    pos = np.zeros(8, np.bool_)
    lab = np.empty(8, np.int64)
    for i in range(n0 - 1):
        for j in range(n1 - 1):
            for k in range(n2 - 1):
                npos = 0
                mneg = np.inf
                for c in range(8):
                    v = phi[i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1)]
                    pos[c] = v > 0
                    if v > 0:
                        npos += 1
                    else:
                        mneg = min(mneg, -v)
                if npos < 2 or npos > 6:
                    continue
                # components of positive corners along the cube's edges (corners differing in one bit)
                for c in range(8):
                    lab[c] = c
                for _ in range(3):
                    for c in range(8):
                        if pos[c]:
                            for b in range(3):
                                d = c ^ (1 << b)
                                if pos[d] and lab[d] < lab[c]:
                                    lab[c] = lab[d]
                bad = False
                for c in range(4):
                    d = 7 - c
                    if pos[c] and pos[d] and lab[c] != lab[d]:
                        bad = True
                if not bad:
                    continue
                cap = np.float32(ratio * mneg)
                for c in range(8):
                    if pos[c]:
                        ii, jj, kk = i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1)
                        if phi[ii, jj, kk] > cap:
                            phi[ii, jj, kk] = cap
                changed += 1
    return changed
