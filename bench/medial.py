"""Medial extraction: ours against the released GEM3D algorithm, timed on the same meshes in the same run.

Usage: python bench/medial.py [--repeats 1] [--shapenet 2] [--shapenet-faces 10000] [--limit N] [--threads T]
       [--no-rays]

* Meshes: the CAD parts fixed_top.ply, 1002_tray_bottom.STL, fertility.off (closed already; normalised to
  the unit cube), then ``--shapenet`` ShapeNet fixtures, one category after another, through the
  pipeline's load → normalize → watertight stages (default config except ``max_faces =
  --shapenet-faces``: the released reference starts from every vertex of the mesh, so a 200k-face mesh,
  ~100k vertices, costs it tens of minutes; both methods get the same decimated mesh). ``--limit`` caps the
  number of meshes.
* Ours: ``gem3d_bench.geometry.medial.extract_medial`` with the pipeline's defaults, mesh → 2048 points
  (median of ``--repeats``, wall and process CPU seconds). Released: ``bench/medial_released.py``, the
  plain reference of the released code (vertex initialisation of the mesh subdivided to edges ≤ 0.05,
  Monte-Carlo gradient of jittered neighbours, λ = 0.1, 50 iterations, SDF < 0 filter, FPS 2048), timed
  once (it is the slow one).
* Per mesh: seconds of both and their ratio (released / ours, wall), points kept (ours: converged set
  inside of 6000 samples; released: initial vertices → unique after its 0.002 rounding → SDF < 0), the
  Chamfer distance between the two 2048-point sets (mean unsquared nearest-neighbour distance, each
  direction, in units of 1/256 of the frame, i.e. voxels), and the visibility coverage of each set (share
  of 100k surface samples visible from one of their 8 nearest points, first hit within 1/256).
* Ray casting backends (unless ``--no-rays``): rays/s of each installed backend on the 2048 × 1000 ray
  targets of fixed_top (1 thread and all threads).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from medial_released import released_medial  # noqa: E402

from gem3d_bench.geometry.medial import extract_medial  # noqa: E402
from gem3d_bench.geometry.medial_coverage import visibility_coverage  # noqa: E402
from gem3d_bench.geometry.normalize import apply, normalization  # noqa: E402
from gem3d_bench.geometry.raycast import available_backends, make_raycaster  # noqa: E402
from gem3d_bench.geometry.sampling import sample_surface  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
CAD = ("fixed_top.ply", "1002_tray_bottom.STL", "fertility.off")
VOXEL = 1.0 / 256  # of the unit frame


def load_unit(path):
    import trimesh

    m = trimesh.load(path, force="mesh", process=True)
    c, s = normalization(m.vertices)
    return trimesh.Trimesh(apply(m.vertices, c, s), m.faces, process=False)


def shapenet_files(root: Path, n: int) -> list[Path]:
    """The first n fixtures taking one model per category in turn (sorted ids), for a spread of shapes."""
    by_cat = {}
    for f in sorted(root.glob("*/*/models/model_normalized.obj")):
        by_cat.setdefault(f.parts[-4], []).append(f)
    out, i = [], 0
    while len(out) < n and any(i < len(v) for v in by_cat.values()):
        out += [v[i] for v in by_cat.values() if i < len(v)]
        i += 1
    return out[:n]


def watertight(path: Path, max_faces: int):
    """The pipeline's load → normalize → watertight on one file (default config but ``max_faces``)."""
    from gem3d_bench.pipelines.stage import ShapeContext, ShapeSource
    from gem3d_bench.pipelines.stages import load, normalize
    from gem3d_bench.pipelines.stages import watertight as wt

    ctx = ShapeContext(source=ShapeSource(f"{path.parts[-4]}/{path.parts[-3]}", "shapenet", str(path)), seed=0)
    load.run(ctx, load.LoadConfig())
    normalize.run(ctx, normalize.NormalizeConfig())
    wt.run(ctx, wt.WatertightConfig(max_faces=max_faces))
    return ctx.mesh


def chamfer_voxels(a, b) -> tuple[float, float]:
    """Mean unsquared nearest-neighbour distance a → b and b → a, in voxels (1/256 of the frame)."""
    from scipy.spatial import cKDTree

    ab = cKDTree(b).query(a)[0].mean()
    ba = cKDTree(a).query(b)[0].mean()
    return float(ab / VOXEL), float(ba / VOXEL)


def compare(name, mesh, args) -> dict:
    walls, cpus, ours = [], [], None
    for r in range(args.repeats):
        t, c = time.perf_counter(), time.process_time()
        rc = make_raycaster(mesh, nthreads=args.threads)
        ours = extract_medial(mesh, rng=np.random.default_rng(r), raycaster=rc)
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    t, c = time.perf_counter(), time.process_time()
    rel = released_medial(mesh, rng=np.random.default_rng(0))
    rel_wall, rel_cpu = time.perf_counter() - t, time.process_time() - c
    rc = make_raycaster(mesh, nthreads=args.threads)
    dense = sample_surface(mesh, 100_000, np.random.default_rng(12345))[0]
    tol = VOXEL * float(np.ptp(np.asarray(mesh.vertices), axis=0).max())
    row = {
        "name": name, "faces": len(mesh.faces), "ours_wall": statistics.median(walls),
        "ours_cpu": statistics.median(cpus), "rel_wall": rel_wall, "rel_cpu": rel_cpu,
        "ours_full": ours.num_full, "ours_samples": ours.info["num_samples"], "rel_init": rel.num_init,
        "rel_unique": rel.num_unique, "rel_full": rel.num_full,
        "cd": chamfer_voxels(ours.points, rel.points),
        "cov_ours": visibility_coverage(dense, ours.points, rc, tol),
        "cov_rel": visibility_coverage(dense, rel.points, rc, tol),
    }
    row["ratio"] = row["rel_wall"] / row["ours_wall"]
    return row


HEADER = (f"{'mesh':34s} {'faces':>6s} {'ours s':>7s} {'rel s':>7s} {'x wall':>6s} {'x cpu':>6s} "
          f"{'ours kept':>10s} {'released kept (init/uniq/in)':>28s} {'CD o>r':>6s} {'CD r>o':>6s} "
          f"{'cov ours':>8s} {'cov rel':>7s}")


def print_row(r):
    kept = f"{r['ours_full']}/{r['ours_samples']}"
    rk = f"{r['rel_init']}/{r['rel_unique']}/{r['rel_full']}"
    print(f"{r['name'][:34]:34s} {r['faces']:6d} {r['ours_wall']:7.2f} {r['rel_wall']:7.2f} {r['ratio']:6.1f} "
          f"{r['rel_cpu'] / r['ours_cpu']:6.1f} {kept:>10s} {rk:>28s} {r['cd'][0]:6.2f} {r['cd'][1]:6.2f} "
          f"{r['cov_ours']:8.4f} {r['cov_rel']:7.4f}", flush=True)


def bench_rays(mesh, repeats):
    from gem3d_bench.pipelines.stages.raycast import RaycastConfig, ray_directions, ray_targets

    print("\n== ray targets: 2048 medial points x 1000 directions (fixed_top) ==")
    pts = extract_medial(mesh, rng=np.random.default_rng(0)).points
    dirs = ray_directions(RaycastConfig(), 0)
    n_rays = len(pts) * len(dirs)
    ref = None
    for backend in available_backends():
        for threads in (1, None):
            rc = make_raycaster(mesh, backend, nthreads=threads)
            best = np.inf
            for _ in range(repeats):
                t = time.perf_counter()
                dist, hit = ray_targets(rc, pts, dirs)
                best = min(best, time.perf_counter() - t)
            if ref is None:
                ref = (dist, hit)
            agree = (hit == ref[1]).mean()
            both = hit & ref[1]
            dmax = float(np.abs(dist[both] - ref[0][both]).max())
            print(f"  {backend:7s} threads={rc.nthreads}: {best:.3f} s/shape, {n_rays / best / 1e6:.2f} M rays/s, "
                  f"hit fraction {hit.mean():.5f}, agrees with first {agree:.5f} (max |dt| {dmax:.1e})")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=1, help="timed runs of ours per mesh (median)")
    ap.add_argument("--shapenet", type=int, default=2, help="how many ShapeNet fixtures (0 = none)")
    ap.add_argument("--shapenet-faces", type=int, default=10_000, help="watertight max_faces for them")
    ap.add_argument("--limit", type=int, default=None, help="at most this many meshes in all")
    ap.add_argument("--threads", type=int, default=None, help="ray-caster threads of ours (default: all)")
    ap.add_argument("--no-rays", action="store_true", help="skip the ray-casting backend timings")
    args = ap.parse_args()
    cad = SHARED / "misc/cad"
    if not cad.is_dir():
        print(f"no shared data at {SHARED}; nothing to measure")
        return
    import trimesh

    # compile / load the numba kernels once so the first mesh is not charged for it
    extract_medial(trimesh.creation.icosphere(2, radius=0.3), rng=np.random.default_rng(0), num_samples=500,
                   num_points=64)
    meshes = [(n, lambda n=n: load_unit(cad / n)) for n in CAD]
    root = SHARED / "shapenet/ShapeNetCore.v2"
    if args.shapenet and root.is_dir():
        meshes += [(f"{f.parts[-4]}/{f.parts[-3]}", lambda f=f: watertight(f, args.shapenet_faces))
                   for f in shapenet_files(root, args.shapenet)]
    elif args.shapenet:
        print(f"ShapeNet fixtures skipped: none at {root}")
    meshes = meshes[: args.limit]
    print(f"backends installed: {available_backends()}")
    print(f"== medial extraction, mesh -> 2048 points: ours (median of {args.repeats}) vs the released reference "
          f"(bench/medial_released.py), same meshes, same run; ShapeNet watertight max_faces={args.shapenet_faces}"
          " ==")
    print("   x = released seconds / ours; CD in voxels (1/256); cov = visibility coverage (8 nearest, 1/256)")
    print(HEADER)
    rows = []
    for name, make in meshes:
        try:
            rows.append(compare(name, make(), args))
        except Exception as e:  # report and go on: this is a benchmark
            print(f"{name}: failed: {type(e).__name__}: {e}")
            continue
        print_row(rows[-1])
    if rows:
        print(f"median ratio (wall) {statistics.median(r['ratio'] for r in rows):.1f}, "
              f"median CD ours->released {statistics.median(r['cd'][0] for r in rows):.2f} vx, "
              f"released->ours {statistics.median(r['cd'][1] for r in rows):.2f} vx, "
              f"min coverage ours {min(r['cov_ours'] for r in rows):.4f}, "
              f"released {min(r['cov_rel'] for r in rows):.4f}")
    if not args.no_rays:
        bench_rays(load_unit(cad / "fixed_top.ply"), max(args.repeats, 3))


if __name__ == "__main__":
    main()
