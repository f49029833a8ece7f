"""Training targets and losses as released (issue 20, part 1): each rule on a hand-made case.

Patch clamps and the released pair rule (pipelines/stages/rayclamp.py, raypairs.py) against naive
references; the patch targets, on-surface mask and sampling weights, pair draws, L1 over pair rays, fresh
encoder input (model/targets.py, data.py, tasks.py); stochastic depth (model/autoencoder.py); warm-up from
zero and the pair-cap warning (model/training.py); the latent data defaults.
"""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import trimesh

from gem3d_bench.common.errors import ConfigError
from gem3d_bench.errors import UserError
from gem3d_bench.geometry.raycast import make_raycaster
from gem3d_bench.geometry.sampling import sample_surface
from gem3d_bench.model import build
from gem3d_bench.model import data as D
from gem3d_bench.model import targets as T
from gem3d_bench.model.autoencoder import DecoderTransformer, drop_path
from gem3d_bench.model.runconfig import TrainConfig, resolve_run_config
from gem3d_bench.model.tasks import AutoencoderData, AutoencoderTask, LatentData
from gem3d_bench.model.training import lr_at
from gem3d_bench.pipelines.stage import ShapeContext, ShapeSource
from gem3d_bench.pipelines.stages import rayclamp as RC
from gem3d_bench.pipelines.stages import raypairs as RP
from gem3d_bench.store.manifest import encode_array
from gem3d_bench.store.schema import BASE_COLUMNS, Column, arrow_schema
from test_model_data import ARRAY_COLUMNS, DIRS, N_STORED, make_row, sphere_distance

torch.set_num_threads(1)
CENTRES = np.array([[-0.25, 0.0, 0.0], [0.25, 0.0, 0.0]])


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(4, radius=0.3)


@pytest.fixture(scope="module")
def two_spheres():
    return trimesh.util.concatenate([trimesh.creation.icosphere(4, radius=0.2).apply_translation(c) for c in CENTRES])


# ---- patch clamps (the raypairs stage) -------------------------------------------------------------------
def test_grouped_quantile_hand_made():
    owner = np.array([0, 0, 0, 1, 0, 3, 3])
    values = np.array([0.1, 0.3, 0.2, np.inf, 0.4, 0.5, 0.7])
    got = RC.grouped_quantile(owner, values, 4, 0.5)
    # group 0: [.1 .2 .3 .4] -> position 1.5 -> 0.25; group 1 only a miss -> NaN; group 2 empty -> NaN;
    # group 3: [.5 .7] -> 0.6
    np.testing.assert_allclose(got[[0, 3]], [0.25, 0.6], rtol=1e-12)
    assert np.isnan(got[1]) and np.isnan(got[2])
    np.testing.assert_allclose(RC.grouped_quantile(owner, values, 4, 0.99)[0], 0.397, rtol=1e-12)  # .3 + .97·.1
    with pytest.raises(ValueError, match="quantile must be in"):
        RC.grouped_quantile(owner, values, 4, 1.5)


def test_patch_clamps_match_the_naive_reference(sphere):
    rng = np.random.default_rng(0)
    rc = make_raycaster(sphere)
    med = rng.uniform(-0.12, 0.12, (30, 3))
    x = sample_surface(sphere, 400, rng)[0]
    fast = RC.patch_clamps(x, med, rc, k=8, quantile=0.99)
    ref = RC.patch_clamps_reference(x, med, rc, k=8, quantile=0.99)
    np.testing.assert_array_equal(np.isnan(fast), np.isnan(ref))
    np.testing.assert_allclose(fast[~np.isnan(fast)], ref[~np.isnan(ref)], rtol=1e-12)
    # on a sphere about the origin the ray towards a surface sample ends at the sample: the clamp is the
    # 0.99-quantile of the distances to the patch's samples, at most the farthest one
    assert (fast[~np.isnan(fast)] <= 0.3 + 0.12 * np.sqrt(3) + 1e-6).all()


def test_points_in_no_patch_get_no_clamp(sphere):
    rc = make_raycaster(sphere)
    # 6 points near the surface on the axes and one at the centre: with k = 1 every sample's nearest point is
    # an outer one, so the centre point has no patch
    med = np.concatenate([np.eye(3) * 0.2, -np.eye(3) * 0.2, [[0.0, 0.0, 0.0]]])
    x = sample_surface(sphere, 2000, np.random.default_rng(1))[0]
    got = RC.patch_clamps(x, med, rc, k=1)
    assert np.isnan(got[6]) and np.isfinite(got[:6]).all()
    assert np.isfinite(RC.patch_clamps(x, med, rc, k=8)).all()  # 8 > 7 points: every one is in every patch
    with pytest.raises(ValueError, match=r"samples must be \(S, 3\) and medial \(n >= 1, 3\), got \(2000, 3\) "
                                         r"and \(0, 3\)"):
        RC.patch_clamps(x, np.zeros((0, 3)), rc)


# ---- the released pair rule ---------------------------------------------------------------------------
def naive_agreeing_pairs(x, med, rc, tol):
    out = []
    for i, xi in enumerate(x):
        two = np.argsort(((med - xi) ** 2).sum(1), kind="stable")[:2]
        ends = []
        for j in two:
            t, hit = rc.first_hit(med[j][None], (xi - med[j])[None])
            ends.append(med[j] + t[0] * (xi - med[j]) / np.linalg.norm(xi - med[j]) if hit[0] else None)
        if ends[0] is not None and ends[1] is not None and np.linalg.norm(ends[0] - ends[1]) < tol:
            out.append((i, two[0], two[1], (ends[0] + ends[1]) / 2))
    return out


def test_agreeing_pairs_match_the_naive_reference(two_spheres):
    rng = np.random.default_rng(2)
    rc = make_raycaster(two_spheres)
    # points in both spheres, two of them near the inner sides (x = ∓0.08): samples there have one point of
    # each sphere among their 2 nearest, whose rays disagree (the other one leaves its own sphere first)
    med = np.concatenate([c + rng.uniform(-0.1, 0.1, (5, 3)) for c in CENTRES] + [[[-0.08, 0, 0], [0.08, 0, 0]]])
    x = sample_surface(two_spheres, 500, rng)[0]
    pairs, hits, sample = RP.agreeing_pairs(x, med, rc, 1e-7)
    ref = naive_agreeing_pairs(x, med, rc, 1e-7)
    assert 0 < len(ref) < len(x)
    assert sample.tolist() == [r[0] for r in ref]
    assert pairs.tolist() == [[r[1], r[2]] for r in ref]
    np.testing.assert_allclose(hits, np.array([r[3] for r in ref]), atol=1e-12)
    np.testing.assert_allclose(hits, x[sample], atol=1e-6)  # the two hits are the sample itself
    # a looser tolerance admits more (never fewer) pairs; a single medial point gives none
    assert len(RP.agreeing_pairs(x, med, rc, 1e-3)[0]) >= len(pairs)
    assert len(RP.agreeing_pairs(x, med[:1], rc, 1e-7)[0]) == 0


def stage_context(mesh, medial, num_full, dense=None):
    ctx = ShapeContext(source=ShapeSource("t/two", "procedural", "x"), seed=0, mesh=mesh)
    ctx.data["medial_points"] = medial
    ctx.row["medial_num_full"] = num_full
    if dense is not None:
        ctx.data["dense_sample"] = (dense, np.zeros_like(dense))
    return ctx


def test_stage_released_defaults_pairs_and_clamps(two_spheres):
    cfg = RP.RaypairsConfig()
    assert (cfg.rule, cfg.num_samples, cfg.num_pairs, cfg.agree_tolerance) == ("released", 100_000, 40_000, 1e-7)
    old = RP.RaypairsConfig(rule="visible")
    assert (old.num_samples, old.num_pairs, old.tolerance) == (2048, 16384, 1 / 256)
    with pytest.raises(ValueError, match=r"rule must be one of \['released', 'visible'\], got 'nearest'"):
        RP.RaypairsConfig(rule="nearest")
    with pytest.raises(ValueError, match="clamp_quantile must be in"):
        RP.RaypairsConfig(clamp_quantile=0.0)
    rng = np.random.default_rng(3)
    med = np.concatenate([c + rng.uniform(-0.08, 0.08, (4, 3)) for c in CENTRES])
    med = np.concatenate([med, med[:3]])  # 8 distinct + 3 padded repeats
    dense = sample_surface(two_spheres, 3000, rng)[0]
    ctx = stage_context(two_spheres, med, 8, dense)
    cfg = RP.RaypairsConfig(num_samples=1000, num_pairs=5000, clamp_samples=3000, coverage_samples=3000)
    RP.run(ctx, cfg)
    for col in RP.columns(cfg):
        if col.shape is not None:
            col.check(ctx.row[col.name])
    count = ctx.row["ray_pair_count"]
    pm, px = ctx.row["ray_pair_medial"], ctx.row["ray_pair_points"].astype(np.float64)
    assert 0 < count <= 1000 and pm[:count].max() < 8
    side = (px[:count, 0] > 0).astype(int)
    assert (np.abs(np.linalg.norm(px[:count] - CENTRES[side], axis=1) - 0.2) < 2e-3).all()  # on the mesh
    clamp = ctx.row["ray_clamp"]
    assert clamp.shape == (11,) and clamp.dtype == np.float32 and np.isnan(clamp[8:]).all()
    want = RC.patch_clamps(dense, med[:8], make_raycaster(two_spheres), k=8, quantile=0.99)
    np.testing.assert_allclose(clamp[:8], want, rtol=1e-6)
    names = [c.name for c in RP.columns(RP.RaypairsConfig(clamps=False))]
    assert "ray_clamp" not in names and "ray_clamp" in [c.name for c in RP.columns(cfg)]


# ---- patch targets, on-surface mask -------------------------------------------------------------------
def test_patch_ray_targets_hand_made():
    inf = np.inf
    dist = np.array([[0.1, 0.2, 0.300004, 0.30003, inf],
                     [0.05, 0.9, 0.00001, 0.5, 0.2]], np.float32)
    hit = np.isfinite(dist)
    target, surf = T.patch_ray_targets(dist, hit, np.array([0.3, 0.4]))
    eps = T.TARGET_EPS
    # min(hit, clamp), a miss becomes the clamp, 0.00001 is clipped up to eps
    want = [[0.1, 0.2, 0.3, 0.3, 0.3], [0.05, 0.4, eps, 0.4, 0.2]]
    np.testing.assert_allclose(target, want, rtol=1e-6)
    # on the surface: hits within 1e-5 of the clamp (0.300004) yes, 3e-5 beyond no, misses and clipped no
    assert surf.tolist() == [[True, True, True, False, False], [True, False, False, False, True]]
    # the own rule (the rule before) marks only hits at or below the clamp
    t_own, s_own = T.apply_clamp(dist, hit, np.array([[0.3], [0.4]]))
    assert s_own[0].tolist() == [True, True, False, False, False]
    np.testing.assert_array_equal(t_own, target)
    with pytest.raises(ValueError, match=r"leave them out"):
        T.patch_ray_targets(dist, hit, np.array([0.3, np.nan]))
    with pytest.raises(ValueError, match=r"clamp must be \(2,\) for distances \(2, 5\), got shape \(3,\)"):
        T.patch_ray_targets(dist, hit, np.ones(3))
    with pytest.raises(UserError, match="half extent 1.0"):
        T.patch_ray_targets(dist, hit, np.array([0.3, 0.4]), frame_half_extent=1.0)


def test_sample_rays_weights_one_class():
    rng = np.random.default_rng(4)
    mask = np.zeros((10, 100), bool)
    mask[:, :20] = True  # 200 weight-1 rays, 800 at 0.1: expected weight-1 share 200 / (200 + 80)
    flat = T.sample_rays(mask, 50_000, rng)
    share = mask.reshape(-1)[flat].mean()
    expect = 200 / (200 + 0.1 * 800)
    assert abs(share - expect) < 5 * np.sqrt(expect * (1 - expect) / 50_000)


# ---- items of a dataset with stored clamps ------------------------------------------------------------
CLAMP = Column("ray_clamp", "float32", (-1,))


def write_clamped(path, rows):
    cols = BASE_COLUMNS + ARRAY_COLUMNS + [CLAMP]
    schema = arrow_schema(cols)
    (path / "shapes").mkdir(parents=True)
    t = pa.Table.from_arrays([c.encode([r.get(c.name) for r in rows]) for c in cols], schema=schema)
    pq.write_table(t, path / "shapes" / "part-00000-of-00001.parquet", row_group_size=2)
    manifest = {"config": {"dataset": {"kind": "folder"}, "stages": {"normalize": {"frame": "unit_cube"}}},
                "columns": [{"name": c.name, "dtype": c.dtype, "shape": list(c.shape) if c.shape else None}
                            for c in cols],
                "dataset_arrays": {"ray_directions": encode_array(DIRS)}, "num_shards": 1, "status": "complete"}
    (path / "manifest.json").write_text(json.dumps(manifest))
    return path


@pytest.fixture(scope="module")
def clamped(tmp_path_factory):
    """One shape (the sphere of test_model_data, 60 distinct medial points) whose clamps are 0.3, except
    points 0..9 that are in no patch (NaN); 8 of 32 directions miss."""
    rng = np.random.default_rng(8)
    row = make_row(rng, "a/x", "a", "train", 60, miss_dirs=range(8), pair_count=3)
    clamp = np.full(N_STORED, 0.3, np.float32)
    clamp[:10] = np.nan
    clamp[60:] = np.nan
    row["ray_clamp"] = clamp
    row["ray_pair_medial"][:] = [[10, 11], [12, 13], [14, 15]] * (len(row["ray_pair_medial"]) // 3) + \
        [[10, 11]] * (len(row["ray_pair_medial"]) % 3)
    return write_clamped(tmp_path_factory.mktemp("clamped") / "ds", [row])


def test_patch_items_use_stored_clamps_and_skip_points_without_one(clamped):
    ds = D.ShapeDataset(clamped, "autoencoder", num_medial=48, num_surface=100, num_rays=20_000, num_pairs=0)
    it = ds[0]
    stored = ds.ds.shapes(columns=["medial_points"]).medial_points[0]
    med = it["medial"].numpy()
    chosen = np.abs(med[:, None, :] - stored[None, :60]).sum(-1).argmin(1)
    assert it["medial_valid"].all() and chosen.min() >= 10  # 50 usable points, 48 drawn, none of 0..9
    r = it["ray_index"].numpy()
    dirs = it["ray_dirs"].numpy().astype(np.float64)
    exact = sphere_distance(med[r].astype(np.float64), dirs)
    hit, tgt, surf = it["ray_hit"].numpy(), it["ray_target"].numpy(), it["ray_surface"].numpy()
    np.testing.assert_allclose(tgt[~hit], 0.3, rtol=1e-6)  # misses become the clamp
    np.testing.assert_allclose(tgt[hit], np.minimum(exact[hit], 0.3), atol=5e-4)  # float16 storage
    assert not surf[~hit].any()
    np.testing.assert_allclose(tgt[surf], exact[surf], atol=5e-4)  # on-surface rays keep their hit length
    np.testing.assert_allclose(tgt[hit & ~surf], 0.3, rtol=1e-6)  # clamped hits end at the clamp
    # released weights: 1 for on-surface rays only, 0.1 for clamped hits and misses
    d16 = ds.ds.shapes(columns=["ray_distances"]).ray_distances[0][10:60].astype(np.float32)
    h_all = np.isfinite(d16)
    on = (h_all & (d16 <= 0.3 + 1e-5)).sum()
    expect = on / (on + 0.1 * (d16.size - on))  # 48 of the 50 rows drawn: close to the whole-row share
    assert abs(surf.mean() - expect) < 0.02
    # the rule before on the same data: weight 1 for every hit
    old = D.ShapeDataset(clamped, "autoencoder", num_medial=48, num_surface=100, num_rays=20_000, num_pairs=0,
                         ray_weights="hits")[0]
    assert abs(old["ray_hit"].numpy().mean() - 24 / (24 + 0.8)) < 0.02


def test_pair_draws_and_l1_over_pair_rays(clamped):
    base = dict(num_medial=50, num_surface=100, num_rays=200, num_pairs=10)
    it = D.ShapeDataset(clamped, "autoencoder", **base)[0]  # all 50 usable points: the 3 stored pairs usable
    assert it["pair_valid"].all()  # 10 draws with replacement from 3 pairs: all valid, repeats
    pr = it["pair_rays"].numpy()
    ends = (it["medial"][it["ray_index"]] + it["ray_target"][:, None] * it["ray_dirs"]).numpy()
    assert len(np.unique(ends[pr[:, 0]].round(5), axis=0)) <= 3
    assert it["ray_l1"].all()  # released: the L1 term covers the pair rays too
    old = D.ShapeDataset(clamped, "autoencoder", **base, pair_draw="distinct", l1_pairs=False)[0]
    assert old["pair_valid"].sum() == 3 and old["ray_l1"][:200].all() and not old["ray_l1"][200:].any()
    mixed = D.ShapeDataset(clamped, "autoencoder", **base, pair_draw="distinct")[0]
    np.testing.assert_array_equal(mixed["ray_l1"][200:].numpy(), np.repeat(mixed["pair_valid"].numpy(), 2))


def test_fresh_encoder_input_draws_dense_points_with_replacement(clamped):
    base = dict(num_medial=48, num_rays=100, num_pairs=0)
    ds = D.ShapeDataset(clamped, "autoencoder", num_surface=600, **base)  # 600 draws from 512 dense points
    dense = ds.ds.shapes(columns=["dense_points"]).dense_points[0].astype(np.float32)
    a = ds[0]["surface"].numpy()
    idx = np.abs(a[:, None, :] - dense[None]).sum(-1).argmin(1)
    np.testing.assert_array_equal(a, dense[idx])
    assert len(np.unique(idx)) < 600  # with replacement
    ds.set_epoch(1)
    assert not np.array_equal(ds[0]["surface"].numpy(), a)  # fresh every epoch (every step)
    stored = D.ShapeDataset(clamped, "autoencoder", num_surface=128, encoder_input="stored", **base)
    surf = stored.ds.shapes(columns=["surface_points"]).surface_points[0]
    np.testing.assert_array_equal(stored[0]["surface"].numpy(), surf)
    assert "dense_points" in ds.columns and "dense_points" not in stored.columns
    with pytest.raises(UserError, match=r"num_surface=600 but surface_points has 128 points"):
        D.ShapeDataset(clamped, "autoencoder", num_surface=600, encoder_input="stored", **base)
    with pytest.raises(UserError, match=r"encoder_input must be one of \['fresh', 'stored'\], got 'x'"):
        D.ShapeDataset(clamped, "autoencoder", num_surface=100, encoder_input="x", **base)


def test_missing_clamp_column_names_the_stage_and_the_option(tmp_path):
    rng = np.random.default_rng(9)
    from test_model_data import write_dataset

    path = write_dataset(tmp_path / "ds", [make_row(rng, "a/x", "a", "train", 60)])
    with pytest.raises(UserError, match=r"lacks column\(s\) \['ray_clamp'\].*stage\(s\) \['raypairs'\].*"
                                        r"data.ray_clamp=own"):
        D.ShapeDataset(path, "autoencoder", num_medial=48, num_surface=100, num_rays=100, num_pairs=0)
    it = D.ShapeDataset(path, "autoencoder", num_medial=48, num_surface=100, num_rays=100, num_pairs=0,
                        ray_clamp="own")[0]
    assert it["ray_target"].shape == (100,)


# ---- the loss ---------------------------------------------------------------------------------------
def test_l1_term_covers_pair_rays_hand_made():
    task = AutoencoderTask(AutoencoderData(), device="cpu")
    r = torch.tensor([[0.5, 0.5, 0.2, 0.3]])
    b = {"ray_target": torch.tensor([[0.4, 0.5, 0.2, 0.2]]), "ray_l1": torch.tensor([[True, True, True, True]]),
         "medial": torch.zeros(1, 2, 3), "ray_index": torch.tensor([[0, 0, 0, 1]]),
         "ray_dirs": torch.tensor([[[1.0, 0, 0]] * 4]), "pair_rays": torch.tensor([[[2, 3]]])}
    loss, m = task.loss_from_radii(r, b)
    # L1 over 2 sampled + 2 pair rays: (0.1 + 0 + 0 + 0.1) / 4 = 0.05; pair: min(200 · 0.1², 0.005) = 0.005
    assert m["ray_l1"] == pytest.approx(0.05, rel=1e-6) and m["ray_pair"] == pytest.approx(0.005, rel=1e-6)
    assert float(loss) == pytest.approx(0.055, rel=1e-6)
    b["ray_l1"] = torch.tensor([[True, True, False, False]])  # l1_pairs=false: the sampled rays only
    assert task.loss_from_radii(r, b)[1]["ray_l1"] == pytest.approx(0.05, rel=1e-6)


def test_pair_cap_watch_warns_after_a_run_of_capped_steps():
    task = AutoencoderTask(AutoencoderData(pair_cap_warn_steps=3), device="cpu")
    seq = [0.005, 0.005, 0.004, 0.005, 0.005, 0.005, 0.005]
    out = [task.watch(i + 1, {"ray_pair": v}) for i, v in enumerate(seq)]
    assert [o is not None for o in out] == [False, False, False, False, False, True, False]
    assert "at its cap data.pair_cap=0.005 for 3 steps in a row (up to step 6)" in out[5]
    never = AutoencoderTask(AutoencoderData(pair_cap_warn_steps=0), device="cpu")
    assert all(never.watch(i, {"ray_pair": 0.005}) is None for i in range(5))
    with pytest.raises(ValueError, match="pair_cap_warn_steps must be >= 0, got -1"):
        AutoencoderData(pair_cap_warn_steps=-1)


def test_collapse_watch_warns_when_the_median_radius_stays_below_the_smallest_target():
    task = AutoencoderTask(AutoencoderData(collapse_warn_steps=2), device="cpu")
    seq = [0.03, 5e-5, 2e-3, 5e-5, 6e-8, 1e-9, 1e-9]  # one low step, recovery, then a run of low steps
    out = [task.watch(i + 1, {"radius_median": v}) for i, v in enumerate(seq)]
    assert [o is not None for o in out] == [False, False, False, False, True, False, False]
    assert "median has been below 0.0001 (the smallest target) for 2 steps in a row (up to step 5" in out[4]
    assert "lower train.lr" in out[4]
    both = AutoencoderTask(AutoencoderData(collapse_warn_steps=1, pair_cap_warn_steps=1), device="cpu")
    msg = both.watch(1, {"radius_median": 0.0, "ray_pair": 0.005})
    assert "at its cap" in msg and "; the predicted radii have collapsed" in msg
    never = AutoencoderTask(AutoencoderData(collapse_warn_steps=0), device="cpu")
    assert all(never.watch(i, {"radius_median": 0.0}) is None for i in range(5))
    with pytest.raises(ValueError, match="collapse_warn_steps must be >= 0, got -2"):
        AutoencoderData(collapse_warn_steps=-2)


def test_loss_reports_the_median_radius_over_the_l1_rays():
    task = AutoencoderTask(AutoencoderData(num_pairs=0), device="cpu")
    r = torch.tensor([[0.1, 0.2, 0.9, 0.7]])
    b = {"ray_target": torch.full((1, 4), 0.1), "ray_l1": torch.tensor([[True, True, True, False]])}
    assert task.loss_from_radii(r, b)[1]["radius_median"] == pytest.approx(0.2)  # 0.7 is not an L1 ray
    b["ray_l1"] = torch.zeros(1, 4, dtype=torch.bool)  # no L1 ray: the median of all
    assert task.loss_from_radii(r, b)[1]["radius_median"] == pytest.approx(0.2)  # torch: the lower middle


@pytest.mark.slow  # builds the shared model dataset (about a minute on 2 cores) when run alone
def test_pair_cap_warning_reaches_the_training_log(model_dataset, tmp_path):
    from gem3d_bench.model.training import train

    lines = []
    out = tmp_path / "run"
    train("autoencoder", model_dataset, out, config="tiny", device="cpu", progress=False, log=lines.append,
          overrides=["train.steps=4", "train.log_every=100", "data.pair_cap=1e-12", "data.pair_cap_warn_steps=2",
                     "data.num_rays=64", "data.num_pairs=16"])
    recs = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    warned = [r for r in recs if "warning" in r]
    assert [r["step"] for r in warned] == [2] and "at its cap" in warned[0]["warning"]
    assert any(x.startswith("warning at step 2: the ray-pair term") for x in lines)


# ---- stochastic depth, warm-up ------------------------------------------------------------------------
def test_drop_path_hand_made():
    x = torch.ones(6, 2, 3)
    g = torch.Generator().manual_seed(0)
    u = torch.rand(6, 1, 1, generator=torch.Generator().manual_seed(0))
    got = drop_path(x, 0.5, g)
    torch.testing.assert_close(got, x * (u < 0.5).float() * 2.0)
    assert drop_path(x, 0.0, g) is x


def test_decoder_stochastic_depth_rates_and_modes():
    t = DecoderTransformer(8, 6, 2, 2, drop_path=0.1)
    np.testing.assert_allclose(t.rates, [0.0, 0.02, 0.04, 0.06, 0.08, 0.1], atol=1e-7)
    x = torch.randn(5, 4, 8)
    t.eval()
    plain = t.norm(t.blocks[5](t.blocks[4](t.blocks[3](t.blocks[2](t.blocks[1](t.blocks[0](x)))))))
    torch.testing.assert_close(t(x, torch.Generator().manual_seed(1)), plain)
    t.train()
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    a, b = t(x, g1), t(x, g2)
    torch.testing.assert_close(a, b)  # the generator decides
    # a naive re-implementation with the same draws
    g = torch.Generator().manual_seed(1)
    y = x
    for blk, rate in zip(t.blocks, t.rates):
        if rate == 0:
            y = blk(y)
            continue
        for branch, norm in ((blk.attn, blk.norm1), (blk.mlp, blk.norm2)):
            keep = (torch.rand(5, 1, 1, generator=g) < 1 - rate).float()
            y = y + branch(norm(y)) * keep / (1 - rate)
    torch.testing.assert_close(a, t.norm(y))
    off = DecoderTransformer(8, 6, 2, 2, drop_path=0.0)
    off.load_state_dict(t.state_dict())
    off.train()
    torch.testing.assert_close(off(x), plain)
    assert build("autoencoder", "paper", device="meta").config.drop_path == 0.1


def test_drop_path_config_refusal():
    with pytest.raises(UserError, match=r"drop_path must be a number in \[0, 1\), got 1.5"):
        build("autoencoder", {"drop_path": 1.5}, device="meta")


def test_warmup_from_zero():
    tr = TrainConfig(steps=100, warmup_steps=10)
    assert lr_at(0, tr, 1.0, 10) == 0.0 and lr_at(5, tr, 1.0, 10) == 0.5 and lr_at(10, tr, 1.0, 10) == 1.0
    before = TrainConfig(steps=100, warmup_steps=10, warmup_from_zero=False)
    assert lr_at(0, before, 1.0, 10) == pytest.approx(0.1) and lr_at(9, before, 1.0, 10) == 1.0


# ---- defaults and config plumbing ------------------------------------------------------------------------
def test_paper_defaults_are_the_released_rules():
    spec = resolve_run_config("autoencoder", "paper")
    d = spec.data
    assert (d.ray_clamp, d.ray_weights, d.pair_draw, d.l1_pairs, d.encoder_input) == \
        ("patch", "released", "replacement", True, "fresh")
    assert (d.num_medial, d.num_surface, d.num_rays, d.num_pairs) == (512, 2048, 10_000, 1000)
    assert spec.train.warmup_from_zero and spec.network.drop_path == 0.1
    lat = LatentData()
    assert (lat.num_medial, lat.num_surface, lat.surface_source) == (512, 4096, "dense")
    assert D.DEFAULTS["latent"] == {"num_medial": 512, "num_surface": 4096, "surface_source": "dense"}
    old = resolve_run_config("autoencoder", "paper", ["data.ray_clamp=own", "data.ray_weights=hits",
                                                      "data.pair_draw=distinct", "data.l1_pairs=false",
                                                      "data.encoder_input=stored", "network.drop_path=0",
                                                      "train.warmup_from_zero=false"])
    assert old.data.ray_clamp == "own" and not old.data.l1_pairs and old.network.drop_path == 0.0
    with pytest.raises(ConfigError, match=r"ray_clamp must be one of \['patch', 'own'\], got 'nearest'"):
        resolve_run_config("autoencoder", "paper", ["data.ray_clamp=nearest"])
