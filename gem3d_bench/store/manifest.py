"""``OUT/manifest.json``: schema/toolkit versions, resolved config and hash, dependencies, dataset arrays."""
from __future__ import annotations

import json
import platform
from importlib import metadata
from pathlib import Path

import numpy as np

from ..common.atomic import write_json_atomic  # noqa: F401 (re-exported)
from ..errors import UserError
from .schema import SCHEMA_VERSION

MANIFEST = "manifest.json"


class CorruptDatasetError(UserError):
    """A dataset file (manifest or shard) cannot be read; the message names the file and the way out."""


DEPENDENCIES = ["numpy", "scipy", "pandas", "pyarrow", "trimesh", "pymeshlab", "embreex", "libigl", "open3d",
                "numba", "pykdtree", "scikit-image", "torch"]


def dependency_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for d in DEPENDENCIES:
        try:
            out[d] = metadata.version(d)
        except metadata.PackageNotFoundError:
            out[d] = None
    return out


def encode_array(a: np.ndarray) -> dict:
    return {"dtype": str(a.dtype), "shape": list(a.shape), "data": a.reshape(-1).tolist()}


def decode_array(d: dict) -> np.ndarray:
    return np.asarray(d["data"], dtype=d["dtype"]).reshape(d["shape"])




def read_manifest(out: Path) -> dict | None:
    p = Path(out) / MANIFEST
    if not p.is_file():
        return None
    try:
        with open(p) as f:
            m = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:  # truncated or overwritten: name the file
        raise CorruptDatasetError(f"{p} is corrupt ({type(e).__name__}: {e}); re-run the preprocess command "
                                  "with --overwrite to rebuild the dataset") from None
    if not isinstance(m, dict):
        raise CorruptDatasetError(f"{p} is not a gem3d-bench manifest (a JSON {type(m).__name__}, not an object); "
                                  "re-run the preprocess command with --overwrite to rebuild the dataset")
    return m


def provenance(manifest: dict) -> dict[str, str]:
    """The key-value metadata written into every Parquet file (small: no dataset arrays)."""
    keep = {k: manifest[k] for k in ("schema_version", "toolkit_version", "config", "config_hash",
                                     "listing_hash", "stage_fingerprints", "dependencies") if k in manifest}
    return {"gem3d_bench.kind": "shapes", "gem3d_bench.schema_version": str(SCHEMA_VERSION),
            "gem3d_bench.provenance": json.dumps(keep, sort_keys=True)}
