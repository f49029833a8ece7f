"""Training data over the Parquet store: ``ShapeDataset``, ``RowGroupSampler`` (ray rules: :mod:`.targets`).

The contract is docs/MODEL.md, "Data interface". Reading is row group by row group: the index of the
selected shapes (file, row group, row) comes from the scalar columns only, an item decodes one row of the
row group it lives in, and at most one row group (still Arrow-encoded) is held per dataset object (per
DataLoader worker). ShapeNet's ray columns are hundreds of GB, so nothing ever reads a whole column.
:class:`RowGroupSampler` orders an epoch so that each row group is read once (per worker).

Randomness: every choice for shape ``s`` in epoch ``e`` comes from
``np.random.default_rng(derive_seed(seed, s, f"{task}:{e}"))``, so an item does not depend on the access
order, the number of workers or the other shapes.

Extras beyond MODEL.md (same batch layout, fixed shapes): ``autoencoder`` items also carry
``ray_surface (R,) bool`` (the on-surface mask, :mod:`.targets`) and ``pair_valid (P,) bool``
(False on padded repeats of pairs); ``skeleton`` items carry ``medial_valid (M,) bool``.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from ..datasets.synsets import SYNSETS
from ..errors import UserError
from ..geometry.sampling import farthest_point_sample
from ..common.seeds import derive_seed
from ..store.reader import Dataset, open_dataset
from ..store.schema import decode_array_column
from .targets import (CLAMP_RULES, ENCODER_INPUTS, MIN_PAIR_LENGTH, MISS_WEIGHT, PAIR_DRAWS,  # noqa: F401
                      SURFACE_TOLERANCE, TARGET_EPS, WEIGHT_RULES, apply_clamp, own_clamps, own_ray_targets,
                      pair_rays, patch_ray_targets, sample_rays, unpack_rows)

TASKS = ("autoencoder", "skeleton", "latent", "skeleton_predictor")

# which preprocessing stage writes each column a task may need
COLUMN_STAGE = {
    "surface_points": "surface", "dense_points": "dense", "medial_points": "medial",
    "medial_num_full": "medial", "medial_radii": "medial", "ray_distances": "raycast", "ray_hit": "raycast",
    "ray_pair_medial": "raypairs", "ray_pair_points": "raypairs", "ray_pair_count": "raypairs",
    "ray_clamp": "raypairs",
}
INDEX_COLUMNS = ["shape_id", "category", "split", "synset", "medial_num_full"]
ROW_CACHE_BYTES = 256 << 20  # decoded rows a ShapeDataset keeps in memory (per process)

DEFAULTS = {
    "autoencoder": {"num_medial": 512, "num_surface": 2048, "surface_source": "surface", "num_rays": 10_000,
                    "ray_quantile": 0.99, "num_pairs": 1000, "ray_clamp": "patch", "ray_weights": "released",
                    "pair_draw": "replacement", "l1_pairs": True, "encoder_input": "fresh"},
    "skeleton": {"num_medial": 1024, "medial_sampling": "fps"},
    # released train_ldm_latents.py: --num_skel_samples 512 (with --use_fps), --point_cloud_size 4096
    "latent": {"num_medial": 512, "num_surface": 4096, "surface_source": "dense"},
    # the skeleton predictor reads the latent's items: surface points in, the stored medial set as target
    "skeleton_predictor": {"num_medial": 2048, "num_surface": 2048, "surface_source": "surface"},
}
CHOICES = {"ray_clamp": CLAMP_RULES, "ray_weights": WEIGHT_RULES, "pair_draw": PAIR_DRAWS,
           "encoder_input": ENCODER_INPUTS, "medial_sampling": ("fps", "random"),
           "surface_source": ("surface", "dense")}


# ---- dataset checks -----------------------------------------------------------------------------------
def _check_min_coverage(ds, value) -> float:
    """``min_coverage`` (None or a number in [0, 1]): shapes whose ``visibility_coverage`` is below it are skipped."""
    if value is None or value == 0:
        return 0.0
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
        raise UserError(f"min_coverage must be a number in [0, 1], got {value!r}")
    if "visibility_coverage" not in ds.columns:
        raise UserError(f"min_coverage={value} needs the visibility_coverage column (raypairs stage), which "
                        f"{ds.path} does not have")
    return float(value)


def _open(dataset_or_path) -> Dataset:
    if isinstance(dataset_or_path, Dataset):
        return dataset_or_path
    try:
        return open_dataset(dataset_or_path)
    except ValueError as e:
        raise UserError(str(e)) from None


def needed_columns(task: str, num_pairs: int = 0, surface_source: str = "surface", *, ray_clamp: str = "own",
                   encoder_input: str = "stored") -> list[str]:
    """The array/scalar columns one task reads (besides the index columns); the keywords are autoencoder options."""
    if task not in TASKS:
        raise UserError(f"unknown task {task!r}; expected one of {list(TASKS)}")
    if surface_source not in ("surface", "dense"):
        raise UserError(f"surface_source must be 'surface' or 'dense', got {surface_source!r}")
    surf = ["surface_points" if surface_source == "surface" else "dense_points"]
    if task == "skeleton":
        return ["medial_points", "medial_num_full"]
    if task in ("latent", "skeleton_predictor"):
        return surf + ["medial_points", "medial_num_full"]
    if encoder_input == "fresh":  # fresh samples of dense_points every step, whatever surface_source says
        surf = ["dense_points"]
    cols = surf + ["medial_points", "medial_num_full", "medial_radii", "ray_distances", "ray_hit"]
    if num_pairs > 0:
        cols += ["ray_pair_medial", "ray_pair_points", "ray_pair_count"]
    if ray_clamp == "patch":
        cols += ["ray_clamp"]
    return cols


def require_columns(dataset, task: str, num_pairs: int = 0, surface_source: str = "surface", *,
                    ray_clamp: str = "own", encoder_input: str = "stored") -> None:
    """Refuse a dataset preprocessed without a stage the task needs, naming the stage (UserError)."""
    ds = _open(dataset)
    have = set(ds.columns)
    missing = [c for c in needed_columns(task, num_pairs, surface_source, ray_clamp=ray_clamp,
                                         encoder_input=encoder_input) if c not in have]
    if missing:
        stages = sorted({COLUMN_STAGE[c] for c in missing}, key=list(COLUMN_STAGE.values()).index)
        hints = [h for c, h in (("ray_pair_count", "num_pairs=0 to turn the ray-pair term off"),
                                ("ray_clamp", "data.ray_clamp=own for the clamp rule before"),
                                ("dense_points", "data.encoder_input=stored for the stored surface points"))
                 if c in missing and task == "autoencoder"]
        extra = f" (or {'; or '.join(hints)})" if hints else ""
        raise UserError(f"dataset {ds.path} lacks column(s) {missing} that task {task!r} needs: preprocess it "
                        f"with stage(s) {stages} enabled (--stages ...,{','.join(stages)}){extra}")
    if task == "autoencoder" and ds.frame_half_extent != 0.5:
        raise UserError(f"dataset {ds.path} is in frame {ds.frame!r} (half extent {ds.frame_half_extent}); the "
                        f"autoencoder's sigmoid ray decoder needs the GEM3D frame [-0.5, 0.5]^3: preprocess "
                        f"with --set stages.normalize.frame=unit_cube")


def column_shape(ds: Dataset, name: str) -> tuple[int, ...]:
    """The stored per-row shape of array column ``name`` (from the manifest), e.g. (2048, 3)."""
    for c in ds.manifest["columns"]:
        if c["name"] == name:
            return tuple(c["shape"] or ())
    raise KeyError(name)


def _is_shapenet(ds: Dataset) -> bool:
    return ds.config.get("dataset", {}).get("kind") == "shapenet"


def _vocabulary_from(keys, shapenet: bool, num_categories: int | None) -> list[str]:
    if shapenet:
        vocab = sorted(SYNSETS)
        if num_categories is not None and num_categories < len(vocab):
            raise UserError(f"ShapeNet conditioning uses the {len(vocab)} synset ids in sorted order; "
                            f"num_categories={num_categories} is too small")
        return vocab
    vocab = sorted(set(keys))
    if num_categories is not None and len(vocab) > num_categories:
        raise UserError(f"the dataset has {len(vocab)} categories {vocab[:8]}{'…' if len(vocab) > 8 else ''}, "
                        f"more than num_categories={num_categories}")
    return vocab


def category_vocabulary(dataset, num_categories: int | None = None) -> list[str]:
    """The conditioning vocabulary: ``category_index`` = position in this list.

    ShapeNet: the 55 synset ids, sorted (the released index; a shape's key is its synset). Other datasets:
    the sorted unique category names (UserError if more than ``num_categories``; None = no limit).
    Reads the scalar ``category`` column only, row group by row group.
    """
    ds = _open(dataset)
    if _is_shapenet(ds):
        return _vocabulary_from((), True, num_categories)
    keys = []
    for f in _shard_files(ds):
        pf = pq.ParquetFile(f)
        for g in range(pf.num_row_groups):
            keys += [c or "" for c in pf.read_row_group(g, columns=["category"]).column("category").to_pylist()]
    return _vocabulary_from(keys, False, num_categories)


def _shard_files(ds: Dataset) -> list[Path]:
    # the same rule as the reader: a shard's shapes file exists only once the shard is complete
    return sorted((ds.path / "shapes").glob("part-*.parquet"))


def _as_list(x) -> list[str] | None:
    return None if x is None else ([x] if isinstance(x, str) else [str(v) for v in x])


# ---- the dataset ----------------------------------------------------------------------------------------
class ShapeDataset(torch.utils.data.Dataset):
    """Items for one training task over a preprocessed dataset (docs/MODEL.md, "Data interface").

    dataset_or_path : a :class:`gem3d_bench.store.reader.Dataset` or its folder
    task : ``autoencoder`` | ``skeleton`` | ``latent``, or a data dataclass of :mod:`.tasks`
        (``AutoencoderData`` ...): then its kind is the task and its fields give ``split``, ``categories`` and
        every option below it has (keyword arguments given here still win)
    split, categories : keep only these (str or list; categories match the stored name or the synset id)
    seed : base of the per-shape, per-epoch seeds
    vocabulary : list of category keys (see :func:`category_vocabulary`; None = that function's result)
    options (released defaults):
      autoencoder: ``num_medial=512``, ``num_surface=2048``, ``encoder_input="fresh"`` (num_surface draws with
        replacement from ``dense_points`` every step; ``"stored"``: ``surface_source="surface"``, the stored
        FPS points, or ``"dense"``, a random subset of ``dense_points``), ``num_rays=10000``,
        ``num_pairs=1000`` (0 = no ray-pair term), ``ray_clamp="patch"`` (or ``"own"`` with
        ``ray_quantile=0.99``), ``ray_weights="released"`` (or ``"hits"``), ``pair_draw="replacement"`` (or
        ``"distinct"``), ``l1_pairs=True`` (the rules: :mod:`.targets`);
      skeleton: ``num_medial=1024``, ``medial_sampling="fps"`` (or ``"random"``);
      latent: ``num_medial=512`` (FPS), ``num_surface=4096``, ``surface_source="dense"``.

    Autoencoder items have R = num_rays + 2·num_pairs rays: the num_rays direction rays (sampled with
    replacement among valid chosen medial points × D directions, weight 1 for the on-surface rays —
    ``hits``: for every hit — and 0.1 for the others; ``ray_l1`` True) followed by two rays per pair
    (``pair_rays[p] = (num_rays + 2p, num_rays + 2p + 1)``; ``ray_l1`` = ``l1_pairs`` and the pair's
    validity). A pair is usable when both of its medial points are among the chosen ones; the num_pairs
    are drawn from the usable ones with replacement, or (``distinct``) without: with fewer usable pairs
    than num_pairs they are repeated (``pair_valid`` False on the repeats). With no usable pair the pair
    rays copy ray 0 and all of ``pair_valid`` is False, so every item has the same shapes. With
    ``ray_clamp="patch"`` the medial points are chosen among those with a stored clamp only.
    """

    def __init__(self, dataset_or_path, task: str, *, split=None, categories=None, seed: int = 0,
                 vocabulary=None, min_coverage=None, **options):
        if dataclasses.is_dataclass(task) and not isinstance(task, type):  # a data dataclass of tasks.py
            data, task = task, getattr(task, "kind", None)
            if task not in TASKS:
                raise UserError(f"{type(data).__name__} is not a data config of a task {list(TASKS)}")
            options = {**{k: getattr(data, k) for k in DEFAULTS[task] if hasattr(data, k)}, **options}
            split = (getattr(data, "split", "") or None) if split is None else split
            categories = (list(getattr(data, "categories", ())) or None) if categories is None else categories
            min_coverage = getattr(data, "min_coverage", None) if min_coverage is None else min_coverage
        if task not in TASKS:
            raise UserError(f"unknown task {task!r}; expected one of {list(TASKS)}")
        unknown = sorted(set(options) - set(DEFAULTS[task]))
        if unknown:
            raise UserError(f"unknown option(s) {unknown} for task {task!r}; allowed: {sorted(DEFAULTS[task])}")
        self.ds = _open(dataset_or_path)
        self.task = task
        self.seed = int(seed)
        self.epoch = 0
        self.options = {**DEFAULTS[task], **options}
        o = self.options
        self._check_options()
        col_opts = (o.get("num_pairs", 0), o.get("surface_source", "surface"))
        col_kw = {k: o[k] for k in ("ray_clamp", "encoder_input") if k in o}
        require_columns(self.ds, task, *col_opts, **col_kw)
        self._check_surface_count()
        self.columns = needed_columns(task, *col_opts, **col_kw)
        if task == "autoencoder":
            dirs = self.ds.dataset_array("ray_directions")
            d = column_shape(self.ds, "ray_distances")[1]
            assert dirs.shape == (d, 3), (dirs.shape, d)
            self.ray_directions = np.ascontiguousarray(dirs, dtype=np.float32)
            self._num_dirs = d
        self._files = [str(f) for f in _shard_files(self.ds)]
        self.min_coverage = _check_min_coverage(self.ds, min_coverage)
        self.skipped_low_coverage = 0  # shapes left out by min_coverage (issue 21)
        self._build_index(_as_list(split), _as_list(categories))
        self._set_vocabulary(vocabulary)
        self._cache: tuple | None = None  # ((file, row group), pyarrow.Table)
        self._rows: dict[int, dict] = {}  # decoded rows, kept up to ROW_CACHE_BYTES (items never write into them)
        self._rows_bytes = 0

    def _check_options(self) -> None:
        o = self.options
        for name in ("num_medial", "num_surface", "num_rays"):
            if name in o and (isinstance(o[name], bool) or not isinstance(o[name], int) or o[name] < 1):
                raise UserError(f"{name} must be a positive integer, got {o[name]!r}")
        if "num_pairs" in o and (not isinstance(o["num_pairs"], int) or o["num_pairs"] < 0):
            raise UserError(f"num_pairs must be an integer >= 0, got {o['num_pairs']!r}")
        if "ray_quantile" in o and not 0.0 < float(o["ray_quantile"]) <= 1.0:
            raise UserError(f"ray_quantile must be in (0, 1], got {o['ray_quantile']}")
        for name, allowed in CHOICES.items():
            if name in o and o[name] not in allowed:
                raise UserError(f"{name} must be one of {list(allowed)}, got {o[name]!r}")
        if "l1_pairs" in o and not isinstance(o["l1_pairs"], bool):
            raise UserError(f"l1_pairs must be true or false, got {o['l1_pairs']!r}")

    def _check_surface_count(self) -> None:  # after require_columns: the columns exist
        o = self.options
        n_stored = column_shape(self.ds, "medial_points")[0]
        if o["num_medial"] > n_stored:
            raise UserError(f"num_medial={o['num_medial']} but the dataset stores {n_stored} medial points")
        if "num_surface" in o and o.get("encoder_input") != "fresh":  # fresh draws with replacement
            col = "surface_points" if o["surface_source"] == "surface" else "dense_points"
            if o["num_surface"] > column_shape(self.ds, col)[0]:
                raise UserError(f"num_surface={o['num_surface']} but {col} has {column_shape(self.ds, col)[0]} "
                                "points")

    def _build_index(self, splits, categories) -> None:
        ids, loc, num_full, keys, groups = [], [], [], [], []
        seen_splits, seen_cats = set(), set()
        for fi, f in enumerate(self._files):
            pf = pq.ParquetFile(f)
            for g in range(pf.num_row_groups):
                t = pf.read_row_group(g, columns=INDEX_COLUMNS + (["visibility_coverage"] if self.min_coverage else [])
                                      ).to_pydict()
                start = len(ids)
                for r, (sid, cat, sp, syn, nf) in enumerate(zip(*(t[c] for c in INDEX_COLUMNS))):
                    if self.min_coverage and not (t["visibility_coverage"][r] or 0.0) >= self.min_coverage:
                        self.skipped_low_coverage += 1  # below data.min_coverage (NaN/missing counts as below)
                        continue
                    seen_splits.add(sp)
                    seen_cats.add(cat)
                    if splits is not None and sp not in splits:
                        continue
                    if categories is not None and cat not in categories and syn not in categories:
                        continue
                    ids.append(sid)
                    loc.append((fi, g, r))
                    num_full.append(nf)
                    keys.append(syn if syn is not None and _is_shapenet(self.ds) else (cat or ""))
                if len(ids) > start:
                    groups.append(np.arange(start, len(ids), dtype=np.int64))
        if not ids:
            raise UserError(f"no shapes for split={splits} categories={categories} in {self.ds.path}: it has "
                            f"splits {sorted(map(str, seen_splits))} and categories {sorted(map(str, seen_cats))}")
        self.shape_ids = ids
        self._loc = np.asarray(loc, dtype=np.int64)
        self._num_full = np.asarray(num_full, dtype=np.int64)
        self._keys = keys
        self._all_categories = sorted(c or "" for c in seen_cats)  # the whole dataset's: same for every split
        self.row_groups = groups  # positions of the selected shapes, one array per (file, row group)

    def _set_vocabulary(self, vocabulary) -> None:
        shapenet = _is_shapenet(self.ds)
        if vocabulary is None:  # category_vocabulary(self.ds), from the index scan instead of a second one
            vocabulary = _vocabulary_from(self._all_categories, shapenet, None)
        self.vocabulary = list(vocabulary)
        pos = {k: i for i, k in enumerate(self.vocabulary)}
        missing = sorted(set(self._keys) - set(pos))
        if missing:
            raise UserError(f"categories {missing[:8]} of the selected shapes are not in the vocabulary "
                            f"({len(self.vocabulary)} entries: {self.vocabulary[:8]}…)")
        self._category_index = np.asarray([pos[k] for k in self._keys], dtype=np.int64)

    # -- torch Dataset API --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.shape_ids)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getstate__(self):  # DataLoader workers start without the parent's decoded row group
        state = dict(self.__dict__)
        state["_cache"] = None
        state["_rows"], state["_rows_bytes"] = {}, 0
        return state

    def generator(self, i: int) -> np.random.Generator:
        """The numpy generator of item ``i`` in the current epoch."""
        return np.random.default_rng(derive_seed(self.seed, self.shape_ids[i], f"{self.task}:{self.epoch}"))

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} shapes")
        i = int(i) % len(self)
        row = self._read_row(i)
        rng = self.generator(i)
        n_valid = int(min(self._num_full[i], len(row["medial_points"])))
        item = {"autoencoder": self._autoencoder_item, "skeleton": self._skeleton_item, "latent": self._latent_item,
                "skeleton_predictor": self._latent_item}[self.task](row, n_valid, rng)
        out = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in item.items()}
        out["shape_id"] = self.shape_ids[i]
        out["category_index"] = torch.tensor(self._category_index[i], dtype=torch.int64)
        return out

    def _read_row(self, i: int) -> dict:
        row = self._rows.get(i)
        if row is None:
            row = self._decode_row(i)
            size = sum(v.nbytes for v in row.values() if isinstance(v, np.ndarray))
            if self._rows_bytes + size <= ROW_CACHE_BYTES:  # small datasets stay decoded: no re-read per step
                self._rows[i] = row
                self._rows_bytes += size
        return row

    def _decode_row(self, i: int) -> dict:
        fi, g, r = (int(x) for x in self._loc[i])
        if self._cache is None or self._cache[0] != (fi, g):
            self._cache = None  # drop the old group before reading the next one
            table = pq.ParquetFile(self._files[fi]).read_row_group(g, columns=self.columns)
            self._cache = ((fi, g), table)
        table = self._cache[1]
        out = {}
        for name in self.columns:
            field = table.schema.field(name)
            col = table.column(name).slice(r, 1)
            if name == "ray_hit":  # stays packed: the item unpacks only the chosen medial points' rows
                assert col.null_count == 0, f"column {name} has a null in row {r}"
                packed = col.combine_chunks().flatten().to_numpy(zero_copy_only=False)
                out[name] = packed.reshape(-1, -(-self._num_dirs // 8))
            elif field.metadata and b"gem3d.shape" in field.metadata:
                dec = decode_array_column(col, field)  # a list for variable-length columns (ray_clamp)
                assert dec[0] is not None, f"column {name} has a null in row {r}"
                out[name] = dec[0]
            else:
                out[name] = col.to_pylist()[0]
        return out

    # -- per-task items -----------------------------------------------------------------------------------
    def _surface(self, row, rng, k: int) -> np.ndarray:
        if self.options.get("encoder_input") == "fresh":  # released: k uniform draws with replacement, every step
            pts = row["dense_points"]
            return pts[rng.integers(len(pts), size=k)].astype(np.float32)
        col = "surface_points" if self.options["surface_source"] == "surface" else "dense_points"
        pts = row[col]
        if k == len(pts):
            return pts.astype(np.float32)
        return pts[np.sort(rng.choice(len(pts), k, replace=False))].astype(np.float32)

    def _autoencoder_item(self, row, n_valid: int, rng) -> dict:
        o = self.options
        m, r_dir, n_pairs = o["num_medial"], o["num_rays"], o["num_pairs"]
        usable, stored_clamp = np.arange(n_valid), None
        if o["ray_clamp"] == "patch":
            c = np.asarray(row["ray_clamp"][:n_valid], dtype=np.float64)
            ok = np.isfinite(c) & (c > 0)
            if ok.any():  # points in no patch are not used (a shape without any patch: the own rule)
                usable, stored_clamp = np.flatnonzero(ok), c
        pos, valid = choose_medial(len(usable), m, rng)
        sel = usable[pos]
        surface = self._surface(row, rng, o["num_surface"])
        mp = row["medial_points"]
        vpos = np.flatnonzero(valid)  # positions of distinct valid points in the chosen M
        vidx = sel[vpos]
        dist = row["ray_distances"][vidx].astype(np.float32)
        hit = unpack_rows(row["ray_hit"], vidx, dist.shape[1])
        if stored_clamp is not None:
            clamp, tol = stored_clamp[vidx], SURFACE_TOLERANCE
        else:
            clamp, tol = own_clamps(dist, hit, float(o["ray_quantile"]), fallback=row["medial_radii"][vidx]), 0.0
        if o["ray_weights"] == "released":  # weight 1 on the surface: the mask of every ray of the chosen rows
            weight_one = apply_clamp(dist, hit, clamp[:, None], surface_tol=tol)[1]
        else:
            weight_one = hit
        flat = sample_rays(weight_one, r_dir, rng)
        nd = hit.shape[1]
        ray_row, ray_dir = flat // nd, flat % nd
        ray_hit = hit[ray_row, ray_dir]
        target, surf = apply_clamp(dist[ray_row, ray_dir], ray_hit, clamp[ray_row], surface_tol=tol)
        rays = {"ray_index": vpos[ray_row], "ray_dirs": self.ray_directions[ray_dir], "ray_target": target,
                "ray_hit": ray_hit, "ray_surface": surf, "ray_l1": np.ones(r_dir, bool)}
        item = {"surface": surface, "medial": mp[sel].astype(np.float32), "medial_valid": valid}
        if n_pairs > 0:
            pairs = pair_rays(row, sel, vpos, n_pairs, rng, draw=o["pair_draw"], l1=bool(o["l1_pairs"]))
            if pairs is None:  # no usable pair: copies of ray 0, all invalid
                pairs = {k: np.repeat(v[:1], 2 * n_pairs, axis=0) for k, v in rays.items()}
                pairs["ray_l1"][:] = False
                pair_valid = np.zeros(n_pairs, bool)
            else:
                pairs, pair_valid = pairs
            rays = {k: np.concatenate([v, pairs[k]]) for k, v in rays.items()}
            item["pair_rays"] = r_dir + np.arange(2 * n_pairs, dtype=np.int64).reshape(n_pairs, 2)
            item["pair_valid"] = pair_valid
        else:
            item["pair_rays"] = np.zeros((0, 2), np.int64)
            item["pair_valid"] = np.zeros(0, bool)
        rays["ray_index"] = rays["ray_index"].astype(np.int64)
        item.update(rays)
        return item

    def _skeleton_item(self, row, n_valid: int, rng) -> dict:
        m, mp = self.options["num_medial"], row["medial_points"]
        if n_valid < m:
            sel, valid = choose_medial(n_valid, m, rng)
        elif self.options["medial_sampling"] == "random":
            sel, valid = np.sort(rng.choice(n_valid, m, replace=False)), np.ones(m, bool)
        elif self._prefix_is_fps(row, m):
            # greedy FPS is prefix-consistent: the first m of the stored FPS order are an FPS of size m
            sel, valid = np.arange(m), np.ones(m, bool)
        else:
            sel = farthest_point_sample(mp[:n_valid], m, start=int(rng.integers(n_valid)))
            valid = np.ones(m, bool)
        return {"medial": mp[sel].astype(np.float32), "medial_valid": valid}

    @staticmethod
    def _prefix_is_fps(row, m: int) -> bool:
        # the medial stage stores an FPS order only when the converged set was larger than what it keeps, and
        # with its coverage selection only the first half is one (the FPS core at the default coverage_budget
        # 0.5; the rest fills unseen places)
        n = len(row["medial_points"])
        return int(row["medial_num_full"]) > n and m <= n // 2

    def _latent_item(self, row, n_valid: int, rng) -> dict:
        m, mp = self.options["num_medial"], row["medial_points"]
        if n_valid > m and not self._prefix_is_fps(row, m):
            sel = farthest_point_sample(mp[:n_valid], m, start=0)  # deterministic: the skeleton is the condition
            valid = np.ones(m, bool)
        else:
            # stored order: FPS prefix, or the whole converged set followed by the medial stage's repeats
            sel, valid = np.arange(m), np.arange(m) < n_valid
        return {"surface": self._surface(row, rng, self.options["num_surface"]),
                "medial": mp[sel].astype(np.float32), "medial_valid": valid}


# ---- sampling helpers -----------------------------------------------------------------------------------
def choose_medial(n_valid: int, m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pick m of the first n_valid (distinct) medial points.

    Returns sel (m,) int64 indices and valid (m,) bool. With n_valid >= m: m distinct indices, all valid.
    Otherwise every valid point once (valid True) then random repeats of them (valid False): a padded
    repeat never counts as a distinct point.
    """
    assert n_valid >= 1, n_valid
    if n_valid >= m:
        return np.sort(rng.choice(n_valid, m, replace=False)).astype(np.int64), np.ones(m, bool)
    sel = np.concatenate([np.arange(n_valid), rng.integers(n_valid, size=m - n_valid)]).astype(np.int64)
    return sel, np.arange(m) < n_valid


# ---- the sampler ----------------------------------------------------------------------------------------
class RowGroupSampler(torch.utils.data.Sampler):
    """Epoch order that reads each row group once: row groups shuffled, then rows within each group.

    dataset : a :class:`ShapeDataset` (uses its ``row_groups``)
    shuffle : False keeps the stored order
    rank, world_size : this process's share for DDP: a contiguous slice of the epoch order (so each rank
        reads about 1/world_size of the row groups), equal length on every rank — padded by wrapping
        around to the start, or cut with ``drop_last``
    """

    def __init__(self, dataset: ShapeDataset, shuffle: bool = True, seed: int = 0, rank: int = 0,
                 world_size: int = 1, drop_last: bool = False):
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"need 0 <= rank < world_size, got rank={rank}, world_size={world_size}")
        self.groups = [np.asarray(g, dtype=np.int64) for g in dataset.row_groups]
        self.n = int(sum(len(g) for g in self.groups))
        if drop_last and self.n < world_size:
            raise ValueError(f"{self.n} shapes cannot be split over {world_size} ranks with drop_last")
        self.shuffle, self.seed, self.rank, self.world_size = shuffle, int(seed), rank, world_size
        self.drop_last = drop_last
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.n // self.world_size if self.drop_last else -(-self.n // self.world_size)

    def epoch_order(self) -> np.ndarray:
        """The whole epoch's order (all ranks), (n,) int64 positions into the dataset."""
        if not self.shuffle:
            return np.concatenate(self.groups)
        rng = np.random.default_rng(derive_seed(self.seed, "", f"row_groups:{self.epoch}"))
        return np.concatenate([rng.permutation(self.groups[g]) for g in rng.permutation(len(self.groups))])

    def __iter__(self):
        order = self.epoch_order()
        per = len(self)
        total = per * self.world_size
        if total > len(order):  # wrap around: every rank gets the same number of items
            order = np.resize(order, total)
        mine = order[self.rank * per:(self.rank + 1) * per]
        return iter(int(i) for i in mine)

