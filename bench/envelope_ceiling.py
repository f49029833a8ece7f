"""The envelope ceiling of every fixture: GEM3D's envelope meshed with a perfect decoder, scored per shape.

Usage: python bench/envelope_ceiling.py [--quick] [--sets shapenet,cad,thingi,unseen] [--limit N] [--per-category N]
       [--only ID,...] [--medial KEY=VALUE ...] [--baseline KEY=VALUE ...] [--no-solid] [--resolution 128]
       [--json OUT] [--rows OUT.jsonl] [--table-from ROWS.jsonl] [--mesh KEY=VALUE ...] [--cache DIR] [--threads T]
       [--candidates 3,exact,shrinking]

Per shape: the pipeline's load → normalize → watertight stages (default config; the watertight mesh is cached
in ``--cache`` as .npz, keyed by set and shape id, so a second run with another ``--medial`` setting only
redoes the medial stage), then the medial stage (default config, ``--medial`` overrides, e.g.
``num_points=4096``) and, with its stored points (float32, as a dataset holds them):

* ``coverage`` — visibility coverage as the raypairs stage measures it: share of 100k fresh surface samples
  visible from one of their 8 nearest stored points (first hit within 1/256 of the longest side);
* the ceiling — ``model/perfect_radius.envelope_ceiling``: ``model/meshing.mesh_envelope`` at
  ``--resolution``³ with the true first-hit distances as the radius function (the released meshing rule:
  0.8-quantile bounds, 3 candidates), scored like ``score recon`` ([−1, 1], 100k points, F1 at 0.02):
  ``F1`` (×100), ``CD`` (3DS2VS, ×100), ``far`` = share of the watertight surface farther than one voxel
  from the envelope (%);
* ``miss`` — the medial stage's cheap ceiling estimate (``medial_envelope_miss``, %);
* ``F1sol`` — the grid's own ceiling (``perfect_radius.solid_ceiling``: the watertight mesh's signed distance
  on the same cell centres, meshed and scored the same way): walls thinner than a voxel are lost by any
  envelope at that resolution, so ``F1sol − F1`` is what the medial points cost;
* ``gap`` = ``F1sol − F1`` (what the medial points and the meshing's candidate rule cost, in F1 points) and
  ``CDsol`` (the solid's CD, ×100);
* seconds of the medial stage and of the meshing.

``--rows`` appends each shape's row to a JSON-lines file as soon as it is measured (a long run that is stopped
keeps what it measured); ``--table-from`` prints the table and summary of such a file without measuring.
``--mesh`` passes options to ``meshing.mesh_envelope`` (e.g. ``quantile=1.0 exact=true``: the paper's true
bounds and the exact candidate search, under which the envelope is the union of the points' visibility regions).
``--candidates`` meshes each shape once per listed rule, in order, from the same medial points (one medial stage,
one solid ceiling; each rule with a fresh radius function, so no rays are shared and the seconds compare): ``3``
(the released rule, variant ``default``), ``exact`` (``exact=True``, ``reconstruct --candidates exact``; variant
``default/exact``) and ``shrinking`` (the exact search stopped early per sample, ``exact="shrinking"``; not exact
under the released bounds). Rows of a rule run without the solid (``--no-solid``) take the shape's grid ceiling
from another row of the same shape in the table.

Sets: ``shapenet`` (the 41 ShapeNet fixtures), ``cad`` (misc/cad), ``thingi`` (the 128 Thingi10K meshes),
``unseen`` (``bench/unseen_shapes.py``: thin shells, handles, slats, bowls — procedural, never tuned on; they
skip the load and watertight stages: they are closed already). ``--quick``: two shapes a set. ``--baseline``
runs every shape a second time with these medial options added (variant ``baseline``; the two alternate in
order per shape, so their medial seconds compare in the same run). Prints the table,
a summary per set (min / mean F1, shapes with F1 < 99, min coverage, shapes below 0.99) and the worst shapes.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SETS = ("shapenet", "cad", "thingi", "unseen")
F1_AIM, COVERAGE_AIM = 99.0, 0.99
# --candidates: the released 3-candidate rule | every point whose bound is below the 3-candidate value (exact=True,
# `--candidates exact` of reconstruct/sample) | that search stopped early per sample (not exact, measured only)
RULES = {"3": {}, "exact": {"exact": True}, "shrinking": {"exact": "shrinking"}}


def _sources(name: str, shared: Path):
    from gem3d_bench.datasets.base import ShapeSource, list_dataset

    if name == "unseen":
        import unseen_shapes

        return [ShapeSource(shape_id=n, dataset="unseen", source_path="") for n in unseen_shapes.BUILDERS]
    kind, root = {"shapenet": ("shapenet", shared / "shapenet" / "ShapeNetCore.v2"),
                  "cad": ("folder", shared / "misc" / "cad"), "thingi": ("thingi10k", shared / "thingi10k")}[name]
    if not root.is_dir():
        return []
    return list_dataset(kind, str(root)).sources


def _watertight(name, src, cfg, cache: Path | None):
    """The watertight mesh of one source (cached), or raises the stage's error."""
    import trimesh

    from gem3d_bench.pipelines.stage import STAGES, ShapeContext

    key = None
    if cache is not None:
        key = cache / f"{name}-{src.shape_id.replace('/', '_')}.npz"
        if key.is_file():
            z = np.load(key)
            return trimesh.Trimesh(z["v"], z["f"], process=False)
    if name == "unseen":
        import unseen_shapes

        mesh = unseen_shapes.build(src.shape_id)
    else:
        ctx = ShapeContext(source=src, seed=cfg.seed, dataset_arrays={})
        for stage in ("load", "normalize", "watertight"):
            STAGES[stage].run(ctx, cfg.stages[stage])
        mesh = ctx.mesh
    if key is not None:
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(key, v=np.asarray(mesh.vertices), f=np.asarray(mesh.faces))
    return mesh


def measure(name, src, cfg, mcfg, args, variant: str = "default", on_row=None) -> list[dict]:
    """One shape's rows, one per ``--candidates`` rule (see the module docstring), each also passed to ``on_row``
    as it is measured; a failing stage gives one row with ``error``."""
    from gem3d_bench.common.seeds import derive_seed
    from gem3d_bench.geometry.medial_coverage import visibility_coverage
    from gem3d_bench.geometry.raycast import make_raycaster
    from gem3d_bench.geometry.sampling import sample_surface
    from gem3d_bench.model.perfect_radius import envelope_ceiling
    from gem3d_bench.pipelines.stage import STAGES, ShapeContext, StageError

    row = {"set": name, "shape": src.shape_id, "variant": variant}
    try:
        mesh = _watertight(name, src, cfg, args.cache)
        ctx = ShapeContext(source=src, seed=cfg.seed, dataset_arrays={})
        ctx.mesh = mesh
        t = time.perf_counter()
        STAGES["medial"].run(ctx, mcfg)
        row["seconds_medial"] = time.perf_counter() - t
    except (StageError, ValueError) as e:
        row["error"] = f"{type(e).__name__}: {e}"[:200]
        if on_row is not None:
            on_row(row)
        return [row]
    med = ctx.row["medial_points"].astype(np.float64)
    num_real = min(int(ctx.row["medial_num_full"]), len(med))  # the rest pads by repeats
    med = med[:num_real]
    rc = make_raycaster(mesh)
    tol = float(np.ptp(np.asarray(mesh.vertices), axis=0).max()) / 256
    fresh = sample_surface(mesh, 100_000, np.random.default_rng(derive_seed(cfg.seed, src.shape_id, "bench_cov")))[0]
    row["coverage"] = visibility_coverage(fresh, med, rc, tol)
    row["points"] = num_real
    row["miss"] = ctx.row.get("medial_envelope_miss", float("nan"))
    solid = {}
    if args.solid and variant == "default":
        from gem3d_bench.model.perfect_radius import solid_ceiling

        s = solid_ceiling(mesh, resolution=args.resolution, seed=derive_seed(cfg.seed, src.shape_id, "bench"))
        solid = dict(f1_solid=100 * s["fscore"], cd_solid=100 * s["chamfer_3ds2vs"], far_solid=100 * s["far_share"])
    rows = []
    for rule in args.candidates:  # each rule meshes with a fresh radius function: no cache shared, fair seconds
        c = envelope_ceiling(mesh, med, rc, resolution=args.resolution,
                             seed=derive_seed(cfg.seed, src.shape_id, "bench"), **{**args.mesh_options, **RULES[rule]})
        one = dict(row, variant=variant if rule == "3" else f"{variant}/{rule}")
        one.update(f1=100 * c["fscore"], cd=100 * c["chamfer_3ds2vs"], far=100 * c["far_share"],
                   seconds_mesh=c["seconds_mesh"], rays=c["rays_cast"], **solid)
        rows.append(one)
        if on_row is not None:
            on_row(one)
    return rows


def _summary(rows):
    out = {}
    for name, variant in dict.fromkeys((r["set"], r["variant"]) for r in rows):
        ok = [r for r in rows if r["set"] == name and r["variant"] == variant and "f1" in r]
        f1 = np.array([r["f1"] for r in ok]) if ok else np.zeros(0)
        cov = np.array([r["coverage"] for r in ok]) if ok else np.zeros(0)
        solid = [r["f1_solid"] for r in ok if "f1_solid" in r]
        out[f"{name}/{variant}"] = {
                     "shapes": len(ok), "failed": sum(1 for r in rows if r["set"] == name and "error" in r
                                                      and r["variant"] == variant),
                     "f1_solid_min": float(min(solid)) if solid else None,
                     f"f1_solid_below_{F1_AIM:g}": int(sum(v < F1_AIM for v in solid)),
                     "gap_max": float(max(r["f1_solid"] - r["f1"] for r in ok if "f1_solid" in r)) if solid else None,
                     "f1_min": float(f1.min()) if ok else None, "f1_mean": float(f1.mean()) if ok else None,
                     f"f1_below_{F1_AIM:g}": int((f1 < F1_AIM).sum()),
                     "coverage_min": float(cov.min()) if ok else None,
                     f"coverage_below_{COVERAGE_AIM:g}": int((cov < COVERAGE_AIM).sum()),
                     "seconds_medial_mean": float(np.mean([r["seconds_medial"] for r in ok])) if ok else None,
                     "seconds_mesh_mean": float(np.mean([r["seconds_mesh"] for r in ok])) if ok else None}
    return out


def _with_solid(rows):
    """Rows of a rule without the solid's ceiling take it from a row of the same shape (another rule or run)."""
    solid = {(r["set"], r["shape"]): r for r in rows if "f1_solid" in r}
    keys = ("f1_solid", "cd_solid", "far_solid")
    return [r if "f1_solid" in r or (r["set"], r["shape"]) not in solid
            else dict(r, **{k: solid[(r["set"], r["shape"])][k] for k in keys}) for r in rows]


def _print(rows, summary, worst: int):
    print(f"{'set':9s} {'variant':17s} {'shape':42s} {'pts':>5s} {'cover':>7s} {'F1':>6s} {'CD':>6s} {'far%':>6s} "
          f"{'miss%':>6s} {'F1sol':>6s} {'CDsol':>6s} {'gap':>6s} {'med s':>6s} {'mesh s':>6s}")
    for r in rows:
        if "error" in r:
            print(f"{r['set']:9s} {r['variant']:17s} {r['shape'][:42]:42s} failed: {r['error']}")
            continue
        print(f"{r['set']:9s} {r['variant']:17s} {r['shape'][:42]:42s} {r['points']:5d} {r['coverage']:7.4f} "
              f"{r['f1']:6.2f} {r['cd']:6.3f} {r['far']:6.2f} {100 * r['miss']:6.2f} {r.get('f1_solid', np.nan):6.2f} "
              f"{r.get('cd_solid', np.nan):6.3f} {r.get('f1_solid', np.nan) - r['f1']:6.2f} "
              f"{r['seconds_medial']:6.2f} {r['seconds_mesh']:6.1f}")
    print()
    for name, s in summary.items():
        print(f"{name}: {s['shapes']} shapes ({s['failed']} failed); F1 min {s['f1_min'] or 0:.2f} mean "
              f"{s['f1_mean'] or 0:.2f}, {s[f'f1_below_{F1_AIM:g}']} below {F1_AIM:g}; coverage min "
              f"{s['coverage_min'] or 0:.4f}, {s[f'coverage_below_{COVERAGE_AIM:g}']} below {COVERAGE_AIM:g}; "
              f"medial {s['seconds_medial_mean'] or 0:.2f} s, meshing {s['seconds_mesh_mean'] or 0:.1f} s a shape; "
              f"grid's own ceiling (solid) F1 min {s['f1_solid_min'] if s['f1_solid_min'] is not None else float('nan'):.2f}, "
              f"{s[f'f1_solid_below_{F1_AIM:g}']} below {F1_AIM:g}; F1sol - F1 at most "
              f"{s['gap_max'] if s['gap_max'] is not None else float('nan'):.2f}")
    ok = sorted((r for r in rows if "f1" in r and r["variant"] == "default"), key=lambda r: r["f1"])[:worst]
    print(f"\nworst {len(ok)} by ceiling F1: " + ", ".join(f"{r['shape']} {r['f1']:.2f} (cover {r['coverage']:.4f})"
                                                     for r in ok))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", default=str(SHARED))
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--quick", action="store_true", help="two shapes a set")
    ap.add_argument("--limit", type=int, default=None, help="shapes a set")
    ap.add_argument("--only", default=None, help="comma-separated shape ids")
    ap.add_argument("--medial", action="append", default=[], help="medial stage option KEY=VALUE (JSON value)")
    ap.add_argument("--baseline", action="append", default=[],
                    help="also run each shape with these medial options KEY=VALUE (variant 'baseline'), same run")
    ap.add_argument("--per-category", type=int, default=None, help="ShapeNet: at most this many shapes a synset")
    ap.add_argument("--reverse", action="store_true", help="shapes of each set in reverse order (a second process "
                    "on the same set meets the first in the middle)")
    ap.add_argument("--no-solid", dest="solid", action="store_false",
                    help="skip the grid's own ceiling (the solid's signed distance meshed at the same resolution)")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--worst", type=int, default=10)
    ap.add_argument("--json", default=None, help="write rows and summary here")
    ap.add_argument("--rows", default=None, help="append each row to this JSON-lines file as it is measured")
    ap.add_argument("--table-from", default=None, help="print the table of a --rows file and stop")
    ap.add_argument("--mesh", action="append", default=[], help="meshing.mesh_envelope option KEY=VALUE (JSON)")
    ap.add_argument("--candidates", default="3", help="comma-separated candidate rules meshed per shape, in this "
                    f"order, each its own row (variant '<variant>/<rule>' but for 3): {' | '.join(RULES)}")
    ap.add_argument("--cache", default="/tmp/gem3d_envelope_cache", help="watertight mesh cache ('' = none)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads of the meshing")
    args = ap.parse_args(argv)
    args.cache = Path(args.cache) if args.cache else None
    args.mesh_options = _pairs(args.mesh)
    args.candidates = [c for c in args.candidates.split(",") if c]
    if not args.candidates or set(args.candidates) - set(RULES):
        raise SystemExit(f"--candidates must list some of {list(RULES)}, got {args.candidates}")
    if args.table_from:
        rows = _with_solid([json.loads(line) for line in Path(args.table_from).read_text().splitlines()
                            if line.strip()])
        _print(rows, _summary(rows), args.worst)
        return
    import torch

    from gem3d_bench.pipelines.config import resolve_config

    if args.threads:
        torch.set_num_threads(args.threads)
    sets = [s for s in args.sets.split(",") if s]
    bad = sorted(set(sets) - set(SETS))
    if bad:
        raise SystemExit(f"unknown set(s) {bad}; expected some of {list(SETS)}")
    from gem3d_bench.pipelines.config import default_stage_names

    def medial_config(pairs):
        over = _pairs(pairs)
        stages = {n: {} for n in default_stage_names()}
        stages["medial"] = over
        return over, resolve_config({"dataset": {"kind": "folder", "root": "."}, "stages": stages})

    over, cfg = medial_config(args.medial)
    mcfg = cfg.stages["medial"]
    base = medial_config(args.medial + args.baseline)[1].stages["medial"] if args.baseline else None
    only = set(args.only.split(",")) if args.only else None
    rows = []
    shared = Path(args.shared)
    for name in sets:
        srcs = _sources(name, shared)
        if only:
            srcs = [s for s in srcs if s.shape_id in only]
        if args.per_category and name == "shapenet":
            seen: dict = {}
            srcs = [s for s in srcs if seen.setdefault(s.synset, []).append(s) or len(seen[s.synset]) <= args.per_category]
        srcs = srcs[::-1] if args.reverse else srcs
        srcs = srcs[:2 if args.quick else args.limit]
        if not srcs:
            print(f"{name}: no shapes under {shared}", file=sys.stderr)
        for i, src in enumerate(srcs):
            todo = [("default", mcfg)] + ([("baseline", base)] if base is not None else [])
            for variant, vcfg in (todo if i % 2 == 0 else todo[::-1]):  # alternating order: fair timings
                def on_row(r, i=i, src=src, name=name):
                    rows.append(r)
                    if args.rows:
                        with open(args.rows, "a") as f:
                            f.write(json.dumps(r) + "\n")
                    msg = r.get("error") or (f"cover {r['coverage']:.4f} F1 {r['f1']:.2f} CD {r['cd']:.3f} "
                                             f"far {r['far']:.2f}% solid F1 {r.get('f1_solid', float('nan')):.2f} "
                                             f"({r['seconds_medial']:.1f} + {r['seconds_mesh']:.1f} s)")
                    print(f"[{name} {i + 1}/{len(srcs)} {r['variant']}] {src.shape_id}: {msg}", file=sys.stderr,
                          flush=True)

                measure(name, src, cfg, vcfg, args, variant, on_row)
    rows = _with_solid(rows)
    summary = _summary(rows)
    _print(rows, summary, args.worst)
    if args.json:
        from gem3d_bench.common.atomic import write_json_atomic

        write_json_atomic(args.json, {"medial": over, "baseline": args.baseline, "mesh": args.mesh_options,
                                      "resolution": args.resolution, "summary": summary, "rows": rows})


def _pairs(pairs) -> dict:
    """``KEY=VALUE`` strings → dict (values JSON where they parse, else strings)."""
    out = {}
    for kv in pairs:
        k, _, v = kv.partition("=")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


if __name__ == "__main__":
    main()
