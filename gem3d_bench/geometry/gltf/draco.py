"""KHR_draco_mesh_compression through the optional ``DracoPy`` package (a capability check, not a hard import).

Without DracoPy a Draco primitive fails permanently naming the extension; it is never read as zeros.
"""
from __future__ import annotations

import numpy as np

from .container import GltfError

EXT = "KHR_draco_mesh_compression"


def draco_available() -> bool:
    """Whether the DracoPy decoder can be imported."""
    try:
        import DracoPy  # noqa: F401
    except ImportError:
        return False
    return True


def decode_draco(data: bytes, position_id: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """A Draco bitstream → (positions (V, 3) float64 in the accessor's stored units, faces (F, 3) int64).

    position_id : the Draco attribute id of POSITION (the extension's ``attributes.POSITION``)
    Quantised files keep their integer values here; the caller applies the accessor's ``normalized`` rule.
    """
    try:
        import DracoPy
    except ImportError:
        raise GltfError(f"{where} uses {EXT} and the Draco decoder is not installed "
                        "(pip install DracoPy)") from None
    try:
        mesh = DracoPy.decode(bytes(data))
    except Exception as e:  # DracoPy raises its own failure types on a bad stream
        raise GltfError(f"{where}: {EXT} stream does not decode ({type(e).__name__}: {e})") from None
    faces = np.asarray(getattr(mesh, "faces", None) if hasattr(mesh, "faces") else None)
    attr = mesh.get_attribute_by_unique_id(position_id) if hasattr(mesh, "get_attribute_by_unique_id") else None
    pts = np.asarray(attr["data"] if attr is not None else mesh.points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GltfError(f"{where}: {EXT} POSITION has shape {pts.shape}, expected (V, 3)")
    if faces is None or faces.ndim != 2 or faces.shape[1] != 3:
        raise GltfError(f"{where}: {EXT} stream has no triangle faces (a Draco point cloud)")
    return pts, faces.astype(np.int64)
