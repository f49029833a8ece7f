"""Visibility coverage of the stored medial set on the ShapeNet fixtures: the selection's variants side by side.

Usage: python bench/medial_coverage.py [--limit N] [--json]

Each fixture goes through the pipeline's load → normalize → watertight stages (default config), then
``extract_medial`` with the medial stage's defaults once; the coverage selection (step 6 of
``geometry/medial.py``) is then re-run on the same converged set and the same selection samples in four
variants, in alternating order per shape:

* ``plain`` — FPS core + coverage picks (unused medial points, chord midpoints) + plain FPS fill
  (``shallow=False, repairs=0``: the selection before this bench);
* ``shallow`` — plus inside points at depth d_8/2 under faces no medial point can cover (``repairs=0``);
* ``repairs2`` / ``default`` — plus the FPS fill that does not undo the picks (2 and 4 repair rounds;
  4 is the default).

Per variant: the selection's process CPU seconds and the visibility coverage (share of 100k fresh surface
samples, independent of the selection's, visible from one of their 8 nearest stored points, first hit within
1/256) — min / mean over the fixtures and how many are below 0.995 (issue #12 item 2's aim). Runs with the
workers' thread settings.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from gem3d_bench.pipelines.executors import THREAD_ENV  # noqa: E402  (imports neither numpy nor any kernel)

os.environ.update(THREAD_ENV)

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import gem3d_bench.geometry.medial_coverage as gmc  # noqa: E402
from gem3d_bench.datasets.base import list_dataset  # noqa: E402
from gem3d_bench.geometry.medial import extract_medial  # noqa: E402
from gem3d_bench.geometry.raycast import make_raycaster  # noqa: E402
from gem3d_bench.geometry.sampling import sample_surface  # noqa: E402
from gem3d_bench.pipelines.config import resolve_config  # noqa: E402
from gem3d_bench.pipelines.stage import STAGES, ShapeContext  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
VARIANTS = {"plain": dict(shallow=False, repairs=0), "shallow": dict(shallow=True, repairs=0),
            "repairs2": dict(shallow=True, repairs=2), "default": {}}
AIM = 0.995


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=str(SHARED))
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    root = Path(args.shared) / "shapenet" / "ShapeNetCore.v2"
    if not root.is_dir():
        print(f"no ShapeNet fixtures at {root}; nothing to measure")
        return
    cfg = resolve_config({"dataset": {"kind": "shapenet", "root": str(root)}})
    mcfg = cfg.stages["medial"]
    select = gmc.select_for_coverage
    captured = {}

    def capture(*a, **k):  # the selection's inputs, as extract_medial calls it
        captured["args"], captured["kwargs"] = a, k
        return select(*a, **k)

    rows = []
    sources = list_dataset("shapenet", str(root)).sources[:args.limit]
    for i, src in enumerate(sources):
        ctx = ShapeContext(source=src, seed=cfg.seed, dataset_arrays={})
        for name in ("load", "normalize", "watertight"):
            STAGES[name].run(ctx, cfg.stages[name])
        rc = make_raycaster(ctx.mesh)
        gmc.select_for_coverage = capture
        try:
            extract_medial(ctx.mesh, num_samples=mcfg.num_samples, num_points=mcfg.num_points,
                           rng=ctx.rng("medial"), raycaster=rc)
        finally:
            gmc.select_for_coverage = select
        fresh = sample_surface(ctx.mesh, 100_000, np.random.default_rng(7))[0]
        tol = captured["kwargs"]["tol"]
        row = {"shape": src.shape_id}
        for name in (list(VARIANTS) if i % 2 == 0 else list(VARIANTS)[::-1]):
            t = time.process_time()
            pts, counts = select(*captured["args"], **{**captured["kwargs"], **VARIANTS[name]})
            row[name] = {"seconds": time.process_time() - t,
                         "coverage": gmc.visibility_coverage(fresh, pts, rc, tol),
                         "shallow": counts["added_shallow"], "banned": counts["fill_banned"]}
        rows.append(row)
        print(f"[{i + 1}/{len(sources)}] {src.shape_id}: " + "  ".join(
            f"{n} {row[n]['coverage']:.4f}" for n in VARIANTS), file=sys.stderr, flush=True)
    summary = {}
    for name in VARIANTS:
        cov = np.array([r[name]["coverage"] for r in rows])
        sec = np.array([r[name]["seconds"] for r in rows])
        summary[name] = {"coverage_min": float(cov.min()), "coverage_mean": float(cov.mean()),
                         f"below_{AIM}": int((cov < AIM).sum()), "seconds_mean": float(sec.mean()),
                         "below": [r["shape"] for r in rows if r[name]["coverage"] < AIM],
                         "shallow_max": int(max(r[name]["shallow"] for r in rows))}
    if args.json:
        print(json.dumps({"shapes": len(rows), "summary": summary, "rows": rows}, indent=1))
        return
    print(f"ShapeNet fixtures: {len(rows)} shapes; coverage of 100k fresh samples, selection CPU seconds")
    print(f"  {'variant':10s} {'min':>7s} {'mean':>8s} {'<' + str(AIM):>7s} {'CPU s':>7s}  below the aim")
    for name, s in summary.items():
        print(f"  {name:10s} {s['coverage_min']:7.4f} {s['coverage_mean']:8.5f} {s[f'below_{AIM}']:7d} "
              f"{s['seconds_mean']:7.3f}  {', '.join(s['below']) or '-'}")


if __name__ == "__main__":
    main()
