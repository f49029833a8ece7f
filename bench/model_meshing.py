"""Envelope meshing on CPU: accelerated field vs the naive all-points minimum, seconds per shape.

Usage: python bench/model_meshing.py [--threads 2] [--medial 2048] [--naive-points 16384] [--json]
       python bench/model_meshing.py --compare [--decoder mlp|tiny|paper] [--fast-dirs 1000,250] [--repeat N]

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

``--compare`` (issue 20) times, in the same run at ``--resolution`` (128), today's path (``mesh_envelope``'s
steps: bound radii over 1000 directions, ``envelope_grid``, marching cubes) against the CPU path
(``--meshing cpu``: ``bound_radii_and_max`` over each of ``--fast-dirs``, ``envelope_grid_lazy`` with the
lower-bound skip unless ``--no-skip``), ``--repeat`` times interleaved (the best time counts), and prints the
seconds of each step, the radius evaluations (bound radii, field), the decoder's seconds, and how far each
CPU path's grid and mesh lie from today's (samples whose sign differs, the largest difference on the samples
marching cubes reads, vertex nearest-neighbour distances in voxels). ``--decoder tiny|paper`` replaces the
bench MLP by a randomly initialised GEM3D decoder of that preset (the real transformer and per-ray MLP, the
cost of a trained one; its output mapped to radii 0.02..0.06). ``--old-cpu`` adds today's path with 250
bound directions (the previous CPU path).

Examples: ``python bench/model_meshing.py --compare --decoder tiny --fast-dirs 1000,250,100 --repeat 2``;
``python bench/model_meshing.py --compare --decoder paper --fast-dirs 100``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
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


class TimedRadius:
    """A radius function counting its queries and the seconds spent in it (the decoder's share)."""

    def __init__(self, fn):
        self.fn, self.queries, self.seconds = fn, 0, 0.0

    def __call__(self, index, dirs):
        t = time.perf_counter()
        r = self.fn(index, dirs)
        self.seconds += time.perf_counter() - t
        self.queries += int(index.shape[0])
        return r

    def reset(self):
        self.queries, self.seconds = 0, 0.0


def decoder_radius(preset: str, medial: torch.Tensor, seed: int = 0):
    """The radius function of a randomly initialised GEM3D decoder of ``preset`` ("tiny" | "paper"): the real
    transformer + per-ray MLP (the cost of a trained one), its sigmoid output s mapped to
    r = 0.04 + 0.02·tanh(20(s − s̄)) (s̄ the output's mean over 4096 random rays): a chair-sized envelope."""
    from gem3d_bench.model import build
    from gem3d_bench.model.generate import radius_function

    torch.manual_seed(seed)
    ae = build("autoencoder", preset).eval()
    g = torch.Generator().manual_seed(seed)
    latents = torch.randn(medial.shape[0], ae.config.width, generator=g)
    fn = radius_function(ae.decoder, medial, latents)
    i = torch.randint(0, medial.shape[0], (4096,), generator=g)
    d = torch.nn.functional.normalize(torch.randn(4096, 3, generator=g), dim=1)
    mean = float(fn(i, d).mean())

    def radius(index, dirs):
        return 0.04 + 0.02 * torch.tanh(20.0 * (fn(index, dirs) - mean))

    return radius


def compare(a, fn, medial, report) -> None:
    """Today's 128³ path against the CPU path (``--meshing cpu``), same shape, same run (see the docstring)."""
    from scipy.spatial import cKDTree

    from gem3d_bench.model.meshing_cpu import SKIP_MARGIN_VOXELS, bound_radii_and_max, envelope_grid_lazy

    import skimage.measure  # noqa: F401  (imports out of the timings)
    import trimesh  # noqa: F401

    res = a.resolution
    tfn = TimedRadius(fn)
    t = time.perf_counter()
    tfn(torch.zeros(65536, dtype=torch.int64), torch.nn.functional.normalize(torch.randn(65536, 3), dim=1))
    report("radius function, 65536 queries", time.perf_counter() - t,
           us_per_query=round((time.perf_counter() - t) / 65536 * 1e6, 3))
    tfn.reset()
    grids, meshes, times = {}, {}, {}
    paths = [("today", 1000, False)] + [(f"cpu{d}", d, True) for d in a.fast_dirs]
    if a.old_cpu:
        paths.insert(1, ("today250", 250, False))
    margin = SKIP_MARGIN_VOXELS * 2.0 * 0.5 / res
    for rep in range(a.repeat):
        for name, dirs, lazy in paths:
            tfn.reset()
            t0 = time.perf_counter()
            if lazy:
                b, bmax = bound_radii_and_max(tfn, a.medial, dirs)
            else:
                b, bmax = bound_radii(tfn, a.medial, dirs), None
            t1 = time.perf_counter()
            bq = tfn.queries
            tfn.reset()
            st = {}
            g = (envelope_grid_lazy(tfn, medial, res, bounds=b, stats=st, bounds_max=None if a.no_skip else bmax,
                                    max_margin=margin) if lazy else envelope_grid(tfn, medial, res, bounds=b))
            t2 = time.perf_counter()
            m = mesh_from_field(g)
            t3 = time.perf_counter()
            if name not in times or t3 - t0 < times[name]:
                grids[name], meshes[name], times[name] = g, m, t3 - t0
            extra = {k: v for k, v in st.items() if k in ("shell", "active", "boundary")}
            report(f"{name}: {'lazy' if lazy else 'envelope_grid'}, {dirs} bound dirs, {res}^3, run {rep + 1} "
                   "(s per shape)", t3 - t0, bounds_s=round(t1 - t0, 2), bound_queries=bq,
                   field_s=round(t2 - t1, 2), field_decoder_s=round(tfn.seconds, 2), field_queries=tfn.queries,
                   marching_cubes_s=round(t3 - t2, 2), faces=len(m.faces), load1=round(os.getloadavg()[0], 2),
                   **extra)
    for name in times:
        report(f"best of {a.repeat}: {name} (s per shape)", times[name],
               today_over_this=round(times["today"] / times[name], 2))
    ref, mref = grids["today"], meshes["today"]
    for name in grids:
        if name == "today":
            continue
        g, m = grids[name], meshes[name]
        d1 = cKDTree(m.vertices).query(mref.vertices)[0] * res
        d2 = cKDTree(mref.vertices).query(m.vertices)[0] * res
        from gem3d_bench.model.meshing_cpu import boundary_samples

        read = boundary_samples(ref < 0) | (ref >= 0)
        both = read & (boundary_samples(g < 0) | (g >= 0))
        report(f"check: {name} vs today", 0.0, samples_sign_differs=int(((g < 0) != (ref < 0)).sum()),
               of_samples=ref.numel(),
               max_abs_diff_read_samples=float((g - ref)[both].abs().max()) if bool(both.any()) else 0.0,
               vertex_nn_mean_voxels=round(float((d1.mean() + d2.mean()) / 2), 5),
               vertex_nn_max_voxels=round(float(max(d1.max(), d2.max())), 4))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--medial", type=int, default=2048)
    ap.add_argument("--naive-points", type=int, default=16384, help="0: the whole 128^3 grid")
    ap.add_argument("--no-256", action="store_true", help="skip the 256^3 mesh")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--compare", action="store_true", help="only today's path vs the CPU path (--meshing cpu)")
    ap.add_argument("--fast-dirs", default="1000,250", help="bound directions of the CPU path(s), comma-separated")
    ap.add_argument("--old-cpu", action="store_true", help="also today's path with 250 bound directions")
    ap.add_argument("--no-skip", action="store_true", help="CPU path without the lower-bound skip (today's mesh)")
    ap.add_argument("--repeat", type=int, default=1, help="--compare: run every path this many times, interleaved")
    ap.add_argument("--decoder", default="mlp", choices=("mlp", "tiny", "paper"),
                    help="radius function: the bench MLP or a random GEM3D decoder of that preset")
    ap.add_argument("--resolution", type=int, default=128, help="grid of --compare")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rng = np.random.default_rng(0)
    medial = torch.from_numpy(chair_skeleton(a.medial, rng))
    a.fast_dirs = [int(x) for x in str(a.fast_dirs).split(",") if x.strip()]
    fn = RandomRadiusMLP(a.medial, seed=0) if a.decoder == "mlp" else decoder_radius(a.decoder, medial)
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
