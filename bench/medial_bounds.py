"""Why a perfect decoder's envelope loses surface: "sees but does not bound", and whether a selection could fix it.

Usage: python bench/medial_bounds.py [--only ID,...] [--sets shapenet] [--samples 20000] [--medial KEY=VALUE ...]

Per shape (the watertight mesh from ``bench/envelope_ceiling.py``'s cache, the medial stage's default points):
the surface samples whose envelope gap (``geometry.medial_envelope.envelope_gap``, the meshing's 3 candidates of
smallest bound ``‖x − s‖ − R_s``) exceeds one 128³ voxel are *lost*. For them:

* ``seen8`` — share visible from one of their 8 nearest stored points (the coverage rule: it sees them, but
  none of the 3 candidates does);
* ``fixable`` — share for which some inside point c *could* enter the 3 candidates and see x: c among the
  converged medial set, the stored points, or points at depths 1/4, 1/2, 3/4 of x's inward chord, with
  ``‖x − c‖ − R_c`` below x's 3rd smallest bound and c seeing x (within half a voxel). What is not fixable
  cannot be recovered by any choice of points from that pool under the meshing's 3-candidate, 0.8-quantile rule;
* ``cand_R`` / ``cand_d`` / ``best_R`` — median bound radius R of the 3 candidates, their median distance from x,
  and the median R of the best point that sees x (a thick part's points win the candidate slots by their large R,
  from farther away than the nearest points).

The candidates are the exact 3 smallest bounds over every stored point
(``geometry.medial_envelope.smallest_bounds``), as the meshing finds them.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def diagnose(mesh, stored, full, rc, samples: int, seed: int, resolution: int = 128, near: int = 64) -> dict:
    """mesh : trimesh; stored : (M, 3) the medial stage's real points; full : (N, 3) the converged set."""
    from pykdtree.kdtree import KDTree

    from gem3d_bench.geometry.medial_coverage import covered, sees
    from gem3d_bench.geometry.medial_envelope import envelope_gap, smallest_bounds, true_bound_radii
    from gem3d_bench.geometry.sampling import sample_surface

    side = float(np.ptp(np.asarray(mesh.vertices), axis=0).max())
    voxel = side / resolution
    x, n, _ = sample_surface(mesh, samples, np.random.default_rng(seed))
    r_s = true_bound_radii(stored, rc)
    gap = envelope_gap(x, stored, r_s, rc)
    lost = np.flatnonzero(gap > voxel)
    out = {"lost": float(len(lost) / len(x)), "lost_n": int(len(lost))}
    if len(lost) == 0:
        return out
    xl, nl = x[lost], n[lost]
    out["seen8"] = float(covered(xl, stored, 8, rc, side / 256, dist="none")[0].mean())
    bv, bi = smallest_bounds(xl, stored, r_s, 3)  # the meshing's 3 candidates, searched over every point
    b3 = bv[:, -1]
    out["cand_R"] = float(np.median(r_s[bi]))
    out["cand_dist"] = float(np.median(np.linalg.norm(xl[:, None] - stored[bi], axis=2)))
    t, hit = rc.first_hit(xl - 1e-5 * nl, -nl)
    t = np.where(hit, t, 0.0)
    chords = [xl - (1e-5 + f * t)[:, None] * nl for f in (0.25, 0.5, 0.75)]
    pool = np.concatenate([full, stored])
    r_p = true_bound_radii(pool, rc)
    fixable = np.zeros(len(xl), dtype=bool)
    best_r = np.full(len(xl), np.nan)
    kk = min(near, len(pool))
    dp, ip = KDTree(pool).query(xl, k=kk)
    dp, ip = np.asarray(dp).reshape(len(xl), kk), np.asarray(ip).reshape(len(xl), kk)
    ok = dp - r_p[ip] < b3[:, None]
    rows, cols = np.nonzero(ok)
    if len(rows):
        seen = sees(pool[ip[rows, cols]], xl[rows], rc, 0.5 * voxel)
        fixable[rows[seen]] = True
        for rr, cc in zip(rows[seen], cols[seen]):
            best_r[rr] = np.fmax(best_r[rr], r_p[ip[rr, cc]])
    for c in chords:
        r_c = true_bound_radii(c, rc)
        good = (np.linalg.norm(xl - c, axis=1) - r_c < b3) & sees(c, xl, rc, 0.5 * voxel)
        fixable |= good
        best_r = np.where(good, np.fmax(best_r, r_c), best_r)
    out["fixable"] = float(fixable.mean())
    out["best_R"] = float(np.nanmedian(best_r)) if np.isfinite(best_r).any() else float("nan")
    return out


def main(argv=None):
    import envelope_ceiling as E

    from gem3d_bench.common.seeds import derive_seed
    from gem3d_bench.geometry.medial import extract_medial
    from gem3d_bench.geometry.raycast import make_raycaster
    from gem3d_bench.pipelines.config import default_stage_names, resolve_config
    from gem3d_bench.pipelines.stage import STAGES, ShapeContext

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", default=str(E.SHARED))
    ap.add_argument("--sets", default="shapenet")
    ap.add_argument("--only", default=None)
    ap.add_argument("--samples", type=int, default=20_000)
    ap.add_argument("--medial", action="append", default=[])
    ap.add_argument("--cache", default="/tmp/gem3d_envelope_cache")
    args = ap.parse_args(argv)
    stages = {s: {} for s in default_stage_names()}
    stages["medial"] = E._pairs(args.medial)
    cfg = resolve_config({"dataset": {"kind": "folder", "root": "."}, "stages": stages})
    mcfg = cfg.stages["medial"]
    only = set(args.only.split(",")) if args.only else None
    print(f"{'shape':44s} {'pts':>5s} {'lost%':>6s} {'seen8':>6s} {'fixable':>7s} {'cand_R':>7s} {'cand_d':>7s} "
          f"{'best_R':>7s}")
    for name in args.sets.split(","):
        for src in E._sources(name, Path(args.shared)):
            if only and src.shape_id not in only:
                continue
            mesh = E._watertight(name, src, cfg, Path(args.cache) if args.cache else None)
            ctx = ShapeContext(source=src, seed=cfg.seed, dataset_arrays={})
            ctx.mesh = mesh
            STAGES["medial"].run(ctx, mcfg)
            stored = ctx.row["medial_points"].astype(np.float64)[:min(int(ctx.row["medial_num_full"]),
                                                                      len(ctx.row["medial_points"]))]
            rc = make_raycaster(mesh)
            full = extract_medial(mesh, num_samples=mcfg.num_samples, num_points=None, raycaster=rc,
                                  rng=np.random.default_rng(derive_seed(cfg.seed, src.shape_id, "bounds"))).points
            d = diagnose(mesh, stored, full, rc, args.samples, derive_seed(cfg.seed, src.shape_id, "bounds_x"))
            print(f"{src.shape_id[:44]:44s} {len(stored):5d} {100 * d['lost']:6.2f} {d.get('seen8', 1.0):6.3f} "
                  f"{d.get('fixable', 1.0):7.3f} {d.get('cand_R', np.nan):7.4f} {d.get('cand_dist', np.nan):7.4f} "
                  f"{d.get('best_R', np.nan):7.4f}",
                  flush=True)


if __name__ == "__main__":
    main()
