"""Watertighting: any triangle soup → a solid, closed, edge-manifold, outward-oriented mesh.

Method (chosen by measurement, see ``bench/watertight.py``):

1. Merge vertices, drop degenerate and duplicate faces, and patch small boundary loops
   (holes of at most ``hole_max_edges`` edges whose fan patch has at most
   ``hole_max_area_fraction`` of the area of the component around it). Patches only feed the
   distance field below; they close holes left by missing faces (Thingi10K defects), which a
   distance band alone closes only when they are narrower than a voxel. Holes touching at a
   vertex are split into simple loops first (one fan each), and a three-edge loop (one
   missing triangle) is always patched. Exact copies of a face (double-sided models: most
   ShapeNet fixtures store each face twice, reversed) are counted (``input_duplicate_faces``) and
   dropped; near copies, a zero-thickness double layer on its own vertices, are dropped too
   (``double_layer_faces``): the layer is one sheet, not a closed solid thinner than a voxel
   (:mod:`gem3d_bench.geometry.sheets`, issue #26).
2. Unsigned distance to the triangles on a grid of voxel size ``2 * half_extent / resolution``,
   cropped to the mesh's bounding box, evaluated exactly (point–triangle) only in a narrow band
   of ``offset + 1`` voxels around the surface (numba kernel, one pass over the triangles; per
   triangle only the grid columns along its dominant normal axis that the band can reach). The
   same pass marks the grid edges that cross a triangle.
3. Flood fill from the grid border through nodes farther than ``offset`` (at half a voxel: no 6-connected path of free nodes can cross a surface between grid points)
   and through edges that cross no triangle. Everything the fill does not reach is solid:
   closed parts become their volume, thin sheets become solids ``2 * offset`` thick, internal
   faces vanish, real handles stay open (down to about two voxels wide at the default offset).
   Open inputs (cracks between the patches of a shell) get a topological closing
   (:mod:`gem3d_bench.geometry.closing`, ``close_voxels``): tunnels that a fill through nodes
   farther than ``close_voxels`` from the surface cannot pass are sealed by one-node membranes,
   everywhere else the outside is the plain fill; closed inputs have no cracks, their tunnels are
   real holes and are kept. ``info["handles_closed"]`` counts the sealed tunnels. Before the
   distance field, cracks between different patches narrower than the closing width get thin
   bridge triangles (``info["gap_bridges"]``): where several such cracks meet, the hole between the
   patch corners is wider than the closing's core radius, and without them the outside passed there
   (spurious handles, or a fragmented shell falling apart; issue #26).
4. Marching cubes (scikit-image, Lewiner) of the field "distance - offset" (negative on the
   solid side), so the surface is the outer boundary of the offset solid: closed and
   manifold, at most ``offset`` away from closed inputs. Before it, positive values are lowered
   where the asymptotic decider would join two outside nodes across a face diagonal or a cube's
   body diagonal (``separate_diagonals``): marching cubes then sees the outside 6-connected, as
   the fill does. Without this, one-node-thick sheets of shells come out with pin-hole tunnels
   wherever the decider joins the two sides (hundreds on a ShapeNet car, measured in
   ``bench/watertight.py``).
5. Drop specks (components with a bounding-box diagonal below ``speck_voxels`` voxels), orient
   outward (positive volume) and, above ``max_faces``, decimate with a numba quadric edge
   collapse that keeps the topology (link condition), closedness and orientation (normal test);
   it is 5-10x faster than pymeshlab's filter on these meshes (``bench/watertight.py``).

The offset is chosen per shape (``offset_voxels="auto"``): a quarter voxel when the cleaned and
patched input is closed (inside/outside well defined; keeps handles down to about one voxel),
half a voxel otherwise (open shells would get spurious handles at thinner offsets). See
:func:`make_watertight`.
"""
from __future__ import annotations

import time
import warnings

import numba as nb
import numpy as np

from .closing import close_outside
from .diagonals import (BODY_RATIO, DIAGONAL_RATIO, _runs_hold, cells_mask, row_transitions,
                        separate_body_diagonal_outside, separate_diagonal_outside, sign_class, sign_runs)
from .decimate import decimate  # noqa: F401  (re-exported: the kernel's decimation step)
from .sheets import _hole_patches, _no_odd_interior_edges, _simple_loops, coincident_copies, gap_bridges  # noqa: F401
from .topology import drop_degenerate_faces, drop_small_components, merge_vertices, unique_faces

DEFAULT_RESOLUTION = 256
AUTO_CLOSED_OFFSET = 0.25  # offset (voxels) of "auto" when the patched input is closed ...
AUTO_OPEN_OFFSET = 0.5  # ... and when it is not (see make_watertight)
DEFAULT_CLOSE_VOXELS = 1.25  # seal tunnels narrower than about twice this (geometry/closing.py)
DOUBLE_LAYER_VOXELS = 0.05  # faces within this of an earlier face, vertex by vertex, are one sheet (sheets.py)


from .distance import band_distance, points_mesh_distance  # noqa: F401  (points_mesh_distance re-exported)


# ---------------------------------------------------------------------------------------------
# preprocessing: clean faces (the hole patches, double layers and gap bridges: geometry/sheets.py)
# ---------------------------------------------------------------------------------------------
def _clean(vertices: np.ndarray, faces: np.ndarray, info: dict | None = None, layer_tol: float = 0.0):
    """Merged vertices, faces without degenerate ones, exact copies (info: ``input_duplicate_faces``) and,
    with layer_tol > 0, near copies within layer_tol (``double_layer_faces``; geometry/sheets.py)."""
    v, f = merge_vertices(vertices, faces)
    f = drop_degenerate_faces(f)
    u = unique_faces(f)
    if info is not None:
        info["input_duplicate_faces"] = len(f) - len(u)
    if layer_tol > 0:
        keep = coincident_copies(v, u, layer_tol)
        u = u[keep]
        if info is not None:
            info["double_layer_faces"] = int((~keep).sum())
    return v, u


# ---------------------------------------------------------------------------------------------
# field → surface
# ---------------------------------------------------------------------------------------------
@nb.njit(cache=True, inline="always")
def _open_between(blocked, use_blocked, x, y, stride, bit):
    """Grid edge between flat nodes x and y = x ± stride crosses no triangle (blocked: bit of the lower end)."""
    return not use_blocked or (blocked[min(x, y)] >> bit) & 1 == 0


@nb.njit(cache=True)
def _fill_runs(free, blocked, use_blocked):
    """Nodes reachable from the grid border through free nodes (and, with use_blocked, edges that cross
    no triangle), by runs: maximal stretches of connected free nodes along k.

    free : (n0, n1, n2) bool ; blocked : (n0, n1, n2) uint8 (bit d: the edge to the +d neighbour
    crosses), read only with use_blocked; both C-contiguous. Returns (n0, n1, n2) bool. A depth-first
    search over the runs (two runs of neighbouring rows are joined where they overlap through an open
    edge) touches each node a few times in memory order, where a search over nodes jumps through the
    grid (~3x faster than scipy's labelling on the fixtures' grids).
    """
    n0, n1, n2 = free.shape
    ff = free.reshape(-1)
    bf = blocked.reshape(-1)
    R = n0 * n1
    start = np.zeros(R + 1, np.int64)  # runs of row r: start[r] .. start[r + 1] - 1
    for sweep in range(2):
        if sweep == 1:
            for r in range(R):
                start[r + 1] += start[r]
            rs = np.empty(start[R], np.int64)
            re = np.empty(start[R], np.int64)
            row = np.empty(start[R], np.int64)
        for r in range(R):
            base = r * n2
            m = start[r] if sweep else 0
            prev = False
            for k in range(n2):
                cur = ff[base + k]
                if cur and prev and not _open_between(bf, use_blocked, base + k - 1, base + k, 1, 2):
                    prev = False  # a crossed edge ends the run
                    if sweep:
                        re[m] = k - 1
                    m += 1
                if cur and not prev and sweep:
                    rs[m], row[m] = k, r
                if prev and not cur:
                    if sweep:
                        re[m] = k - 1
                    m += 1
                prev = cur
            if prev:
                if sweep:
                    re[m] = n2 - 1
                m += 1
            if not sweep:
                start[r + 1] = m
    seen = np.zeros(start[R], np.bool_)
    stack = np.empty(start[R], np.int64)  # each run is pushed once
    top = 0
    for r in range(R):
        i, j = r // n1, r % n1
        edge = i == 0 or j == 0 or i == n0 - 1 or j == n1 - 1
        for q in range(start[r], start[r + 1]):
            if edge or rs[q] == 0 or re[q] == n2 - 1:
                seen[q] = True
                stack[top] = q
                top += 1
    while top > 0:
        top -= 1
        q = stack[top]
        r = row[q]
        i, j = r // n1, r % n1
        a, b = rs[q], re[q]
        for d in range(4):
            if d == 0:
                ok, nb_, bit = i > 0, r - n1, 0
            elif d == 1:
                ok, nb_, bit = i < n0 - 1, r + n1, 0
            elif d == 2:
                ok, nb_, bit = j > 0, r - 1, 1
            else:
                ok, nb_, bit = j < n1 - 1, r + 1, 1
            if not ok:
                continue
            stride = (nb_ - r) * n2
            for p in range(start[nb_], start[nb_ + 1]):
                if re[p] < a:
                    continue
                if rs[p] > b:
                    break
                if seen[p]:
                    continue
                joined = not use_blocked
                for k in range(max(a, rs[p]), min(b, re[p]) + 1):
                    if joined:
                        break
                    x = r * n2 + k
                    joined = _open_between(bf, use_blocked, x, x + stride, stride, bit)
                if joined:
                    seen[p] = True
                    stack[top] = p
                    top += 1
    out = np.zeros(free.shape, np.bool_)
    of = out.reshape(-1)
    for q in range(start[R]):
        if seen[q]:
            base = row[q] * n2
            of[base + rs[q]:base + re[q] + 1] = True
    return out


def _outside_label(free: np.ndarray) -> np.ndarray:
    """Nodes of ``free`` (bool grid) 6-connected to the grid border (the set scipy's labelling of
    ``free`` gave, ``bench/baseline_flood.py``; here by runs, :func:`_fill_runs`)."""
    return _fill_runs(np.ascontiguousarray(free, dtype=bool), np.zeros((1, 1, 1), np.uint8), False)


def _flood_outside(free: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """Nodes reachable from the grid border through free nodes and edges that cross no triangle.

    free : (n0, n1, n2) bool ; blocked : (n0, n1, n2) uint8 (bit k: edge to the +k neighbour crosses)
    Returns (n0, n1, n2) bool (the set of the node-by-node search in ``bench/baseline_flood.py``).
    """
    return _fill_runs(np.ascontiguousarray(free, dtype=bool), np.ascontiguousarray(blocked, dtype=np.uint8), True)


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


@nb.njit(cache=True)
def _has_degenerate(verts, faces):
    """verts (V, 3) float32, faces (F, 3) int → whether a face has two vertices at the same point."""
    for t in range(faces.shape[0]):
        for a, b in ((0, 1), (0, 2), (1, 2)):
            p, q = faces[t, a], faces[t, b]
            if verts[p, 0] == verts[q, 0] and verts[p, 1] == verts[q, 1] and verts[p, 2] == verts[q, 2]:
                return True
    return False


def _marching_cubes(phi: np.ndarray, mask: np.ndarray | None = None):
    """Level 0 of phi (positive outside); returns vertices in grid units (M, 3) float64, faces (K, 3) int64.

    scikit-image's Lewiner, without degenerate faces. mask : optional (n0, n1, n2) bool, as
    diagonals.cells_mask gives it (same output, without the one-sign cells: ~2x faster on the
    fixtures). The degenerate-face removal pass costs ~0.1 s per million faces and changes nothing
    when no face has two vertices at one point, so it runs (through the same call) only when one has.
    """
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(phi, level=0.0, allow_degenerate=True, mask=mask)
    if _has_degenerate(np.ascontiguousarray(verts), np.ascontiguousarray(faces)):
        verts, faces, _, _ = marching_cubes(phi, level=0.0, allow_degenerate=False, mask=mask)
    return verts.astype(np.float64), faces.astype(np.int64)


@nb.njit(cache=True)
def _phi_field(udf, outside, zone, sealed, eps, use_zone, use_sealed):
    """The field marching cubes contours (make_watertight, step 4) and its sign runs, in one pass.

    udf : (n0, n1, n2) float32 ; outside, zone, sealed : (n0, n1, n2) bool (zone / sealed read only
    when use_zone / use_sealed), all C-contiguous ; eps : float32 offset. phi = udf - eps outside
    (udf - 0.5 in the sheet zone); on the solid side -udf - eps where udf >= eps, else udf - eps (or
    udf - 0.5 in the zone), capped at -1e-3, and at -0.5 on sealed nodes (the numpy passes of
    ``bench/baseline_flood.py``, node by node). Returns phi (n0, n1, n2) float32 and what
    diagonals._count_runs returns for it.
    """
    n0, n1, n2 = udf.shape
    uf, of, zf, sf = udf.reshape(-1), outside.reshape(-1), zone.reshape(-1), sealed.reshape(-1)
    phi = np.empty(udf.shape, np.float32)
    pf = phi.reshape(-1)
    c0 = np.empty(n0 * n1, np.int8)
    start = np.zeros(n0 * n1 + 1, np.int64)
    half, cap, seal = np.float32(0.5), np.float32(-1e-3), np.float32(-0.5)
    vmax, mneg, zero = np.float32(-np.inf), np.float32(np.inf), False
    n = 0
    for r in range(n0 * n1):
        base = r * n2
        prev = -1
        for k in range(n2):
            x = base + k
            u = uf[x]
            p = u - half if use_zone and zf[x] else u - eps
            if not of[x]:
                if u >= eps:
                    p = -u - eps
                p = min(p, cap)
            if use_sealed and sf[x]:
                p = min(p, seal)
            pf[x] = p
            c = sign_class(p)
            vmax = max(vmax, p)
            if c == 1:
                mneg = min(mneg, -p)
            elif c == 2:
                zero = True
            if k == 0:
                c0[r] = c
            elif c != prev:
                n += 1
            prev = c
        start[r + 1] = n
    return phi, c0, start, float(vmax), float(mneg), zero


@nb.njit(cache=True)
def _volume6(v, f):
    """6 x signed volume of the mesh v (V, 3) float64, f (F, 3) int64, and a bound on its terms' magnitudes."""
    s = 0.0
    bound = 0.0
    for t in range(f.shape[0]):
        a, b, c = v[f[t, 0]], v[f[t, 1]], v[f[t, 2]]
        x = b[1] * c[2] - b[2] * c[1]
        y = b[2] * c[0] - b[0] * c[2]
        z = b[0] * c[1] - b[1] * c[0]
        s += a[0] * x + a[1] * y + a[2] * z
        bound += (abs(a[0]) * (abs(b[1] * c[2]) + abs(b[2] * c[1])) + abs(a[1]) * (abs(b[2] * c[0]) + abs(b[0] * c[2]))
                  + abs(a[2]) * (abs(b[0] * c[1]) + abs(b[1] * c[0])))
    return s, bound


def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Signed volume of a closed mesh v (V, 3) float64, f (F, 3) int64 (positive: outward orientation).

    One numba pass (numpy's gather, cross product and einsum cost ~0.2 s per million faces; trimesh's
    ``volume``, the full mass properties, ~0.08 s per 200k faces). Where the sum is within a generous
    rounding bound of 0, numpy's formula (the previous one, ``bench/baseline_flood.py``) decides, so the
    sign is always that formula's; elsewhere the value agrees with it to rounding (float64 sums).
    """
    s, bound = _volume6(np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64))
    if abs(s) > 1e-6 * bound:
        return s / 6.0
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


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
                    offset_voxels: float | str = "auto", hole_max_edges: int = 16, hole_max_area_fraction: float = 0.1,
                    max_faces: int | None = 200_000, speck_voxels: float = 2.0, max_grid_nodes: int = 80_000_000,
                    close_voxels: float = DEFAULT_CLOSE_VOXELS, separate_diagonals: bool = True,
                    double_layers: bool = True, bridge_gaps: bool = True):
    """Solid watertight version of a mesh (see the module docstring for the method).

    mesh : trimesh.Trimesh (or anything with ``vertices`` (V, 3) and ``faces`` (F, 3) int)
    resolution : grid cells across the frame's cube side (voxel = 2 * half_extent / resolution)
    half_extent : half side of the frame's cube (0.5 for [-0.5, 0.5]^3, 1.0 for [-1, 1]^3); only
        fixes the voxel size and grid alignment, the grid itself is cropped to the mesh
    offset_voxels : surface offset in voxels, in [0.1, 2], or ``"auto"`` (default): 0.25 when the
        cleaned and patched input is closed (no boundary edge left, every edge used by an even
        number of faces), 0.5 otherwise. At 0.5 and above every grid edge that crosses the
        surface has an end inside the band, so the result is the plain flood fill of the band.
        Below 0.5 the fill is also stopped by the grid edges that cross a triangle: closed parts
        keep holes down to about one voxel wide (two at 0.5), sheets (both sides outside) keep a
        half-voxel band; but open shells (a hole too big to patch) can get spurious handles
        where the surface passes between grid nodes, hence the per-shape choice (measured in
        bench/watertight.py). ``info["offset_voxels"]`` says which offset was used.
    hole_max_edges / hole_max_area_fraction : which boundary loops get patched (0 edges = none)
    max_faces : decimate above this many faces (None = never)
    speck_voxels : drop output components whose bounding-box diagonal is below this many voxels
    close_voxels : open inputs only: seal the tunnels that a fill through nodes farther than this
        many voxels from the surface cannot pass (cracks and holes narrower than about twice this;
        0 = off). Real handles of open shells narrower than that are sealed too; the default 1.25 keeps
        the slats of ShapeNet benches (gaps of about 3 voxels) and seals the cracks of tubs and chairs
    separate_diagonals : make marching cubes see the outside 6-connected (module docstring, step 4);
        False gives scikit-image's own decisions
    double_layers : drop faces within ``DOUBLE_LAYER_VOXELS`` of an earlier face, vertex by vertex (a
        zero-thickness double layer is one sheet; exact copies are always dropped); counted in
        ``info["double_layer_faces"]``, exact copies in ``info["input_duplicate_faces"]``
    bridge_gaps : when the closing runs, span the cracks between different patches narrower than
        ``2 * close_voxels`` voxels with thin triangles (distance field only; ``info["gap_bridges"]``
        triangles): junctions of such cracks are then sealed too (geometry/sheets.py, issue #26).
        False for both gives the kernel before issue #26

    Returns (trimesh.Trimesh with float64 vertices / int64 faces, info dict with timings in
    seconds and counts). Raises ValueError for invalid input or an empty result.
    """
    import trimesh

    if int(resolution) < 8:
        raise ValueError(f"resolution must be >= 8, got {resolution}")
    auto = isinstance(offset_voxels, str)
    if auto and offset_voxels != "auto":
        raise ValueError(f"offset_voxels must be 'auto' or a number in [0.1, 2], got {offset_voxels!r}")
    if not auto and not 0.1 <= offset_voxels <= 2.0:
        raise ValueError(f"offset_voxels must be in [0.1, 2], got {offset_voxels}")
    if not half_extent > 0:
        raise ValueError(f"half_extent must be > 0, got {half_extent}")
    if not 0 <= close_voxels <= 8:
        raise ValueError(f"close_voxels must be in [0, 8] (0 = no closing), got {close_voxels}")
    if max_faces is not None and max_faces < 4:
        raise ValueError(f"max_faces must be >= 4 or None, got {max_faces}")
    v_in, f_in = _validate(mesh)
    info: dict = {}
    t0 = time.perf_counter()
    h = 2.0 * half_extent / int(resolution)
    v, f = _clean(v_in, f_in, info, DOUBLE_LAYER_VOXELS * h if double_layers else 0.0)
    info.setdefault("double_layer_faces", 0)
    if len(f) == 0:
        raise ValueError("mesh has no non-degenerate faces")
    patch, n_patched, n_holes = _hole_patches(v, f, hole_max_edges, hole_max_area_fraction)
    info["holes_patched"] = n_patched
    info["holes_left_open"] = n_holes - n_patched
    info["input_closed"] = n_holes == n_patched and _no_odd_interior_edges(f)
    if auto:
        offset_voxels = AUTO_CLOSED_OFFSET if info["input_closed"] else AUTO_OPEN_OFFSET
    info["offset_voxels"] = float(offset_voxels)
    eps = offset_voxels  # grid units from here on
    # a closed input has no cracks (inside and outside are defined): its tunnels are real holes
    closing = close_voxels > eps and not info["input_closed"]
    # exact distances where a level crossing can involve the voxel, and as far as the closing's core
    radius = max(eps + 1.0, float(close_voxels) if closing else 0.0) + 1e-3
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
    info["gap_bridges"] = 0
    if closing and bridge_gaps:
        bridges, _ = gap_bridges(v, f, 2.0 * float(close_voxels) * h, h)
        info["gap_bridges"] = len(bridges)
        if len(bridges):
            tris = np.concatenate([tris, bridges])
    tris_grid = (tris - origin) / h
    info["seconds_prepare"] = time.perf_counter() - t0

    t = time.perf_counter()
    # at offsets >= 0.5 voxel every crossed edge has an end in the band: the edge marks change nothing
    thin = eps < 0.5
    udf, blocked = band_distance(tris_grid, shape, radius, return_blocked=True) if thin else (
        band_distance(tris_grid, shape, radius), None)
    info["seconds_distance"] = time.perf_counter() - t

    t = time.perf_counter()
    info["sheet_nodes"] = 0
    info["handles_closed"] = info["sealed_nodes"] = 0
    sealed = None
    flood = (lambda m: _flood_outside(m, blocked)) if thin else _outside_label
    if closing:
        outside, cinfo = close_outside(udf > eps, udf, close_voxels, blocked=blocked if thin else None, flood=flood)
        sealed = cinfo["sealed"]
        info["handles_closed"], info["sealed_nodes"] = cinfo["handles_closed"], cinfo["sealed_nodes"]
    else:
        outside = flood(udf > eps)
    if thin:
        sheet, zone = _sheet_nodes(outside, udf, blocked)
        outside &= ~sheet
        info["sheet_nodes"] = int(sheet.sum())
    # phi > 0 exactly on the outside; the solid side is < 0 (never exactly 0: no vertices on nodes).
    # Around sheets the offset is half a voxel: a closed layer of solid nodes on both sides. Solid
    # nodes farther than the offset are enclosed by the surface: their signed distance is -udf, so
    # "distance - offset" is -udf - eps (clamping them to ~0 instead pulled the surface up to one
    # voxel inward on thin closed parts); nodes within the offset keep udf - eps. Membranes: half a
    # voxel inside, so the caps over sealed tunnels are plain.
    dummy = np.zeros((1, 1, 1), bool)
    phi, c0, start, vmax, mneg, zero = _phi_field(udf, np.ascontiguousarray(outside), zone if thin else dummy,
                                                  sealed if sealed is not None else dummy, np.float32(eps), thin,
                                                  sealed is not None)
    runs = ((c0, start) + row_transitions(phi, start), vmax, 0.0 if zero else mneg)
    if separate_diagonals:  # both visit only the cells with corners of both signs (runs)
        info["diagonal_fixes"] = separate_diagonal_outside(phi, runs=runs)
        info["body_fixes"] = separate_body_diagonal_outside(phi, runs=runs)
        if not _runs_hold(runs[1], runs[2], DIAGONAL_RATIO, BODY_RATIO):  # a fix may have zeroed a value (never at these offsets)
            runs = sign_runs(phi)
    mc_mask = cells_mask(*runs[0], phi.shape)  # the cells marching cubes must visit
    info["seconds_flood"] = time.perf_counter() - t
    info["grid_shape"] = shape

    t = time.perf_counter()
    mv, mf = _marching_cubes(phi, mc_mask)
    if len(mf) == 0:
        raise ValueError("marching cubes found no surface (mesh smaller than a voxel?)")
    mv = mv * h + origin
    mv, mf, n_specks = drop_small_components(mv, mf, speck_voxels * h)
    info["specks_dropped"] = n_specks
    if signed_volume(mv, mf) < 0:
        mf = mf[:, ::-1].copy()
    info["seconds_marching_cubes"] = time.perf_counter() - t
    info["faces_marching_cubes"] = int(len(mf))

    t = time.perf_counter()
    info["decimation"] = "none"
    if max_faces is not None and len(mf) > max_faces:
        mv, mf, info["decimation"] = decimate(mv, mf, max_faces)
    info["seconds_decimate"] = time.perf_counter() - t
    info["seconds_total"] = time.perf_counter() - t0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = trimesh.Trimesh(mv, mf, process=False, validate=False)
    return out, info
