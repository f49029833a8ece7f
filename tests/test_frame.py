"""Every stored point lies inside the dataset's frame (issue #12 item 3).

The watertight surface is the input offset outward by a fraction of a voxel, and normalised inputs
touch the frame: before the clamp in the watertight stage, vertices (and so surface samples and ray
hits) stuck out by up to the offset (1/512 at the default 256 grid).
"""
import numpy as np
import pytest

import gem3d_bench

POINT_COLUMNS = ("mesh_vertices", "surface_points", "dense_points", "medial_points", "ray_pair_points")


def _outside(ds) -> dict[str, float]:
    """{column: largest excess of |coordinate| over the frame's half extent (<= 0 inside)}, float64."""
    half = float(ds.frame_half_extent)
    cols = [c for c in POINT_COLUMNS if c in ds.columns]
    df = ds.shapes(columns=["shape_id", *cols])
    out = {}
    for c in cols:
        worst = max(float(np.abs(np.asarray(a, np.float64).reshape(-1, 3)).max()) for a in df[c])
        out[c] = worst - half
    return out


def test_procedural_dataset_points_inside_frame(model_dataset):
    ds = gem3d_bench.open_dataset(model_dataset)
    excess = _outside(ds)
    assert set(excess) == set(POINT_COLUMNS), sorted(excess)
    assert all(e <= 0.0 for e in excess.values()), excess
    # the frame is reached (normalisation fills it): the clamp does not shrink the shapes
    assert excess["mesh_vertices"] > -1e-6, excess
    # and it keeps the topology the shapes were built with (the stage also re-checks closedness)
    genus = dict(ds.shapes(columns=["shape_id", "genus"]).itertuples(index=False))
    assert {k: genus[k] for k in ("torus/torus_a", "torus/torus_b", "capsule/capsule_a", "plate/plate_2")} == {
        "torus/torus_a": 1, "torus/torus_b": 1, "capsule/capsule_a": 0, "plate/plate_2": 2}


def test_shapenet_chairs_inside_frame(shared_data, tmp_path):
    from gem3d_bench.pipelines import run_preprocess

    chairs = sorted((shared_data / "shapenet" / "ShapeNetCore.v2" / "03001627").glob("*/models/model_normalized.obj"))
    if len(chairs) < 3:
        pytest.skip(f"fewer than 3 ShapeNet chairs under {shared_data}")
    src = tmp_path / "chairs"
    src.mkdir()
    for p in chairs[:3]:  # links, not copies: the data is read in place
        (src / f"{p.parent.parent.name}.obj").symlink_to(p)
    raw = {"dataset": {"kind": "folder", "root": str(src)}, "runner": {"workers": 0, "executor": "inline"},
           "stages": {"load": {}, "normalize": {}, "watertight": {"resolution": 128, "quality_points": 500},
                      "surface": {"num_points": 512}, "dense": {"num_points": 5000},
                      "medial": {"num_points": 256, "num_samples": 1000},
                      "raycast": {"num_points": 256, "num_directions": 100}, "raypairs": {"num_pairs": 512}}}
    run_preprocess(raw, tmp_path / "ds", progress=False)
    ds = gem3d_bench.open_dataset(tmp_path / "ds")
    assert len(ds) == 3
    excess = _outside(ds)
    assert set(excess) == set(POINT_COLUMNS) and all(e <= 0.0 for e in excess.values()), excess
