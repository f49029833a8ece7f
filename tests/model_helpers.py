"""A small preprocessed dataset of procedural shapes for the model tests (built once per session)."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

# (category, name, split): four training shapes of distinct topology, two test shapes
SHAPES = [("torus", "torus_a", "train"), ("capsule", "capsule_a", "train"), ("chair", "chair_a", "train"),
          ("plate", "plate_2", "train"), ("torus", "torus_b", "test"), ("capsule", "capsule_b", "test")]
STAGES = {"watertight": {"resolution": 64}, "surface": {"num_points": 512}, "dense": {"num_points": 20000},
          "medial": {"num_points": 512, "num_samples": 2000}, "raycast": {"num_points": 512, "num_directions": 200},
          "raypairs": {"num_pairs": 2048}}


def write_shapes(folder: Path) -> Path:
    from gem3d_bench.datasets import procedural as P

    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, (cat, name, split) in enumerate(SHAPES):
        rng = np.random.default_rng(i)
        mesh = {"torus": lambda: P.torus(rng), "capsule": lambda: P.capsule(rng),
                "chair": lambda: P.box_chair(back_hole=True, rng=rng),
                "plate": lambda: P.plate_with_holes(2, rng=rng)}[cat]()
        (folder / cat).mkdir(exist_ok=True)
        mesh.export(folder / cat / f"{name}.ply")
        rows.append({"shape_id": f"{cat}/{name}", "category": cat, "split": split})
    with open(folder / "metadata.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["shape_id", "category", "split"])
        w.writeheader()
        w.writerows(rows)
    return folder


def build_dataset(root: Path) -> Path:
    from gem3d_bench.pipelines import run_preprocess

    meshes = write_shapes(root / "meshes")
    raw = {"dataset": {"kind": "folder", "root": str(meshes)}, "shard_size": 4, "runner": {"workers": 0, "executor": "inline"},
           "stages": {"load": {}, "normalize": {}, **STAGES}}
    run_preprocess(raw, root / "dataset", progress=False)
    return root / "dataset"
