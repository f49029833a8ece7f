"""Marching cubes' view of the outside (make_watertight, step 4): per-row sign runs of the field, the
fixes that keep marching cubes from joining outside nodes across face and body diagonals, and the
mask of the cells marching cubes has to visit.

The field phi is positive outside and negative on the solid side. Along each grid row (fixed i, j)
its sign class (> 0, < 0, other) changes only where the row crosses the surface: ``sign_runs``
records those transitions (the watertight field's assembly counts them as it writes phi), and
``mixed_cells`` turns the transitions of a group of neighbouring rows into the cells whose corners
are not all of one class. Only those cells can need a fix or hold a piece of the surface; the fixes
keep every sign, so visiting them in scan order gives the full scan's result (kept verbatim in
``bench/baseline_flood.py``).
"""
from __future__ import annotations

import numba as nb
import numpy as np

# how far the fixes lower positive values (the defaults of the two passes; make_watertight uses them)
DIAGONAL_RATIO = 0.25  # face diagonals: a·c lowered to this times b·d
BODY_RATIO = 0.1  # body diagonals: positive corners lowered to this times the smallest negative magnitude


@nb.njit(cache=True, inline="always")
def sign_class(v):
    """0 for v > 0, 1 for v < 0, 2 for 0 or NaN."""
    return 0 if v > 0 else (1 if v < 0 else 2)


@nb.njit(cache=True)
def row_transitions(phi, start):
    """Fill the transitions of sign_runs: start (R + 1,) int64 already holds the prefix sums of the
    per-row counts. Returns pos (T,) int64, cls (T,) int8. (A second pass: growing the arrays inside
    the scan made numba count references at every node, 20x slower.)"""
    n0, n1, n2 = phi.shape
    pf = phi.reshape(-1)
    tpos = np.empty(start[n0 * n1], np.int64)
    tcls = np.empty(start[n0 * n1], np.int8)
    for r in range(n0 * n1):
        base = r * n2
        n = start[r]
        prev = sign_class(pf[base])
        for k in range(1, n2):
            c = sign_class(pf[base + k])
            if c != prev:
                tpos[n] = k - 1
                tcls[n] = c
                n += 1
                prev = c
    return tpos, tcls


@nb.njit(cache=True)
def _count_runs(phi):
    """Per-row class at k = 0, prefix sums of the transition counts, max value, min |negative|, any 0/NaN."""
    n0, n1, n2 = phi.shape
    pf = phi.reshape(-1)
    c0 = np.empty(n0 * n1, np.int8)
    start = np.zeros(n0 * n1 + 1, np.int64)
    vmax, mneg, zero = np.float32(-np.inf), np.float32(np.inf), False
    n = 0
    for r in range(n0 * n1):
        base = r * n2
        prev = sign_class(pf[base])
        c0[r] = prev
        for k in range(n2):
            v = pf[base + k]
            c = sign_class(v)
            vmax = max(vmax, v)
            if c == 1:
                mneg = min(mneg, -v)
            elif c == 2:
                zero = True
            if c != prev:
                n += 1
                prev = c
        start[r + 1] = n
    return c0, start, float(vmax), float(mneg), zero


def sign_runs(phi: np.ndarray):
    """Where the sign class (sign_class) changes along each grid row, and the value extremes.

    phi : (n0, n1, n2) float32 → ((c0 (R,) int8 class at k = 0 of row r = i * n1 + j, start (R + 1,)
    int64, pos (T,) int64, cls (T,) int8: row r's transitions start[r] .. start[r + 1] - 1, each at a
    k whose class differs from k + 1's, which is cls), the largest value, the smallest magnitude of
    the negative values (inf when there are none, 0 when a value is 0 or NaN)). The diagonal fixes
    below visit only the cells that are not of one class; the watertight field's assembly counts
    the same as it goes.
    """
    phi = np.ascontiguousarray(phi, dtype=np.float32)
    c0, start, vmax, mneg, zero = _count_runs(phi)
    tpos, tcls = row_transitions(phi, start)
    return (c0, start, tpos, tcls), vmax, (0.0 if zero else mneg)


@nb.njit(cache=True, inline="always")
def mixed_cells(rows, nrows, dk, kmax, c0, start, tpos, tcls, ks, ptr, cls):
    """Cells k = 0..kmax (nodes k..k + dk) of a group of rows whose nodes are not all of one class.

    rows : (4,) int64, the first nrows used ; writes the cells' k into ks (n2,) in increasing order and
    returns their count; ptr, cls : (4,) work arrays. Jumps over the stretches where every row keeps
    one class and all rows share it.
    """
    for q in range(nrows):
        ptr[q] = start[rows[q]]
        cls[q] = c0[rows[q]]
    m = 0
    k = 0
    while k <= kmax:
        nxt = 1 << 60  # the next transition at or after k in any row
        same = True
        for q in range(nrows):
            end = start[rows[q] + 1]
            while ptr[q] < end and tpos[ptr[q]] < k:
                cls[q] = tcls[ptr[q]]
                ptr[q] += 1
            if ptr[q] < end:
                nxt = min(nxt, tpos[ptr[q]])
            if cls[q] != cls[0]:
                same = False
        if same:
            k2 = nxt if dk == 1 else nxt + 1  # the first cell whose nodes are not all of the one class
            if k2 > k:
                k = k2
                continue
        ks[m] = k
        m += 1
        k += 1
    return m


@nb.njit(cache=True, inline="always")
def _common_transitions(r1, r2, start, tpos, ks):
    """Positions k where both rows r1 and r2 have a transition (sign_runs), increasing, into ks; returns the count."""
    a, a_end = start[r1], start[r1 + 1]
    b, b_end = start[r2], start[r2 + 1]
    m = 0
    while a < a_end and b < b_end:
        if tpos[a] < tpos[b]:
            a += 1
        elif tpos[b] < tpos[a]:
            b += 1
        else:
            ks[m] = tpos[a]
            m += 1
            a += 1
            b += 1
    return m


@nb.njit(cache=True)
def _diagonal_kernel(phi, ratio, c0, start, tpos, tcls, full):
    n0, n1, n2 = phi.shape
    changed = 0
    rows = np.zeros(4, np.int64)
    ks = np.empty(n2, np.int64)
    ptr = np.empty(4, np.int64)
    cls = np.empty(4, np.int8)
    for ax in range(3):
        for i in range(n0 - (ax != 0)):
            for j in range(n1 - (ax != 1)):
                kmax = n2 - 1 - (ax != 2)
                if full:
                    m = kmax + 1
                    for k in range(m):
                        ks[k] = k
                else:
                    # the faces that can alternate: along k (ax 0, 1) both rows change class between k
                    # and k + 1; across rows (ax 2) rows (i, j) and (i + 1, j) differ at k
                    r = i * n1 + j
                    if ax != 2:
                        m = _common_transitions(r, r + 1 if ax == 0 else r + n1, start, tpos, ks)
                    else:
                        rows[0], rows[1] = r, r + n1
                        m = mixed_cells(rows, 2, 0, kmax, c0, start, tpos, tcls, ks, ptr, cls)
                for q in range(m):
                    k = ks[q]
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
def _body_kernel(phi, ratio, c0, start, tpos, tcls, full):
    n0, n1, n2 = phi.shape
    changed = 0
    pos = np.zeros(8, np.bool_)
    lab = np.empty(8, np.int64)
    rows = np.zeros(4, np.int64)
    ks = np.empty(n2, np.int64)
    ptr = np.empty(4, np.int64)
    cls = np.empty(4, np.int8)
    for i in range(n0 - 1):
        for j in range(n1 - 1):
            if full:
                m = n2 - 1
                for k in range(m):
                    ks[k] = k
            else:  # a cube needs corners of two classes
                r = i * n1 + j
                rows[0], rows[1], rows[2], rows[3] = r, r + 1, r + n1, r + n1 + 1
                m = mixed_cells(rows, 4, 1, n2 - 2, c0, start, tpos, tcls, ks, ptr, cls)
            for q in range(m):
                k = ks[q]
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


def _runs_hold(vmax: float, mneg: float, ratio_diag: float, ratio_body: float) -> bool:
    """Whether no lowered value can round to <= 0 (then the signs, hence the runs, never change).

    The smallest value the fixes write is float32(ratio · mneg² / vmax) (face diagonals; the product
    of two negatives is formed in float32) or float32(ratio · mneg) (cubes); the watertight field's
    solid side is <= -1e-3 and its outside below a few voxels, far from underflow.
    """
    if mneg == np.inf or vmax <= 0:
        return True  # one sign only: nothing to fix anywhere
    sq = np.float32(mneg) * np.float32(mneg)
    return bool(np.float32(ratio_diag * float(sq) / vmax) > 0 and np.float32(ratio_body * mneg) > 0)


def separate_diagonal_outside(phi: np.ndarray, ratio: float = DIAGONAL_RATIO, runs=None) -> int:
    """Lower positive values so that marching cubes never joins outside nodes across a face diagonal.

    phi : (n0, n1, n2) float32, positive outside, negative solid; modified in place. On a face whose
    corners alternate in sign (outside a, c on one diagonal, solid b, d on the other) the
    asymptotic decider of marching cubes joins a and c when ``a·c > b·d``; there the larger of a, c
    is scaled so that ``a·c = ratio·b·d``. Lowering positive values only shrinks the outside region
    of the interpolant, so no other face starts joining outside nodes. The outside is then
    6-connected for marching cubes too, as it is for the flood fill and the closing. Returns the
    number of values changed.

    Faces are visited in the order of a scan of the whole grid, but only those whose corners can
    alternate (from ``runs``: :func:`sign_runs`' triple, computed here when None): the fixes keep
    every sign, so a skipped face could never qualify and the result is the full scan's
    (``bench/baseline_flood.py``; where a lowered value could round to 0, every face is visited).
    """
    (c0, start, tpos, tcls), vmax, mneg = sign_runs(phi) if runs is None else runs
    return int(_diagonal_kernel(phi, ratio, c0, start, tpos, tcls, not _runs_hold(vmax, mneg, ratio, BODY_RATIO)))


def separate_body_diagonal_outside(phi: np.ndarray, ratio: float = BODY_RATIO, runs=None) -> int:
    """Lower positive values in cubes where two outside corners are opposite ends of a body diagonal
    and not joined along the cube's edges: marching cubes' interior test could join them by a tube.

    phi : (n0, n1, n2) float32, modified in place; every positive corner of such a cube is lowered to
    at most ``ratio`` times the smallest magnitude of its negative corners, which keeps the outside
    part of the trilinear interpolant within the corners' neighbourhoods. Returns the cube count.
    Cubes are visited in scan order, only those with corners of two sign classes (``runs``, as in
    :func:`separate_diagonal_outside`).
    """
    (c0, start, tpos, tcls), vmax, mneg = sign_runs(phi) if runs is None else runs
    return int(_body_kernel(phi, ratio, c0, start, tpos, tcls, not _runs_hold(vmax, mneg, DIAGONAL_RATIO, ratio)))


@nb.njit(cache=True)
def cells_mask(c0, start, tpos, tcls, shape):
    """(n0, n1, n2) bool: True at the far corner (i + 1, j + 1, k + 1) of every cell (i, j, k) whose
    corners are not all of one sign class (sign_runs' arrays for a field of that shape).

    scikit-image's marching cubes visits a cell exactly when its mask is True at that corner; every
    other cell has one class, i.e. case 0, and adds nothing (no vertex, no face): with this mask its
    output is the one without a mask.
    """
    n0, n1, n2 = shape
    mask = np.zeros((n0, n1, n2), np.bool_)
    rows = np.zeros(4, np.int64)
    ks = np.empty(n2, np.int64)
    ptr = np.empty(4, np.int64)
    cls = np.empty(4, np.int8)
    for i in range(n0 - 1):
        for j in range(n1 - 1):
            r = i * n1 + j
            rows[0], rows[1], rows[2], rows[3] = r, r + 1, r + n1, r + n1 + 1
            m = mixed_cells(rows, 4, 1, n2 - 2, c0, start, tpos, tcls, ks, ptr, cls)
            for q in range(m):
                mask[i + 1, j + 1, ks[q] + 1] = True
    return mask
