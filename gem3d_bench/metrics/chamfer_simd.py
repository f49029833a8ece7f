"""Register-blocked float32 leaf blocks for the Chamfer matrices (issue #24).

:func:`nn_pair32_simd` is :func:`.chamfer_ordered.nn_pair32_ordered` (the same leaves, the same visiting order and
pruning) with the steps that run per candidate leaf written as explicit LLVM vector code (numba ``@intrinsic``:
portable LLVM IR, lowered to whatever vector width the host has: 16-lane halves are one AVX-512 register or two AVX2
ones, so there is no capability check):

* the leaf block, for a query leaf of exactly ``SIMD_LEAF`` points: the query coordinates and the current
  distances stay in vector registers while the reference points stream past as broadcasts, so a block loads and
  stores the distances once instead of once per pass over the query points. numba's loop form
  (:func:`.chamfer_ordered._leaf_block2`) goes through memory every pass (it cannot prove that the arrays do not
  alias), and that store-to-load chain and the per-pass set-up were about half of a block's time: a trivial body in
  the same loop form cost 106 of its 242 ns (one thread, 32 x 32 points);
* the point-to-box test as one vector pass per half and a mask (instead of an int64 count), which also says which
  half of the query leaf can improve: the block updates only those halves. :func:`split_halves` orders each full
  leaf's points along its widest axis first, so a half is one side of a median split (for 2048-point shape samples
  half of the candidate blocks then need one half only);
* the candidate leaves gathered and ranked without data-dependent branches (:func:`_candidates_ranked`: the same
  leaves in the same order as :func:`.chamfer_ordered._candidates`).

Query leaves of other sizes (the odd leaves of clouds whose size is not ``SIMD_LEAF`` times a power of two) take the
loop-form code of :mod:`.chamfer_ordered`. With ``fused=False`` every distance is the scalar kernels' formula
(``(x - y)`` per axis, ``ex*ex + ey*ey + ez*ez`` in that order, no fast-math), the minimum is exact and the box
test and worst distance round as before, so the per-point distances are :func:`.chamfer_f32.nn_pair32`'s bit for
bit. ``fused=True`` (the default of ``pairwise_chamfer(precision="float32")``) computes ``fma(ez, ez, fma(ey, ey,
ex*ex))`` (``llvm.fmuladd``: fused where the target has FMA): the float32 squared distance of the same pair with
fewer roundings, within ``FUSED_ULPS`` units in the last place of the plain one per point. The Chamfer sums of the
float32 matrices then differ from the previous kernel's by ~1e-9 relative (within ``chamfer_f32.F32_RTOL`` of the
float64 kernel as before). tests/test_metrics_chamfer_simd.py checks both against the previous kernels and the brute
force. The ``|r|^2 - 2 q.r`` expansion (3 FMAs a distance) was measured and not kept: its minimum is approximate,
and keeping the index of the minimum (to recompute the exact distance) cost more than the expansion saved
(docs/SCALING.md).
"""
from __future__ import annotations

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from .chamfer import CloudIndex, _argmin4
from .chamfer_f32 import F32_LEAF_SIZE, _max4_32
from .chamfer_ordered import _bounds, _leaf_block2

SIMD_LEAF = F32_LEAF_SIZE  # query leaves of exactly this many points (32) take the vector path
LANES = 16  # points per vector half: one AVX-512 register, two AVX2 ones (must divide SIMD_LEAF)
ALL_HALVES = (1 << (SIMD_LEAF // LANES)) - 1
# tested bound of |fused - plain| per point, in float32 units in the last place of the plain distance: both are
# within 3 roundings (2^-24 relative each; every term is >= 0, so nothing cancels) of the exact squared length of
# the same float32 difference, so they differ by at most 6 * 2^-24 * d < 6 ulp(d); the minimum over the points of a
# leaf stays within that of the other formula's minimum (near-ties included)
FUSED_ULPS = 6

_F32 = ir.FloatType()
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
_VEC = ir.VectorType(_F32, LANES)


def _is_points(a) -> bool:
    return isinstance(a, types.Array) and a.ndim == 2 and a.dtype == types.float32 and a.layout == "C"


def _is_values(a) -> bool:
    return isinstance(a, types.Array) and a.ndim == 1 and a.dtype == types.float32 and a.layout == "C"


def _elem(builder, arr, row, col):
    """Pointer to arr[row, col] of a C-contiguous 2-D float32 array (row, col: i64 values)."""
    n1 = builder.extract_value(arr.shape, 1)
    return builder.gep(arr.data, [builder.add(builder.mul(row, n1), col)])


def _vload(builder, ptr):
    return builder.load(builder.bitcast(ptr, _VEC.as_pointer()), align=4)


def _vstore(builder, value, ptr):
    builder.store(value, builder.bitcast(ptr, _VEC.as_pointer()), align=4)


def _splat(builder, scalar):
    v = builder.insert_element(ir.Constant(_VEC, ir.Undefined), scalar, ir.Constant(_I32, 0))
    return builder.shuffle_vector(v, ir.Constant(_VEC, ir.Undefined), ir.Constant(ir.VectorType(_I32, LANES),
                                                                                   [0] * LANES))


def _vmin(builder, a, b):
    """a < b ? a : b lane by lane (numba's min on the values here: no NaN, no -0.0)."""
    return builder.select(builder.fcmp_ordered("<", a, b), a, b)


def _vmax(builder, a, b):
    return builder.select(builder.fcmp_ordered(">", a, b), a, b)


def _hmax(builder, v):
    """The largest lane of v (halving shuffles)."""
    w = LANES
    while w > 1:
        h = w // 2
        lo = builder.shuffle_vector(v, v, ir.Constant(ir.VectorType(_I32, h), list(range(h))))
        hi = builder.shuffle_vector(v, v, ir.Constant(ir.VectorType(_I32, h), list(range(h, w))))
        v = _vmax(builder, hi, lo)
        w = h
    return builder.extract_element(v, ir.Constant(_I32, 0))


def _i64(context, builder, value, ty):
    return context.cast(builder, value, ty, types.int64)


def _squared(builder, e, fused):
    """|e|^2 of three vectors: ``e0*e0 + e1*e1 + e2*e2`` in that order, or with two fused multiply-adds."""
    if not fused:
        sq = [builder.fmul(v, v) for v in e]
        return builder.fadd(builder.fadd(sq[0], sq[1]), sq[2])
    # llvm.fmuladd: fused where the target has an FMA unit (x86-64 since 2013, ARMv8), two roundings elsewhere
    fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VEC, [_VEC, _VEC, _VEC]),
                                         f"llvm.fmuladd.v{LANES}f32")
    return builder.call(fma, [e[2], e[2], builder.call(fma, [e[1], e[1], builder.fmul(e[0], e[0])])])


def _make_block(fused: bool, name: str, doc: str):
    """The vector leaf block intrinsic (see :func:`_block_exact`), with the plain or the fused distance formula."""

    def block(typingctx, xp, a0, yp, b0, b1, od, halves):
        if not (_is_points(xp) and _is_points(yp) and _is_values(od)):
            return None
        sig = types.float32(xp, a0, yp, b0, b1, od, halves)

        def codegen(context, builder, sig, args):
            xa = context.make_array(sig.args[0])(context, builder, args[0])
            ya = context.make_array(sig.args[2])(context, builder, args[2])
            oa = context.make_array(sig.args[5])(context, builder, args[5])
            a0v = _i64(context, builder, args[1], sig.args[1])
            b0v = _i64(context, builder, args[3], sig.args[3])
            n = builder.sub(_i64(context, builder, args[4], sig.args[4]), b0v)
            mask = _i64(context, builder, args[6], sig.args[6])
            rows = [ir.Constant(_I64, r) for r in range(3)]
            worst = None
            for k, h in enumerate(range(0, SIMD_LEAF, LANES)):
                q0 = builder.add(a0v, ir.Constant(_I64, h))
                optr = builder.gep(oa.data, [q0])
                bit = builder.and_(mask, ir.Constant(_I64, 1 << k))
                on = builder.icmp_unsigned("!=", bit, ir.Constant(_I64, 0))
                with builder.if_then(on):
                    qs = [_vload(builder, _elem(builder, xa, r, q0)) for r in rows]
                    acc = cgutils.alloca_once_value(builder, _vload(builder, optr))  # a register after mem2reg
                    with cgutils.for_range(builder, n) as loop:
                        j = builder.add(b0v, loop.index)
                        e = [builder.fsub(qs[r], _splat(builder, builder.load(_elem(builder, ya, rows[r], j))))
                             for r in range(3)]
                        builder.store(_vmin(builder, _squared(builder, e, fused), builder.load(acc)), acc)
                    _vstore(builder, builder.load(acc), optr)
                m = _vload(builder, optr)
                worst = m if worst is None else _vmax(builder, m, worst)
            return _hmax(builder, worst)

        return sig, codegen

    block.__name__ = block.__qualname__ = name
    block.__doc__ = doc
    return intrinsic(block)


_block_exact = _make_block(False, "_block_exact", """xp, yp : (3, N) float32, od : (N,) float32 → float32.

xp : (3, >= a0 + SIMD_LEAF), yp : (3, >= b1) float32 C-contiguous leaf-ordered points; od : (>= a0 + SIMD_LEAF,)
float32 C-contiguous; a0, b0, b1 integers (b1 > b0); halves : int. For the query points q of the halves whose bit
is set (bit h: a0 + h*LANES ... a0 + (h + 1)*LANES - 1) od[q] = min(od[q], min_j |x_q - y_j|^2) over j in b0:b1;
the other halves are left as they are. Returns the largest of the SIMD_LEAF distances afterwards. The formula
and minimum of :func:`.chamfer_ordered._leaf_block2` (so the same bits), the maximum of
:func:`.chamfer_f32._max4_32` (od >= 0).
""")
_block_fused = _make_block(True, "_block_fused", """xp, yp : (3, N) float32, od : (N,) float32 → float32.

:func:`_block_exact` with |e|^2 = fma(e2, e2, fma(e1, e1, e0 * e0)) (llvm.fmuladd). Fewer roundings, so each
distance is within ``FUSED_ULPS`` of the plain formula's (the float32 squared distance of the same pair, rounded
differently), and fewer instructions: the float32 matrices' default.
""")


@intrinsic
def _hits_simd(typingctx, xp, a0, od, bmn0, bmn1, bmn2, bmx0, bmx1, bmx2):
    """Whether some point q of a0 : a0 + SIMD_LEAF has its squared distance to the box (bmn, bmx) below od[q].

    xp : (3, N) float32 C-contiguous, od : (N,) float32, the bounds float32. The scalar test's formula:
    g = max(bmn - x, x - bmx, 0) per axis, g0*g0 + g1*g1 + g2*g2 in that order, compared with ``<``.
    """
    if not (_is_points(xp) and _is_values(od)):
        return None
    sig = types.int64(xp, a0, od, bmn0, bmn1, bmn2, bmx0, bmx1, bmx2)

    def codegen(context, builder, sig, args):
        xa = context.make_array(sig.args[0])(context, builder, args[0])
        oa = context.make_array(sig.args[2])(context, builder, args[2])
        a0v = _i64(context, builder, args[1], sig.args[1])
        zero = ir.Constant(_VEC, [0.0] * LANES)
        lo = [_splat(builder, context.cast(builder, args[3 + r], sig.args[3 + r], types.float32)) for r in range(3)]
        hi = [_splat(builder, context.cast(builder, args[6 + r], sig.args[6 + r], types.float32)) for r in range(3)]
        halves = ir.Constant(_I64, 0)
        for k, h in enumerate(range(0, SIMD_LEAF, LANES)):
            q0 = builder.add(a0v, ir.Constant(_I64, h))
            g = None
            for r in range(3):
                x = _vload(builder, _elem(builder, xa, ir.Constant(_I64, r), q0))
                # numba's max(a, b, c) on these values (no NaN): the largest, 0 when both differences are <= 0
                t = _vmax(builder, _vmax(builder, builder.fsub(lo[r], x), builder.fsub(x, hi[r])), zero)
                t2 = builder.fmul(t, t)
                g = t2 if g is None else builder.fadd(g, t2)
            c = builder.fcmp_ordered("<", g, _vload(builder, builder.gep(oa.data, [q0])))
            bits = builder.bitcast(c, ir.IntType(LANES))
            hit = builder.zext(builder.icmp_unsigned("!=", bits, ir.Constant(ir.IntType(LANES), 0)), _I64)
            halves = builder.or_(halves, builder.shl(hit, ir.Constant(_I64, k)))
        return halves

    return sig, codegen


@nb.njit(cache=True, parallel=True)
def _split_halves(pts, perm, start, nleaf, box):
    """Reorders, in place, the points of every ``SIMD_LEAF``-point leaf by their coordinate along the leaf box's
    widest axis (a stable insertion sort), so each ``LANES``-point half is one side of a median split.

    pts : (B, 3, N) float64, perm : (B, N) int64, start, nleaf, box as in ``CloudIndex``.
    """
    for b in nb.prange(pts.shape[0]):
        key = np.empty(SIMD_LEAF)
        o = np.empty(SIMD_LEAF, np.int64)
        tmp = np.empty((3, SIMD_LEAF))
        pm = np.empty(SIMD_LEAF, np.int64)
        for leaf in range(nleaf[b]):
            s = start[b, leaf]
            if start[b, leaf + 1] - s != SIMD_LEAF:
                continue
            w0 = box[b, leaf, 3] - box[b, leaf, 0]
            w1 = box[b, leaf, 4] - box[b, leaf, 1]
            w2 = box[b, leaf, 5] - box[b, leaf, 2]
            axis = 0
            if w1 > w0 and w1 >= w2:
                axis = 1
            elif w2 > w0 and w2 > w1:
                axis = 2
            for i in range(SIMD_LEAF):
                v = pts[b, axis, s + i]
                p = i
                while p > 0 and key[p - 1] > v:
                    key[p] = key[p - 1]
                    o[p] = o[p - 1]
                    p -= 1
                key[p] = v
                o[p] = i
            for i in range(SIMD_LEAF):
                tmp[0, i] = pts[b, 0, s + i]
                tmp[1, i] = pts[b, 1, s + i]
                tmp[2, i] = pts[b, 2, s + i]
                pm[i] = perm[b, s + i]
            for i in range(SIMD_LEAF):
                pts[b, 0, s + i] = tmp[0, o[i]]
                pts[b, 1, s + i] = tmp[1, o[i]]
                pts[b, 2, s + i] = tmp[2, o[i]]
                perm[b, s + i] = pm[o[i]]


def split_halves(index: CloudIndex, copy: bool = True) -> CloudIndex:
    """``index`` (leaves of ``SIMD_LEAF`` points) with each full leaf's points ordered along its widest axis.

    index : CloudIndex of B clouds (pts (B, 3, N) float64, perm (B, N) int64), as built by ``build_index``;
    copy=False reorders index.pts and index.perm in place. The leaves, boxes and point sets are unchanged; only the
    order of the points inside each full leaf differs, so :func:`_hits_simd` can tell which half of a query leaf a
    reference leaf can improve and the block skips the other half.
    """
    pts, perm = (index.pts.copy(), index.perm.copy()) if copy else (index.pts, index.perm)
    _split_halves(pts, perm, index.start, index.nleaf, index.box)
    return index._replace(pts=pts, perm=perm)


@nb.njit(cache=True, nogil=True, inline="always")
def _candidates_ranked(lb, ynl, first, worst, order, lc, ic):
    """:func:`.chamfer_ordered._candidates` without data-dependent branches: the same leaves in the same order.

    lb : (>= ynl,) float64; order, ic : (>= ynl,) int64 and lc : (>= ynl,) float64 scratch. The leaves other than
    ``first`` with lb < worst are gathered with a branch-free store, then each is placed at its rank (the count of
    gathered leaves with a smaller bound, or an equal bound and a smaller index: the insertion sort's stable order).
    """
    k = 0
    for bl in range(ynl):
        v = lb[bl]
        lc[k] = v
        ic[k] = bl
        k += (v < worst) & (bl != first)
    for i in range(k):
        v = lc[i]
        r = 0
        for j in range(k):
            r += (lc[j] < v) | ((lc[j] == v) & (j < i))
        order[r] = ic[i]
    return k


@nb.njit(cache=True, nogil=True, inline="always")
def _hits_loop(x0, x1, x2, na, od, yboxt32, bl):
    """The loop-form point-to-box test of :func:`.chamfer_ordered.nn_pair32_ordered` (leaves of other sizes)."""
    bmn0 = yboxt32[0, bl]
    bmn1 = yboxt32[1, bl]
    bmn2 = yboxt32[2, bl]
    bmx0 = yboxt32[3, bl]
    bmx1 = yboxt32[4, bl]
    bmx2 = yboxt32[5, bl]
    hit = 0
    for q in range(na):
        g0 = max(bmn0 - x0[q], x0[q] - bmx0, np.float32(0.0))
        g1 = max(bmn1 - x1[q], x1[q] - bmx1, np.float32(0.0))
        g2 = max(bmn2 - x2[q], x2[q] - bmx2, np.float32(0.0))
        hit += (g0 * g0 + g1 * g1 + g2 * g2) < od[q]
    return hit > 0


@nb.njit(cache=True, nogil=True, inline="always")
def _leaf_step(xp, a0, yp, b0, b1, out_d2, halves, x0, x1, x2, na, od, vec, fused):
    """One block of query leaf ``a0`` against reference points ``yp[:, b0:b1]``: the vector block of ``halves``
    (``vec``: a full leaf; ``fused`` picks the formula) or the loop form. Returns the leaf's worst distance
    (float32)."""
    if vec:
        if fused:
            return _block_fused(xp, a0, yp, b0, b1, out_d2, halves)
        return _block_exact(xp, a0, yp, b0, b1, out_d2, halves)
    _leaf_block2(x0, x1, x2, na, yp, b0, b1, od)
    return _max4_32(od, na)


@nb.njit(cache=True, nogil=True)
def nn_pair32_simd(xp, xstart, xnl, xbox, yp, ystart, ynl, yboxt, yboxt32, out_d2, lb, cd, order, ic, fused):
    """xp : (3, Nx), yp : (3, Ny) float32 → out_d2 (Nx,) float32: nearest squared distances, vector blocks.

    xp, yp : C-contiguous leaf-ordered points; xstart, xnl, xbox, ystart, ynl as in ``CloudIndex``, yboxt : (6, Ly)
    float64, yboxt32 : the same as float32; out_d2 : (>= Nx,) float32 C-contiguous (X's leaf order); lb, cd :
    (>= ynl,) float64 and order, ic : (>= ynl,) int64 scratch; fused : bool, the block formula (:func:`_block_fused`;
    False: :func:`_block_exact`, then the distances are :func:`.chamfer_ordered.nn_pair32_ordered`'s bit for bit).
    The leaves, visiting order and pruning of :func:`.chamfer_ordered.nn_pair32_ordered`.
    """
    for a in range(xnl):
        a0 = xstart[a]
        a1 = xstart[a + 1]
        _bounds(xbox, a, yboxt, ynl, lb, cd)
        first = _argmin4(cd, ynl)
        na = a1 - a0
        od = out_d2[a0:a1]
        x0 = xp[0, a0:a1]
        x1 = xp[1, a0:a1]
        x2 = xp[2, a0:a1]
        for q in range(na):
            od[q] = np.float32(np.inf)
        vec = na == SIMD_LEAF
        w = _leaf_step(xp, a0, yp, ystart[first], ystart[first + 1], out_d2, ALL_HALVES, x0, x1, x2, na, od, vec,
                       fused)
        worst = np.float64(w) * (1.0 + 1e-6)  # float32 rounding: never prune a closer leaf (as nn_pair32)
        nc = _candidates_ranked(lb, ynl, first, worst, order, cd, ic)  # cd is free once first is known
        for c in range(nc):
            bl = order[c]
            if lb[bl] >= worst:
                break  # the rest are at least as far
            if vec:
                hit = _hits_simd(xp, a0, out_d2, yboxt32[0, bl], yboxt32[1, bl], yboxt32[2, bl], yboxt32[3, bl],
                                 yboxt32[4, bl], yboxt32[5, bl])
            else:
                hit = np.int64(_hits_loop(x0, x1, x2, na, od, yboxt32, bl))
            if hit == 0:
                continue
            w = _leaf_step(xp, a0, yp, ystart[bl], ystart[bl + 1], out_d2, hit, x0, x1, x2, na, od, vec, fused)
            worst = np.float64(w) * (1.0 + 1e-6)


@nb.njit(cache=True, nogil=True, inline="always")
def _sums(d2buf, n, sqbuf):
    """(sum d^2, sum d) of d2buf[:n] (float32) in float64, in index order: the loop of ``pair_sums32``, with the
    square roots taken first in a loop of their own (it vectorises; the same values, summed in the same order)."""
    for i in range(n):
        sqbuf[i] = np.sqrt(np.float64(d2buf[i]))
    s2 = 0.0
    s1 = 0.0
    for i in range(n):
        s2 += np.float64(d2buf[i])
        s1 += sqbuf[i]
    return s2, s1


@nb.njit(cache=True, nogil=True)
def pair_sums32_simd(xp32, xs, xnl, xb, xbt, xbt32, xn, yp32, ys, ynl, yb, ybt, ybt32, yn, d2buf, lb, cd, order, ic,
                     sqbuf, fused):
    """:func:`.chamfer_ordered.pair_sums32_ordered` on :func:`nn_pair32_simd`.

    → (sum d^2 x→y, sum d x→y, sum d^2 y→x, sum d y→x), float64 sums of the float32 squared distances;
    d2buf : (>= max(xn, yn),) float32 C-contiguous, sqbuf : the same size, float64; ic : (>= max leaves,) int64;
    fused : the block formula (see :func:`nn_pair32_simd`); the other arguments as there.
    """
    nn_pair32_simd(xp32, xs, xnl, xb, yp32, ys, ynl, ybt, ybt32, d2buf, lb, cd, order, ic, fused)
    s2xy, s1xy = _sums(d2buf, xn, sqbuf)
    nn_pair32_simd(yp32, ys, ynl, yb, xp32, xs, xnl, xbt, xbt32, d2buf, lb, cd, order, ic, fused)
    s2yx, s1yx = _sums(d2buf, yn, sqbuf)
    return s2xy, s1xy, s2yx, s1yx


@intrinsic
def take_next(typingctx, counter):
    """counter : (1,) int64 → int64: the counter's value before adding 1, atomically (work handed out by count)."""
    if not (isinstance(counter, types.Array) and counter.ndim == 1 and counter.dtype == types.int64):
        return None
    sig = types.int64(counter)

    def codegen(context, builder, sig, args):
        arr = context.make_array(sig.args[0])(context, builder, args[0])
        return builder.atomic_rmw("add", arr.data, ir.Constant(_I64, 1), "monotonic")

    return sig, codegen
