"""import-released (released .pth -> run folder), the skeleton predictor, reconstruct --skeleton, sample's
progress and skeleton clipping. Runs are made from seeded random tiny networks written in the released
layouts, so nothing here trains."""
from __future__ import annotations

import argparse
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from gem3d_bench.errors import UserError
from gem3d_bench.model import build, load_released
from gem3d_bench.model import checkpoints as ck
from gem3d_bench.model.released_run import import_released
from gem3d_bench.model.skeleton_predictor import chamfer_density_loss, chamfer_density_loss_naive

REFERENCE = Path(os.environ.get("GEM3D_SHARED", Path(__file__).resolve().parents[1].parent / "shared")) \
    / "model_reference"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _tiny_state(kind, seed):
    torch.manual_seed(seed)
    return build(kind, "tiny").state_dict()


def _write_released(kind, path: Path, seed=0):
    """A file in the released layout of ``kind`` with seeded random tiny weights; returns the state dict."""
    sd = _tiny_state(kind, seed)
    if kind == "autoencoder":  # a plain state dict, the ray MLP in old-style weight norm
        obj = {}
        for n, t in sd.items():
            if re.search(r"decoder\.fc\.l\w+\.weight$", n):
                g = t.norm(dim=1, keepdim=True)
                obj[n[:-len("weight")] + "weight_g"], obj[n[:-len("weight")] + "weight_v"] = g, t * 3.0
            else:
                obj[n] = t
    elif kind == "skeleton_predictor":  # the released SkelAutoencoder's state dict: skel_model.* (+ extras)
        obj = {"skel_model." + n: t for n, t in sd.items()}
        obj["encoder.layers.0.0.norm.weight"] = torch.ones(4)
    else:
        obj = {"model": sd, "optimizer": {"state": {}, "param_groups": []}, "epoch": 11, "scaler": {"scale": 1.0},
               "args": argparse.Namespace(lr=1e-4, batch_size=8, data_path="/x")}
    torch.save(obj, path)
    return sd


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """{kind: run folder} imported from released-layout files (tiny networks)."""
    root = tmp_path_factory.mktemp("imported")
    runs, states = {}, {}
    for kind in ("autoencoder", "skeleton", "skeleton_predictor", "latent"):
        states[kind] = _write_released(kind, root / f"{kind}.pth", seed=len(runs))
        runs[kind] = root / f"{kind}_run"
        import_released(kind, root / f"{kind}.pth", runs[kind], config="tiny",
                        autoencoder=runs["autoencoder"] if kind == "latent" else None)
    return runs, states, root


# ------------------------------------------------------------------------------------------ import-released
def test_imported_runs_load_with_the_file_weights_and_record_provenance(imported):
    runs, states, root = imported
    for kind, run in runs.items():
        model, cfg = ck.load_trained(run, kind)
        sd = model.state_dict()
        for n, t in states[kind].items():
            assert torch.allclose(sd[n], t, rtol=1e-6, atol=1e-7), (kind, n)
        rel = cfg["released"]
        digest = ck.sha256_file(root / f"{kind}.pth")
        assert rel["file"] == f"{kind}.pth" and rel["sha256"] == digest and rel["kind"] == kind
        if kind in ("skeleton", "latent"):
            assert rel["layout"] == "training_dict" and rel["epoch"] == 11
            assert rel["args"] == {"lr": 1e-4, "batch_size": 8, "data_path": "/x"}
            assert len(cfg["vocabulary"]) == 55 and cfg["vocabulary"] == sorted(cfg["vocabulary"])
        else:
            assert rel["layout"] == "state_dict" and rel["epoch"] is None and cfg["vocabulary"] is None
        assert json.loads((run / ".gem3d-bench.json").read_text())["kind"] == "train"
    assert (runs["latent"] / "autoencoder" / "model.safetensors").is_file()


def test_import_refuses_wrong_files_and_existing_runs_with_one_line(imported, tmp_path):
    runs, _, root = imported
    with pytest.raises(UserError, match=r"does not match the network: .*missing tensors"):
        import_released("skeleton", root / "latent.pth", tmp_path / "x", config="tiny")
    assert not (tmp_path / "x").exists()  # a wrong file leaves no half-made run
    with pytest.raises(UserError, match="needs --autoencoder"):
        import_released("latent", root / "latent.pth", tmp_path / "y", config="tiny")
    with pytest.raises(UserError, match="no such file"):
        import_released("autoencoder", root / "nope.pth", tmp_path / "z", config="tiny")
    with pytest.raises(UserError, match="already holds a run"):
        import_released("autoencoder", root / "autoencoder.pth", runs["autoencoder"], config="tiny")
    import_released("autoencoder", root / "autoencoder.pth", runs["autoencoder"], config="tiny", overwrite=True)
    bad = tmp_path / "pickle.pth"
    torch.save({"model": {"w": torch.zeros(1)}, "args": object()}, bad)  # needs more than the allow-list
    with pytest.raises(UserError, match="cannot read released checkpoint"):
        import_released("skeleton", bad, tmp_path / "w", config="tiny")


def test_import_released_command_line(imported, tmp_path, capsys):
    from gem3d_bench.cli import main

    _, _, root = imported
    code = main(["import-released", "--kind", "skeleton_predictor", "--pth", str(root / "skeleton_predictor.pth"),
                 "--out", str(tmp_path / "run"), "--config", "tiny", "--json"])
    out = capsys.readouterr().out
    assert code == 0 and json.loads(out)["sha256"] == ck.sha256_file(root / "skeleton_predictor.pth")
    code = main(["import-released", "--kind", "vae", "--pth", str(root / "latent.pth"), "--out", str(tmp_path / "v")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err[-1].startswith("error: --kind must be one of autoencoder, skeleton"), err


# ---------------------------------------------------------------------------------------- skeleton predictor
def test_skeleton_predictor_paper_size_and_released_key_list():
    model = build("skeleton_predictor", "paper", device="meta")
    n = sum(p.numel() for p in model.parameters())
    assert abs(n - 9.48e6) / 9.48e6 < 0.01, n
    path = REFERENCE / "released_skeleton_predictor_keys.txt"
    if not path.is_file():
        pytest.skip(f"released key list not found at {path}")
    keys = [line.split()[0] for line in path.read_text().splitlines() if line.strip()]
    assert ["skel_model." + k for k in model.state_dict()] == keys


def test_skeleton_predictor_loads_released_prefix_and_predicts_the_median(tmp_path):
    sd = _write_released("skeleton_predictor", tmp_path / "p.pth", seed=3)
    model = load_released(tmp_path / "p.pth", "skeleton_predictor", "tiny")
    surface = torch.rand(2, 40, 3) - 0.5
    disp = model(surface)
    assert disp.shape == (2, 40, 4, 3) and float(disp.detach().abs().max()) < 1.0
    pred = model.predict(surface)
    cand = surface[:, :, None, :] + disp
    # torch's lower median of 4 candidates: the 2nd smallest per coordinate
    assert torch.allclose(pred, cand.sort(dim=2).values[:, :, 1, :])
    assert model.predict(surface, "none").shape == (2, 160, 3)
    assert all(torch.equal(model.state_dict()[n], t) for n, t in sd.items())
    with pytest.raises(ValueError, match=r"surface must be a \(B, K, 3\) float tensor, got shape \(40, 3\)"):
        model(surface[0])


def test_chamfer_density_loss_hand_case_and_naive_reference():
    cd, dens = chamfer_density_loss(torch.tensor([[[0.0, 0, 0]]]), torch.tensor([[[1.0, 0, 0]]]), k=16)
    assert float(cd) == pytest.approx(2.0) and float(dens) == pytest.approx(0.2)  # |0 − 1| · 0.2
    g = torch.Generator().manual_seed(0)
    pred, target = torch.rand(2, 30, 3, generator=g), torch.rand(2, 25, 3, generator=g)
    cd, dens = chamfer_density_loss(pred, target, k=5)
    for b in range(2):
        rc, rd = chamfer_density_loss_naive(pred[b].numpy(), target[b].numpy(), k=5)
        # float32 cdist (as released): ~1e-6 of rounding against the float64 reference
        assert float(cd[b]) == pytest.approx(rc, abs=5e-6) and float(dens[b]) == pytest.approx(rd, abs=5e-6)
    with pytest.raises(ValueError, match=r"target must be a \(B, N, 3\) float tensor, got shape \(25, 3\)"):
        chamfer_density_loss(pred, target[0])


def test_skeleton_predictor_task_trains_down(model_dataset):
    from gem3d_bench.model.data import ShapeDataset
    from gem3d_bench.model.predictor_task import SkeletonPredictorData, SkeletonPredictorTask

    data = SkeletonPredictorData(num_medial=128, num_surface=128)
    ds = ShapeDataset(model_dataset, data)
    batch = torch.utils.data.default_collate([ds[i] for i in range(2)])
    torch.manual_seed(0)
    model = build("skeleton_predictor", "tiny")
    task = SkeletonPredictorTask(data, device="cpu")
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for step in range(25):
        loss, metrics, name = task.loss(model, batch, step, torch.Generator().manual_seed(step))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert name == "main" and set(metrics) == {"chamfer", "density"}
    assert losses[-1] < 0.8 * losses[0], losses


# --------------------------------------------------------------------------------- reconstruct --skeleton
def test_reconstruct_predicted_and_stored_skeletons_are_recorded(imported, model_dataset, tmp_path):
    from gem3d_bench.model.generate import reconstruct

    runs, _, _ = imported
    s = reconstruct(runs["autoencoder"], model_dataset, tmp_path / "pred", skeleton_run=runs["skeleton_predictor"],
                    resolution=16, limit=1, bound_dirs=20, device="cpu", progress=False)
    on_disk = json.loads((tmp_path / "pred" / "reconstruct.json").read_text())
    assert s["skeleton"] == on_disk["skeleton"] == "predicted"
    assert on_disk["skeleton_run"] == str(runs["skeleton_predictor"].resolve())
    s = reconstruct(runs["autoencoder"], model_dataset, tmp_path / "stored", resolution=16, limit=1, bound_dirs=20,
                    device="cpu", progress=False, meshing="released")
    assert s["skeleton"] == "stored" and s["skeleton_run"] is None and s["meshing"] == "released"
    with pytest.raises(UserError, match="--skeleton predicted needs --skeleton-run"):
        reconstruct(runs["autoencoder"], model_dataset, tmp_path / "x", skeleton="predicted", device="cpu")
    with pytest.raises(UserError, match="--skeleton must be one of predicted, stored, got 'oracle'"):
        reconstruct(runs["autoencoder"], model_dataset, tmp_path / "x", skeleton="oracle", device="cpu")
    # a resumed folder of another skeleton rule is refused (its kept meshes were made otherwise)
    with pytest.raises(UserError, match="made with --skeleton predicted --meshing default"):
        reconstruct(runs["autoencoder"], model_dataset, tmp_path / "pred", skeleton="stored", resolution=16,
                    limit=1, device="cpu", progress=False)


def test_predicted_skeleton_fps_subset():
    from gem3d_bench.model.generate import predicted_skeleton

    torch.manual_seed(0)
    model = build("skeleton_predictor", "tiny").eval()
    surface = torch.rand(50, 3) - 0.5
    full = predicted_skeleton(model, surface)
    sub = predicted_skeleton(model, surface, 10)
    assert full.shape == (50, 3) and sub.shape == (10, 3)
    assert torch.equal(sub[0], full[0])  # FPS starts at point 0
    assert all(bool((full == p).all(1).any()) for p in sub)


# ------------------------------------------------------------------------------- sample: progress, clipping
def test_clip_to_frame_counts_points_outside():
    from gem3d_bench.model.generate import clip_to_frame

    pts = torch.tensor([[[0.1, 0.2, 0.3], [0.6, 0.0, 0.0], [-0.7, 0.55, 0.0]], [[0.5, -0.5, 0.0]] * 3])
    out, counts = clip_to_frame(pts, 0.5)
    assert counts == [2, 0]
    assert torch.equal(out[0, 1], torch.tensor([0.5, 0.0, 0.0])) and torch.equal(out[0, 2], torch.tensor([-0.5, 0.5, 0]))
    assert torch.equal(out[1], pts[1])


def test_sample_shows_progress_per_skeleton_and_mesh_and_reports_clipping(imported, tmp_path, capsys):
    from gem3d_bench.model.generate import sample

    runs, _, _ = imported
    s = sample(runs["skeleton"], runs["latent"], "chair", 2, tmp_path / "gen", num_points=64, skeleton_steps=2,
               latent_steps=2, resolution=16, bound_dirs=20, device="cpu", progress=True)
    err = capsys.readouterr().err
    assert "[skeletons] 2/2 done" in err and "[meshes] 2/2 done" in err
    skel = np.load(Path(s["folder"]) / "03001627_gen_skel_seed_0.npy")
    assert float(np.abs(skel).max()) <= 0.5
    assert s["skeleton_points_clipped"] == sum(s["skeleton_points_clipped_by_seed"].values())
    if s["skeleton_points_clipped"]:
        assert "clipped" in err
    s2 = sample(runs["skeleton"], runs["latent"], "chair", 2, tmp_path / "gen2", num_points=64, skeleton_steps=2,
                latent_steps=2, resolution=16, bound_dirs=20, device="cpu", progress=False, clip_skeleton=False)
    raw = np.load(Path(s2["folder"]) / "03001627_gen_skel_seed_0.npy")
    assert int((np.abs(raw) > 0.5).any(1).sum()) == s["skeleton_points_clipped_by_seed"].get("0", 0)
