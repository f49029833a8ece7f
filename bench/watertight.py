"""Benchmark and quality figures of the watertighting kernel (issue #3).

Usage: .venv/bin/python bench/watertight.py [--shared ../shared/data] [--resolution 256]
       [--genus-resolutions 256,512] [--limit N] [--no-baselines] [--no-genus-shapenet]
       [--only genus-shapenet] [--fusion-resolution 256] [--fusion-views 100]
       .venv/bin/python bench/watertight.py --only sheets [--sheet-resolution 128] [--json rows.json]

Prints, at the given resolution:
* ShapeNet and Thingi10K fixtures that load: % watertight + winding consistent + positive volume,
  seconds per mesh (median / max; wall and process CPU, the machine is shared), faces, mean
  unsquared distance from 10k output samples to the input surface (in 1/256 of the cube side);
* closed inputs with known genus (Thingi10K meshes whose metadata defines a genus, CAD parts),
  clean and damaged (3% faces deleted, 3% flipped, 3% duplicated, seed 0): % genus kept, the
  failures, and the mean distance to the input;
* baselines timed in the same run: exact distances on the whole (cropped) grid with libigl's
  AABB tree vs the narrow-band kernel; libigl's fast winding number on a coarse grid (scaled to
  256^3); pymeshlab's quadric edge collapse vs the numba decimator on one marching-cubes mesh;
* genus on the ShapeNet fixtures (issue #12 item 1): distribution (bins 0, 1, 2, 3-4, 5-9, 10-19,
  >=20) and per-shape list before (``close_voxels=0, separate_diagonals=False``: the kernel before issue #12) and after (the default closing), handles
  closed per shape, and the mesh-fusion reference (bench/mesh_fusion.py: 100 depth maps fused into
  a 256^3 TSDF with open3d) on the same meshes: genus or "not closed", % closed, mean unsquared
  Chamfer to the input both ways, seconds per mesh, and the ratio of seconds ours / reference.
* ``--only sheets`` (issue #26): issue #26's procedural double-sided and fragmented shells, then the ShapeNet
  fixtures, each before (``double_layers=False, bridge_gaps=False``) and after, in the same run: genus,
  components, handles closed, duplicate / double-layer faces, bridges, process CPU seconds, the genus table.
* ``--only decimation`` (issue #24): the ShapeNet fixtures' marching-cubes meshes above ``--max-faces`` (made with
  max_faces=None), decimated by the greedy heap with ``decimate.FAST_HEAP`` off and on (process CPU seconds,
  alternating, outputs compared bit for bit).
"""
from __future__ import annotations

import argparse
import glob
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem3d_bench.geometry.io import MeshLoadError, load_mesh  # noqa: E402
from gem3d_bench.geometry.normalize import apply, normalization  # noqa: E402
from gem3d_bench.geometry.topology import mesh_topology  # noqa: E402
from gem3d_bench.geometry.decimate import decimate  # noqa: E402
from gem3d_bench.geometry.distance import points_mesh_distance  # noqa: E402
from gem3d_bench.geometry.watertight import make_watertight  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from mesh_damage import damage_mesh  # noqa: E402  (test-side helper, shared with the bench)



def _mesh_fusion():
    """bench/mesh_fusion.py's reference, loaded by path (bench/ on sys.path would shadow packages: bench/ray.py)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_mesh_fusion", Path(__file__).resolve().parent / "mesh_fusion.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.mesh_fusion


def _load_norm(path):
    import trimesh

    m = load_mesh(path)
    c, s = normalization(m.vertices)
    return trimesh.Trimesh(apply(m.vertices, c, s), m.faces, process=False, validate=False)


def _dist_to(points, mesh):
    import igl

    d2, _, _ = igl.point_mesh_squared_distance(points, np.asarray(mesh.vertices, np.float64),
                                               np.asarray(mesh.faces, np.int64))
    return np.sqrt(np.maximum(d2, 0))


def _one(mesh, resolution, seed=0):
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    out, info = make_watertight(mesh, resolution=resolution)
    wall, cpu = time.perf_counter() - t_wall, time.process_time() - t_cpu
    topo = mesh_topology(out, merge=False, speck_size=2.0 / resolution)
    ok = bool(out.is_watertight and out.is_winding_consistent and out.volume > 0 and topo["is_vertex_manifold"])
    rng = np.random.default_rng(seed)
    from gem3d_bench.geometry.sampling import sample_surface

    pts, _, _ = sample_surface(out, 10_000, rng)
    p_in, _, _ = sample_surface(mesh, 10_000, rng)
    t = time.perf_counter()  # the stage's two distance columns: output→input and input→output
    d_to = points_mesh_distance(pts, mesh.vertices, mesh.faces)
    points_mesh_distance(p_in, out.vertices, out.faces)
    t_cols = time.perf_counter() - t
    cd = float(d_to.mean())
    return dict(ok=ok, wall=wall, cpu=cpu, faces=len(out.faces), genus=topo["genus"], cd=cd, info=info, out=out,
                t_cols=t_cols)


def _summary(name, rows):
    if not rows:
        print(f"{name}: no meshes")
        return
    ok = np.array([r["ok"] for r in rows])
    wall = np.array([r["wall"] for r in rows])
    cpu = np.array([r["cpu"] for r in rows])
    cd = np.array([r["cd"] for r in rows]) * 256
    print(f"{name}: {len(rows)} meshes, watertight+consistent+manifold+positive volume {ok.mean() * 100:.1f}% | "
          f"seconds wall median {np.median(wall):.3f} max {wall.max():.3f} | cpu median {np.median(cpu):.3f} "
          f"max {cpu.max():.3f} | faces median {int(np.median([r['faces'] for r in rows]))} | "
          f"mean dist to input {cd.mean():.3f}/256 (max {cd.max():.3f}/256)")
    print(f"   distance columns (2 x 10k samples, spatial hash): median {np.median([r['t_cols'] for r in rows]):.3f} s"
          f" max {np.max([r['t_cols'] for r in rows]):.3f} s; closed inputs (offset 0.25): "
          f"{np.mean([r['info'].get('input_closed', False) for r in rows]) * 100:.0f}%")
    parts = ["seconds_prepare", "seconds_distance", "seconds_flood", "seconds_marching_cubes", "seconds_decimate"]
    print("   median seconds per step: " + ", ".join(
        f"{p[len('seconds_'):]} {np.median([r['info'][p] for r in rows]):.3f}" for p in parts))
    bad = [r["name"] for r in rows if not r["ok"]]
    if bad:
        print("   not solid:", bad)


def genus_cases(shared: Path):
    import pandas as pd

    cases = []
    meta = shared / "thingi10k/metadata/geometry_data.csv"
    if meta.is_file():
        df = pd.read_csv(meta)
        ok = ((df.num_connected_components == 1) & (df.num_boundary_edges == 0) & (df.vertex_manifold == 1)
              & (df.euler_characteristic % 2 == 0))
        gen = dict(zip(df.file_id[ok], (2 - df.euler_characteristic[ok]) // 2))
        for p in sorted(glob.glob(str(shared / "thingi10k/raw_meshes/*.stl"))):
            fid = int(Path(p).stem)
            if fid in gen:
                cases.append((p, int(gen[fid]), "thingi"))
    for p in sorted(glob.glob(str(shared / "misc/cad/*"))):
        t = mesh_topology(load_mesh(p))  # closed CAD parts: their genus is the surface's
        if t["genus"] >= 0:
            cases.append((p, t["genus"], "cad"))
    return cases


def bench_genus(shared, resolution):
    cases = genus_cases(shared)
    res = {False: [], True: []}
    for p, g, kind in cases:
        m = _load_norm(p)
        for dmg in (False, True):
            mesh = m
            if dmg:
                import trimesh

                v, f = damage_mesh(m.vertices, m.faces, np.random.default_rng(0))
                mesh = trimesh.Trimesh(v, f, process=False, validate=False)
            r = _one(mesh, resolution)
            r.update(name=os.path.basename(p), source_genus=g, kind=kind)
            # distance to the *undamaged* input surface
            from gem3d_bench.geometry.sampling import sample_surface

            pts, _, _ = sample_surface(r["out"], 10_000, np.random.default_rng(1))
            r["cd"] = float(_dist_to(pts, m).mean())
            del r["out"]
            res[dmg].append(r)
    for dmg in (False, True):
        rows = res[dmg]
        kept = np.array([r["genus"] == r["source_genus"] for r in rows])
        label = "damaged" if dmg else "clean"
        print(f"[res {resolution}] genus kept ({label}): {kept.mean() * 100:.1f}% of {len(rows)} "
              f"(thingi {np.mean([k for k, r in zip(kept, rows) if r['kind'] == 'thingi']) * 100:.1f}%, "
              f"cad {np.mean([k for k, r in zip(kept, rows) if r['kind'] == 'cad']) * 100:.1f}%) | solid "
              f"{np.mean([r['ok'] for r in rows]) * 100:.1f}% | mean dist to input "
              f"{np.mean([r['cd'] for r in rows]) * 256:.3f}/256 (max {np.max([r['cd'] for r in rows]) * 256:.3f}/256)"
              f" | cpu s median {np.median([r['cpu'] for r in rows]):.3f}")
        nb = np.array([not r["name"].startswith("box.") for r in rows])
        # box.STL: 10 closed parts touching along faces; its surface genus (21) is the sum over
        # the parts, but their solid union has another genus (13): no solid output can keep 21
        print(f"    without box.STL: {kept[nb].mean() * 100:.1f}% of {nb.sum()}")
        for k, r in zip(kept, rows):
            if not k:
                print(f"    {r['name']}: source genus {r['source_genus']} -> {r['genus']}")


GENUS_BINS = ((0, 0, "0"), (1, 1, "1"), (2, 2, "2"), (3, 4, "3-4"), (5, 9, "5-9"), (10, 19, "10-19"),
              (20, None, ">=20"))


def genus_histogram(genera) -> dict:
    """{bin label: count} over GENUS_BINS plus "not closed" (genus -1) for a sequence of ints."""
    g = np.asarray(list(genera), np.int64)
    out = {lab: int(((g >= lo) & ((g <= hi) if hi is not None else True)).sum()) for lo, hi, lab in GENUS_BINS}
    out["not closed"] = int((g < 0).sum())
    return out


def _chamfer_both(out, mesh, n=10_000, seed=0):
    """Mean unsquared distances (output→input, input→output) of n area-uniform samples, in 1/256."""
    from gem3d_bench.geometry.sampling import sample_surface

    rng = np.random.default_rng(seed)
    p_out, _, _ = sample_surface(out, n, rng)
    p_in, _, _ = sample_surface(mesh, n, rng)
    return (float(points_mesh_distance(p_out, mesh.vertices, mesh.faces).mean()) * 256,
            float(points_mesh_distance(p_in, out.vertices, out.faces).mean()) * 256)


def _timed(fn, *args, **kw):
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    res = fn(*args, **kw)
    return res, time.perf_counter() - t_wall, time.process_time() - t_cpu


def _genus_or_open(topo):
    return topo["genus"] if topo["is_watertight"] else -1


def bench_genus_shapenet(files, shared, resolution, fusion_resolution, fusion_views):
    """Genus before/after the closing and the mesh-fusion reference on the ShapeNet fixtures (docstring)."""
    mesh_fusion = _mesh_fusion()

    print(f"genus on ShapeNet fixtures: ours at res {resolution}, before = close_voxels 0 and separate_diagonals False (the kernel before issue #12), after = default; "
          f"reference = mesh-fusion ({fusion_views} views, TSDF {fusion_resolution}^3 over the padded cube)")
    rows, unreadable = [], 0
    for p in files:
        try:
            m = _load_norm(p)
        except (MeshLoadError, ValueError):
            unreadable += 1
            continue
        r = {"name": "/".join(Path(p).parts[-4:-2])}  # synset/model_id
        for key, kw in (("before", dict(close_voxels=0, separate_diagonals=False)), ("after", {})):
            (out, info), wall, cpu = _timed(make_watertight, m, resolution=resolution, **kw)
            topo = mesh_topology(out, merge=False, speck_size=2.0 / resolution)
            r[key] = dict(genus=_genus_or_open(topo), wall=wall, cpu=cpu,
                          handles_closed=int(info.get("handles_closed", 0)), cd=_chamfer_both(out, m))
        (out, info), wall, cpu = _timed(mesh_fusion, m, resolution=fusion_resolution, n_views=fusion_views)
        # specks: the same 2 voxels, of the reference's own grid (1.2x coarser: the padding)
        topo = mesh_topology(out, merge=False, speck_size=2.0 / (fusion_resolution * info["scale"]))
        r["ref"] = dict(genus=_genus_or_open(topo), wall=wall, cpu=cpu, cd=_chamfer_both(out, m))
        rows.append(r)
        print(f"  {r['name']}: genus before {r['before']['genus']} after {r['after']['genus']} "
              f"(handles closed {r['after']['handles_closed']}) reference "
              f"{r['ref']['genus'] if r['ref']['genus'] >= 0 else 'not closed'} | CD out->in / in->out (1/256) "
              f"after {r['after']['cd'][0]:.3f}/{r['after']['cd'][1]:.3f} ref {r['ref']['cd'][0]:.3f}/"
              f"{r['ref']['cd'][1]:.3f} | cpu s after {r['after']['cpu']:.2f} ref {r['ref']['cpu']:.2f}", flush=True)
    if not rows:
        print(f"  no ShapeNet meshes ({unreadable} did not load)")
        return rows
    keys = (("before", "ours before"), ("after", "ours after"), ("ref", "mesh-fusion"))
    hists = {k: genus_histogram(r[k]["genus"] for r in rows) for k, _ in keys}
    labels = [lab for _, _, lab in GENUS_BINS] + ["not closed"]
    print(f"genus distribution, {len(rows)} ShapeNet meshes ({unreadable} did not load):")
    print("  " + f"{'genus':<14}" + "".join(f"{lab:>11}" for lab in labels))
    for k, name in keys:
        print("  " + f"{name:<14}" + "".join(f"{hists[k][lab]:>11}" for lab in labels))
    hc = [r["after"]["handles_closed"] for r in rows]
    print(f"  handles closed per shape: total {sum(hc)}, median {np.median(hc):.0f}, max {max(hc)}")
    print(f"  {'':<14}{'% closed':>10}{'CD out->in':>12}{'CD in->out':>12}{'CD mean':>10}"
          f"{'cpu s/mesh':>12}{'wall s/mesh':>13}   (CD: mean unsquared, 1/256 of the cube side)")
    for k, name in keys:
        cd = np.array([r[k]["cd"] for r in rows])
        print(f"  {name:<14}{np.mean([r[k]['genus'] >= 0 for r in rows]) * 100:>9.1f}%{cd[:, 0].mean():>12.3f}"
              f"{cd[:, 1].mean():>12.3f}{cd.mean():>10.3f}{np.mean([r[k]['cpu'] for r in rows]):>12.2f}"
              f"{np.mean([r[k]['wall'] for r in rows]):>13.2f}")
    for k, name in keys[:2]:
        cpu = sum(r[k]["cpu"] for r in rows) / sum(r["ref"]["cpu"] for r in rows)
        wall = sum(r[k]["wall"] for r in rows) / sum(r["ref"]["wall"] for r in rows)
        print(f"  seconds {name} / mesh-fusion (same run, same meshes): cpu {cpu:.3f}, wall {wall:.3f}")
    print("  per shape (genus before -> after [handles closed] | mesh-fusion):")
    for r in rows:
        print(f"    {r['name']}: {r['before']['genus']} -> {r['after']['genus']} [{r['after']['handles_closed']}] | "
              f"{r['ref']['genus'] if r['ref']['genus'] >= 0 else 'not closed'}")
    return rows


def bench_sheets(files, resolution, repeats=1):
    """Issue #26 on the ShapeNet fixtures: genus and CPU per shape without (``double_layers=False,
    bridge_gaps=False``, the kernel before issue #26) and with the double-layer and gap handling, in the same
    run, alternating which goes first per shape; process CPU seconds of make_watertight, best of ``repeats``."""
    print(f"issue #26 on ShapeNet fixtures (res {resolution}): before = double_layers False, bridge_gaps False; "
          "after = default; process cpu seconds of make_watertight, the two alternating per shape")
    rows = []
    for n, p in enumerate(files):
        try:
            m = _load_norm(p)
        except (MeshLoadError, ValueError):
            continue
        r = {"name": "/".join(Path(p).parts[-4:-2])}
        order = (("before", dict(double_layers=False, bridge_gaps=False)), ("after", {}))
        for key, kw in (order if n % 2 == 0 else order[::-1]):
            best = None
            for _ in range(repeats):
                (out, info), wall, cpu = _timed(make_watertight, m, resolution=resolution, **kw)
                best = cpu if best is None else min(best, cpu)
            topo = mesh_topology(out, merge=False, speck_size=2.0 / resolution)
            r[key] = dict(genus=_genus_or_open(topo), comps=int(topo["num_components"]), cpu=best,
                          hc=int(info["handles_closed"]), dup=int(info.get("input_duplicate_faces", 0)),
                          layer=int(info.get("double_layer_faces", 0)), bridges=int(info.get("gap_bridges", 0)))
        r["new_steps_cpu"] = _new_steps_cpu(m, resolution, repeats)
        rows.append(r)
        b, a = r["before"], r["after"]
        print(f"  {r['name']}: genus {b['genus']} -> {a['genus']} | components {b['comps']} -> {a['comps']} | "
              f"handles closed {b['hc']} -> {a['hc']} | duplicate faces {a['dup']} double-layer faces {a['layer']} "
              f"bridges {a['bridges']} | cpu {b['cpu']:.3f} -> {a['cpu']:.3f} (the new steps alone "
              f"{r['new_steps_cpu']:.3f})", flush=True)
    if not rows:
        print("  no ShapeNet meshes")
        return rows
    labels = [lab for _, _, lab in GENUS_BINS] + ["not closed"]
    print("  " + f"{'genus':<8}" + "".join(f"{lab:>11}" for lab in labels))
    for k in ("before", "after"):
        hist = genus_histogram(r[k]["genus"] for r in rows)
        print("  " + f"{k:<8}" + "".join(f"{hist[lab]:>11}" for lab in labels))
    changed = [r["name"] for r in rows if r["before"]["genus"] != r["after"]["genus"]]
    print(f"  genus changed on {len(changed)} of {len(rows)}: {changed}")
    cb = np.array([r["before"]["cpu"] for r in rows])
    ca = np.array([r["after"]["cpu"] for r in rows])
    print(f"  cpu s/shape before mean {cb.mean():.3f} median {np.median(cb):.3f} | after mean {ca.mean():.3f} "
          f"median {np.median(ca):.3f} | ratio of sums after/before {ca.sum() / cb.sum():.3f}, median of per-shape "
          f"ratios {np.median(ca / cb):.3f}")
    cn = np.array([r["new_steps_cpu"] for r in rows])
    print(f"  the new steps alone (near copies + gap bridges, best of {repeats}): mean {cn.mean():.4f} s, median "
          f"{np.median(cn):.4f} s, max {cn.max():.4f} s per shape = {cn.sum() / cb.sum() * 100:.1f}% of the before cpu")
    return rows


def _new_steps_cpu(mesh, resolution, repeats):
    """Process CPU seconds (best of repeats) of issue #26's added steps on one normalised mesh: the near-copy
    search and the gap bridges (computed whether or not the closing would run)."""
    from gem3d_bench.geometry.sheets import coincident_copies, gap_bridges
    from gem3d_bench.geometry.watertight import DEFAULT_CLOSE_VOXELS, DOUBLE_LAYER_VOXELS, _clean

    h = 1.0 / resolution
    v, f = _clean(mesh.vertices, mesh.faces)
    best = None
    for _ in range(max(1, repeats)):
        t = time.process_time()
        keep = coincident_copies(v, f, DOUBLE_LAYER_VOXELS * h)
        gap_bridges(v, f[keep], 2 * DEFAULT_CLOSE_VOXELS * h, h)
        dt = time.process_time() - t
        best = dt if best is None else min(best, dt)
    return best


def sheet_cases(resolution):
    """Issue #26's procedural shapes (tests/sheet_shapes.py) at ``resolution``: {name: (vertices, faces, genus a
    person sees)}; gaps in voxels of that grid."""
    from sheet_shapes import box_patches, boundary_vertices, double_sided, mug, sphere_patches

    h = 1.0 / resolution
    v, f = mug()
    cases = {"mug, double-sided (exact copies)": (*double_sided(v, f), 1),
             "mug, double-sided (copies on own vertices)": (*double_sided(v, f, noise=1e-5), 1),
             "mug, double-sided, stitched at the rim": (*double_sided(v, f, noise=1e-5,
                                                                       stitch=boundary_vertices(f, len(v))), 1)}
    for g in (1.5, 2.0):
        cases[f"mug, 25 patches, {g}-voxel cracks, double-sided"] = (
            *double_sided(*mug(patches_around=8, patches_up=3, gap=g * h), noise=1e-5), 1)
        cases[f"vase (cylinder), 105 patches, {g}-voxel cracks"] = (
            *mug(patches_around=13, patches_up=8, gap=g * h, handle=False, around=52), 0)
    for g in (1.5, 2.0, 3.0):
        cases[f"box, 96 patches, {g}-voxel cracks"] = (*box_patches(n=4, gap=g * h), 0)
    for g in (1.5, 2.0, 2.4):
        cases[f"sphere, 54 patches, {g}-voxel cracks"] = (*sphere_patches(n=3, gap=g * h), 0)
    cases["box, 96 patches, 2-voxel cracks, double layers on own vertices"] = (
        *double_sided(*box_patches(n=4, gap=2.0 * h), noise=1e-6), 0)
    cases["sphere, 54 patches overlapping 1 voxel, radii +-0.5 voxel (intersecting)"] = (
        *sphere_patches(n=3, gap=-1.0 * h, radial=0.5 * h), 0)
    cases["sphere, 54 patches overlapping 2 voxels, radii +-1.5 voxels (intersecting)"] = (
        *sphere_patches(n=3, gap=-2.0 * h, radial=1.5 * h), 0)
    return cases


def bench_sheet_shapes(resolution):
    """Genus, components and volume of issue #26's procedural shapes before / after (same switches as
    bench_sheets), process CPU seconds of make_watertight."""
    import trimesh

    print(f"issue #26 procedural shapes (res {resolution}; tests/sheet_shapes.py): genus [components] volume "
          "before -> after | cpu s")
    for name, (v, f, want) in sheet_cases(resolution).items():
        m = trimesh.Trimesh(v, f, process=False)
        res = {}
        for key, kw in (("before", dict(double_layers=False, bridge_gaps=False)), ("after", {})):
            (out, info), _, cpu = _timed(make_watertight, m, resolution=resolution, **kw)
            t = mesh_topology(out, merge=False, speck_size=2.0 / resolution)
            res[key] = (_genus_or_open(t), t["num_components"], float(out.volume), cpu, info)
        (gb, cb, vb, tb, ib), (ga, ca, va, ta, ia) = res["before"], res["after"]
        print(f"  {name} (a person sees genus {want}): {gb} [{cb}] {vb:.4f} -> {ga} [{ca}] {va:.4f} | handles "
              f"closed {ib['handles_closed']} -> {ia['handles_closed']}, double-layer faces {ia['double_layer_faces']}, "
              f"bridges {ia['gap_bridges']} | cpu {tb:.2f} -> {ta:.2f}", flush=True)


def bench_decimation(files, resolution, max_faces):
    import gem3d_bench.geometry.decimate as gdc

    print(f"decimation to {max_faces} faces (process CPU seconds, FAST_HEAP off / on alternating)")
    tot = {"heap plain": 0.0, "heap fast": 0.0}
    for i, p in enumerate(files):
        out, _ = make_watertight(_load_norm(p), resolution=resolution, max_faces=None)
        v, f = np.asarray(out.vertices), np.asarray(out.faces)
        if len(f) <= max_faces:
            continue
        res = {}
        try:
            for fast in ((False, True) if i % 2 else (True, False)):
                gdc.FAST_HEAP = fast
                out, _, t = _timed(decimate, v, f, max_faces)
                res["heap fast" if fast else "heap plain"] = (out, t)
        finally:
            gdc.FAST_HEAP = True
        same = all(np.array_equal(a, b) for a, b in zip(res["heap fast"][0], res["heap plain"][0]))
        for k in res:
            tot[k] += res[k][1]
        print(f"  {os.path.relpath(p, Path(p).parents[3])[:30]} {len(f)} faces: heap plain {res['heap plain'][1]:.2f} "
              f"fast {res['heap fast'][1]:.2f} s (identical: {same})", flush=True)
    if tot["heap fast"]:
        print(f"  sums: heap plain {tot['heap plain']:.2f} s, fast {tot['heap fast']:.2f} s; plain / fast "
              f"{tot['heap plain'] / tot['heap fast']:.3f}; load {os.getloadavg()[0]:.2f}")


def bench_baselines(shapenet_files, cad_file, resolution):
    import igl

    print("baselines (same run):")
    # 1. exact distances on the whole cropped grid (libigl AABB) vs the narrow-band kernel
    m = _load_norm(shapenet_files[0])
    _, info = make_watertight(m, resolution=resolution)
    shape = info["grid_shape"]
    h = 1.0 / resolution
    lo = np.floor((m.vertices.min(0) + 0.5) / h) - 4
    axes = [(-0.5 + (lo[k] + np.arange(shape[k])) * h) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    t = time.process_time()
    igl.point_mesh_squared_distance(grid, np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))
    t_full = time.process_time() - t
    t = time.process_time()
    _, info2 = make_watertight(m, resolution=resolution)
    print(f"  distance field on {shape} nodes: libigl AABB, every node {t_full:.2f} s cpu vs band kernel "
          f"{info2['t_distance']:.3f} s wall ({t_full / max(info2['t_distance'], 1e-9):.0f}x)")
    # 2. fast winding number on a coarse grid, scaled to a full 256^3
    c = _load_norm(cad_file)
    n = 64
    ax = np.linspace(-0.5, 0.5, n)
    q = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    t = time.process_time()
    igl.fast_winding_number(np.asarray(c.vertices, np.float64), np.asarray(c.faces, np.int64), q)
    t_w = time.process_time() - t
    t = time.process_time()
    out, info3 = make_watertight(c, resolution=resolution)
    t_k = time.process_time() - t
    print(f"  {os.path.basename(cad_file)}: igl fast winding number on {n}^3 {t_w:.2f} s cpu "
          f"(≈ {t_w * (256 / n) ** 3:.1f} s at 256^3) vs whole watertighting {t_k:.2f} s cpu")
    # 3. decimation: pymeshlab quadric edge collapse vs the numba decimator
    big = None
    for p in shapenet_files:
        mm = _load_norm(p)
        o, inf = make_watertight(mm, resolution=resolution, max_faces=None)
        if len(o.faces) > 300_000:
            big = o
            break
    if big is None:
        print("  no marching-cubes mesh over 300k faces for the decimation baseline")
        return
    import pymeshlab

    v, f = np.asarray(big.vertices), np.asarray(big.faces)
    t = time.process_time()
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, f.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=200_000, preservetopology=True)
    t_p = time.process_time() - t
    t = time.process_time()
    vd, fd, st = decimate(v, f, 200_000)
    t_d = time.process_time() - t
    print(f"  decimation {len(f)} -> 200000 faces: pymeshlab {t_p:.2f} s cpu vs numba {t_d:.2f} s cpu "
          f"({t_p / t_d:.1f}x), status {st}, genus {mesh_topology((v, f), merge=False)['genus']} -> "
          f"{mesh_topology((vd, fd), merge=False)['genus']}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--genus-resolutions", default="256")
    ap.add_argument("--limit", type=int, default=0, help="at most N meshes per dataset (0 = all)")
    ap.add_argument("--no-baselines", action="store_true")
    ap.add_argument("--no-genus-shapenet", action="store_true", help="skip the genus before/after section")
    ap.add_argument("--only", choices=["genus-shapenet", "sheets", "decimation"], help="run only this section")
    ap.add_argument("--max-faces", type=int, default=200_000, help="decimation section: the face budget")
    ap.add_argument("--json", help="sheets section: write its per-shape rows to this file")
    ap.add_argument("--repeats", type=int, default=1, help="sheets section: best of N cpu timings")
    ap.add_argument("--sheet-resolution", type=int, default=128, help="sheets section: grid of the procedural shapes")
    ap.add_argument("--fusion-resolution", type=int, default=256, help="mesh-fusion reference TSDF grid")
    ap.add_argument("--fusion-views", type=int, default=100, help="mesh-fusion reference depth maps")
    a = ap.parse_args()
    shared = Path(a.shared)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (shared machine: cpu seconds are "
          "the steadier figure)")
    sn = sorted(glob.glob(str(shared / "shapenet/ShapeNetCore.v2/*/*/models/model_normalized.obj")))
    th = sorted(glob.glob(str(shared / "thingi10k/raw_meshes/*.stl")))
    if a.limit:
        sn, th = sn[:a.limit], th[:a.limit]
    if sn:
        make_watertight(_load_norm(sn[0]), resolution=32)  # compile / load numba caches
    if a.only == "sheets":
        bench_sheet_shapes(a.sheet_resolution)
        rows = bench_sheets(sn, a.resolution, a.repeats)
        if a.json:
            import json

            Path(a.json).write_text(json.dumps(rows, indent=1))
        return
    if a.only == "decimation":
        bench_decimation(sn, a.resolution, a.max_faces)
        return
    if a.only == "genus-shapenet":
        bench_genus_shapenet(sn, shared, a.resolution, a.fusion_resolution, a.fusion_views)
        return
    for name, files in (("ShapeNet", sn), ("Thingi10K", th)):
        rows, unreadable = [], 0
        for p in files:
            try:
                m = _load_norm(p)
            except (MeshLoadError, ValueError):
                unreadable += 1
                continue
            r = _one(m, a.resolution)
            del r["out"]
            r["name"] = os.path.relpath(p, shared)
            rows.append(r)
        _summary(f"{name} (res {a.resolution}, {unreadable} did not load)", rows)
    for res in [int(x) for x in a.genus_resolutions.split(",") if x]:
        bench_genus(shared, res)
    if not a.no_baselines and sn:
        bench_baselines(sn, str(shared / "misc/cad/fixed_top.ply"), a.resolution)
    if not a.no_genus_shapenet:
        bench_genus_shapenet(sn, shared, a.resolution, a.fusion_resolution, a.fusion_views)


if __name__ == "__main__":
    main()
