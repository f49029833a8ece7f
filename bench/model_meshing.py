"""Envelope meshing on CPU: accelerated field vs the naive all-points minimum, seconds per shape.

Usage: python bench/model_meshing.py [--threads 2] [--medial 2048] [--naive-points 16384] [--json]

A chair-like skeleton (a seat sheet, a back sheet, four legs: 2048 points) and a decoder-like random MLP
radius function (per-point latent + Fourier features of the direction → 2 hidden layers of 64 → radius
0.02..0.06) stand in for a trained autoencoder. Timed in the same run:

* naive: ``envelope_field_naive`` (every grid point against every medial point). Its cost is exactly
  linear in the number of points (each point makes N radius queries), so by default it is timed on
  ``--naive-points`` random grid points and scaled to 128³; ``--naive-points 0`` times the whole grid.
* accelerated, all points: ``envelope_field`` on all 128³ cell centres (no coarse pass).
* accelerated, coarse to fine: ``envelope_grid`` at 128³ (the meshing path), and the steps of
  ``mesh_envelope`` (bound radii + field + marching cubes) at 128³ and 256³: seconds per shape.

Prints ratios naive / accelerated; ``--json`` adds one JSON object per measurement.

``--compare`` (issue 20) times, in the same run at 128³, today's path (bound radii over 1000 directions,
coarse blocks tested through the cell lists of ``smallest_bounds``, as before this change) against the CPU
path (bound radii over ``--fast-dirs`` directions, computed once and reusable, coarse blocks tested by the
brute-force ``min_bound``) and the released rule (``--meshing released``), and prints how far the CPU
path's mesh lies from today's (sign agreement of the grids, vertex nearest-neighbour distances in voxels).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem3d_bench.model.meshing import (bound_radii, envelope_field, envelope_field_naive,  # noqa: E402
                                       envelope_grid, grid_coordinates, mesh_from_field)


def chair_skeleton(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float32 medial points: a seat and a back (sheets) and four legs (segments)."""
    legs = [(-0.22, -0.22), (-0.22, 0.22), (0.22, -0.22), (0.22, 0.22)]
    n_seat, n_back = int(0.35 * n), int(0.3 * n)
    n_leg = (n - n_seat - n_back) // 4
    out = [np.stack([rng.uniform(-0.25, 0.25, n_seat), np.zeros(n_seat), rng.uniform(-0.25, 0.25, n_seat)], 1),
           np.stack([rng.uniform(-0.25, 0.25, n_back), rng.uniform(0.0, 0.4, n_back), np.full(n_back, -0.25)], 1)]
    for x, z in legs:
        out.append(np.stack([np.full(n_leg, x), rng.uniform(-0.4, 0.0, n_leg), np.full(n_leg, z)], 1))
    pts = np.concatenate(out)
    if len(pts) < n:
        pts = np.concatenate([pts, pts[rng.integers(0, len(pts), n - len(pts))]])
    return (pts + rng.normal(0, 0.005, pts.shape)).astype(np.float32)


class RandomRadiusMLP:
    """A decoder-like radius function: r = 0.02 + 0.04·sigmoid(MLP(z_i, fourier(d)))."""

    def __init__(self, num_medial: int, seed: int = 0, latent: int = 32, hidden: int = 64, freqs: int = 4):
        g = torch.Generator().manual_seed(seed)
        self.z = torch.randn(num_medial, latent, generator=g)
        self.basis = torch.randn(3, freqs, generator=g) * 2.0
        width = latent + 3 + 2 * freqs
        self.l1 = torch.nn.Linear(width, hidden)
        self.l2 = torch.nn.Linear(hidden, hidden)
        self.l3 = torch.nn.Linear(hidden, 1)
        with torch.no_grad():
            for lin in (self.l1, self.l2, self.l3):
                lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) / math.sqrt(lin.in_features))
                lin.bias.zero_()

    @torch.no_grad()
    def __call__(self, index: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        proj = dirs @ self.basis
        h = torch.cat([self.z[index], dirs, proj.sin(), proj.cos()], 1)
        h = torch.relu(self.l2(torch.relu(self.l1(h))))
        return 0.02 + 0.04 * torch.sigmoid(self.l3(h)[:, 0])


def timed(fn, *args, **kw):
    t = time.perf_counter()
    out = fn(*args, **kw)
    return time.perf_counter() - t, out


def compare(a, fn, medial, report) -> None:
    """Today's 128³ path vs the CPU path vs the released rule, same shape, same run (see the docstring)."""
    from scipy.spatial import cKDTree

    from gem3d_bench.model import meshing as M
    from gem3d_bench.model.meshing_released import mesh_envelope_released

    import skimage.measure  # noqa: F401  (imports out of the timings)

    def cells_min_bound(med, pts, b):  # the coarse test as it was: smallest_bounds with k = 1
        return M.smallest_bounds(med, pts, b, 1)[0][:, 0]

    fast_min_bound = M.min_bound
    t0 = time.perf_counter()
    b_today = bound_radii(fn, a.medial, 1000)
    t1 = time.perf_counter()
    M.min_bound = cells_min_bound
    try:
        g_today = envelope_grid(fn, medial, 128, bounds=b_today)
    finally:
        M.min_bound = fast_min_bound
    t2 = time.perf_counter()
    m_today = mesh_from_field(g_today)
    t3 = time.perf_counter()
    today = t3 - t0
    report("today 128^3 (s per shape)", today, bounds_s=round(t1 - t0, 2), field_s=round(t2 - t1, 2),
           marching_cubes_s=round(t3 - t2, 2), faces=len(m_today.faces))
    t0 = time.perf_counter()
    b_fast = bound_radii(fn, a.medial, a.fast_dirs)
    t1 = time.perf_counter()
    g_fast = envelope_grid(fn, medial, 128, bounds=b_fast)
    t2 = time.perf_counter()
    m_fast = mesh_from_field(g_fast)
    t3 = time.perf_counter()
    report(f"CPU path 128^3, {a.fast_dirs} bound dirs (s per shape)", t3 - t0, bounds_s=round(t1 - t0, 2),
           field_s=round(t2 - t1, 2), marching_cubes_s=round(t3 - t2, 2), faces=len(m_fast.faces),
           today_over_cpu=round(today / (t3 - t0), 2))
    t2b = time.perf_counter()
    g_same = envelope_grid(fn, medial, 128, bounds=b_today)
    report("CPU path field only, today's bounds", time.perf_counter() - t2b,
           identical_to_today=bool(torch.equal(g_same < 0, g_today < 0)),
           max_abs_diff_near_zero=float((g_same - g_today)[g_today.abs() <= 0.02].abs().max()))
    d1 = cKDTree(m_fast.vertices).query(m_today.vertices)[0] * 128
    d2 = cKDTree(m_today.vertices).query(m_fast.vertices)[0] * 128
    report("check: CPU path vs today", 0.0, sign_agree=float(((g_fast < 0) == (g_today < 0)).double().mean()),
           samples_sign_differs=int(((g_fast < 0) != (g_today < 0)).sum()),
           vertex_nn_mean_voxels=round(float((d1.mean() + d2.mean()) / 2), 5),
           vertex_nn_max_voxels=round(float(max(d1.max(), d2.max())), 3),
           bound_rel_diff_max=round(float(((b_fast - b_today) / b_today).abs().max()), 5))
    t0 = time.perf_counter()
    m_rel = mesh_envelope_released(fn, medial, 128, use="reconstruct")
    report("released rule 128^3 (s per shape)", time.perf_counter() - t0, faces=len(m_rel.faces),
           today_over_released=round(today / (time.perf_counter() - t0), 2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--medial", type=int, default=2048)
    ap.add_argument("--naive-points", type=int, default=16384, help="0: the whole 128^3 grid")
    ap.add_argument("--no-256", action="store_true", help="skip the 256^3 mesh")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--compare", action="store_true", help="only today's path vs the CPU path vs released")
    ap.add_argument("--fast-dirs", type=int, default=250)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rng = np.random.default_rng(0)
    medial = torch.from_numpy(chair_skeleton(a.medial, rng))
    fn = RandomRadiusMLP(a.medial, seed=0)
    rows = []

    def report(name, seconds, **extra):
        rows.append({"name": name, "seconds": seconds, **extra})
        print(f"{name:40s} {seconds:9.3f} s " + " ".join(f"{k}={v}" for k, v in extra.items()))

    if a.compare:
        compare(a, fn, medial, report)
        if a.json:
            for r in rows:
                print(json.dumps({"bench": "model_meshing", "threads": a.threads, **r}))
        return
    t_b, bounds = timed(bound_radii, fn, a.medial)
    report("bound_radii (1000 dirs)", t_b, medial=a.medial)
    xs = grid_coordinates(128, 0.5)
    pts = torch.stack(torch.meshgrid(xs, xs, xs, indexing="ij"), -1).reshape(-1, 3)
    if a.naive_points and a.naive_points < len(pts):
        sub = pts[torch.from_numpy(rng.choice(len(pts), a.naive_points, replace=False))]
        t_sub, f_sub = timed(envelope_field_naive, fn, medial, sub)
        t_naive = t_sub * len(pts) / len(sub)
        report("naive field 128^3 (extrapolated)", t_naive, timed_points=len(sub), timed_seconds=round(t_sub, 3))
    else:
        sub = pts
        t_naive, f_sub = timed(envelope_field_naive, fn, medial, pts)
        report("naive field 128^3", t_naive)
    t_all, f_all = timed(envelope_field, fn, medial, pts, bounds)
    report("accelerated field, all 128^3 points", t_all, ratio=round(t_naive / t_all, 1))
    t_grid, grid = timed(envelope_grid, fn, medial, 128, bounds=bounds)
    report("accelerated field, coarse-to-fine 128^3", t_grid, ratio=round(t_naive / t_grid, 1))
    # agreement on the naive-timed points (band points only: elsewhere the field holds a lower bound)
    f_acc = envelope_field(fn, medial, sub, bounds)
    band = f_sub.abs() <= 0.02
    dev = (f_acc - f_sub)[band].abs()
    report("check: |acc - naive| on band points", 0.0, band_points=int(band.sum()),
           max_abs=float(dev.max()) if band.any() else 0.0,
           frac_equal=round(float((dev < 1e-5).double().mean()) if band.any() else 1.0, 4),
           sign_agree=round(float(((f_acc < 0) == (f_sub < 0)).double().mean()), 5))
    import skimage.measure  # noqa: F401  (imports out of the timings)
    import trimesh  # noqa: F401
    for res in (128,) + (() if a.no_256 else (256,)):
        t0 = time.perf_counter()
        b = bound_radii(fn, a.medial)
        t1 = time.perf_counter()
        grid = envelope_grid(fn, medial, res, bounds=b)
        t2 = time.perf_counter()
        mesh = mesh_from_field(grid)
        t3 = time.perf_counter()
        report(f"mesh_envelope {res}^3 (s per shape)", t3 - t0, bounds_s=round(t1 - t0, 2),
               field_s=round(t2 - t1, 2), marching_cubes_s=round(t3 - t2, 2), faces=len(mesh.faces),
               watertight=bool(mesh.is_watertight))
    if a.json:
        for r in rows:
            print(json.dumps({"bench": "model_meshing", "threads": a.threads, **r}))


if __name__ == "__main__":
    main()
