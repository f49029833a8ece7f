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

from .topology import _find  # union-find root with path halving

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
            ru, rv = _find(parent, u), _find(parent, v)
            if ru != rv:
                parent[max(ru, rv)] = min(ru, rv)
    seen = np.zeros(18, np.bool_)
    count = 0
    for m in range(18):
        if inn[m] and face[m] and _link_open(blocked, use_blocked, i, j, k, i + n18[m, 0], j + n18[m, 1],
                                             k + n18[m, 2]):
            r = _find(parent, m)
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
                ru, rv = _find(parent, u), _find(parent, v)
                if ru != rv:
                    parent[max(ru, rv)] = min(ru, rv)
        seen[:] = False
        count = 0
        for m in range(18):
            if (mask >> m) & 1 and face[m]:
                r = _find(parent, m)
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
def _push(head, tail, vals, nxt, n, lev, val):
    """Append val as entry n to level lev of the bucket queue (FIFO linked lists head/tail/nxt (L,), (cap,))."""
    vals[n] = val
    nxt[n] = -1
    if tail[lev] >= 0:
        nxt[tail[lev]] = n
    else:
        head[lev] = n
    tail[lev] = n


@nb.njit(cache=True)
def _grow(out, free, udf, lo, hi, blocked, use_blocked, table, n18, face, pairs, cap):
    """Grow ``out`` (in place) into ``free`` nodes with T6 == 1, farthest from the surface first.

    out, free : (n0, n1, n2) bool, C-contiguous ; udf : (n0, n1, n2) float32 ; cap : queue capacity,
    at least 7 x the free nodes not in out (each is queued once as frontier and at most once per face
    neighbour that joins). A bucket queue over ``NUM_LEVELS`` distance levels between lo and hi, first
    in first out within a level: the growth is a breadth-first wave where the distance is flat (beyond
    the band the field is clamped to one value). An arbitrary order there grows tendrils that fold back
    on themselves, and every node between two folds then has T6 = 2 and is refused for good. A node is
    queued each time a face neighbour joins the outside; a refused node waits for the next one.
    Flat indices, and T6 read from ``table`` without bounds tests away from the grid border (the
    order of the queue, hence the result, is that of the per-axis version it replaced,
    ``bench/baseline_flood.py``). Returns the number of nodes added.
    """
    n0, n1, n2 = out.shape
    L = NUM_LEVELS
    of = out.reshape(-1)
    ff = free.reshape(-1)
    uf = udf.reshape(-1)
    s0 = n1 * n2
    off = np.empty(18, np.int64)
    for m in range(18):
        off[m] = n18[m, 0] * s0 + n18[m, 1] * n2 + n18[m, 2]
    head = np.full(L, -1, np.int64)
    tail = np.full(L, -1, np.int64)
    vals = np.empty(cap, np.int64)
    nxt = np.empty(cap, np.int64)
    n = 0
    scale = (L - 1) / max(hi - lo, 1e-9)
    # the frontier: free nodes with a face neighbour outside, in scan order
    for i in range(n0):
        for j in range(n1):
            base = i * s0 + j * n2
            for k in range(n2):
                idx = base + k
                if not ff[idx] or of[idx]:
                    continue
                if not ((i > 0 and of[idx - s0]) or (i + 1 < n0 and of[idx + s0])
                        or (j > 0 and of[idx - n2]) or (j + 1 < n1 and of[idx + n2])
                        or (k > 0 and of[idx - 1]) or (k + 1 < n2 and of[idx + 1])):
                    continue
                _push(head, tail, vals, nxt, n, min(L - 1, max(0, int((uf[idx] - lo) * scale))), idx)
                n += 1
    top = L - 1
    added = 0
    while True:
        while top >= 0 and head[top] < 0:
            top -= 1
        if top < 0:
            break
        e = head[top]
        head[top] = nxt[e]
        if head[top] < 0:
            tail[top] = -1
        idx = vals[e]
        if of[idx]:
            continue
        k = idx % n2
        j = (idx // n2) % n1
        i = idx // s0
        interior = 0 < i < n0 - 1 and 0 < j < n1 - 1 and 0 < k < n2 - 1
        if use_blocked:
            t6 = t6_outside(out, blocked, use_blocked, i, j, k, n18, face, pairs)
        else:
            mask = 0
            for m in range(18):
                if interior:
                    if of[idx + off[m]]:
                        mask |= 1 << m
                else:
                    a, b, c = i + n18[m, 0], j + n18[m, 1], k + n18[m, 2]
                    if 0 <= a < n0 and 0 <= b < n1 and 0 <= c < n2 and of[idx + off[m]]:
                        mask |= 1 << m
            t6 = table[mask]
        if t6 != 1:
            continue
        of[idx] = True
        added += 1
        for d in range(6):
            if d == 0:
                ok, q = i + 1 < n0, idx + s0
            elif d == 1:
                ok, q = i > 0, idx - s0
            elif d == 2:
                ok, q = j + 1 < n1, idx + n2
            elif d == 3:
                ok, q = j > 0, idx - n2
            elif d == 4:
                ok, q = k + 1 < n2, idx + 1
            else:
                ok, q = k > 0, idx - 1
            if not ok or of[q] or not ff[q]:
                continue
            if use_blocked and not _link_open(blocked, use_blocked, i, j, k, q // s0, (q // n2) % n1, q % n2):
                continue
            # a node above the current level joins the current one (the wave never goes back up)
            _push(head, tail, vals, nxt, n, min(top, max(0, int((uf[q] - lo) * scale))), q)
            n += 1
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


@nb.njit(cache=True)
def _rest_min(plain, core, udf):
    """Count and smallest udf of the nodes in plain but not in core (all (n0, n1, n2); count 0 → min 0)."""
    pf, cf, uf = plain.reshape(-1), core.reshape(-1), udf.reshape(-1)
    n = 0
    lo = np.float32(np.inf)
    for x in range(pf.shape[0]):
        if pf[x] and not cf[x]:
            n += 1
            if uf[x] < lo:
                lo = uf[x]
    return n, (float(lo) if n else 0.0)


@nb.njit(cache=True)
def _sealed_nodes(plain, out):
    """sealed = plain & ~out (n0, n1, n2) bool, its count, and whether out has a node outside plain."""
    sealed = np.zeros(plain.shape, np.bool_)
    pf, of, sf = plain.reshape(-1), out.reshape(-1), sealed.reshape(-1)
    n = 0
    stray = False
    for x in range(pf.shape[0]):
        if pf[x]:
            if not of[x]:
                sf[x] = True
                n += 1
        elif of[x]:
            stray = True
    return sealed, n, stray


@nb.njit(cache=True)
def _sealed_merges(plain, out):
    """How many 26-components of the solid the sealed nodes merge: b0(solid) − b0(solid ∪ sealed).

    plain, out : (n0, n1, n2) bool, C-contiguous, out ⊂ plain; solid = ~plain, sealed = plain & ~out.
    Union-find over runs along k of solid nodes and of sealed nodes (two runs are 26-adjacent when
    their rows are neighbours and their k ranges overlap within one): first the solid runs among
    themselves, then every pair with a sealed run; the merge count is the second phase's successful
    unions minus the sealed runs (each is one more element). Replaces two scipy labellings of the grid.
    """
    n0, n1, n2 = plain.shape
    pf, of = plain.reshape(-1), out.reshape(-1)
    R = n0 * n1
    start = np.zeros(R + 1, np.int64)
    for r in range(R):  # runs of constant class: 0 solid, 1 sealed (-1: outside, no run)
        m = 0
        prev = -1
        for k in range(n2):
            x = r * n2 + k
            c = -1 if of[x] else (1 if pf[x] else 0)
            if c >= 0 and c != prev:
                m += 1
            prev = c
        start[r + 1] = start[r] + m
    T = start[R]
    rs = np.empty(T, np.int64)
    re = np.empty(T, np.int64)
    cl = np.empty(T, np.int8)
    for r in range(R):
        m = start[r]
        prev = -1
        for k in range(n2):
            x = r * n2 + k
            c = -1 if of[x] else (1 if pf[x] else 0)
            if c != prev:
                if prev >= 0:
                    re[m] = k - 1
                    m += 1
                if c >= 0:
                    rs[m], cl[m] = k, c
            prev = c
        if prev >= 0:
            re[m] = n2 - 1
    parent = np.arange(T)
    n_sealed_runs = 0
    second = 0
    for phase in range(2):
        for r in range(R):
            i, j = r // n1, r % n1
            for q in range(start[r], start[r + 1]):
                if cl[q] != phase:
                    continue
                if phase == 1:
                    n_sealed_runs += 1
                    for p in (q - 1, q + 1):  # the touching runs of the same row (the other class)
                        if start[r] <= p < start[r + 1] and (re[p] + 1 == rs[q] or rs[p] == re[q] + 1):
                            a, b = _find(parent, q), _find(parent, p)
                            if a != b:
                                parent[max(a, b)] = min(a, b)
                                second += 1
                for di in range(-1, 2):
                    for dj in range(-1, 2):
                        if (di == 0 and dj == 0) or not (0 <= i + di < n0 and 0 <= j + dj < n1):
                            continue
                        r2 = r + di * n1 + dj
                        for p in range(start[r2], start[r2 + 1]):
                            if rs[p] > re[q] + 1:
                                break
                            if re[p] < rs[q] - 1 or (phase == 0 and cl[p] != 0):
                                continue
                            a, b = _find(parent, q), _find(parent, p)
                            if a != b:
                                parent[max(a, b)] = min(a, b)
                                second += phase
    return second - n_sealed_runs


def close_outside(free: np.ndarray, udf: np.ndarray, close_voxels: float, *, blocked: np.ndarray | None = None,
                  flood=None) -> tuple[np.ndarray, dict]:
    """Outside nodes after sealing the tunnels narrower than the closing size (module docstring).

    free : (n0, n1, n2) bool — nodes the plain fill may cross (distance > offset)
    udf : (n0, n1, n2) float32 — unsigned distance to the surface (grid units); exact at least up to
        ``close_voxels`` (the caller's band must reach that far)
    close_voxels : the core is the fill through nodes with ``udf > close_voxels`` (> the offset)
    blocked : optional (n0, n1, n2) uint8 edge marks (bit k: edge to +k crosses a triangle), as in
        :func:`gem3d_bench.geometry.distance.band_distance`; the outside never crosses a marked edge
    flood : callable ``flood(free_mask) -> outside_mask`` (the plain fill used for the core), returning
        a new array (the core's is grown in place)

    Returns (outside (n0, n1, n2) bool, info with ``core_nodes``, ``grown_nodes`` and, computed
    against the plain fill, ``sealed_nodes``, ``handles_closed`` and ``sealed`` (n0, n1, n2) bool: the
    membrane nodes, free in the plain fill but not outside).
    """
    assert free.shape == udf.shape
    udf = np.ascontiguousarray(udf, dtype=np.float32)
    use_blocked = blocked is not None
    bl = blocked if use_blocked else np.zeros((1, 1, 1), np.uint8)
    plain = np.ascontiguousarray(flood(free), dtype=bool)
    inner = udf > np.float32(close_voxels)
    inner &= free
    out = np.ascontiguousarray(flood(inner), dtype=bool)  # the core, grown in place below
    n_core = int(out.sum())
    n_rest, lo = _rest_min(plain, out, udf)
    grown = _grow(out, plain, udf, lo, float(close_voxels), bl, use_blocked, t6_table(), _N18, _FACE, _PAIRS,
                  7 * n_rest + 1)
    sealed, n_sealed, stray = _sealed_nodes(plain, out)
    assert not stray
    handles = 0
    if n_sealed:
        # handles closed = −Δgenus of the solid = Δχ − Δb0 (genus = b0 − χ for a solid without cavities)
        handles = int(_euler_gain(~plain, sealed)) + int(_sealed_merges(plain, out))
    return out, {"core_nodes": n_core, "grown_nodes": int(grown), "sealed_nodes": int(n_sealed),
                 "handles_closed": handles, "sealed": sealed}


# the diagonal fixes moved to diagonals.py; re-exported for callers of the closing module
from .diagonals import separate_body_diagonal_outside, separate_diagonal_outside  # noqa: E402, F401
