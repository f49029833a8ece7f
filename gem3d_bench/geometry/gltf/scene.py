"""A glTF 2.0 scene flattened to one triangle soup in world coordinates.

* The default scene (``scene``, else the first; a file without scenes draws its root nodes) is walked
  from its roots; each node's local matrix (``matrix``, else T·R·S) is composed down the tree, so
  roots such as Sketchfab's Z-up → Y-up matrix are applied.
* A mesh used by several nodes is placed once per node; ``EXT_mesh_gpu_instancing`` places it once
  per instance (T·R·S from the TRANSLATION / ROTATION / SCALE accessors) under the node's transform.
* Triangle strips and fans become triangle lists; points, lines, line loops and line strips are
  dropped and counted (``dropped_primitives``). A negative-determinant placement flips the winding.
* Positions are read through the accessor rules of :mod:`.container` (sparse accessors,
  ``KHR_mesh_quantization``: normalised integers rescaled, plain integers taken as values and rescaled by
  the node transform), Draco through :mod:`.draco`, meshopt through :mod:`.meshopt`.
* Skinned meshes are posed by linear blend skinning with the joints' stored node transforms (the file's
  pose with no animation applied; the bind pose where the file stores its joints at bind). Morph targets
  are not applied: the base mesh (its bind pose), whatever ``weights`` say.
* An extension listed in ``extensionsRequired`` that changes geometry and is not implemented fails
  naming it; material, texture and light extensions are ignored.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .container import Document, GltfError

IMPLEMENTED = {"KHR_mesh_quantization", "KHR_draco_mesh_compression", "EXT_meshopt_compression",
               "EXT_mesh_gpu_instancing"}
# extensions that only change appearance: safe to ignore for geometry
IGNORED_PREFIXES = ("KHR_materials_", "KHR_texture_", "EXT_texture_", "KHR_lights_", "MSFT_texture_",
                    "EXT_lights_", "KHR_xmp", "KHR_animation_pointer", "EXT_materials_")
MODE_NAMES = {0: "points", 1: "lines", 2: "line_loop", 3: "line_strip", 4: "triangles", 5: "triangle_strip",
              6: "triangle_fan"}
MAX_DEPTH = 1024


@dataclass
class GltfScene:
    """The flattened scene.

    vertices : (V, 3) float64 world coordinates; faces : (F, 3) int64 triangles
    num_nodes : nodes reached from the scene's roots; num_meshes : distinct meshes drawn;
    num_placements : mesh placements (per node, times GPU instances)
    dropped_primitives : primitives not made of triangles (points, lines), per placement; by mode in
    ``dropped_by_mode``; extras : ``asset.extras`` (Sketchfab: author, license, source, title)
    notes : what was approximated (skinning, morph targets ignored)
    """

    vertices: np.ndarray
    faces: np.ndarray
    num_nodes: int = 0
    num_meshes: int = 0
    num_placements: int = 0
    dropped_primitives: int = 0
    dropped_by_mode: dict[str, int] = field(default_factory=dict)
    extras: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """q : (..., 4) float64 quaternions (x, y, z, w), normalised here → (..., 3, 3) rotation matrices."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / np.where(n == 0, 1.0, n)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def trs_matrix(t=None, r=None, s=None, n: int | None = None) -> np.ndarray:
    """T·R·S as (4, 4) float64 (or (n, 4, 4) from (n, 3) / (n, 4) arrays)."""
    shape = () if n is None else (n,)
    m = np.zeros(shape + (4, 4))
    rot = quat_matrix(np.broadcast_to(np.asarray(r, np.float64), shape + (4,))) if r is not None else \
        np.broadcast_to(np.eye(3), shape + (3, 3))
    scale = np.broadcast_to(np.asarray(s, np.float64), shape + (3,)) if s is not None else np.ones(shape + (3,))
    m[..., :3, :3] = rot * scale[..., None, :]
    if t is not None:
        m[..., :3, 3] = np.broadcast_to(np.asarray(t, np.float64), shape + (3,))
    m[..., 3, 3] = 1.0
    return m


def node_matrix(node: dict, index: int) -> np.ndarray:
    """A node's local (4, 4) matrix (column-major ``matrix``, else T·R·S)."""
    if "matrix" in node:
        m = np.asarray(node["matrix"], np.float64)
        if m.shape != (16,) or not np.isfinite(m).all():
            raise GltfError(f"nodes[{index}].matrix is not 16 finite numbers")
        return m.reshape(4, 4).T
    parts = {}
    for key, n in (("translation", 3), ("rotation", 4), ("scale", 3)):
        if key in node:
            v = np.asarray(node[key], np.float64)
            if v.shape != (n,) or not np.isfinite(v).all():
                raise GltfError(f"nodes[{index}].{key} is not {n} finite numbers")
            parts[key] = v
    return trs_matrix(parts.get("translation"), parts.get("rotation"), parts.get("scale"))


def check_extensions(doc: dict) -> None:
    for ext in doc.get("extensionsRequired") or []:
        if ext in IMPLEMENTED or str(ext).startswith(IGNORED_PREFIXES):
            continue
        raise GltfError(f"the file requires extension {ext}, which this loader does not implement")


def _scene_roots(doc: Document) -> list[int]:
    scenes = doc.items("scenes")
    if scenes:
        s = doc.doc.get("scene", 0)
        return list(doc.item("scenes", s).get("nodes") or [])
    children = {c for n in doc.items("nodes") for c in (n.get("children") or [])}
    return [i for i in range(len(doc.items("nodes"))) if i not in children]


def _instance_matrices(doc: Document, node: dict, index: int) -> np.ndarray | None:
    ext = (node.get("extensions") or {}).get("EXT_mesh_gpu_instancing")
    if not ext:
        return None
    attrs = ext.get("attributes") or {}
    arrays = {k: doc.accessor(attrs[k]) for k in ("TRANSLATION", "ROTATION", "SCALE") if k in attrs}
    if not arrays:
        raise GltfError(f"nodes[{index}]: EXT_mesh_gpu_instancing without TRANSLATION, ROTATION or SCALE")
    counts = {len(a) for a in arrays.values()}
    if len(counts) != 1:
        raise GltfError(f"nodes[{index}]: EXT_mesh_gpu_instancing attributes have different counts {sorted(counts)}")
    n = counts.pop()
    return trs_matrix(arrays.get("TRANSLATION"), arrays.get("ROTATION"), arrays.get("SCALE"), n=n)


def _triangles(idx: np.ndarray, mode: int, where: str) -> np.ndarray:
    """Index list of a triangle primitive → (F, 3) int64."""
    n = len(idx)
    if mode == 4:
        if n % 3:
            raise GltfError(f"{where}: {n} triangle indices, not a multiple of 3")
        return idx.reshape(-1, 3)
    if n < 3:
        return np.zeros((0, 3), np.int64)
    i = np.arange(n - 2)
    if mode == 5:  # strip: (v_i, v_{i+1+i%2}, v_{i+2-i%2})
        return np.stack([idx[i], idx[i + 1 + i % 2], idx[i + 2 - i % 2]], axis=1)
    return np.stack([idx[i + 1], idx[i + 2], np.full(n - 2, idx[0])], axis=1)  # fan


class _Builder:
    def __init__(self, doc: Document, max_faces: int | None):
        self.doc = doc
        self.max_faces = max_faces
        self.verts: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.nv = self.nf = 0
        self.meshes: set[int] = set()
        self.placements = 0
        self.dropped: dict[str, int] = {}
        self.notes: set[str] = set()
        self._prims: dict[tuple[int, int], tuple[np.ndarray, np.ndarray] | None] = {}

    def primitive(self, mi: int, pi: int, prim: dict) -> tuple[np.ndarray, np.ndarray] | None:
        """(positions (V, 3) float64 in mesh space, faces (F, 3) int64), cached per primitive; None = dropped."""
        key = (mi, pi)
        if key in self._prims:
            return self._prims[key]
        where = f"meshes[{mi}].primitives[{pi}]"
        mode = prim.get("mode", 4)
        if mode not in MODE_NAMES:
            raise GltfError(f"{where}: unknown mode {mode!r}")
        attrs = prim.get("attributes") or {}
        if mode < 4 or "POSITION" not in attrs:
            self._prims[key] = None
            return None
        if prim.get("targets"):
            self.notes.add("morph targets not applied (base mesh)")
        draco = (prim.get("extensions") or {}).get("KHR_draco_mesh_compression")
        acc = self.doc.item("accessors", attrs["POSITION"])
        if draco is not None:
            from .container import NORMALIZE_DIVISOR
            from .draco import decode_draco

            pid = (draco.get("attributes") or {}).get("POSITION")
            if pid is None:
                raise GltfError(f"{where}: KHR_draco_mesh_compression has no POSITION attribute id")
            pos, tri = decode_draco(self.doc.buffer_view(int(draco.get("bufferView", -1))), int(pid), where)
            if acc.get("normalized") and acc.get("componentType") in NORMALIZE_DIVISOR:
                pos = pos / NORMALIZE_DIVISOR[acc["componentType"]]
                if acc["componentType"] in (5120, 5122):
                    np.maximum(pos, -1.0, out=pos)
            if mode != 4:
                tri = _triangles(tri.reshape(-1), mode, where)
        else:
            pos = self.doc.accessor(attrs["POSITION"])
            if pos.shape[1] != 3:
                raise GltfError(f"{where}: POSITION has {pos.shape[1]} components, expected 3")
            if "indices" in prim:
                idx = self.doc.accessor(prim["indices"], as_float=False).reshape(-1).astype(np.int64)
            else:
                idx = np.arange(len(pos), dtype=np.int64)
            tri = _triangles(idx, mode, where)
        if len(tri) and (tri.min() < 0 or tri.max() >= len(pos)):
            raise GltfError(f"{where}: index {int(tri.max())} out of range for {len(pos)} vertices")
        self._prims[key] = (pos, tri)
        return pos, tri

    def skin(self, node: dict, prim: dict, pos: np.ndarray, world_of) -> np.ndarray | None:
        """Positions posed by linear blend skinning with the joints' node transforms, or None (not skinned)."""
        attrs = prim.get("attributes") or {}
        if "skin" not in node or "JOINTS_0" not in attrs or "WEIGHTS_0" not in attrs or \
                (prim.get("extensions") or {}).get("KHR_draco_mesh_compression"):
            return None
        skin = self.doc.item("skins", node["skin"])
        joints = list(skin.get("joints") or [])
        if not joints:
            return None
        ibm = (self.doc.accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
               if "inverseBindMatrices" in skin else np.broadcast_to(np.eye(4), (len(joints), 4, 4)))
        if len(ibm) < len(joints):
            raise GltfError(f"skins[{node['skin']}]: {len(ibm)} inverse bind matrices for {len(joints)} joints")
        jm = np.stack([world_of(j) @ ibm[k] for k, j in enumerate(joints)])
        js = self.doc.accessor(attrs["JOINTS_0"], as_float=False).astype(np.int64)
        ws = self.doc.accessor(attrs["WEIGHTS_0"])
        if len(js) != len(pos) or len(ws) != len(pos) or js.shape[1] != 4 or ws.shape[1] != 4:
            raise GltfError("skinned primitive: JOINTS_0 / WEIGHTS_0 do not match POSITION")
        if js.max(initial=0) >= len(joints):
            raise GltfError(f"skinned primitive: joint index {int(js.max())} out of range ({len(joints)} joints)")
        wsum = ws.sum(axis=1, keepdims=True)
        ws = ws / np.where(wsum == 0, 1.0, wsum)
        m = np.einsum("vk,vkij->vij", ws, jm[js])
        self.notes.add("skinned mesh posed with its joints' stored node transforms")
        return np.einsum("vij,vj->vi", m[:, :3, :3], pos) + m[:, :3, 3]

    def place(self, pos: np.ndarray, tri: np.ndarray, mats: np.ndarray) -> None:
        """Add ``tri`` over ``pos`` once per (4, 4) matrix of ``mats`` (k, 4, 4)."""
        add = len(tri) * len(mats)
        if self.max_faces is not None and self.nf + add > self.max_faces:
            raise GltfError(f"scene has over {self.max_faces} faces (the limit) after placing "
                            f"{self.placements + len(mats)} mesh instance(s)")
        world = np.einsum("kij,vj->kvi", mats[:, :3, :3], pos) + mats[:, None, :3, 3]
        flip = np.linalg.det(mats[:, :3, :3]) < 0
        f = np.broadcast_to(tri, (len(mats),) + tri.shape).copy()
        f[flip] = f[flip][:, :, [0, 2, 1]]
        f += (self.nv + np.arange(len(mats)) * len(pos))[:, None, None]
        self.verts.append(world.reshape(-1, 3))
        self.faces.append(f.reshape(-1, 3))
        self.nv += len(mats) * len(pos)
        self.nf += add


def load_gltf(path: str | os.PathLike, *, max_faces: int | None = None) -> GltfScene:
    """Load a ``.gltf`` / ``.glb`` file as one flattened scene (see the module docstring).

    path : the file (a ``.gltf``'s buffers are resolved next to it)
    max_faces : stop with GltfError once the placed triangles exceed it (before building them)

    Raises GltfError naming the reason (an unimplemented extension, a missing decoder, a bad accessor …).
    """
    doc = Document.open(Path(path))
    check_extensions(doc.doc)
    nodes = doc.items("nodes")
    b = _Builder(doc, max_faces)
    world: dict[int, np.ndarray] = {}

    # walk the tree: world matrices of every reachable node (cycles and depth refused)
    stack = [(r, np.eye(4), 0, ()) for r in reversed(_scene_roots(doc))]
    order = []
    while stack:
        i, parent, depth, path_ = stack.pop()
        node = doc.item("nodes", i)
        if i in path_:
            raise GltfError(f"nodes[{i}] is its own ancestor (a cycle in the node tree)")
        if depth > MAX_DEPTH:
            raise GltfError(f"node tree deeper than {MAX_DEPTH}")
        m = parent @ node_matrix(node, i)
        world.setdefault(i, m)
        order.append((i, m))
        for c in reversed(node.get("children") or []):
            stack.append((c, m, depth + 1, path_ + (i,)))

    def world_of(j: int) -> np.ndarray:
        if j in world:
            return world[j]
        # a joint outside the scene: its own chain from the roots of the node list
        parents = {c: p for p, n in enumerate(nodes) for c in (n.get("children") or [])}
        m, k, seen = np.eye(4), j, set()
        while k is not None and k not in seen:
            seen.add(k)
            m = node_matrix(doc.item("nodes", k), k) @ m
            k = parents.get(k)
        world[j] = m
        return m

    for i, m in order:
        node = nodes[i]
        if "mesh" not in node:
            continue
        mi = node["mesh"]
        mesh = doc.item("meshes", mi)
        inst = _instance_matrices(doc, node, i)
        mats = m[None] if inst is None else m[None] @ inst
        b.meshes.add(mi)
        for pi, prim in enumerate(mesh.get("primitives") or []):
            got = b.primitive(mi, pi, prim)
            if got is None:
                name = MODE_NAMES.get(prim.get("mode", 4), "?")
                b.dropped[name] = b.dropped.get(name, 0) + len(mats)
                continue
            pos, tri = got
            posed = b.skin(node, prim, pos, world_of)
            if posed is not None:  # skinning replaces the node's own transform (glTF 2.0 §3.7.3)
                b.place(posed, tri, np.eye(4)[None] if inst is None else inst)
            else:
                b.place(pos, tri, mats)
        b.placements += len(mats)
    extras = (doc.doc.get("asset") or {}).get("extras")
    verts = np.concatenate(b.verts) if b.verts else np.zeros((0, 3))
    faces = np.concatenate(b.faces) if b.faces else np.zeros((0, 3), np.int64)
    return GltfScene(vertices=verts, faces=faces, num_nodes=len(order), num_meshes=len(b.meshes),
                     num_placements=b.placements, dropped_primitives=sum(b.dropped.values()),
                     dropped_by_mode=dict(sorted(b.dropped.items())),
                     extras=extras if isinstance(extras, dict) else {}, notes=sorted(b.notes))
