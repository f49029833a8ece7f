"""Medial extraction (Algorithm 1) and ray targets: seconds per mesh, ratio vs the released GEM3D code.

Usage: python bench/medial.py [--repeats 3] [--shapenet N] [--threads 1]

* CAD meshes (closed already; unit-cube normalised): seconds from the mesh to 2048 medial
  points (median of ``--repeats``, wall and process CPU), and the ratio against the released
  implementation's published seconds on a 2-core machine (10.3 s fixed_top, 5.1 s
  1002_tray_bottom, 23.5 s fertility).
* ShapeNet fixtures (first ``--shapenet`` models): made watertight with
  ``geometry.watertight.make_watertight`` (not timed), then timed like the CAD meshes.
* Ray casting backends: rays/s of each installed backend on the 2048 × 1000 ray targets of
  fixed_top (1 thread and all threads), and the seconds per shape of the ray targets.

``--threads`` caps the threads the ray casters use (default: all cores); the rest of the
medial extraction is single-threaded.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem3d_bench.geometry.medial import extract_medial  # noqa: E402
from gem3d_bench.geometry.normalize import apply, normalization  # noqa: E402
from gem3d_bench.geometry.raycast import available_backends, make_raycaster  # noqa: E402
from gem3d_bench.pipelines.stages.raycast import RaycastConfig, ray_directions, ray_targets  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
PUBLISHED = {"fixed_top.ply": 10.3, "1002_tray_bottom.STL": 5.1, "fertility.off": 23.5}


def load_unit(path):
    import trimesh

    m = trimesh.load(path, force="mesh", process=True)
    c, s = normalization(m.vertices)
    return trimesh.Trimesh(apply(m.vertices, c, s), m.faces, process=False)


def time_medial(mesh, repeats, threads):
    walls, cpus, res = [], [], None
    for r in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        rc = make_raycaster(mesh, nthreads=threads)
        res = extract_medial(mesh, rng=np.random.default_rng(r), raycaster=rc)
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus), res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--shapenet", type=int, default=41, help="how many ShapeNet fixtures (0 = none)")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    cad = SHARED / "misc/cad"
    if not cad.is_dir():
        print(f"no shared data at {SHARED}; nothing to measure")
        return
    import trimesh

    # compile / load the numba kernels once so the first mesh is not charged for it
    extract_medial(trimesh.creation.icosphere(2, radius=0.3), rng=np.random.default_rng(0), num_samples=500,
                   num_points=64)

    default = make_raycaster(load_unit(cad / "fixed_top.ply")).backend
    print(f"backends installed: {available_backends()}; default: {default}")
    print("\n== medial extraction, mesh -> 2048 medial points (median of %d) ==" % args.repeats)
    print(f"{'mesh':28s} {'faces':>7s} {'wall s':>7s} {'cpu s':>7s} {'published':>9s} {'x(wall)':>7s} "
          f"{'x(cpu)':>7s}  full  dropped  iters  sd/iter/finish s")
    for name, pub in PUBLISHED.items():
        mesh = load_unit(cad / name)
        w, c, res = time_medial(mesh, args.repeats, args.threads)
        i = res.info
        print(f"{name:28s} {len(mesh.faces):7d} {w:7.3f} {c:7.3f} {pub:9.1f} {pub / w:7.1f} {pub / c:7.1f} "
              f"{res.num_full:5d} {i['dropped_outside']:7d} {i['iterations']:6d}  "
              f"{i['seconds_diameter']:.3f}/{i['seconds_iterate']:.3f}/{i['seconds_finish']:.3f}")

    root = SHARED / "shapenet/ShapeNetCore.v2"
    if args.shapenet and root.is_dir():
        try:
            from gem3d_bench.geometry.watertight import make_watertight
        except ImportError:
            make_watertight = None
        if make_watertight is None:
            print("\nShapeNet fixtures skipped: gem3d_bench.geometry.watertight.make_watertight not available")
        else:
            files = sorted(root.glob("*/*/models/model_normalized.obj"))[: args.shapenet]
            walls, cpus, fails = [], [], 0
            print(f"\n== ShapeNet fixtures ({len(files)}), watertight mesh -> 2048 medial points ==")
            for f in files:
                try:
                    wt, _ = make_watertight(load_unit(f))
                    w, c, res = time_medial(wt, 1, args.threads)
                except Exception as e:  # report and go on: this is a benchmark
                    fails += 1
                    print(f"  {f.parts[-4]}/{f.parts[-3]}: failed: {e}")
                    continue
                walls.append(w)
                cpus.append(c)
                print(f"  {f.parts[-4]}/{f.parts[-3][:12]} faces {len(wt.faces):6d}  wall {w:.3f} s  cpu {c:.3f} s  "
                      f"full {res.num_full}  dropped {res.info['dropped_outside']}")
            if walls:
                print(f"ShapeNet median: wall {statistics.median(walls):.3f} s, cpu {statistics.median(cpus):.3f} s, "
                      f"max wall {max(walls):.3f} s, failures {fails}")
    elif args.shapenet:
        print(f"\nShapeNet fixtures skipped: none at {root}")

    print("\n== ray targets: 2048 medial points x 1000 directions (fixed_top) ==")
    mesh = load_unit(cad / "fixed_top.ply")
    pts = extract_medial(mesh, rng=np.random.default_rng(0)).points
    dirs = ray_directions(RaycastConfig(), 0)
    n_rays = len(pts) * len(dirs)
    ref = None
    for backend in available_backends():
        for threads in (1, None):
            rc = make_raycaster(mesh, backend, nthreads=threads)
            best = np.inf
            for _ in range(args.repeats):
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


if __name__ == "__main__":
    main()
