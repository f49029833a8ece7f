"""Speed of the reconstruction metrics against baselines timed in the same run.

Prints throughput and ratios for
1. pairwise Chamfer of 2048-point clouds vs a loop building scipy cKDTrees per pair and vs
   pykdtree with trees built once (goal: >= 3,000 pairs/s on a 2-core machine);
2. 256^3 occupancy of a watertight ShapeNet-sized mesh vs open3d's compute_occupancy on the
   same cell centres (goal: <= 0.15 s);
3. approximate EMD at 2048 points vs a direct numpy port of Fan et al.'s matcher (goal: >= 20
   pairs/s, aim 50).
Uses the ShapeNet fixtures in ../shared/data when present, procedural shapes otherwise.
Run: .venv/bin/python bench/metrics_recon.py [--quick] [--no-occupancy]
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
    # the float32 kernel against the float64 one (the reference), alternating, medians of 3 runs each
    t64s, t32s = [], []
    for _ in range(3):
        t64s.append(timed(lambda: pairwise_chamfer(S, R, convention="3ds2vs"), label="float64 matrix")[0])
        t32, mat32 = timed(lambda: pairwise_chamfer(S, R, convention="3ds2vs", precision="float32"),
                           label="float32 matrix")
        t32s.append(t32)
    t64, t32 = float(np.median(t64s)), float(np.median(t32s))
    print(f"    precision=float32: {k * k / t32:,.0f} pairs/s vs float64 {k * k / t64:,.0f} pairs/s (medians of 3, "
          f"alternating) -> ratio {t64 / t32:.2f}x; max rel diff {np.max(np.abs(mat32 - mat) / mat):.1e}; "
          f"goal >= 12,000 pairs/s: {'met' if k * k / t32 >= 12000 else 'NOT met'}")
    t_b, _ = timed(lambda: chamfer_distance(S, R, convention="3ds2vs"), reps=3)
    print(f"    batched chamfer_distance (paired, builds included) {k / t_b:,.0f} pairs/s")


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
    k = 4 if QUICK else 8
    S = clouds(meshes, k)
    R = clouds(meshes[::-1], 4)
    t_np, ref = timed(lambda: [numpy_approxmatch(S[i], R[i]) for i in range(2)], label="numpy approx EMD, 2 pairs")
    t_ours, mat = timed(lambda: pairwise_emd(S, R, method="approx"), label=f"ours approx EMD, {k * 4} pairs")
    pps = k * 4 / t_ours
    err = max(abs(mat[i, i] - ref[i]) / ref[i] for i in range(2))
    print(f"[approx EMD, 2048 pts] ours {pps:,.1f} pairs/s ({k}x4 pairs); numpy port {2 / t_np:.2f} pairs/s "
          f"-> ratio {pps * t_np / 2:.0f}x; max rel diff {err:.1e}")
    print(f"    goal >= 20 pairs/s (aim 50): {'met' if pps >= 20 else 'NOT met'}")


def main():
    import numba

    print(f"numba threads: {numba.config.NUMBA_NUM_THREADS}, cpu count: {os.cpu_count()}")
    meshes = shapes(8)
    bench_chamfer(meshes)
    if "--no-occupancy" not in sys.argv:
        bench_occupancy(meshes)
    bench_emd(meshes)
    print("timings (wall vs this process's CPU; CPU > wall means parallel, CPU << wall means a busy machine):")
    for line in CPU_LOG:
        print("   ", line)
    print(f"load average during the run: {os.getloadavg()[0]:.2f} (machine has {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
