"""Prediction files: one loader and the naming rules shared by ``score recon``, ``score gen`` and the model package.

Loading
-------
:func:`load_prediction` reads one file into a :class:`Prediction`, in the file's own coordinates:

* meshes: ``.ply .obj .off .stl .glb .gltf`` (``geometry.io.MESH_SUFFIXES``) → ``vertices (V, 3) float64``,
  ``faces (F, 3) int64``; a ``.ply`` without faces is a point cloud;
* point clouds: ``.npy`` (an ``(N, 3)`` or ``(N, 6)`` array, the last three columns normals), ``.npz``
  (the first of the keys ``points, pointcloud, pc, xyz, surface_points``, else the first ``(N, 3|6)``
  array; normals from ``normals``/``normal`` when they match), ``.xyz`` (text, 3 or 6 columns)
  → ``points (N, 3) float64`` and ``normals (N, 3) float64`` or None.

A file that cannot be used raises :class:`PredictionError` with ``status`` ``"unreadable"`` (unparsable,
wrong shape, NaN/inf) or ``"empty"`` (no points, no faces' area); it is a per-file outcome, not a user
mistake, so it is *not* a :class:`~gem3d_bench.errors.UserError`.

Naming: reconstructions (``score recon``)
-----------------------------------------
Every file under the prediction folder (recursively) with a suffix in :data:`PREDICTION_SUFFIXES` is a
candidate, except hidden files and ``*.skeleton.npy`` (the predicted skeletons ``reconstruct --skeleton
predicted`` writes beside its meshes: inputs of the decoding, not reconstructions). It matches the reference shape ``shape_id`` by the first rule that applies:

1. its path relative to the folder without the suffix equals ``shape_id``
   (``02691156/1a2b.ply`` ↔ ``02691156/1a2b``; ``chairs/a.obj`` ↔ ``chairs/a`` for folder datasets);
2. its stem equals ``shape_id`` with ``/`` replaced by ``_`` (GEM3D: ``<synset>_<model_id>.ply``);
3. its stem is ``<dataset>_<split>_<id>`` with ``<id>`` the flattened shape_id or the model id;
4. its stem equals the model id (the last ``/`` component of ``shape_id``) when that id is unique;
5. its stem is ``<folder>_<rest>`` (``<folder>`` has no ``_``) with ``<rest>`` the flattened shape_id or
   the unique model id: GEM3D's released ``reconstruct_dataset.py`` names its outputs
   ``<folder>_<id>.ply``, e.g. ``00000000_1207667.ply`` for the Thingi10K file ``1207667``.

A user pattern (``score recon --match REGEX``, :func:`compile_match_pattern`) replaces these rules: a
regular expression with a named group ``id``, searched (``re.search``) in the file's relative path
without its suffix (POSIX separators); the ``id`` text matches a reference whose shape_id, flattened
shape_id or unique model id it equals. Files the pattern does not fit are unmatched.

Unmatched files are listed (the run goes on); of several files matching one shape the first in
sorted path order is used and the others are listed as duplicates. ``score recon`` then refuses
(a user mistake) when fewer than ``--min-coverage`` of the selected reference shapes (after
``--category``/``--split``) have a file, naming unmatched examples: a folder scored under the wrong
naming would otherwise give 0% coverage and exit 0.

Naming: generations (``score gen``)
-----------------------------------
Samples of one category are ``<root>/<name or synset>/**`` when such a subfolder exists, else the
files of ``<root>`` named ``<synset>-<seed>-<k>.ply`` / ``<name>-*`` / ``<name>_*`` (GEM3D's
generation outputs), else (one category only) every sample file of ``<root>``. Skeleton arrays
(``*_skel*``) and hidden files are ignored.

Seeds
-----
:func:`prediction_rng` gives the generator for sampling a prediction: ``derive_seed(seed, key, purpose)``
(blake2b of the three), with ``key`` the shape_id (recon) or the file name (gen), so a file's
points depend on the seed and its key only, not on the order of the files.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import UserError
from ..geometry.io import MESH_SUFFIXES

CLOUD_SUFFIXES = (".npy", ".npz", ".xyz")
PREDICTION_SUFFIXES = MESH_SUFFIXES + CLOUD_SUFFIXES
NPZ_POINT_KEYS = ("points", "pointcloud", "pc", "xyz", "surface_points")
NPZ_NORMAL_KEYS = ("normals", "normal")
STATUSES = ("unreadable", "empty")
_SYNSET_PREFIX = re.compile(r"^(\d{8})[-_]")


class PredictionError(Exception):
    """A prediction file that cannot be scored; ``status`` is ``"unreadable"`` or ``"empty"``."""

    def __init__(self, status: str, reason: str):
        assert status in STATUSES, status
        super().__init__(reason)
        self.status = status
        self.reason = reason


@dataclass(frozen=True)
class Prediction:
    """A loaded prediction: a mesh or a point cloud.

    vertices : (V, 3) float64 and faces : (F, 3) int64 for a mesh, else None
    points : (N, 3) float64 and normals : (N, 3) float64 or None for a point cloud, else None
    """

    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    points: np.ndarray | None = None
    normals: np.ndarray | None = None

    @property
    def is_mesh(self) -> bool:
        return self.faces is not None

    @property
    def coordinates(self) -> np.ndarray:
        """(V, 3) or (N, 3) float64: the mesh's vertices or the cloud's points."""
        return self.vertices if self.is_mesh else self.points

    def transformed(self, fn) -> "Prediction":
        """The same prediction with ``fn`` ((K, 3) float64 → (K, 3) float64) applied to its coordinates."""
        if self.is_mesh:
            return Prediction(vertices=fn(self.vertices), faces=self.faces)
        return Prediction(points=fn(self.points), normals=self.normals)


# --- loading ------------------------------------------------------------------------------------

def _split_normals(a: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray | None]:
    if a.ndim != 2 or a.shape[-1] not in (3, 6) or not np.issubdtype(a.dtype, np.number):
        raise PredictionError("unreadable", f"{what} has shape {a.shape}, dtype {a.dtype}; expected (N, 3) or (N, 6)")
    if a.shape[-1] == 6:
        return a[:, :3], a[:, 3:]
    return a, None


def _read_npz(p: Path) -> tuple[np.ndarray, np.ndarray | None]:
    with np.load(p, allow_pickle=False) as z:
        keys = list(z.keys())
        key = next((k for k in NPZ_POINT_KEYS if k in keys), None)
        if key is None:
            key = next((k for k in keys if z[k].ndim == 2 and z[k].shape[-1] in (3, 6)), None)
        if key is None:
            raise PredictionError("unreadable", f"npz has no (N, 3) point array (keys: {', '.join(keys)})")
        pts, normals = _split_normals(z[key], f"npz array {key!r}")
        nk = next((k for k in NPZ_NORMAL_KEYS if k in keys), None)
        if nk is not None:
            normals = z[nk]
    return pts, normals


def _read_cloud(p: Path) -> tuple[np.ndarray, np.ndarray | None]:
    suffix = p.suffix.lower()
    if p.is_file() and p.stat().st_size == 0:
        raise PredictionError("empty", "empty file (0 bytes)")
    if suffix in (".npz", ".npy"):
        with open(p, "rb") as f:
            magic = f.read(6)
        want = b"PK" if suffix == ".npz" else b"\x93NUMPY"  # zip archive / numpy array header
        if not magic.startswith(want):
            raise PredictionError("unreadable", f"not a {suffix} file (it does not start with {want!r})")
    try:
        if suffix == ".npz":
            pts, normals = _read_npz(p)
        elif suffix == ".npy":
            pts, normals = _split_normals(np.load(p, allow_pickle=False), "point array")
        else:
            pts, normals = _split_normals(np.loadtxt(p, ndmin=2), "xyz table")
    except PredictionError:
        raise
    except Exception as e:  # numpy raises anything from EOFError to ValueError on bad files
        raise PredictionError("unreadable", f"could not read {suffix} file: {type(e).__name__}: {e}") from None
    if normals is not None and np.shape(normals) != pts.shape:
        normals = None  # normals of another length belong to something else: ignore them
    return pts, normals


def _read_ply_points(p: Path) -> np.ndarray:
    import trimesh

    try:
        pts = np.asarray(trimesh.load(str(p), process=False).vertices, np.float64)
    except Exception as e:  # trimesh's parsers raise many types on bad files
        raise PredictionError("unreadable", f"could not read ply points: {type(e).__name__}: {e}") from None
    return pts.reshape(-1, 3)


def load_prediction(path: str | Path) -> Prediction:
    """Load one prediction file (mesh or point cloud; formats in the module docstring).

    path : a file with a suffix in :data:`PREDICTION_SUFFIXES`

    Returns a :class:`Prediction` in the file's coordinates (float64). Raises
    :class:`PredictionError` ("unreadable" or "empty") when the file cannot be used.
    """
    from ..geometry.io import MeshLoadError, load_mesh

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in PREDICTION_SUFFIXES:
        raise PredictionError("unreadable", f"unsupported suffix {suffix!r}; expected one of "
                                            f"{', '.join(PREDICTION_SUFFIXES)}")
    if suffix in CLOUD_SUFFIXES:
        pts, nrm = _read_cloud(p)
        pred = Prediction(points=np.asarray(pts, np.float64),
                          normals=None if nrm is None else np.asarray(nrm, np.float64))
    else:
        try:
            m = load_mesh(p)
            pred = Prediction(vertices=np.asarray(m.vertices, np.float64), faces=np.asarray(m.faces, np.int64))
        except MeshLoadError as e:
            msg = str(e)
            if suffix == ".ply" and "no faces" in msg:
                pred = Prediction(points=_read_ply_points(p))
            elif "empty" in msg or "no vertices" in msg or "zero surface area" in msg:
                raise PredictionError("empty", msg) from None
            else:
                raise PredictionError("unreadable", msg) from None
    if len(pred.coordinates) == 0:
        raise PredictionError("empty", "point cloud has no points")
    if not np.isfinite(pred.coordinates).all():
        raise PredictionError("unreadable", "coordinates contain NaN or inf")
    return pred


def prediction_rng(seed: int, key: str, purpose: str) -> np.random.Generator:
    """The generator for sampling one prediction: ``default_rng(derive_seed(seed, key, purpose))``."""
    from ..common.seeds import derive_seed

    return np.random.default_rng(derive_seed(int(seed), str(key), purpose))


# --- recon naming -------------------------------------------------------------------------------

SKELETON_SUFFIX = ".skeleton.npy"  # reconstruct's predicted skeletons (model/generate.py), never predictions


def _is_candidate(p: Path) -> bool:
    return (p.is_file() and p.suffix.lower() in PREDICTION_SUFFIXES and not p.name.startswith(".")
            and not p.name.lower().endswith(SKELETON_SUFFIX))


def list_prediction_files(root: str | Path, option: str = "--pred") -> list[Path]:
    """Every candidate prediction file under ``root`` (recursively), sorted. Raises UserError if no folder."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"{option} must be a folder of predictions, got {str(root)!r} (not a folder)")
    return sorted(p for p in root.rglob("*") if _is_candidate(p))


class ReconMatch(NamedTuple):
    """matched : {shape_id: path}; unmatched, duplicates : relative posix paths."""

    matched: dict[str, Path]
    unmatched: list[str]
    duplicates: list[str]


def compile_match_pattern(pattern: str | None) -> re.Pattern | None:
    """``--match`` text → compiled regex with a named group ``id``; UserError naming the pattern."""
    if pattern is None:
        return None
    try:
        rx = re.compile(pattern)
    except re.error as e:
        raise UserError(f"--match is not a valid regular expression: {pattern!r} ({e})") from None
    if "id" not in rx.groupindex:
        raise UserError(f"--match needs a named group 'id', e.g. '(?P<id>[0-9]+)', got {pattern!r}")
    return rx


def _id_lookup(rows: list[dict], models: list[str], model_count: dict[str, int]) -> dict[str, str]:
    """{shape_id, flattened shape_id, unique model id: shape_id} (the first spelling wins)."""
    out: dict[str, str] = {}
    for r, model in zip(rows, models):
        sid = str(r["shape_id"])
        for key in (sid, sid.replace("/", "_")) + ((model,) if model_count[model] == 1 else ()):
            out.setdefault(key, sid)
    return out


def match_recon_predictions(files: list[Path], root: str | Path, refs, pattern: str | re.Pattern | None = None
                            ) -> ReconMatch:
    """Assign prediction files to reference shapes by the rules of the module docstring.

    files : paths under ``root`` (sorted: the first match wins)
    refs : DataFrame with ``shape_id`` and, optionally, ``dataset`` and ``split`` columns
    pattern : a ``--match`` regex with a named group ``id`` (replaces the built-in rules), or None
    """
    root = Path(root)
    rows = refs.to_dict("records")
    models = [str(r["shape_id"]).rsplit("/", 1)[-1] for r in rows]
    model_count: dict[str, int] = {}
    for m in models:
        model_count[m] = model_count.get(m, 0) + 1
    ids = _id_lookup(rows, models, model_count)
    rx = compile_match_pattern(pattern) if isinstance(pattern, str) else pattern
    by_rule: list[dict[str, str]] = [{}, {}, {}, {}]
    for r, model in zip(rows, models):
        sid = str(r["shape_id"])
        flat = sid.replace("/", "_")
        by_rule[0][sid] = sid
        by_rule[1][flat] = sid
        ds, sp = r.get("dataset"), r.get("split")
        if isinstance(ds, str) and isinstance(sp, str):
            for tail in (flat, model):
                by_rule[2].setdefault(f"{ds}_{sp}_{tail}", sid)
        if model_count[model] == 1:
            by_rule[3][model] = sid

    def find(rel: Path, stem: str) -> str | None:
        path_key = rel.with_suffix("").as_posix()
        if rx is not None:
            m = rx.search(path_key)
            return None if m is None or m.group("id") is None else ids.get(m.group("id"))
        keys = (path_key, stem, stem, stem)
        sid = next((rule[k] for rule, k in zip(by_rule, keys) if k in rule), None)
        if sid is None and "_" in stem:  # rule 5: GEM3D's <folder>_<id>
            sid = ids.get(stem.split("_", 1)[1])
        return sid

    matched: dict[str, Path] = {}
    unmatched, dups = [], []
    for p in files:
        rel = p.relative_to(root)
        sid = find(rel, p.stem)
        if sid is None:
            unmatched.append(rel.as_posix())
        elif sid in matched:
            dups.append(rel.as_posix())
        else:
            matched[sid] = p
    return ReconMatch(matched, unmatched, dups)


# --- gen naming ---------------------------------------------------------------------------------

def _sample_files(folder: Path, recursive: bool) -> list[Path]:
    it = folder.rglob("*") if recursive else folder.iterdir()
    return sorted(p for p in it if _is_candidate(p) and "_skel" not in p.name)


def find_gen_samples(root: str | Path, synset: str | None, name: str, *, several: bool) -> list[Path]:
    """Sample files of one category by the rules of the module docstring.

    root : the samples folder; synset : ShapeNet synset id or None; name : category name ("all": every file)
    several : whether several categories are scored (then the last rule, "every file", is refused)

    Raises UserError naming the folder when no file fits.
    """
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"--samples folder does not exist: {root}")
    if name == "all":
        files = _sample_files(root, recursive=False)
        if not files:
            raise UserError(f"--category all: no sample files (meshes or point clouds) directly in {root}")
        return files
    keys = [k for k in (name, name.replace(" ", "_"), synset) if k]
    for k in keys:
        sub = root / k
        if sub.is_dir():
            files = _sample_files(sub, recursive=True)
            if not files:
                raise UserError(f"no sample files in {sub}")
            return files
    files = _sample_files(root, recursive=False)

    def starts(p: Path) -> bool:
        return any(p.name.lower().startswith(f"{k.lower()}{sep}") for k in keys for sep in "-_")

    prefixed = [p for p in files if _SYNSET_PREFIX.match(p.name) or starts(p)]
    if prefixed:
        mine = [p for p in prefixed if starts(p)]
        if not mine:
            raise UserError(f"no sample files for category {name!r} in {root} (expected a subfolder "
                            f"{name!r}/{synset!r} or files named '{synset or name}-*')")
        return mine
    if several:
        raise UserError(f"several categories requested but {root} has neither per-category subfolders nor "
                        f"category-prefixed file names")
    if not files:
        raise UserError(f"no sample files (meshes or point clouds) in {root}")
    return files
