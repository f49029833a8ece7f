"""model.data: the `own` ray-target rule (the rule before the released one), ShapeDataset items per task, row-group reading, the sampler.

The autoencoder items here use the rules before the released ones (``OLD``: own clamps, weight 1 for every
hit, distinct pairs, no L1 on pair rays, the stored surface points); the released rules are tested in
tests/test_model_targets_released.py. Most tests use small hand-written datasets (a sphere's exact ray distances, chosen medial_num_full, a few
shards and row groups) so that every expected value is known.
"""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from gem3d_bench.datasets.synsets import SYNSETS
from gem3d_bench.errors import UserError
from gem3d_bench.model import data as D
from gem3d_bench.store.manifest import encode_array
from gem3d_bench.store.schema import BASE_COLUMNS, Column, arrow_schema

torch.set_num_threads(1)

N_STORED, N_DIRS, N_SURF, N_DENSE, N_PAIRS = 64, 32, 128, 512, 40
RADIUS = 0.4  # the synthetic shapes are this sphere about the origin


def sphere_distance(s, d, r=RADIUS):
    """Exact first-hit distance from inside points s (N, 3) along unit d (N, 3) (or (N, D, 3))."""
    sd = np.einsum("...k,...k->...", s, d)
    return -sd + np.sqrt(sd**2 - np.einsum("...k,...k->...", s, s) + r * r)


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def make_row(rng, shape_id, category, split, num_full, *, miss_dirs=(), synset=None, pair_count=N_PAIRS):
    n_valid = min(num_full, N_STORED)
    med = rng.uniform(-1, 1, (N_STORED, 3)) * 0.1
    # padded rows get marker coordinates far outside the shape: sampling one would show
    med[n_valid:] = 9.0 + np.arange(N_STORED - n_valid)[:, None]
    dirs = DIRS.astype(np.float64)
    inside = np.where(np.arange(N_STORED)[:, None] < n_valid, med, 0.0)  # markers get the centre's distances
    dist = sphere_distance(inside[:, None, :], np.broadcast_to(dirs, (N_STORED, N_DIRS, 3)))
    hit = np.ones((N_STORED, N_DIRS), bool)
    hit[:, list(miss_dirs)] = False
    dist = np.where(hit, dist, np.inf)
    surf = unit(rng.normal(size=(N_SURF, 3))) * RADIUS
    dense = unit(rng.normal(size=(N_DENSE, 3))) * RADIUS
    pm = np.zeros((N_PAIRS, 2), np.int32)
    px = np.zeros((N_PAIRS, 3), np.float32)
    for p in range(pair_count):
        i, j = rng.choice(n_valid, 2, replace=False)
        pm[p] = i, j
        px[p] = unit(rng.normal(size=3)) * RADIUS
    if pair_count:
        rep = np.resize(np.arange(pair_count), N_PAIRS)
        pm, px = pm[rep], px[rep]
    return {"shape_id": shape_id, "dataset": "folder", "category": category, "synset": synset, "split": split,
            "source_path": shape_id, "source_sha256": "0", "source_genus": 0, "license": None,
            "surface_points": surf.astype(np.float32), "dense_points": dense.astype(np.float16),
            "medial_points": med.astype(np.float32), "medial_radii": np.full(N_STORED, 0.3, np.float32),
            "medial_num_full": num_full, "ray_distances": dist.astype(np.float16), "ray_hit": hit,
            "ray_pair_medial": pm, "ray_pair_points": px, "ray_pair_count": pair_count,
            "visibility_coverage": 1.0}


ARRAY_COLUMNS = [
    Column("surface_points", "float32", (N_SURF, 3)), Column("dense_points", "float16", (N_DENSE, 3)),
    Column("medial_points", "float32", (N_STORED, 3)), Column("medial_radii", "float32", (N_STORED,)),
    Column("medial_num_full", "int64"), Column("ray_distances", "float16", (N_STORED, N_DIRS)),
    Column("ray_hit", "bits", (N_STORED, N_DIRS)), Column("ray_pair_medial", "int32", (N_PAIRS, 2)),
    Column("ray_pair_points", "float32", (N_PAIRS, 3)), Column("ray_pair_count", "int64"),
    Column("visibility_coverage", "float64"),
]
DIRS = unit(np.random.default_rng(99).normal(size=(N_DIRS, 3))).astype(np.float32)


def write_dataset(path, rows, *, shard_size=5, group_size=2, kind="folder", frame="unit_cube", drop=()):
    """A dataset folder as the runner writes it: manifest + shards of row groups (sorted by shape_id)."""
    cols = [c for c in BASE_COLUMNS + ARRAY_COLUMNS if c.name not in drop]
    schema = arrow_schema(cols)
    rows = sorted(rows, key=lambda r: r["shape_id"])
    shards = [rows[i:i + shard_size] for i in range(0, len(rows), shard_size)]
    (path / "shapes").mkdir(parents=True)
    for s, part in enumerate(shards):
        t = pa.Table.from_arrays([c.encode([r.get(c.name) for r in part]) for c in cols], schema=schema)
        pq.write_table(t, path / "shapes" / f"part-{s:05d}-of-{len(shards):05d}.parquet", row_group_size=group_size)
    manifest = {"config": {"dataset": {"kind": kind}, "stages": {"normalize": {"frame": frame}}},
                "columns": [{"name": c.name, "dtype": c.dtype, "shape": list(c.shape) if c.shape else None}
                            for c in cols],
                "dataset_arrays": {"ray_directions": encode_array(DIRS)}, "num_shards": len(shards),
                "status": "complete"}
    (path / "manifest.json").write_text(json.dumps(manifest))
    return path


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """13 shapes in 3 shards of row groups of 2: varied medial_num_full, misses on directions 0..7."""
    rng = np.random.default_rng(0)
    rows = []
    for i in range(13):
        num_full = [20, 40, 1000][i % 3]  # fewer than num_medial, between, more than stored
        rows.append(make_row(rng, f"{['chair', 'lamp'][i % 2]}/s{i:02d}", ["chair", "lamp"][i % 2],
                             "test" if i % 4 == 0 else "train", num_full, miss_dirs=range(8)))
    return write_dataset(tmp_path_factory.mktemp("synth") / "ds", rows)


OLD = {"ray_clamp": "own", "ray_weights": "hits", "pair_draw": "distinct", "l1_pairs": False,
       "encoder_input": "stored"}
AE = {"num_medial": 48, "num_surface": 100, "num_rays": 3000, "num_pairs": 12, **OLD}


# ---- the ray-target rule --------------------------------------------------------------------------------
def test_own_ray_targets_hand_made():
    inf = np.inf
    dist = np.array([[0.1, 0.2, 0.3, 0.4, inf],
                     [inf, inf, inf, inf, inf],
                     [0.6, 1.5, 0.0, 0.9, 1.2]], np.float16)
    hit = np.isfinite(dist)
    target, mask = D.own_ray_targets(dist, hit, 0.5, fallback=np.array([1.0, 0.07, 1.0]))
    eps = D.TARGET_EPS
    # row 0: finite [.1 .2 .3 .4], median position 1.5 -> 0.25; the miss becomes the clamp
    # row 1: no finite ray -> the fallback; row 2: sorted [0 .6 .9 1.2 1.5] -> 0.9; 0 is clipped up to eps
    want = np.array([[0.1, 0.2, 0.25, 0.25, 0.25], [0.07] * 5, [0.6, 0.9, eps, 0.9, 0.9]])
    np.testing.assert_allclose(target, want, rtol=1e-3, atol=1e-6)
    assert target.dtype == np.float32 and mask.dtype == bool
    assert mask.tolist() == [[True, True, False, False, False], [False] * 5, [True, False, False, True, False]]
    # fallback None: the median clamp of the other points (0.25, 0.9) -> 0.575
    t2, _ = D.own_ray_targets(dist, hit, 0.5)
    np.testing.assert_allclose(t2[1], 0.575, rtol=1e-3)
    # distances above 1 are clipped to 1 - eps (quantile 1 keeps 1.5 as the clamp)
    t3, m3 = D.own_ray_targets(dist[2:], hit[2:], 1.0)
    assert t3[0, 1] == np.float32(1 - eps) and not m3[0, 1] and m3[0, 4] is np.False_


def test_own_ray_targets_match_numpy_quantile():
    rng = np.random.default_rng(1)
    dist = rng.uniform(0.01, 0.9, (50, 300)).astype(np.float16)
    hit = rng.random((50, 300)) > 0.2
    dist[~hit] = np.inf
    target, mask = D.own_ray_targets(dist, hit, 0.99)
    for n in range(50):  # naive reference: numpy's quantile per row, then the clamp
        c = np.quantile(dist[n][hit[n]].astype(np.float64), 0.99)
        want = np.where(hit[n] & (dist[n] <= c), dist[n].astype(np.float64), c)
        np.testing.assert_allclose(target[n], want, rtol=1e-6)
        assert (mask[n] == (hit[n] & (dist[n].astype(np.float64) <= c))).all()
    assert 0 < target.min() and target.max() < 1


def test_own_ray_targets_refusals():
    d, h = np.ones((2, 3)) * 0.5, np.ones((2, 3), bool)
    with pytest.raises(UserError, match=r"half extent 1.0.*--set stages.normalize.frame=unit_cube"):
        D.own_ray_targets(d, h, frame_half_extent=1.0)
    with pytest.raises(ValueError, match=r"got \(2, 3\) and \(3, 2\)"):
        D.own_ray_targets(d, h.T)
    with pytest.raises(ValueError, match="hit must be bool, got dtype float64"):
        D.own_ray_targets(d, d)
    with pytest.raises(ValueError, match="quantile must be in"):
        D.own_ray_targets(d, h, 0.0)


# ---- autoencoder items ----------------------------------------------------------------------------------
def stored_row(ds, i):
    return ds.ds.shapes(columns=["shape_id", "medial_points", "medial_num_full", "ray_pair_medial",
                                 "ray_pair_points", "ray_pair_count"]).set_index("shape_id").loc[ds.shape_ids[i]]


def test_autoencoder_item_layout_and_targets(synth):
    ds = D.ShapeDataset(synth, "autoencoder", **AE)
    assert len(ds) == 13
    for i in range(3):  # num_full 20, 40, 1000
        it = ds[i]
        r, p = AE["num_rays"], AE["num_pairs"]
        assert it["surface"].shape == (100, 3) and it["medial"].shape == (48, 3)
        assert it["ray_index"].shape == (r + 2 * p,) and it["ray_dirs"].shape == (r + 2 * p, 3)
        assert it["ray_index"].dtype == torch.int64 and it["category_index"].dtype == torch.int64
        # direction rays: the stored direction set; targets of unclamped hits are the sphere's distances
        dirs, idx, tgt = it["ray_dirs"][:r].numpy(), it["ray_index"][:r].numpy(), it["ray_target"][:r].numpy()
        match = np.abs(dirs[:, None, :] - DIRS[None]).sum(-1).min(1)
        assert match.max() == 0
        surf = it["ray_surface"][:r].numpy()
        exact = sphere_distance(it["medial"].numpy()[idx].astype(np.float64), dirs.astype(np.float64))
        np.testing.assert_allclose(tgt[surf], exact[surf], atol=5e-4)  # float16 storage
        clamped = it["ray_hit"][:r].numpy() & ~surf
        assert clamped.any() and (tgt[clamped] <= exact[clamped] + 5e-4).all()  # clamped hits are shorter
        assert it["ray_l1"][:r].all() and not it["ray_l1"][r:].any()
        # the fast path (clamps of the chosen rows, rule on the sampled rays) = the public rule on whole rows
        full = ds.ds.shapes(columns=["shape_id", "ray_distances", "ray_hit", "medial_radii", "medial_points"])
        row = full.set_index("shape_id").loc[ds.shape_ids[i]]
        want_t, want_m = D.own_ray_targets(row.ray_distances, row.ray_hit, 0.99, fallback=row.medial_radii)
        srow = np.abs(it["medial"].numpy()[idx][:, None, :] - row.medial_points[None]).sum(-1).argmin(1)
        sdir = np.abs(dirs[:, None, :] - DIRS[None]).sum(-1).argmin(1)
        np.testing.assert_array_equal(tgt, want_t[srow, sdir])
        np.testing.assert_array_equal(surf, want_m[srow, sdir])
        np.testing.assert_array_equal(it["ray_hit"][:r].numpy(), row.ray_hit[srow, sdir])
        assert ((0 < it["ray_target"]) & (it["ray_target"] < 1)).all()
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))  # fixed shapes: the default collate works
    assert batch["ray_index"].shape == (4, 3024) and batch["pair_rays"].shape == (4, 12, 2)
    assert len(batch["shape_id"]) == 4 and batch["category_index"].shape == (4,)


def test_padded_repeats_never_sampled_as_distinct(synth):
    ds = D.ShapeDataset(synth, "autoencoder", **AE)
    for i in range(len(ds)):
        it = ds[i]
        n_full = int(stored_row(ds, i).medial_num_full)
        n_valid = min(n_full, N_STORED)
        med, valid = it["medial"].numpy(), it["medial_valid"].numpy()
        assert (np.abs(med) < 1).all()  # no padded (marker) row of the store was ever chosen
        uniq = np.unique(med[valid], axis=0)
        assert len(uniq) == valid.sum() == min(n_valid, 48)  # valid = distinct
        if n_valid < 48:
            assert not valid[n_valid:].any()
            # repeats copy valid points; rays only start at valid positions
            assert all((np.abs(uniq - m).sum(1) == 0).any() for m in med[~valid])
            assert valid[it["ray_index"].numpy()].all()


def test_hit_miss_ratio_follows_the_weights(tmp_path):
    rng = np.random.default_rng(5)
    path = write_dataset(tmp_path / "ds", [make_row(rng, "a/x", "a", "train", 1000, miss_dirs=range(8))])
    ds = D.ShapeDataset(path, "autoencoder", num_medial=64, num_surface=100, num_rays=40_000, num_pairs=0, **OLD)
    hit = ds[0]["ray_hit"].numpy()
    miss_share = 1 - hit.mean()
    expect = 8 * D.MISS_WEIGHT / (24 + 8 * D.MISS_WEIGHT)  # same 8 missing directions at every point
    assert abs(miss_share - expect) < 5 * np.sqrt(expect * (1 - expect) / len(hit))
    assert ds[0]["pair_rays"].shape == (0, 2)


def test_pair_rays_reach_the_shared_point(synth):
    ds = D.ShapeDataset(synth, "autoencoder", **AE)
    for i in (0, 2):
        it, row = ds[i], stored_row(ds, i)
        pr = it["pair_rays"].numpy()
        assert pr.shape == (12, 2) and pr.dtype == np.int64
        s = it["medial"].numpy().astype(np.float64)[it["ray_index"].numpy()]
        d = it["ray_dirs"].numpy().astype(np.float64)
        t = it["ray_target"].numpy().astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(d[pr.ravel()], axis=1), 1, atol=1e-6)
        end = s + t[:, None] * d
        np.testing.assert_allclose(end[pr[:, 0]], end[pr[:, 1]], atol=1e-6)
        stored_x = row.ray_pair_points[:int(row.ray_pair_count)]
        got = end[pr[:, 0]]
        assert (np.abs(got[:, None, :] - stored_x[None]).max(-1).min(1) < 1e-6).all()
        assert it["ray_hit"][pr.ravel()].all() and not it["ray_l1"][pr.ravel()].any()
        assert (it["ray_index"][pr[:, 0]] != it["ray_index"][pr[:, 1]]).all()


def test_few_pairs_are_padded_and_marked(tmp_path):
    rng = np.random.default_rng(6)
    rows = [make_row(rng, "a/few", "a", "train", 30, pair_count=3), make_row(rng, "a/none", "a", "train", 30,
                                                                             pair_count=0)]
    ds = D.ShapeDataset(write_dataset(tmp_path / "ds", rows), "autoencoder", num_medial=48, num_surface=100,
                        num_rays=500, num_pairs=10, **OLD)
    few = ds[0]  # all 30 valid points are chosen, so all 3 stored pairs are usable
    assert few["pair_valid"].sum() == 3 and few["pair_valid"][:3].all()
    ends = (few["medial"][few["ray_index"]] + few["ray_target"][:, None] * few["ray_dirs"]).numpy()
    pair_ends = ends[few["pair_rays"][:, 0].numpy()]
    assert len(np.unique(pair_ends.round(5), axis=0)) == 3  # the 7 padding pairs repeat the 3 real ones
    none = ds[1]
    assert not none["pair_valid"].any() and none["ray_index"].shape == (520,)


# ---- determinism ----------------------------------------------------------------------------------------
def items_by_id(ds, **loader):
    out = {}
    for it in torch.utils.data.DataLoader(ds, batch_size=None, **loader):
        out[it["shape_id"]] = it
    return out


def same(a, b):
    return a.keys() == b.keys() and all(
        a[k] == b[k] if isinstance(a[k], str) else torch.equal(a[k], b[k]) for k in a)


def test_items_do_not_depend_on_workers_or_order(synth):
    a = D.ShapeDataset(synth, "autoencoder", seed=3, **AE)
    b = D.ShapeDataset(str(synth), "autoencoder", seed=3, **AE)
    ia = items_by_id(a)
    ib = items_by_id(b, num_workers=2, sampler=D.RowGroupSampler(b, shuffle=True, seed=11))
    assert ia.keys() == ib.keys() and len(ia) == 13
    assert all(same(ia[k], ib[k]) for k in ia)
    assert same(b[5], ia[b.shape_ids[5]])  # random access in the parent too
    a.set_epoch(1)
    moved = a[0]
    assert not torch.equal(moved["ray_index"], ia[a.shape_ids[0]]["ray_index"])
    a.set_epoch(0)
    assert same(a[0], ia[a.shape_ids[0]])
    c = D.ShapeDataset(synth, "autoencoder", seed=4, **AE)
    assert not torch.equal(c[0]["medial"], ia[c.shape_ids[0]]["medial"])


# ---- row-group reading ----------------------------------------------------------------------------------
def test_reads_row_group_by_row_group(synth, monkeypatch):
    calls = []

    class SpyFile(pq.ParquetFile):
        def __init__(self, source, *args, **kw):
            super().__init__(source, *args, **kw)
            self._name = str(source).rsplit("/", 1)[-1]

        def read_row_group(self, i, columns=None, **kw):
            calls.append((self._name, i, tuple(columns)))
            return super().read_row_group(i, columns=columns, **kw)

        def read(self, *a, **kw):
            raise AssertionError("read the whole file")

        def iter_batches(self, *a, **kw):
            raise AssertionError("iterated the whole file")

    def no_table(*a, **kw):
        raise AssertionError("read a whole table")

    monkeypatch.setattr(pq, "ParquetFile", SpyFile)
    monkeypatch.setattr(pq, "read_table", no_table)
    ds = D.ShapeDataset(synth, "autoencoder", **AE)
    index_calls = list(calls)
    # 3 shards (5, 5, 3 rows) in row groups of 2: 3 + 3 + 2 groups
    assert len(index_calls) == 8 and all(set(c[2]) == set(D.INDEX_COLUMNS) for c in index_calls)
    calls.clear()
    for i in D.RowGroupSampler(ds, seed=2):
        ds[i]
    assert sorted(calls) == sorted({(f, g, tuple(ds.columns)) for f, g, _ in index_calls})  # each group once
    assert "ray_distances" in ds.columns and "dense_points" not in ds.columns and "mesh_vertices" not in ds.columns
    calls.clear()
    sk = D.ShapeDataset(synth, "skeleton", num_medial=16)
    sk[0]
    assert calls[-1][2] == ("medial_points", "medial_num_full")


# ---- refusals -------------------------------------------------------------------------------------------
def test_missing_columns_name_the_stage(tmp_path):
    rng = np.random.default_rng(7)
    rows = [make_row(rng, "a/x", "a", "train", 100)]
    no_pairs = write_dataset(tmp_path / "np", rows, drop=("ray_pair_medial", "ray_pair_points", "ray_pair_count"))
    with pytest.raises(UserError, match=r"lacks column\(s\) \['ray_pair_medial'.*stage\(s\) \['raypairs'\].*"
                                        r"num_pairs=0"):
        D.ShapeDataset(no_pairs, "autoencoder", **AE)
    assert D.ShapeDataset(no_pairs, "autoencoder", **{**AE, "num_pairs": 0})[0]["pair_rays"].shape == (0, 2)
    no_rays = write_dataset(tmp_path / "nr", rows, drop=("ray_distances", "ray_hit"))
    with pytest.raises(UserError, match=r"stage\(s\) \['raycast'\]"):
        D.require_columns(no_rays, "autoencoder", 0)
    D.require_columns(no_rays, "latent")  # latent does not need rays
    no_dense = write_dataset(tmp_path / "nd", rows, drop=("dense_points",))
    with pytest.raises(UserError, match=r"\['dense_points'\].*stage\(s\) \['dense'\]"):
        D.ShapeDataset(no_dense, "latent", surface_source="dense", num_medial=64, num_surface=100)
    sym = write_dataset(tmp_path / "sym", rows, frame="sym_unit_cube")
    with pytest.raises(UserError, match=r"frame 'sym_unit_cube'.*--set stages.normalize.frame=unit_cube"):
        D.ShapeDataset(sym, "autoencoder", **AE)
    D.ShapeDataset(sym, "skeleton", num_medial=16)  # the skeleton does not care about the sigmoid range
    with pytest.raises(UserError, match="not a gem3d-bench dataset"):
        D.ShapeDataset(tmp_path, "skeleton")


def test_bad_selection_and_options(synth):
    with pytest.raises(UserError, match=r"no shapes for split=\['val'\] categories=None .* it has splits "
                                        r"\['test', 'train'\] and categories \['chair', 'lamp'\]"):
        D.ShapeDataset(synth, "skeleton", split="val", num_medial=16)
    with pytest.raises(UserError, match=r"no shapes for split=None categories=\['sofa'\]"):
        D.ShapeDataset(synth, "skeleton", categories="sofa", num_medial=16)
    with pytest.raises(UserError, match=r"unknown option\(s\) \['num_rays'\] for task 'skeleton'"):
        D.ShapeDataset(synth, "skeleton", num_rays=3)
    with pytest.raises(UserError, match="num_medial=1024 but the dataset stores 64 medial points"):
        D.ShapeDataset(synth, "skeleton")
    with pytest.raises(UserError, match="unknown task 'vae'"):
        D.ShapeDataset(synth, "vae")
    chairs = D.ShapeDataset(synth, "skeleton", categories=["chair"], split="train", num_medial=16)  # s02 s06 s10
    assert len(chairs) == 3 and all(s.startswith("chair/") for s in chairs.shape_ids)


# ---- other tasks, vocabulary ----------------------------------------------------------------------------
def naive_fps(pts, k, start):
    chosen = [start]
    d = np.linalg.norm(pts - pts[start], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(pts - pts[chosen[-1]], axis=1))
    return np.array(chosen)


def test_skeleton_and_latent_items(synth):
    sk = D.ShapeDataset(synth, "skeleton", num_medial=16)
    for i in range(3):  # num_full 20, 40, 1000
        row = stored_row(sk, i)
        n_valid = min(int(row.medial_num_full), N_STORED)
        med = sk[i]["medial"].numpy()
        assert med.shape == (16, 3) and sk[i]["medial_valid"].all()
        if n_valid == N_STORED:  # the stored order is an FPS order: its prefix
            np.testing.assert_array_equal(med, row.medial_points[:16])
        else:
            start = int(sk.generator(i).integers(n_valid))
            want = row.medial_points[:n_valid][naive_fps(row.medial_points[:n_valid].astype(np.float64), 16, start)]
            np.testing.assert_array_equal(med, want)
    rnd = D.ShapeDataset(synth, "skeleton", num_medial=16, medial_sampling="random")
    med = rnd[1]["medial"].numpy()
    assert len(np.unique(med, axis=0)) == 16 and (np.abs(med) < 1).all()
    small = D.ShapeDataset(synth, "skeleton", num_medial=32)
    assert small[0]["medial_valid"].sum() == 20  # 20 valid of 32: repeats marked
    lat = D.ShapeDataset(synth, "latent", num_medial=64, num_surface=N_SURF)
    it, row = lat[0], stored_row(lat, 0)
    assert it["surface"].shape == (N_SURF, 3) and it["medial_valid"].sum() == 20
    np.testing.assert_array_equal(it["medial"][:20].numpy(), row.medial_points[:20])
    dense = D.ShapeDataset(synth, "latent", num_medial=64, num_surface=300, surface_source="dense")
    assert dense[0]["surface"].shape == (300, 3) and dense[0]["surface"].dtype == torch.float32


def test_category_vocabulary(synth, tmp_path):
    assert D.category_vocabulary(synth) == ["chair", "lamp"]
    with pytest.raises(UserError, match="2 categories .* more than num_categories=1"):
        D.category_vocabulary(synth, 1)
    ds = D.ShapeDataset(synth, "skeleton", num_medial=16)
    assert [int(ds[i]["category_index"]) for i in range(3)] == [0 if s.startswith("chair") else 1
                                                               for s in ds.shape_ids[:3]]
    with pytest.raises(UserError, match=r"categories \['lamp'\] of the selected shapes are not in the vocabulary"):
        D.ShapeDataset(synth, "skeleton", num_medial=16, vocabulary=["chair"])
    rng = np.random.default_rng(8)
    rows = [make_row(rng, "03001627/m1", "chair", "train", 100, synset="03001627"),
            make_row(rng, "02691156/m2", "airplane", "train", 100, synset="02691156")]
    sn = write_dataset(tmp_path / "sn", rows, kind="shapenet")
    vocab = D.category_vocabulary(sn, 55)
    assert vocab == sorted(SYNSETS) and len(vocab) == 55
    with pytest.raises(UserError, match="55 synset ids"):
        D.category_vocabulary(sn, 13)
    sds = D.ShapeDataset(sn, "skeleton", num_medial=16, categories=["03001627"])
    assert sds.shape_ids == ["03001627/m1"] and int(sds[0]["category_index"]) == vocab.index("03001627")


# ---- the sampler ----------------------------------------------------------------------------------------
def test_row_group_sampler_partitions_across_ranks(synth):
    ds = D.ShapeDataset(synth, "skeleton", num_medial=16)
    groups = [set(g.tolist()) for g in ds.row_groups]
    assert sum(map(len, groups)) == 13 and len(groups) == 8
    one = D.RowGroupSampler(ds, seed=1)
    order = list(one)
    assert sorted(order) == list(range(13))
    # each row group's rows come together, and the order changes with the epoch but not without it
    runs = [next(k for k, g in enumerate(groups) if i in g) for i in order]
    assert [k for n, k in enumerate(runs) if n == 0 or runs[n - 1] != k] == list(dict.fromkeys(runs))
    assert list(one) == order
    one.set_epoch(1)
    assert list(one) != order and sorted(one) == list(range(13))
    assert list(D.RowGroupSampler(ds, shuffle=False)) == list(range(13))
    parts = [list(D.RowGroupSampler(ds, seed=1, rank=r, world_size=3)) for r in range(3)]
    assert [len(p) for p in parts] == [5, 5, 5]
    flat = sum(parts, [])
    assert set(flat) == set(range(13)) and flat[:13] == order  # contiguous slices, then wrapped padding
    dropped = [list(D.RowGroupSampler(ds, seed=1, rank=r, world_size=3, drop_last=True)) for r in range(3)]
    assert [len(p) for p in dropped] == [4, 4, 4] and len(set(sum(dropped, []))) == 12
    with pytest.raises(ValueError, match="need 0 <= rank < world_size, got rank=3, world_size=3"):
        D.RowGroupSampler(ds, rank=3, world_size=3)
