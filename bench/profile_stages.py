"""Per-shape preprocessing cost by stage, and inside the watertight stage, old kernels vs new (issue #12 item 8).

Usage: .venv/bin/python bench/profile_stages.py [--limit N] [--stages load,normalize,watertight,...]
       [--only-new] [--baseline all|raypairs|coherent|queries|fused|decimate|fifth] [--json]

Runs the default pipeline on the ShapeNet fixtures in this process (single-threaded workers
are what a preprocessing run has) and times every stage with ``time.process_time`` (CPU
seconds: the machine is shared, wall time is not a measure). Each shape runs twice, once with
the previous kernels patched in (``old``) and once as the package is (``new``), alternating
which goes first; the table prints per stage the median / mean / max CPU seconds of both and
the ratio old / new of the totals, then the same for the parts of the watertight, medial, raycast and raypairs
stages (``stage: part``; ``rays`` is the CPU time inside the ray casters' calls of that stage, ``_run_chunks``
the part of it inside embree's chunked casts, the rest being the numpy/numba preparation around them). Both
runs must produce the same row (every column, bit for bit): the bench says so or names the
columns that differ.

Old kernels (the baselines): ``mesh_topology_reference`` (numpy/scipy) for the stage's topology,
``bench/baseline_kernels.py`` for the distance queries and the decimator,
``sample_surface_reference`` (numpy on ``mesh.triangles``) for every stage that samples, and
``ray_targets_reference`` (one ``first_hit`` call over every pair, embree's full-output query)
for the raycast stage (and embree's full-output query for every ``first_hit``); embree scenes built from
the triangle soup, every ray traced to infinity (no ray ends, no occlusion queries; the bounded answer
taken from the full one), coverage with the k-nearest query of every sample (``_covered_exact``), the
raypairs stage's pairs, coverage and clamps each casting their own rays (``SHARE_RAYS = False``), and the
rays traced in input order with raypairs' numpy path (``--baseline coherent`` alone: ``COHERENT_RAYS = False``
and ``FAST_PATCH_RAYS = False``, the code before issue #24's second round), the medial iterations' k-NN cache
refreshed through pykdtree (``FAST_REQUERY = False``), ``points_mesh_distance``'s queries in input order
(``COHERENT_QUERIES = False``) and ``first_hit``'s numpy preparation of its rays (``FUSED_RAY_PREP = False``;
``--baseline queries`` alone: these three, the code before issue #24's third round), and the medial and raypairs
stages' numpy ray building and searches of issue #24's fourth round (``--baseline fused`` alone: ``FAST_BOUNDS``,
``FUSED_DIAMETER_RAYS``, ``FUSED_SEES``, ``BUCKET_FILL``, ``TABLE_SEARCH``, ``TOP_QUANTILE``, ``FUSED_AGREE`` and
``FAST_EXTENT`` off), and the decimator's plain heap of the same round (``--baseline decimate`` alone:
``decimate.FAST_HEAP = False``, no row alignment or prefetching), and raypairs' patch rays cast to infinity, the
coverage selection's nearest pick of every sample and its re-checks casting every nearest point's segment again (``--baseline fifth``
alone: ``rayclamp.BOUNDED_PATCH_RAYS``, ``medial_coverage.FILTERED_AFFECTED`` and ``REUSE_NEAREST_SEES`` off, issue
#24's fifth round).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from gem3d_bench.pipelines.executors import THREAD_ENV  # noqa: E402  (imports neither numpy nor any kernel)

# what a preprocessing worker sets: one thread per kernel. Without it OpenMP (pykdtree) and the ray casters
# use every core, and idle OpenMP threads spin: their CPU seconds are not what a worker spends
os.environ.update(THREAD_ENV)

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

import baseline_kernels as old  # noqa: E402
import gem3d_bench.geometry.decimate as gdc  # noqa: E402
import gem3d_bench.geometry.distance as gdi  # noqa: E402
import gem3d_bench.geometry.extent as gex  # noqa: E402
import gem3d_bench.geometry.medial as gm  # noqa: E402
import gem3d_bench.geometry.medial_coverage as gmc  # noqa: E402
import gem3d_bench.geometry.medial_envelope as gme  # noqa: E402
import gem3d_bench.geometry.raycast as grc  # noqa: E402
import gem3d_bench.geometry.sampling as gsm  # noqa: E402
import gem3d_bench.geometry.watertight as gwt  # noqa: E402
import gem3d_bench.pipelines.stages.dense as sdn  # noqa: E402
import gem3d_bench.pipelines.stages.medial as smd  # noqa: E402
import gem3d_bench.pipelines.stages.rayclamp as srcl  # noqa: E402
import gem3d_bench.pipelines.stages.raycast as src  # noqa: E402
import gem3d_bench.pipelines.stages.raypairs as srp  # noqa: E402
import gem3d_bench.pipelines.stages.surface as ssf  # noqa: E402
import gem3d_bench.pipelines.stages.watertight as swt  # noqa: E402
from gem3d_bench.datasets.base import list_dataset  # noqa: E402
from gem3d_bench.geometry.topology import mesh_topology_reference  # noqa: E402
from gem3d_bench.pipelines.config import resolve_config  # noqa: E402
from gem3d_bench.pipelines.process import mesh_summary  # noqa: E402
from gem3d_bench.pipelines.stage import STAGES, ShapeContext  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
# parts of the watertight stage, timed by wrapping the names its modules call (missing ones are skipped)
PARTS = [(swt, "make_watertight"), (gwt, "_clean"), (gwt, "_hole_patches"), (gwt, "band_distance"),
         (gwt, "close_outside"), (gwt, "_flood_outside"), (gwt, "_outside_label"), (gwt, "_sheet_nodes"),
         (gwt, "_marching_cubes"), (gwt, "drop_small_components"), (gwt, "decimate"), (swt, "mesh_topology"),
         (swt, "sample_surface"), (swt, "_distances"),
         (smd, "make_raycaster"), (gm, "shape_diameter"), (gm, "start_inside"), (gm, "medial_iterations"),
         (gm, "recentre"), (gm, "inside_mask"), (gm, "requery_candidates"), (gmc, "select_for_coverage"), (gm._NearestSurface, "__call__"),
         (smd, "envelope_miss"), (smd, "true_bound_radii"), (smd, "envelope_gap"),
         (srp, "shared_released"), (srp, "patch_casts"), (srp, "nearest_rays"), (srp, "grouped_quantile"),
         (srp, "grouped_quantile_reference"), (srp, "_agreeing"),
         (grc._Raycaster, "first_hit"), (grc._Raycaster, "first_hit_prepared"), (grc._Raycaster, "any_hit"),
         (grc._Raycaster, "first_hit_grid"), (src, "ray_targets"), (grc.EmbreeRaycaster, "_run_chunks"),
         (gmc, "affected"), (gmc, "affected_reference"), (srcl, "bounded_patch_hits")]
RAY_CALLS = ("first_hit", "first_hit_prepared", "any_hit", "first_hit_grid")  # summed per stage as "rays"
PART_LABELS = {"__call__": "radii (closest points)", "_run_chunks": "_run_chunks (embree)",
               "affected_reference": "affected", "bounded_patch_hits": "patch rays"}
PART_STAGES = ("watertight", "medial", "raycast", "raypairs")  # stages whose parts are printed
_STAGE = [""]  # the stage running now (part times are kept per stage)


def _old_distances(points, mesh):
    return old.points_mesh_distance_old(points, mesh.vertices, mesh.faces)


def _old_cast_distance(self, o, d):
    return self._cast(o, d)[0]


_FIRST_HIT, _COVERED = grc._Raycaster.first_hit, gmc.covered


def _first_hit_unbounded(self, origins, directions, *, max_distance=None, return_index=False, order=None):
    # every ray traced to infinity, a hit not nearer than max_distance dropped afterwards (as the callers did)
    res = _FIRST_HIT(self, origins, directions, return_index=return_index, order=order)
    if max_distance is not None:
        far = ~(res[0] < np.asarray(max_distance, dtype=np.float64).astype(np.float32))
        res[0][far] = np.inf
        res[1][far] = False
        if return_index:
            res[2][far] = -1
    return res


def _any_hit_unbounded(self, origins, directions, max_distance):
    # the medial take-back test before segment queries: an unbounded first hit against the segment's end
    t, hit = _first_hit_unbounded(self, origins, directions)
    return hit & (t <= np.asarray(max_distance, dtype=np.float64))


def _covered_exact(points, medial, k, raycaster, tol, *, dist="exact"):
    # the k-nearest query of every point, whatever the caller asks for
    return _COVERED(points, medial, k, raycaster, tol, dist="exact")


@contextlib.contextmanager
def patched(mode: str, baseline: str = "all"):
    """The package as it is (``new``) or with the previous kernels in its place (``old``; ``baseline``
    ``raypairs``: only the raypairs stage's separate casts)."""
    saved = []

    def put(mod, name, value):
        saved.append((mod, name, getattr(mod, name)))
        setattr(mod, name, value)

    if mode == "old" and baseline in ("fused", "all"):  # issue #24's fourth round ("all": and the rest below)
        for mod, name in ((gme, "FAST_BOUNDS"), (gm, "FUSED_DIAMETER_RAYS"), (gmc, "FUSED_SEES"),
                          (gmc, "BUCKET_FILL"), (gsm, "TABLE_SEARCH"), (srcl, "TOP_QUANTILE"), (srp, "FUSED_AGREE"),
                          (gex, "FAST_EXTENT")):
            put(mod, name, False)
    if mode == "old" and baseline in ("fifth", "all"):  # issue #24's fifth round
        put(srcl, "BOUNDED_PATCH_RAYS", False)
        put(gmc, "FILTERED_AFFECTED", False)
        put(gmc, "REUSE_NEAREST_SEES", False)
    if mode == "old" and baseline == "raypairs":
        put(srp, "SHARE_RAYS", False)
    elif mode == "old" and baseline == "decimate":
        put(gdc, "FAST_HEAP", False)
    elif mode == "old" and baseline == "queries":
        put(gm, "FAST_REQUERY", False)
        put(gdi, "COHERENT_QUERIES", False)
        put(grc, "FUSED_RAY_PREP", False)
    elif mode == "old" and baseline in ("fused", "fifth"):
        pass  # only the switches above
    elif mode == "old" and baseline == "coherent":
        put(grc, "COHERENT_RAYS", False)
        put(srp, "FAST_PATCH_RAYS", False)
    elif mode == "old":
        put(gm, "FAST_REQUERY", False)
        put(gdi, "COHERENT_QUERIES", False)
        put(grc, "FUSED_RAY_PREP", False)
        put(grc, "COHERENT_RAYS", False)
        put(srp, "FAST_PATCH_RAYS", False)
        put(swt, "mesh_topology", mesh_topology_reference)
        put(swt, "_distances", _old_distances)
        put(swt, "decimate", old.decimate_old)
        put(gwt, "decimate", old.decimate_old)
        put(src, "ray_targets", src.ray_targets_reference)
        put(grc.EmbreeRaycaster, "_cast_distance", _old_cast_distance)
        put(grc.EmbreeRaycaster, "__init__", old.embree_init_soup)
        put(grc._Raycaster, "first_hit", _first_hit_unbounded)
        put(grc._Raycaster, "any_hit", _any_hit_unbounded)
        put(gmc, "covered", _covered_exact)
        put(srp, "SHARE_RAYS", False)  # raypairs: pairs, coverage and clamps each cast their own rays
        for mod in (gsm, swt, ssf, sdn):  # medial and raypairs import it from gsm when they run
            put(mod, "sample_surface", gsm.sample_surface_reference)
    try:
        yield
    finally:
        for mod, name, value in reversed(saved):
            setattr(mod, name, value)


@contextlib.contextmanager
def part_timers(acc: dict):
    """Accumulate process CPU seconds of each PARTS function (calls nest: make_watertight holds the others)."""
    saved = []
    for mod, name in PARTS:
        fn = getattr(mod, name, None)
        if fn is None:
            continue

        def timed(*a, _fn=fn, _key=name, **k):
            t = time.process_time()
            try:
                return _fn(*a, **k)
            finally:
                key = f"{_STAGE[0]}: {'rays' if _key in RAY_CALLS else PART_LABELS.get(_key, _key)}"
                acc[key] = acc.get(key, 0.0) + time.process_time() - t

        saved.append((mod, name, fn))
        setattr(mod, name, timed)
    try:
        yield
    finally:
        for mod, name, fn in reversed(saved):
            setattr(mod, name, fn)


def run_shape(cfg, arrays, source, mode: str, baseline: str = "all"):
    """One shape through the enabled stages. Returns (row, stage CPU seconds, part CPU seconds)."""
    ctx = ShapeContext(source=source, seed=cfg.seed, dataset_arrays=arrays)
    stages, parts = {}, {}
    with patched(mode, baseline), part_timers(parts):
        for name, scfg in cfg.stages.items():
            _STAGE[0] = name
            t = time.process_time()
            STAGES[name].run(ctx, scfg)
            stages[name] = time.process_time() - t
        if ctx.mesh is not None:
            t = time.process_time()
            ctx.row.update(mesh_summary(ctx.mesh, ctx.data.get("topology")))
            stages["finalize"] = time.process_time() - t
    stages["total"] = sum(stages.values())
    return ctx.row, stages, parts


def rows_differ(a: dict, b: dict) -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            same = x.shape == y.shape and x.dtype == y.dtype and np.array_equal(
                x, y, equal_nan=x.dtype.kind in "fc")
        else:
            same = x == y or (isinstance(x, float) and isinstance(y, float) and np.isnan(x) and np.isnan(y))
        if not same:
            out.append(k)
    return out


def _stats(v):
    return statistics.median(v), statistics.mean(v), max(v)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=str(SHARED))
    ap.add_argument("--limit", type=int, default=None, help="first N fixtures only")
    ap.add_argument("--stages", default=None, help="comma list (default: the default pipeline)")
    ap.add_argument("--only-new", action="store_true", help="skip the old kernels (per-stage profile only)")
    ap.add_argument("--baseline", choices=("all", "raypairs", "coherent", "queries", "fused", "decimate", "fifth"),
                    default="all",
                    help="old = every previous kernel (all), only raypairs' separate casts (raypairs), only "
                         "the input-order rays and raypairs' numpy path (coherent), or only pykdtree for the medial "
                         "re-queries, the input-order mesh distances and first_hit's numpy ray preparation "
                         "(queries), or only the medial and raypairs stages' numpy ray building, k-d bound search, "
                         "plain FPS fill, np.searchsorted sampling, sorted quantiles, numpy pair agreement and np.ptp "
                         "(fused), or only the decimator's plain heap (decimate), or only raypairs' patch rays "
                         "cast to infinity, the coverage rounds' nearest pick of every sample and their re-cast "
                         "nearest segments (fifth)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    root = Path(args.shared) / "shapenet" / "ShapeNetCore.v2"
    if not root.is_dir():
        print(f"no ShapeNet fixtures at {root}; nothing to measure")
        return
    raw = {"dataset": {"kind": "shapenet", "root": str(root)}}
    if args.stages:
        raw["stages"] = args.stages.split(",")
    cfg = resolve_config(raw)
    arrays = {}
    for name, scfg in cfg.stages.items():
        if STAGES[name].dataset_arrays:
            arrays.update(STAGES[name].dataset_arrays(scfg, cfg.seed))
    sources = list_dataset("shapenet", str(root)).sources[:args.limit]
    modes = ["new"] if args.only_new else ["old", "new"]
    load0 = list(os.getloadavg())
    for m in modes:  # numba compiles / loads its caches outside the timings
        run_shape(cfg, arrays, sources[0], m, args.baseline)
    res = {m: {"stages": [], "parts": []} for m in modes}
    differ = {}
    for i, s in enumerate(sources):
        rows = {}
        for m in (modes if i % 2 == 0 else modes[::-1]):
            rows[m], st, pt = run_shape(cfg, arrays, s, m, args.baseline)
            res[m]["stages"].append(st)
            res[m]["parts"].append(pt)
        if len(modes) == 2:
            d = rows_differ({k: v for k, v in rows["old"].items()}, rows["new"])
            if d:
                differ[s.shape_id] = d
        print(f"[{i + 1}/{len(sources)}] {s.shape_id}: " + ", ".join(
            f"{m} {res[m]['stages'][-1]['total']:.2f} s" for m in modes), file=sys.stderr, flush=True)
    summary = {"shapes": len(sources), "stages": list(res[modes[-1]]["stages"][0]), "modes": modes,
               "rows_identical": not differ, "rows_differ": differ, "load_average_start": load0,
               "load_average_end": list(os.getloadavg())}
    for kind in ("stages", "parts"):
        keys = []
        for m in modes:
            for r in res[m][kind]:
                keys += [k for k in r if k not in keys]
        if kind == "parts":
            keys = [k for k in keys if k.split(": ")[0] in PART_STAGES]
        summary[kind] = {k: {m: _stats([r.get(k, 0.0) for r in res[m][kind]]) for m in modes} for k in keys}
    if args.json:
        print(json.dumps(summary, indent=1))
        return
    print(f"ShapeNet fixtures: {len(sources)} shapes, process CPU seconds per shape, median / mean / max; load "
          f"average (1, 5, 15 min) at the start {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, at the end "
          + " ".join(f"{v:.2f}" for v in summary["load_average_end"]))
    for kind, title in (("stages", "stage"), ("parts", "stage: part")):
        print(f"  {title:34s}" + "".join(f"{m + ' med / mean / max':>26s}" for m in modes)
              + ("   old/new (sum)" if len(modes) == 2 else ""))
        for k, by in summary[kind].items():
            line = f"  {k:34s}" + "".join(f"{by[m][0]:9.3f}{by[m][1]:8.3f}{by[m][2]:8.3f}  " for m in modes)
            if len(modes) == 2:
                so = sum(r.get(k, 0.0) for r in res["old"][kind])
                sn = sum(r.get(k, 0.0) for r in res["new"][kind])
                line += f"   {so / sn:6.2f}x" if sn > 0 else "        -"
            print(line)
    if len(modes) == 2:
        print("  rows old vs new: " + ("identical on every shape (all columns, bit for bit)" if not differ else
                                       f"DIFFER on {len(differ)} shapes: {differ}"))


if __name__ == "__main__":
    main()
