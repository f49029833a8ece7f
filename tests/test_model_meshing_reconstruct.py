"""``reconstruct --skeleton predicted`` saves the predicted skeleton beside each reconstruction.

Runs are made here from freshly initialised ``tiny`` networks (no training): the skeleton file must hold
exactly what the predictor gives for the shape's surface points, be named in ``reconstruct.json``, survive a
resume, and be written again for a kept mesh that has none.
"""
import json

import numpy as np
import pytest
import torch

from gem3d_bench.model import build
from gem3d_bench.model import checkpoints as ck

torch.set_num_threads(2)


def _run(folder, kind, seed):
    """A finished run folder of a freshly initialised tiny ``kind`` network (weights + config)."""
    torch.manual_seed(seed)
    model = build(kind, "tiny").eval()
    folder.mkdir(parents=True)
    cfg = {"kind": kind, "network": {"preset": "tiny"}, "train": {"seed": 0}}
    (folder / "config.json").write_text(json.dumps(cfg))
    ck.save_final(folder, ck.model_state(model), cfg)
    return folder


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("fresh_runs")
    return {"autoencoder": _run(root / "ae", "autoencoder", 0),
            "skeleton_predictor": _run(root / "pred", "skeleton_predictor", 1)}


def _expected_skeleton(runs, data, sid):
    """The predictor's skeleton of shape ``sid`` computed here, from the items reconstruct reads."""
    from gem3d_bench.model.data import ShapeDataset, column_shape
    from gem3d_bench.model.generate import predicted_skeleton
    from gem3d_bench.store.reader import open_dataset

    ds = open_dataset(data)
    items = ShapeDataset(ds, "latent", split="test", seed=0, num_medial=column_shape(ds, "medial_points")[0],
                         num_surface=min(2048, column_shape(ds, "surface_points")[0]))
    item = items[items.shape_ids.index(sid)]
    predictor = ck.load_trained(runs["skeleton_predictor"], "skeleton_predictor", "cpu")[0]
    with torch.no_grad():
        return predicted_skeleton(predictor, item["surface"]).numpy()


def test_predicted_skeleton_is_saved_beside_each_reconstruction(runs, model_dataset, tmp_path):
    from gem3d_bench.model.generate import SKELETON_SUFFIX, reconstruct

    out = tmp_path / "rec"
    kw = dict(resolution=12, bound_dirs=10, device="cpu", progress=False)
    s = reconstruct(runs["autoencoder"], model_dataset, out, skeleton_run=runs["skeleton_predictor"], **kw)
    on_disk = json.loads((out / "reconstruct.json").read_text())
    assert SKELETON_SUFFIX == ".skeleton.npy"
    assert s["skeleton_file"] == on_disk["skeleton_file"] == "<shape_id>.skeleton.npy"
    assert s["skeletons_written"] == s["shapes"] == 2
    sids = ["capsule/capsule_b", "torus/torus_b"]
    for sid in sids:
        skel = np.load(out / f"{sid}.skeleton.npy")
        assert skel.dtype == np.float32 and skel.shape == (512, 3)
        assert np.allclose(skel, _expected_skeleton(runs, model_dataset, sid), atol=1e-6, rtol=0)
    # atomic writes: nothing but the meshes, the skeletons and the marker / summary
    names = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert names == sorted([".gem3d-bench.json", "reconstruct.json"] + [f"{sid}.ply" for sid in sids]
                           + [f"{sid}.skeleton.npy" for sid in sids]), names
    # score recon matches the meshes only; the skeleton files are not candidates (not even unmatched ones)
    import pandas as pd

    from gem3d_bench.scoring import predictions as P

    assert P.SKELETON_SUFFIX == SKELETON_SUFFIX
    files = P.list_prediction_files(out)
    assert sorted(f.name for f in files) == ["capsule_b.ply", "torus_b.ply"]
    got = P.match_recon_predictions(files, out, pd.DataFrame({"shape_id": sids}))
    assert {k: v.name for k, v in got.matched.items()} == {sid: sid.split("/")[1] + ".ply" for sid in sids}
    assert not got.unmatched and not got.duplicates
    # a resume keeps both files; a kept mesh whose skeleton is missing gets it again, the same bytes
    first = (out / "torus/torus_b.skeleton.npy").read_bytes()
    (out / "torus/torus_b.skeleton.npy").unlink()
    s2 = reconstruct(runs["autoencoder"], model_dataset, out, skeleton_run=runs["skeleton_predictor"], **kw)
    assert s2["kept_existing"] == 2 and s2["written"] == 0 and s2["skeletons_written"] == 1
    assert (out / "torus/torus_b.skeleton.npy").read_bytes() == first


def test_stored_skeleton_writes_no_skeleton_file(runs, model_dataset, tmp_path):
    from gem3d_bench.model.generate import reconstruct

    out = tmp_path / "stored"
    s = reconstruct(runs["autoencoder"], model_dataset, out, resolution=12, bound_dirs=10, limit=1, device="cpu",
                    progress=False, meshing="cpu")
    assert s["skeleton"] == "stored" and s["skeleton_file"] is None and s["skeletons_written"] == 0
    assert s["meshing"] == "cpu" and not list(out.rglob("*.skeleton.npy"))


def test_meshing_choice_includes_cpu():
    from gem3d_bench.errors import UserError
    from gem3d_bench.model.generate_settings import ReconstructSettings, SampleSettings

    assert ReconstructSettings(meshing="cpu").meshing == SampleSettings(meshing="cpu").meshing == "cpu"
    with pytest.raises(UserError, match=r"--meshing must be one of default, released, cpu, got 'fast'"):
        ReconstructSettings(meshing="fast")
