"""glTF 2.0 / GLB scene loading (see :mod:`.scene` for what is read and how).

``load_gltf(path)`` → :class:`GltfScene` (world-space triangles, node / mesh counts, dropped primitives,
``asset.extras``); ``read_json_chunk(path)`` reads only the JSON (for licences at listing time).
"""
from __future__ import annotations

from .container import GltfError, read_json_chunk  # noqa: F401
from .draco import draco_available  # noqa: F401
from .scene import GltfScene, load_gltf  # noqa: F401
