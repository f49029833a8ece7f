"""The released training targets against the rules before, on a preprocessed dataset (issue 20, part 1).

Prints, all measured in this run on DATA (a dataset preprocessed with the ``raypairs`` stage's clamps, e.g.
three ShapeNet mugs):

1. per shape, over the rays of the distinct medial points: the share of rays whose target is not their own
   hit length (clamped hits and misses) under the released ``patch`` clamp and under the ``own`` clamp, the
   share of misses, the median ratio own clamp / patch clamp, the mean |target_patch − target_own| (over the
   points that have a patch clamp) and the share of points in no patch;
2. with ``--train``: the tiny autoencoder trained twice from the same seed for the same steps — the released
   rules (the ``paper`` data defaults) and the rules before (``ray_clamp=own``, ``ray_weights=hits``,
   ``pair_draw=distinct``, ``l1_pairs=false``, ``encoder_input=stored``, ``network.drop_path=0``; the stored
   pairs are the dataset's in both) — and each one's Chamfer distance (``convention="onet_l1"``, as
   tests/test_model_training.py scores the tiny autoencoder) of its decoded meshes (64³) to the training
   meshes, with the same 4000-point reference samples for both.

3. with ``--stage-cost``: seconds of the ``raypairs`` stage per shape, released defaults (pairs of 100k samples,
   40k stored, patch clamps) against the rule before (``rule=visible``, no clamps), same mesh, same medial
   points, same 100k dense sample, alternating, best of ``--repeat``.

4. with ``--item-cost M,K,R,P``: milliseconds per autoencoder item (num_medial M, num_surface K, num_rays R,
   num_pairs P), released rules against the rules before, alternating over the same shapes and epochs, best of
   5 passes.

Usage: ``python bench/model_targets.py DATA [--train --steps 300] [--stage-cost] [--item-cost 512,2048,10000,1000]``
(``--json`` one line per figure).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OLD_RULES = ["data.ray_clamp=own", "data.ray_weights=hits", "data.pair_draw=distinct", "data.l1_pairs=false",
             "data.encoder_input=stored", "network.drop_path=0"]


def target_figures(data) -> list[dict]:
    from gem3d_bench import open_dataset
    from gem3d_bench.model.targets import apply_clamp, own_clamps

    ds = open_dataset(data)
    rows = ds.shapes(columns=["shape_id", "ray_distances", "ray_hit", "ray_clamp", "medial_radii",
                              "medial_num_full"])
    out = []
    for _, row in rows.iterrows():
        n = int(min(row.medial_num_full, len(row.ray_distances)))
        d = np.asarray(row.ray_distances[:n], dtype=np.float32)
        h = np.asarray(row.ray_hit[:n], dtype=bool)
        own = own_clamps(d, h, 0.99, fallback=np.asarray(row.medial_radii[:n], dtype=np.float64))
        patch = np.asarray(row.ray_clamp[:n], dtype=np.float64)
        has = np.isfinite(patch) & (patch > 0)
        t_own, s_own = apply_clamp(d, h, own[:, None])
        t_pat, s_pat = apply_clamp(d[has], h[has], patch[has, None], surface_tol=1e-5)
        finite = h & np.isfinite(d)
        clamped_own = ~(finite & (d <= own[:, None]))
        clamped_pat = ~(finite[has] & (d[has] <= patch[has, None]))
        out.append({"shape_id": row.shape_id, "points": n, "points_no_patch": int((~has).sum()),
                    "rays_missed": float((~h).mean()),
                    "clamped_patch": float(clamped_pat.mean()), "clamped_own": float(clamped_own.mean()),
                    "on_surface_patch": float(s_pat.mean()), "on_surface_own": float(s_own.mean()),
                    "median_clamp_ratio_own_over_patch": float(np.median(own[has] / patch[has])),
                    "median_clamp_patch": float(np.median(patch[has])), "median_clamp_own": float(np.median(own)),
                    "mean_abs_target_change": float(np.abs(t_pat.astype(np.float64) - t_own[has]).mean())})
    return out


def score_run(data, run, seed: int, resolution: int) -> list[float]:
    """Chamfer distances (``onet_l1``) of a trained autoencoder run's decoded training shapes (64³ default)."""
    import torch
    import trimesh

    from gem3d_bench import open_dataset
    from gem3d_bench.geometry.sampling import sample_surface
    from gem3d_bench.metrics import chamfer_distance
    from gem3d_bench.model import checkpoints as ck
    from gem3d_bench.model.generate import decode_mesh

    ds = open_dataset(data)
    rows = ds.shapes(columns=["shape_id", "surface_points", "medial_points", "medial_num_full", "mesh_vertices",
                              "mesh_faces"], splits="train")
    rng = np.random.default_rng(seed)  # the same reference samples for every run
    refs = {r.shape_id: sample_surface(trimesh.Trimesh(r.mesh_vertices, r.mesh_faces, process=False), 4000, rng)[0]
            for _, r in rows.iterrows()}
    model, _ = ck.load_trained(run, "autoencoder")
    cds = []
    srng = np.random.default_rng(seed + 1)  # the same prediction samples' stream for every run
    for _, r in rows.iterrows():
        n = int(min(r.medial_num_full, len(r.medial_points)))
        medial = torch.tensor(np.array(r.medial_points[:n]), dtype=torch.float32)
        surface = torch.tensor(np.array(r.surface_points), dtype=torch.float32)
        with torch.no_grad():
            z = model.encode(surface[None], medial[None])[0]
        mesh = decode_mesh(model.decoder, medial, z, resolution=resolution)
        cds.append(float(chamfer_distance(sample_surface(mesh, 4000, srng)[0], refs[r.shape_id],
                                          convention="onet_l1")))
    return cds


def train_and_score(data, steps: int, seed: int, resolution: int, rules=("released", "before"),
                    emit=None) -> list[dict]:
    import torch

    from gem3d_bench.model.training import train

    torch.set_num_threads(2)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, sets in (("released", []), ("before", OLD_RULES)):
            if name not in rules:
                continue
            run = Path(tmp) / name
            t0 = time.perf_counter()
            summary = train("autoencoder", data, run, config="tiny", device="cpu", progress=False,
                            overrides=[f"train.steps={steps}", f"train.seed={seed}",
                                       f"train.checkpoint_every={steps}"] + sets, log=lambda m: None)
            seconds = time.perf_counter() - t0
            cds = score_run(data, run, seed, resolution)
            out.append({"rules": name, "steps": steps, "seed": seed, "seconds_train": seconds,
                        "ray_l1_first": summary["first"]["ray_l1"], "ray_l1_last": summary["last"]["ray_l1"],
                        "chamfer_onet_l1": cds, "chamfer_onet_l1_mean": float(np.mean(cds))})
            if emit is not None:  # each rule set's figures as soon as they are measured
                emit(out[-1])
    return out


def stage_cost(data, repeat: int) -> list[dict]:
    import trimesh

    from gem3d_bench import open_dataset
    from gem3d_bench.geometry.raycast import make_raycaster
    from gem3d_bench.geometry.sampling import sample_surface
    from gem3d_bench.pipelines.stage import ShapeContext, ShapeSource
    from gem3d_bench.pipelines.stages import raypairs as RP

    ds = open_dataset(data)
    rows = ds.shapes(columns=["shape_id", "medial_points", "medial_num_full", "mesh_vertices", "mesh_faces"])
    out = []
    for _, r in rows.iterrows():
        mesh = trimesh.Trimesh(r.mesh_vertices, r.mesh_faces, process=False)
        dense = sample_surface(mesh, 100_000, np.random.default_rng(0))[0]
        rc = make_raycaster(mesh)
        best = {}
        for _ in range(repeat):
            for name, cfg in (("released", RP.RaypairsConfig()), ("before", RP.RaypairsConfig(rule="visible",
                                                                                                clamps=False))):
                ctx = ShapeContext(source=ShapeSource(r.shape_id, "folder", "x"), seed=0, mesh=mesh)
                ctx.data.update(medial_points=np.asarray(r.medial_points), dense_sample=(dense, dense),
                                raycaster=(mesh, rc))
                ctx.row["medial_num_full"] = int(r.medial_num_full)
                t0 = time.perf_counter()
                RP.run(ctx, cfg)
                best[name] = min(best.get(name, np.inf), time.perf_counter() - t0)
        out.append({"shape_id": r.shape_id, "seconds_raypairs_released": best["released"],
                    "seconds_raypairs_before": best["before"], "ratio": best["released"] / best["before"]})
    return out


def item_cost(data, sizes: str) -> dict:
    from gem3d_bench.model import data as D

    m, k, r, p = (int(v) for v in sizes.split(","))
    base = dict(num_medial=m, num_surface=k, num_rays=r, num_pairs=p)
    old = dict(ray_clamp="own", ray_weights="hits", pair_draw="distinct", l1_pairs=False, encoder_input="stored")
    sets = {"released": D.ShapeDataset(data, "autoencoder", **base),
            "before": D.ShapeDataset(data, "autoencoder", **base, **old)}
    best = {name: np.inf for name in sets}
    for _ in range(5):
        for name, ds in sets.items():
            t0 = time.perf_counter()
            for e in range(4):
                ds.set_epoch(e)
                for i in range(len(ds)):
                    ds[i]
            best[name] = min(best[name], (time.perf_counter() - t0) / (4 * len(ds)))
    return {"item_sizes": sizes, "ms_per_item_released": best["released"] * 1e3,
            "ms_per_item_before": best["before"] * 1e3, "ratio": best["released"] / best["before"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--stage-cost", action="store_true")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--item-cost", default=None, metavar="M,K,R,P")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--rules", default="released,before", help="rule sets to train (comma list)")
    ap.add_argument("--score", default=None, help="only score this trained autoencoder run folder")
    a = ap.parse_args()

    def emit(f: dict) -> None:
        print(json.dumps(f) if a.json else "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                                     for k, v in f.items()), flush=True)

    if a.score:
        cds = score_run(a.data, a.score, a.seed, a.resolution)
        emit({"run": a.score, "chamfer_onet_l1": cds, "chamfer_onet_l1_mean": float(np.mean(cds))})
        return
    for f in target_figures(a.data):
        emit(f)
    if a.stage_cost:
        for f in stage_cost(a.data, a.repeat):
            emit(f)
    if a.item_cost:
        emit(item_cost(a.data, a.item_cost))
    if a.train:
        train_and_score(a.data, a.steps, a.seed, a.resolution, rules=a.rules.split(","), emit=emit)


if __name__ == "__main__":
    main()
