"""Benchmark of the generative metrics at the paper's scale (one category: 337 refs x 1011 samples).

Prints throughputs and ratios against naive baselines timed in the same run:

* the full CD-based metric set (MMD/COV from S x R, 1-NNA from S x S and R x R) with
  ``pairwise_chamfer`` vs a per-pair cKDTree Chamfer;
* default features for all 1348 clouds, then FID, KID, PRD and improved P&R on them;
* approximate EMD pairs/s (``emd_approx_pair`` and threaded ``pairwise_emd``) vs the exact
  assignment (scipy) per pair;
* the share of pairs the pruned exact-EMD search solves on the fixtures (GEM3D's 9 real
  generated meshes vs the 41 ShapeNet fixtures, and fixtures split in two halves).

Clouds are jittered/deformed copies of the ShapeNet fixtures (../shared/data), 2048 points.

    .venv/bin/python bench/metrics_gen.py [--refs 337] [--samples 1011] [--skip-exact] [--exact-points 2048]
"""
from __future__ import annotations

import argparse
import glob
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared" / "data"


def log(*a):
    print(*a, flush=True)


def unit_cube(p):
    lo, hi = p.min(axis=-2, keepdims=True), p.max(axis=-2, keepdims=True)
    return (p - (lo + hi) / 2) / (hi - lo).max(axis=-1, keepdims=True)


def mesh_cloud(path, n, dense, seed):
    import trimesh

    from gem3d_bench.geometry.sampling import fps_surface

    m = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    v = np.asarray(m.vertices)
    m = trimesh.Trimesh(unit_cube(v), m.faces, process=False)
    return fps_surface(m, n, dense, np.random.default_rng(seed))[0]


def fixtures(n=2048, dense=20_000):
    files = sorted(glob.glob(str(SHARED / "shapenet/ShapeNetCore.v2/*/*/models/model_normalized.obj")))
    clouds = np.stack([mesh_cloud(f, n, dense, 0) for f in files])
    return clouds, [f.split("/")[-4] for f in files]


def gem3d_outputs(n=2048, dense=20_000):
    files = sorted(glob.glob(str(SHARED / "gem3d_outputs/generation/*.ply")))
    return np.stack([mesh_cloud(f, n, dense, 0) for f in files])


def deformed(base, count, rng):
    """count clouds: random fixture, anisotropic scale 0.8-1.2, rotation about y, jitter 0.005."""
    out = np.empty((count,) + base.shape[1:])
    for i in range(count):
        p = base[rng.integers(len(base))] * rng.uniform(0.8, 1.2, 3)
        a = rng.uniform(-0.3, 0.3)
        rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        p = p @ rot.T + rng.normal(0, 0.005, p.shape)
        out[i] = unit_cube(p)
    return out


def timed(fn, *a, **k):
    t = time.perf_counter()
    r = fn(*a, **k)
    return r, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--refs", type=int, default=337)
    ap.add_argument("--samples", type=int, default=1011)
    ap.add_argument("--skip-exact", action="store_true")
    ap.add_argument("--exact-points", type=int, default=2048, help="points per cloud for the exact-EMD fraction")
    args = ap.parse_args()
    if not SHARED.is_dir():
        sys.exit(f"shared data not found at {SHARED}")

    from scipy.spatial import cKDTree

    from gem3d_bench.metrics.emd import emd_approx_pair, emd_approx_pair_previous, emd_exact_pair
    from gem3d_bench.metrics.features import get_extractor
    from gem3d_bench.metrics.fid import fid, kid
    from gem3d_bench.metrics.generative import chamfer_matrix, chamfer_self_matrix, emd_set_minima
    from gem3d_bench.metrics.pairwise import pairwise_emd
    from gem3d_bench.metrics.prd import improved_precision_recall, prd
    from gem3d_bench.metrics.sets import coverage, mmd, one_nna

    (base, cats), t = timed(fixtures)
    log(f"fixtures: {len(base)} clouds of {base.shape[1]} points loaded in {t:.1f}s")
    rng = np.random.default_rng(0)
    R = deformed(base, args.refs, rng)
    S = deformed(base, args.samples, rng)
    ns, nr = len(S), len(R)

    # --- Chamfer: naive baseline, then the full CD metric set ----------------------------------------
    def naive_cd(x, y):
        a = cKDTree(y).query(x)[0]
        b = cKDTree(x).query(y)[0]
        return (a * a).mean() + (b * b).mean()

    k = 60
    _, t = timed(lambda: [naive_cd(S[i % ns], R[i % nr]) for i in range(k)])
    naive_pps = k / t
    chamfer_matrix(S[:2], R[:2], "pointflow")  # compile / warm up
    total = {}
    d_sr, total["cd_sr"] = timed(chamfer_matrix, S, R, "pointflow")
    cd_pps = d_sr.size / total["cd_sr"]
    d_ss, total["cd_ss"] = timed(chamfer_self_matrix, S, "pointflow")
    d_rr, total["cd_rr"] = timed(chamfer_self_matrix, R, "pointflow")
    res, total["cd_metrics"] = timed(lambda: (mmd(d_sr), coverage(d_sr), one_nna(d_ss, d_rr, d_sr)))
    log(f"chamfer S x R: {d_sr.size} pairs in {total['cd_sr']:.1f}s = {cd_pps:.0f} pairs/s "
          f"(naive cKDTree baseline {naive_pps:.0f} pairs/s, ratio {cd_pps / naive_pps:.1f}x)")
    log(f"chamfer S x S + R x R (upper block triangles): {total['cd_ss'] + total['cd_rr']:.1f}s")
    log(f"  MMD-CD {res[0]:.5f}  COV-CD {res[1]:.3f}  1-NNA-CD {res[2].accuracy:.3f}")

    # --- features and feature metrics ----------------------------------------------------------------
    ext = get_extractor("default")
    fs, total["features"] = timed(ext.extract, S)
    fr, t = timed(ext.extract, R)
    total["features"] += t
    log(f"default features ({ext.dim}-D) for {ns + nr} clouds: {total['features']:.1f}s "
          f"({(ns + nr) / total['features']:.0f} clouds/s)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        v_fid, total["fid"] = timed(fid, fs, fr)
    v_kid, total["kid"] = timed(kid, fs, fr, seed=0)
    v_prd, total["prd"] = timed(prd, fs, fr, seed=0)
    v_ipr, total["ipr"] = timed(improved_precision_recall, fs, fr)
    log(f"FID {v_fid:.4f} ({total['fid']:.2f}s)  KID {v_kid.mean:.5f}±{v_kid.std:.5f} ({total['kid']:.2f}s)  "
          f"PRD P {v_prd.precision:.3f} R {v_prd.recall:.3f} ({total['prd']:.2f}s)  "
          f"IPR P {v_ipr.precision:.3f} R {v_ipr.recall:.3f} ({total['ipr']:.2f}s)")
    full = sum(total.values())
    log(f"FULL CD + features + FID/KID/PRD/IPR metric set, {nr} refs x {ns} samples: {full:.1f}s "
          f"({full / 60:.2f} min; goal <= 10 min)")

    # --- EMD throughput -------------------------------------------------------------------------------
    emd_approx_pair(S[0], R[0])
    emd_approx_pair_previous(S[0], R[0])
    k = 12
    _, t = timed(lambda: [emd_approx_pair(S[i % ns], R[i % nr]) for i in range(k)])
    approx_pps = k / t
    _, t = timed(lambda: [emd_approx_pair_previous(S[i % ns], R[i % nr]) for i in range(k)])
    log(f"approx EMD per pair call: gathered kernel {approx_pps:.1f} pairs/s, previous kernel "
        f"(emd.approx_match_cost) {k / t:.1f} pairs/s -> ratio new/previous {approx_pps * t / k:.2f}x (issue #24)")
    pairwise_emd(S[:2], R[:2], method="approx")
    blk, t = timed(pairwise_emd, S[:8], R[:6], method="approx")
    approx_block_pps = blk.size / t
    k = 2
    _, t = timed(lambda: [emd_exact_pair(S[i], R[i]) for i in range(k)])
    exact_pps = k / t
    log(f"approx EMD: {approx_pps:.1f} pairs/s per pair call, {approx_block_pps:.1f} pairs/s pairwise_emd "
          f"(threads); exact assignment {exact_pps:.2f} pairs/s (approx/exact {approx_pps / exact_pps:.0f}x)")

    # --- exact-EMD pruning on the fixtures ------------------------------------------------------------
    if not args.skip_exact:
        n = args.exact_points
        fixt = unit_cube(base[:, :n])  # the first n FPS points are themselves an FPS sample
        gen = unit_cube(gem3d_outputs()[:, :n])
        pair = lambda a, b: float(emd_exact_pair(a, b))  # noqa: E731
        for label, s_, r_ in [("GEM3D 9 outputs vs 41 fixtures", gen, fixt),
                              ("fixture halves (20 vs 21)", fixt[0::2], fixt[1::2])]:
            (mins, st), t = timed(emd_set_minima, s_, r_, pair)
            log(f"exact EMD pruned, {label}, {n} points: solved {st.pairs_solved}/{st.pairs_total} pairs "
                  f"= {100 * st.fraction_solved:.1f}% (nn-bound evaluations {st.pairs_mid_bound}), {t:.1f}s; "
                  f"MMD-EMD {mins['rs_min'].mean():.5f}")


if __name__ == "__main__":
    main()
