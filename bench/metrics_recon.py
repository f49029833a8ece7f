"""Speed of the reconstruction metrics against baselines timed in the same run.

Prints throughput and ratios for
1. pairwise Chamfer of 2048-point clouds vs a loop building scipy cKDTrees per pair and vs
   pykdtree with trees built once (goal: >= 3,000 pairs/s on a 2-core machine);
2. 256^3 occupancy of a watertight ShapeNet-sized mesh vs open3d's compute_occupancy on the
   same cell centres (goal: <= 0.15 s);
3. approximate EMD at 2048 points vs a direct numpy port of Fan et al.'s matcher and vs the previous
   numba kernel (``emd.approx_match_cost``, same run; issue #24 goal: >= 60 pairs/s);
4. (issue #24) where a float32 Chamfer matrix's time goes (builds, kernel, a call's fixed cost), the keyed
   float32 kernel (``chamfer_keyed``) against the vector one it replaced (``chamfer_simd``) and the ordered one
   (one thread, CPU seconds; two threads, wall), the matrix's
   wall time on 1 and 2 numba threads, the binned index build (``chamfer_build``) against build_index +
   split_halves, and ``nearest_neighbor``'s
   two-point index kernel against the one-point one (``chamfer._batch_nn``).
Uses the ShapeNet fixtures in ../shared/data when present, procedural shapes otherwise.
Run: .venv/bin/python bench/metrics_recon.py [--quick] [--no-occupancy] [--chamfer-only (no occupancy, no EMD)]
[--schedule (the float32 matrix's two-thread schedule replayed from per-task costs)]
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem3d_bench.metrics import occupancy as occ  # noqa: E402
from gem3d_bench.metrics.chamfer import chamfer_distance  # noqa: E402
from gem3d_bench.metrics.reference import numpy_approxmatch  # noqa: E402
from gem3d_bench.metrics.pairwise import pairwise_chamfer, pairwise_emd  # noqa: E402

SHARED = Path(os.environ.get("GEM3D_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data"
QUICK = "--quick" in sys.argv


def shapes(k: int) -> list[trimesh.Trimesh]:
    root = SHARED / "shapenet" / "ShapeNetCore.v2"
    out = []
    if root.is_dir():
        for p in sorted(root.glob("*/*/models/model_normalized.obj")):
            m = trimesh.load(p, force="mesh")
            if len(m.faces):
                out.append(m)
            if len(out) == k:
                break
    if not out:
        out = [trimesh.creation.torus(0.3, 0.1), trimesh.creation.icosphere(4, 0.4),
               trimesh.creation.box((0.8, 0.5, 0.3)), trimesh.creation.capsule(0.6, 0.2)]
    for m in out:  # into [-0.5, 0.5]^3
        m.apply_translation(-m.bounds.mean(0))
        m.apply_scale(1.0 / m.extents.max())
    return out


def clouds(meshes, count: int, n: int = 2048) -> np.ndarray:
    rng = np.random.default_rng(0)
    res = []
    for i in range(count):
        pts, _ = trimesh.sample.sample_surface(meshes[i % len(meshes)], n, seed=int(rng.integers(1 << 31)))
        res.append(pts)
    return np.stack(res)


CPU_LOG: list[str] = []
LAST_CPU = [0.0]  # process CPU seconds per call of the latest timed() run


def timed(fn, reps: int = 1, label: str = ""):
    """Wall seconds per call (after a warm-up call); CPU seconds are logged as a contention check."""
    fn()  # warm-up (numba caches, page faults)
    t = time.perf_counter()
    c = time.process_time()
    for _ in range(reps):
        out = fn()
    wall = (time.perf_counter() - t) / reps
    LAST_CPU[0] = (time.process_time() - c) / reps
    if label:
        CPU_LOG.append(f"{label}: wall {wall:.4f} s, process CPU {(time.process_time() - c) / reps:.4f} s")
    return wall, out


def bench_chamfer(meshes):
    from pykdtree.kdtree import KDTree
    from scipy.spatial import cKDTree

    k = 24 if QUICK else 48
    S = clouds(meshes, k)
    R = clouds(meshes[::-1], k)
    pairs = [(i, j) for i in range(8) for j in range(8)]

    def scipy_loop():
        out = []
        for i, j in pairs:
            dxy = cKDTree(R[j]).query(S[i])[0]
            dyx = cKDTree(S[i]).query(R[j])[0]
            out.append(dxy.mean() + dyx.mean())
        return out

    s_trees = [KDTree(s) for s in S[:8]]
    r_trees = [KDTree(r) for r in R[:8]]

    def pykd_loop():
        out = []
        for i, j in pairs:
            dxy = r_trees[j].query(S[i])[0]
            dyx = s_trees[i].query(R[j])[0]
            out.append(dxy.mean() + dyx.mean())
        return out

    # baselines first, before numba's thread pool exists (its idle workers would compete with them)
    t_scipy, ref = timed(scipy_loop, label="scipy loop, 64 pairs")
    t_pykd, _ = timed(pykd_loop, label="pykdtree prebuilt, 64 pairs")
    t_ours, mat = timed(lambda: pairwise_chamfer(S, R, convention="3ds2vs"), reps=2, label=f"ours, {k * k} pairs")
    ours_pps = k * k / t_ours
    ours_cpu = k * k / LAST_CPU[0]
    err = max(abs(mat[i, j] - v) for (i, j), v in zip(pairs, ref))
    print(f"[pairwise CD, 2048 pts] ours {ours_pps:,.0f} pairs/s (|S|=|R|={k}, index builds included; "
          f"{ours_cpu:,.0f} pairs per CPU-second, {t_ours:.3f} s wall, {LAST_CPU[0]:.3f} CPU-s)")
    print(f"    scipy cKDTree loop {len(pairs) / t_scipy:,.0f} pairs/s  "
          f"-> ratio {ours_pps * t_scipy / len(pairs):.1f}x")
    print(f"    pykdtree prebuilt  {len(pairs) / t_pykd:,.0f} pairs/s  -> ratio {ours_pps * t_pykd / len(pairs):.1f}x")
    print(f"    goal >= 3,000 pairs/s: {'met' if ours_pps >= 3000 else 'NOT met'}; max |diff| vs scipy {err:.2e}")
    # issue #24: the nearest-box-first kernels (chamfer_ordered) against the index-order ones (the previous
    # kernels, same bits) in float64 and float32, alternating, medians of 3 runs each
    from gem3d_bench.metrics.pairwise import _cpu_chamfer_matrix

    ln = np.full(k, S.shape[1])
    variants = {
        "float64 previous": lambda: _cpu_chamfer_matrix(S, ln, R, ln, "3ds2vs", "float64", previous=True),
        "float64": lambda: pairwise_chamfer(S, R, convention="3ds2vs"),
        "float32 previous": lambda: _cpu_chamfer_matrix(S, ln, R, ln, "3ds2vs", "float32", previous=True),
        "float32 ordered": lambda: _cpu_chamfer_matrix(S, ln, R, ln, "3ds2vs", "float32", kernel="ordered"),
        "float32 simd": lambda: _cpu_chamfer_matrix(S, ln, R, ln, "3ds2vs", "float32", kernel="simd"),
        "float32 keyed": lambda: _cpu_chamfer_matrix(S, ln, R, ln, "3ds2vs", "float32", kernel="keyed"),
        "float32 keyed_binned": lambda: _cpu_chamfer_matrix(S, ln, R, ln, "3ds2vs", "float32",
                                                            kernel="keyed_binned"),
        "float32": lambda: pairwise_chamfer(S, R, convention="3ds2vs", precision="float32"),
    }
    times = {name: [] for name in variants}
    mats = {}
    for _ in range(3):
        for name, fn in variants.items():
            t, mats[name] = timed(fn, label=f"{name} matrix")
            times[name].append(t)
    pps = {name: k * k / float(np.median(v)) for name, v in times.items()}
    for p in ("float64", "float32"):
        same = np.array_equal(mats[p], mats[f"{p} previous"])
        rel = float(np.max(np.abs(mats[p] - mats[f"{p} previous"]) / mats[f"{p} previous"]))
        print(f"    precision={p}: {pps[p]:,.0f} pairs/s vs previous (index-order) kernel {pps[p + ' previous']:,.0f} "
              f"pairs/s (medians of 3, alternating) -> ratio new/previous {pps[p] / pps[p + ' previous']:.2f}x; "
              f"bit-identical: {same} (max rel diff {rel:.1e})")
    rel_o = float(np.max(np.abs(mats["float32"] - mats["float32 ordered"]) / mats["float32 ordered"]))
    rel_s = float(np.max(np.abs(mats["float32"] - mats["float32 simd"]) / mats["float32 simd"]))
    print(f"    float32 default (the keyed kernel on the binned index) vs the vector kernel keyed replaced "
          f"(chamfer_simd): {pps['float32']:,.0f} vs {pps['float32 simd']:,.0f} pairs/s -> ratio "
          f"{pps['float32'] / pps['float32 simd']:.2f}x (max rel diff {rel_s:.1e}); vs the ordered float32 kernel "
          f"{pps['float32 ordered']:,.0f} pairs/s -> {pps['float32'] / pps['float32 ordered']:.2f}x (max rel diff "
          f"{rel_o:.1e}); index-order float32: {pps['float32'] / pps['float32 previous']:.2f}x")
    rel_b = float(np.max(np.abs(mats["float32 keyed_binned"] - mats["float32 keyed"]) / mats["float32 keyed"]))
    print(f"    float32 keyed_binned (the keyed kernel on chamfer_build's binned index) vs keyed (the index of "
          f"build_index + split_halves): {pps['float32 keyed_binned']:,.0f} vs {pps['float32 keyed']:,.0f} pairs/s -> "
          f"ratio {pps['float32 keyed_binned'] / pps['float32 keyed']:.2f}x (max rel diff {rel_b:.1e}); the default "
          f"(pairwise_chamfer, float32) {pps['float32']:,.0f}")
    print(f"    float32 (new) vs float64 previous (the default before issue #24): ratio "
          f"{pps['float32'] / pps['float64 previous']:.2f}x")
    print(f"    float32 vs float64 (new kernels): ratio {pps['float32'] / pps['float64']:.2f}x; max rel diff "
          f"{np.max(np.abs(mats['float32'] - mats['float64']) / mats['float64']):.1e}; goal >= 12,000 pairs/s: "
          f"{'met' if max(pps['float32'], pps['float64']) >= 12000 else 'NOT met'} "
          f"(best {max(pps['float32'], pps['float64']):,.0f})")
    t_b, _ = timed(lambda: chamfer_distance(S, R, convention="3ds2vs"), reps=3)
    print(f"    batched chamfer_distance (paired, builds included) {k / t_b:,.0f} pairs/s")
    chamfer_breakdown(S, R)
    chamfer_threads(S, R)
    if "--schedule" in sys.argv:
        chamfer_schedule(S, R)
    bench_nearest(S, R)


def chamfer_breakdown(S, R):
    """Where a float32 Chamfer matrix's time goes (index builds, the kernel, one call's fixed cost), the keyed kernel
    (``chamfer_keyed``, the default) against the vector one it replaced (``chamfer_simd``) and the ordered one on the
    same index.

    One numba thread: process CPU seconds, medians of 5 alternating runs; two threads: wall seconds, medians of 5
    (issue #24).
    """
    import numba

    from gem3d_bench.metrics.chamfer import build_index
    from gem3d_bench.metrics.chamfer_build import build_indices_binned
    from gem3d_bench.metrics.chamfer_f32 import F32_LEAF_SIZE
    from gem3d_bench.metrics.chamfer_simd import split_halves
    from gem3d_bench.metrics.pairwise import _tile_sums32, _tile_sums32_keyed, _tile_sums32_simd

    k = len(S)
    ln = np.full(k, S.shape[1])

    def builds():
        out = []
        for X in (S, R):
            ix = split_halves(build_index(X, ln, F32_LEAF_SIZE), copy=False)
            out.append((ix, ix.pts.astype(np.float32), ix.boxt.astype(np.float32)))
        return out

    def binned_builds():
        return [(ix, ix.pts.astype(np.float32), ix.boxt.astype(np.float32))
                for ix in build_indices_binned(S, ln, R, ln, F32_LEAF_SIZE)]

    (si, sp, sbt), (ri, rp, rbt) = builds()
    ia = np.arange(k)
    sums = np.empty((k, k, 4))
    tile_args = (ia, sp, si.start, si.nleaf, si.box, si.boxt, sbt, si.lengths,
                 ia, rp, ri.start, ri.nleaf, ri.box, ri.boxt, rbt, ri.lengths, sums)
    one = np.zeros((1, 1, 3))
    ti = build_index(one, np.array([1]), F32_LEAF_SIZE)
    tp, tbt = ti.pts.astype(np.float32), ti.boxt.astype(np.float32)
    s1 = np.empty((1, 1, 4))
    i0 = np.arange(1)
    one_args = (i0, tp, ti.start, ti.nleaf, ti.box, ti.boxt, tbt, ti.lengths, i0, tp, ti.start, ti.nleaf, ti.box,
                ti.boxt, tbt, ti.lengths, s1, True)
    fns = {
        # the kernels alone on the same (split_halves) index: the per-point work does not depend on the order of
        # the points inside a leaf
        "keyed": lambda th: _tile_sums32_keyed(*tile_args, True, th),
        "keyed exact": lambda th: _tile_sums32_keyed(*tile_args, False, th),
        "simd": lambda th: _tile_sums32_simd(*tile_args, True, th),
        "simd exact": lambda th: _tile_sums32_simd(*tile_args, False, th),
        "ordered": lambda th: _tile_sums32(*tile_args),
        "builds": lambda th: builds(),
        "binned builds": lambda th: binned_builds(),
        "100 calls, 1 pair of 1 point": lambda th: [_tile_sums32_keyed(*one_args, th) for _ in range(100)],
        "matrix": lambda th: pairwise_chamfer(S, R, convention="3ds2vs", precision="float32"),
    }
    old = numba.get_num_threads()
    res = {}
    try:
        for th in (1, 2):
            numba.set_num_threads(th)
            for fn in fns.values():
                fn(th)
            cpu = {name: [] for name in fns}
            wall = {name: [] for name in fns}
            for _ in range(5):
                for name, fn in fns.items():
                    c, w = time.process_time(), time.perf_counter()
                    fn(th)
                    cpu[name].append(time.process_time() - c)
                    wall[name].append(time.perf_counter() - w)
            res[th] = ({n: float(np.median(v)) for n, v in cpu.items()},
                       {n: float(np.median(v)) for n, v in wall.items()})
    finally:
        numba.set_num_threads(old)
    c1, _ = res[1]
    _, w2 = res[2]
    us = {name: c1[name] / (k * k) * 1e6 for name in ("keyed", "keyed exact", "simd", "simd exact", "ordered")}
    print(f"    float32 matrix {k}x{k}, one thread, CPU ms (medians of 5, alternating): all {c1['matrix'] * 1e3:.1f} = "
          f"index builds (binned, both sets + float32 copies) {c1['binned builds'] * 1e3:.1f} "
          f"({c1['binned builds'] / c1['matrix']:.0%}) + kernel {c1['keyed'] * 1e3:.1f} "
          f"({c1['keyed'] / c1['matrix']:.0%}) + the rest (tiling, sums to distances, Python) "
          f"{(c1['matrix'] - c1['binned builds'] - c1['keyed']) * 1e3:.1f}; one kernel call's fixed cost "
          f"{c1['100 calls, 1 pair of 1 point'] * 1e4:.0f} us (one call per 64x64 tile)")
    print(f"    kernel alone, one thread, CPU us a pair: keyed {us['keyed']:.0f} (exact {us['keyed exact']:.0f}), "
          f"simd (previous default) {us['simd']:.0f} (exact {us['simd exact']:.0f}), ordered {us['ordered']:.0f} -> "
          f"keyed vs simd {us['simd'] / us['keyed']:.2f}x (exact {us['simd exact'] / us['keyed exact']:.2f}x), vs "
          f"ordered {us['ordered'] / us['keyed']:.2f}x")
    print(f"    index builds, one thread, CPU ms: binned (chamfer_build, both sets in one region) "
          f"{c1['binned builds'] * 1e3:.1f} vs build_index + split_halves {c1['builds'] * 1e3:.1f} -> "
          f"{c1['builds'] / c1['binned builds']:.2f}x; two threads, wall: {w2['binned builds'] * 1e3:.1f} vs "
          f"{w2['builds'] * 1e3:.1f}")
    print(f"    two threads, wall ms (medians of 5): all {w2['matrix'] * 1e3:.1f} "
          f"({k * k / w2['matrix']:,.0f} pairs/s) = "
          f"index builds {w2['binned builds'] * 1e3:.1f} + kernel "
          f"{w2['keyed'] * 1e3:.1f} (simd {w2['simd'] * 1e3:.1f}; {w2['simd'] / w2['keyed']:.2f}x)")


def chamfer_threads(S, R):
    """Wall seconds of one float32 matrix on 1 and 2 numba threads, alternating, medians of 3, with the process CPU
    seconds (how many cores the run got) (issue #24)."""
    import numba

    k = len(S)
    res = {1: [], 2: []}
    for _ in range(3):
        for threads in (1, 2):
            t, _ = timed(lambda: pairwise_chamfer(S, R, convention="3ds2vs", precision="float32", n_threads=threads),
                         label=f"float32 matrix, {threads} thread(s)")
            res[threads].append((t, LAST_CPU[0]))
    one, two = (float(np.median([t for t, _ in res[n]])) for n in (1, 2))
    cpu2 = float(np.median([c for _, c in res[2]]))
    print(f"    float32 matrix {k}x{k} wall (medians of 3): 1 thread {one:.3f} s ({k * k / one:,.0f} pairs/s), "
          f"2 threads {two:.3f} s ({k * k / two:,.0f} pairs/s, {one / two:.2f}x; process CPU {cpu2:.3f} s = "
          f"{cpu2 / two:.2f} cores busy on average; numba threads available {numba.config.NUMBA_NUM_THREADS}; the "
          f"pairs are handed to the threads one at a time)")


def chamfer_schedule(S, R):
    """The two-thread schedule of a float32 matrix, replayed from per-task costs (issue #24; ``--schedule``).

    Each cloud's build and each pair's kernel call is timed alone on one numba thread (wall, medians of 5 rounds,
    a 1-point call's fixed cost subtracted; each build phase then scaled to its batch call's CPU time); the phases are then replayed on two threads as the code hands them
    out: numba's prange default (equal contiguous shares) for ``build_index`` / ``split_halves``, one task at a time
    (the next to the first free thread) for the pair kernel and the binned build. It tells how much a schedule can
    leave a core idle on a machine whose two cores really run in parallel (this one often does not: see the
    threads line); it is a replay, not a two-thread measurement.
    """
    import numba

    from gem3d_bench.metrics.chamfer import build_index
    from gem3d_bench.metrics.chamfer_build import build_index_binned, build_indices_binned
    from gem3d_bench.metrics.chamfer_f32 import F32_LEAF_SIZE
    from gem3d_bench.metrics.chamfer_simd import split_halves
    from gem3d_bench.metrics.pairwise import _tile_sums32_keyed

    k = len(S)
    clouds_ = np.concatenate([S, R])
    one = np.array([S.shape[1]])
    tiny = np.zeros((1, 1, 3))

    def once(fn):
        t = time.perf_counter()
        fn()
        return time.perf_counter() - t

    def idx(X):
        ix = split_halves(build_index(X, np.full(len(X), X.shape[1]), F32_LEAF_SIZE), copy=False)
        return ix, ix.pts.astype(np.float32), ix.boxt.astype(np.float32)

    (si, sp, sbt), (ri, rp, rbt) = idx(S), idx(R)
    (ti, tp, tbt) = idx(tiny)
    s1 = np.empty((1, 1, 4))

    def pair(a, b, x=(si, sp, sbt), y=(ri, rp, rbt)):
        (xi, xp, xbt), (yi, yp, ybt) = x, y
        ia, ib = np.array([a]), np.array([b])
        return lambda: _tile_sums32_keyed(ia, xp, xi.start, xi.nleaf, xi.box, xi.boxt, xbt, xi.lengths, ib, yp,
                                          yi.start, yi.nleaf, yi.box, yi.boxt, ybt, yi.lengths, s1, True, 1)

    ix1 = build_index(tiny, np.array([1]), F32_LEAF_SIZE)
    tasks = {
        "build": ([(lambda c=c: build_index(clouds_[c:c + 1], one, F32_LEAF_SIZE)) for c in range(2 * k)],
                  lambda: build_index(tiny, np.array([1]), F32_LEAF_SIZE)),
        "split": ([(lambda ix=build_index(clouds_[c:c + 1], one, F32_LEAF_SIZE): split_halves(ix))  # on a copy
                   for c in range(2 * k)], lambda: split_halves(ix1)),
        "binned": ([(lambda c=c: build_index_binned(clouds_[c:c + 1], one, F32_LEAF_SIZE)) for c in range(2 * k)],
                   lambda: build_index_binned(tiny, np.array([1]), F32_LEAF_SIZE)),
        "pairs": ([pair(a, b) for a in range(k) for b in range(k)], pair(0, 0, (ti, tp, tbt), (ti, tp, tbt))),
    }
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    cost = {}
    try:
        for name, (fns, empty) in tasks.items():
            for fn in fns:
                fn()
            rounds = np.array([[once(fn) for fn in fns] for _ in range(5)])
            fixed = float(np.median([once(empty) for _ in range(30)]))
            cost[name] = np.maximum(np.median(rounds, 0) - fixed, 0.0)
        # one-cloud calls carry per-call costs a batch call does not: scale each phase's costs to its batch CPU time
        # (one thread, medians of 5), keeping their spread across clouds
        lk = np.full(k, S.shape[1])
        batch = {"build": lambda: (build_index(S, lk, F32_LEAF_SIZE), build_index(R, lk, F32_LEAF_SIZE)),
                 "binned": lambda: build_indices_binned(S, lk, R, lk, F32_LEAF_SIZE)}
        fresh = [(build_index(S, lk, F32_LEAF_SIZE), build_index(R, lk, F32_LEAF_SIZE)) for _ in range(3)]
        batch["split"] = lambda: [split_halves(ix, copy=False) for ix in fresh.pop()]  # unsorted leaves each time
        for name, fn in batch.items():
            cpu = []
            for _ in range(3 if name == "split" else 5):
                c = time.process_time()
                fn()
                cpu.append(time.process_time() - c)
            cost[name] *= float(np.median(cpu)) / max(float(cost[name].sum()), 1e-12)
    finally:
        numba.set_num_threads(old)

    def static(c):  # numba's prange default on 2 threads: equal contiguous shares
        h = (len(c) + 1) // 2
        return [float(c[:h].sum()), float(c[h:].sum())]

    def dynamic(c):  # one at a time from a counter: the next task goes to the first free thread
        busy = [0.0, 0.0]
        for t in c:
            busy[int(np.argmin(busy))] += float(t)
        return busy

    b, sp_, bn, pc = cost["build"], cost["split"], cost["binned"], cost["pairs"]
    plans = {"before (build_index S | R, split_halves S | R: static shares; pairs one at a time)":
             [("build S", static(b[:k])), ("build R", static(b[k:])), ("split S", static(sp_[:k])),
              ("split R", static(sp_[k:])), ("pairs", dynamic(pc))],
             "after (binned build of S and R in one region, one cloud at a time; pairs one at a time)":
             [("builds", dynamic(bn)), ("pairs", dynamic(pc))]}
    print(f"    two-thread schedule of the {k}x{k} float32 matrix, replayed from one-thread task costs (medians of 5; "
          f"a pair {np.median(pc) * 1e6:.0f} us median, {pc.min() * 1e6:.0f}-{pc.max() * 1e6:.0f}; a cloud's build "
          f"{np.median(b) * 1e6:.0f} + split {np.median(sp_) * 1e6:.0f} us vs binned {np.median(bn) * 1e6:.0f}):")
    for plan, phases in plans.items():
        wall = sum(max(v) for _, v in phases)
        busy = [sum(v[i] for _, v in phases) for i in (0, 1)]
        parts = ", ".join(f"{n} {v[0] * 1e3:.2f}/{v[1] * 1e3:.2f}" for n, v in phases)
        print(f"      {plan}: {parts} ms (thread 0/1 busy); wall {wall * 1e3:.2f} ms, idle {2 * wall - sum(busy):.2e} s "
              f"= {(2 * wall - sum(busy)) / (2 * wall):.1%} of 2 threads x wall")


def bench_nearest(S, R):
    """nearest_neighbor (distances and indices): the two-point block with the index kept against the one-point
    loop (chamfer._batch_nn, the reference), same run, alternating, medians of 3 (issue #24)."""
    from gem3d_bench.metrics.chamfer import _batch_nn, build_index, nearest_neighbor

    ln = np.full(len(S), S.shape[1])

    def previous():
        xi, yi = build_index(S, ln), build_index(R, ln)
        d2, idx = np.full(S.shape[:2], np.nan), np.full(S.shape[:2], -1, np.int64)
        _batch_nn(xi.pts, xi.start, xi.nleaf, xi.box, xi.lengths, xi.perm, yi.pts, yi.start, yi.nleaf, yi.boxt,
                  yi.perm, d2, idx)
        return d2, idx

    t_new, t_old = [], []
    for _ in range(3):
        t, new = timed(lambda: nearest_neighbor(S, R), label=f"nearest_neighbor two-point, {len(S)} pairs")
        t_new.append(t)
        t, old = timed(previous, label=f"nearest_neighbor one-point (previous), {len(S)} pairs")
        t_old.append(t)
    same = np.array_equal(new[0], old[0]) and np.array_equal(new[1], old[1])
    tn, to = float(np.median(t_new)), float(np.median(t_old))
    print(f"[nearest_neighbor, 2048 pts, with indices] two-point block {len(S) / tn:,.0f} clouds/s vs one-point "
          f"(previous) {len(S) / to:,.0f} -> ratio {to / tn:.2f}x (builds included); distances and indices "
          f"bit-identical: {same}")
    # the kernels alone (indices built once), one numba thread, process CPU seconds, best of 5, alternating
    import numba

    from gem3d_bench.metrics.chamfer_ordered import batch_nn_idx2

    xi, yi = build_index(S, ln), build_index(R, ln)
    d2, idx = np.full(S.shape[:2], np.nan), np.full(S.shape[:2], -1, np.int64)
    args = (xi.pts, xi.start, xi.nleaf, xi.box, xi.lengths, xi.perm, yi.pts, yi.start, yi.nleaf, yi.boxt, yi.perm,
            d2, idx)
    best = {"two-point": np.inf, "one-point": np.inf}
    old_threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        batch_nn_idx2(*args)
        _batch_nn(*args)
        for _ in range(5):
            for name, fn in (("two-point", batch_nn_idx2), ("one-point", _batch_nn)):
                c = time.process_time()
                fn(*args)
                best[name] = min(best[name], time.process_time() - c)
    finally:
        numba.set_num_threads(old_threads)
    two, one = best["two-point"], best["one-point"]
    print(f"    kernels alone, one thread: two-point {two / len(S) * 1e3:.2f} ms a cloud vs one-point "
          f"{one / len(S) * 1e3:.2f} (CPU s, best of 5) -> ratio {one / two:.2f}x")


def watertight_mesh(mesh: trimesh.Trimesh, res: int = 192) -> trimesh.Trimesh:
    """A closed marching-cubes surface around ``mesh`` (a stand-in for the watertight stage's output)."""
    from scipy import ndimage
    from skimage import measure

    pitch = 1.1 / res
    vox = mesh.voxelized(pitch).fill()
    grid = np.pad(vox.matrix, 2)
    grid = ndimage.binary_dilation(grid, iterations=1)
    v, f, _, _ = measure.marching_cubes(grid.astype(np.float32), 0.5)
    v = v * pitch
    m = trimesh.Trimesh(v, f, process=True)
    m.apply_translation(-m.bounds.mean(0))
    m.apply_scale(0.98 / m.extents.max())
    return m


def bench_occupancy(meshes):
    import open3d as o3d

    m = watertight_mesh(meshes[min(4, len(meshes) - 1)])
    res = 256
    print(f"[occupancy 256^3] watertight mesh: {len(m.vertices):,} vertices, {len(m.faces):,} faces "
          f"(watertight={m.is_watertight})")
    t_ours, g = timed(lambda: occ.occupancy_grid(m, res), reps=3, label="ours occupancy 256^3")
    lo, hi = occ.frame_bounds(0.5)
    c = lo[0] + (np.arange(res) + 0.5) * (hi[0] - lo[0]) / res
    pts = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(m.faces, np.uint32)))

    def o3d_occ():
        return scene.compute_occupancy(o3d.core.Tensor(pts)).numpy().reshape(res, res, res)

    t_o3d, g_o3d = timed(o3d_occ, label="open3d compute_occupancy 256^3")
    agree = (g == g_o3d.astype(bool)).mean()
    print(f"    ours {t_ours:.3f} s; open3d compute_occupancy {t_o3d:.3f} s -> ratio {t_o3d / t_ours:.1f}x; "
          f"cells agreeing {agree * 100:.4f}%")
    print(f"    goal <= 0.15 s: {'met' if t_ours <= 0.15 else 'NOT met'}")


def bench_emd(meshes):
    from gem3d_bench.metrics.emd import _approx

    k = 4 if QUICK else 8
    S = clouds(meshes, k)
    R = clouds(meshes[::-1], 4)
    t_np, ref = timed(lambda: [numpy_approxmatch(S[i], R[i]) for i in range(2)], label="numpy approx EMD, 2 pairs")
    # the previous kernel (emd.approx_match_cost) on the same k x 4 pairs, threaded the same way (one pair per task)
    xs = np.repeat(S, 4, axis=0)
    ys = np.tile(R, (k, 1, 1))
    lens = np.full(k * 4, S.shape[1])

    def previous():
        return _approx(xs, ys, lens, lens, previous=True)[0].reshape(k, 4)

    t_new, t_old, t_32 = [], [], []
    c_new, c_old, c_32 = [], [], []
    for _ in range(3):  # alternating, medians of 3
        t, mat = timed(lambda: pairwise_emd(S, R, method="approx"),
                       label=f"ours approx EMD (gathered), {k * 4} pairs")
        t_new.append(t)
        c_new.append(LAST_CPU[0])
        t, mat_old = timed(previous, label=f"previous approx EMD kernel, {k * 4} pairs")
        t_old.append(t)
        c_old.append(LAST_CPU[0])
        t, mat32 = timed(lambda: pairwise_emd(S, R, method="approx", precision="float32"),
                         label=f"ours approx EMD, float32 weights, {k * 4} pairs")
        t_32.append(t)
        c_32.append(LAST_CPU[0])
    t_ours, t_prev = float(np.median(t_new)), float(np.median(t_old))
    t32 = float(np.median(t_32))
    cn, co, c32 = (float(np.median(v)) for v in (c_new, c_old, c_32))
    pps = k * 4 / t_ours
    err = max(abs(mat[i, i] - ref[i]) / ref[i] for i in range(2))
    err_prev = float(np.max(np.abs(mat - mat_old) / mat_old))
    print(f"[approx EMD, 2048 pts] ours {pps:,.1f} pairs/s ({k}x4 pairs, medians of 3 alternating); previous kernel "
          f"{k * 4 / t_prev:,.1f} pairs/s -> ratio new/previous {t_prev / t_ours:.2f}x; numpy port "
          f"{2 / t_np:.2f} pairs/s -> ratio {pps * t_np / 2:.0f}x")
    print(f"    max rel diff vs numpy port {err:.1e}, vs previous kernel {err_prev:.1e}")
    rel32 = float(np.max(np.abs(mat32 - mat) / mat))
    print(f"    precision='float32' (float32 weights): {k * 4 / t32:,.1f} pairs/s -> ratio vs float64 (gathered) "
          f"{t_ours / t32:.2f}x, vs previous {t_prev / t32:.2f}x; process CPU s a pair: float32 {c32 / (k * 4):.4f}, "
          f"float64 {cn / (k * 4):.4f}, previous {co / (k * 4):.4f} -> CPU ratios {cn / c32:.2f}x / {co / c32:.2f}x; "
          f"max rel diff vs float64 {rel32:.1e}")
    best = max(pps, k * 4 / t32)
    print(f"    goal >= 60 pairs/s: {'met' if best >= 60 else 'NOT met'} (best {best:,.1f})")


def main():
    import numba

    print(f"numba threads: {numba.config.NUMBA_NUM_THREADS}, cpu count: {os.cpu_count()}")
    meshes = shapes(8)
    bench_chamfer(meshes)
    if "--no-occupancy" not in sys.argv and "--chamfer-only" not in sys.argv:
        bench_occupancy(meshes)
    if "--chamfer-only" not in sys.argv:
        bench_emd(meshes)
    print("timings (wall vs this process's CPU; CPU > wall means parallel, CPU << wall means a busy machine):")
    for line in CPU_LOG:
        print("   ", line)
    print(f"load average during the run: {os.getloadavg()[0]:.2f} (machine has {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
