"""Stage ``watertight``: replace ``ctx.mesh`` by a solid, closed, manifold, outward-oriented mesh.

``ctx.source_mesh`` keeps the normalised input; the quality figures compare the two:

* ``chamfer_to_input_l1_mean`` — mean *unsquared* distance from ``quality_points`` area-uniform
  samples of the watertight surface to the input surface (the normalised input's triangles,
  without the hole patches; exact point–triangle distances through a spatial hash of the
  triangles, :func:`gem3d_bench.geometry.distance.points_mesh_distance`);
* ``chamfer_from_input_l1_mean`` — the same from input-surface samples to the watertight surface
  (large where the input has internal faces that the solid swallows);
* ``chamfer_l1_sym`` — the halved sum of the two;
* ``dist_to_input_max`` — the largest of the watertight→input sample distances.

Frame: every vertex is clamped into the dataset's frame ``[-h, h]^3`` (``h = frame_half_extent``). The
offset surface lies up to ``offset`` (a quarter or half voxel, 1/1024 or 1/512 at the default 256 grid)
outside the input, and normalised inputs touch the frame, so without the clamp the mesh, and every
point sampled from it or found on it, stuck out of the frame by that much (on chairs along the height
axis). The clamp flattens only that sliver, where the surface is a cap over the frame's face; it keeps
the connectivity (genus, closedness) and moves a vertex only by how far it stuck out (the offset, or
a little more where decimation placed it); shrinking the
normalisation instead would change every shape's scale by a shape-dependent amount.

Genus and component count are those of :func:`gem3d_bench.geometry.topology.mesh_topology`
after dropping specks below ``speck_voxels`` voxels (bounding-box diagonal).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry.sampling import sample_surface
from ...geometry.topology import merge_vertices, mesh_topology
from ...geometry.decimate import decimate
from ...geometry.distance import points_mesh_distance
from ...geometry.watertight import DEFAULT_CLOSE_VOXELS, DEFAULT_RESOLUTION, make_watertight, signed_volume
from ...store.schema import Column
from ..stage import ShapeContext, StageError, StageSpec, register_stage


@dataclass(frozen=True)
class WatertightConfig:
    resolution: int = DEFAULT_RESOLUTION  # grid cells across the frame's cube side
    offset_voxels: float | str = "auto"  # voxels; "auto": 0.25 for closed inputs, else 0.5 (make_watertight)
    keep_if_closed: bool = False  # keep inputs that are closed, manifold, oriented, self-intersection free
    max_faces: int = 200_000  # decimate above (GEM3D: <= 200k faces)
    speck_voxels: float = 2.0  # drop components with a bounding-box diagonal below this many voxels
    hole_max_edges: int = 16  # patch boundary loops up to this many edges (0 = never) ...
    hole_max_area_fraction: float = 0.1  # ... whose patch is at most this fraction of their component's area
    quality_points: int = 10_000  # samples per direction for the distance figures
    # open inputs: seal tunnels that a fill through nodes farther than this (voxels) cannot pass, i.e.
    # cracks narrower than about twice this between patches (0 = off; make_watertight, geometry/closing.py)
    close_voxels: float = DEFAULT_CLOSE_VOXELS
    # issue #26: near copies of faces (a zero-thickness double layer) are one sheet; cracks between patches
    # narrower than the closing width get bridges, so the junctions of such cracks are sealed too
    double_layers: bool = True
    bridge_gaps: bool = True
    # False: the mesh is handed on to later stages but mesh_vertices / mesh_faces are not stored (a training
    # store: the model never reads them; score recon then refuses the dataset as a reference)
    store_mesh: bool = True

    # fields that choose which columns are stored, not their values: out of the stage fingerprint, and out of the
    # hashed config at their default (pipelines/fingerprint.py: stage_config_dict)
    STORAGE_OPTIONS = ("store_mesh",)

    def __post_init__(self):
        if self.resolution < 8:
            raise ValueError(f"resolution must be >= 8, got {self.resolution}")
        if self.offset_voxels != "auto" and not (isinstance(self.offset_voxels, (int, float))
                                                 and 0.1 <= self.offset_voxels <= 2.0):
            raise ValueError(f"offset_voxels must be 'auto' or a number in [0.1, 2], got {self.offset_voxels!r}")
        if self.max_faces < 4:
            raise ValueError(f"max_faces must be >= 4, got {self.max_faces}")
        if self.speck_voxels < 0:
            raise ValueError(f"speck_voxels must be >= 0, got {self.speck_voxels}")
        if self.hole_max_edges < 0 or not 0 <= self.hole_max_area_fraction <= 1:
            raise ValueError(f"need hole_max_edges >= 0 and 0 <= hole_max_area_fraction <= 1, got "
                             f"{self.hole_max_edges}, {self.hole_max_area_fraction}")
        if not (isinstance(self.close_voxels, (int, float)) and 0 <= self.close_voxels <= 8):
            raise ValueError(f"close_voxels must be a number in [0, 8] (0 = off), got {self.close_voxels!r}")
        if self.quality_points < 1:
            raise ValueError(f"quality_points must be >= 1, got {self.quality_points}")


def closed_clean(mesh) -> tuple[np.ndarray, np.ndarray] | None:
    """The vertex-merged mesh when it is closed, manifold, oriented, intersection free; else None.

    mesh : trimesh.Trimesh with vertices (V, 3) float and faces (F, 3) int (a raw STL is a triangle soup)
    Returns (vertices (V', 3) float64, faces (F, 3) int64) or None.

    Every test runs on the merged mesh: on the soup no two faces share a vertex, so meshlab's
    self-intersection test (which skips faces sharing a vertex) flags every pair of neighbours and no
    STL was ever kept. Also refused: non-positive volume (inward orientation) and zero-area faces
    (their normals are undefined downstream).
    """
    import pymeshlab

    v, f = merge_vertices(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    if len(f) == 0:
        return None
    t = mesh_topology((v, f), merge=False, speck_size=0.0)
    if not (t["is_watertight"] and t["is_vertex_manifold"] and t["is_winding_consistent"] and t["genus"] >= 0):
        return None
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    if not (np.linalg.norm(cross, axis=1) > 0).all():
        return None
    if np.einsum("ij,ij->", a, cross) <= 0:  # 6 x signed volume (divergence theorem)
        return None
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, f.astype(np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    return (v, f) if ms.current_mesh().selected_face_number() == 0 else None


def _distances(points: np.ndarray, mesh) -> np.ndarray:
    """points : (P, 3) → (P,) float64 exact distance to the mesh's triangles (spatial hash, numba)."""
    return points_mesh_distance(points, mesh.vertices, mesh.faces)


def run(ctx: ShapeContext, cfg: WatertightConfig) -> None:
    import trimesh

    src = ctx.mesh
    if src is None:
        raise StageError("no mesh to watertight (load/normalize did not run)")
    half = float(ctx.data.get("frame_half_extent", 0.5))
    voxel = 2.0 * half / cfg.resolution
    kept = False
    info = {"holes_patched": 0, "faces_marching_cubes": 0, "decimation": "none", "handles_closed": 0,
            "input_duplicate_faces": 0, "double_layer_faces": 0, "gap_bridges": 0}  # a kept closed input has none
    clean = closed_clean(src) if cfg.keep_if_closed else None
    if clean is not None:
        v, f = clean
        if len(f) > cfg.max_faces:
            v, f, info["decimation"] = decimate(v, f, cfg.max_faces)
        out = trimesh.Trimesh(v, f, process=False, validate=False)
        kept = True
    else:
        try:
            out, info = make_watertight(src, resolution=cfg.resolution, half_extent=half,
                                        offset_voxels=cfg.offset_voxels, hole_max_edges=cfg.hole_max_edges,
                                        hole_max_area_fraction=cfg.hole_max_area_fraction,
                                        max_faces=cfg.max_faces, speck_voxels=cfg.speck_voxels,
                                        close_voxels=cfg.close_voxels, double_layers=cfg.double_layers,
                                        bridge_gaps=cfg.bridge_gaps)
        except ValueError as e:
            raise StageError(f"watertighting failed: {e}") from None
    # the offset surface bulges past the frame where the input touches it: clamp (module docstring)
    # rounded to the stored float32 so later stages see what the dataset holds (an incremental re-run
    # rebuilds this mesh from its columns and must give the same results)
    out = trimesh.Trimesh(np.clip(np.asarray(out.vertices, np.float64), -half, half).astype(np.float32)
                          .astype(np.float64), out.faces, process=False,
                          validate=False)
    topo = mesh_topology(out, merge=False, speck_size=cfg.speck_voxels * voxel)
    volume = float(signed_volume(out.vertices, out.faces))  # trimesh's volume: mass properties, 10x the cost
    if not (topo["is_watertight"] and topo["is_winding_consistent"] and volume > 0):
        raise StageError(f"watertight result is not closed and outward oriented (watertight="
                         f"{topo['is_watertight']}, consistent={topo['is_winding_consistent']}, volume={volume:.3g})")
    rng = ctx.rng("watertight")
    base = ctx.source_mesh if ctx.source_mesh is not None else src
    try:
        p_out, _, _ = sample_surface(out, cfg.quality_points, rng)
        p_in, _, _ = sample_surface(base, cfg.quality_points, rng)
    except ValueError as e:
        raise StageError(f"cannot sample for quality figures: {e}") from None
    d_to = _distances(p_out, base)
    d_from = _distances(p_in, out)
    ctx.mesh = out
    ctx.data["topology"] = (out, topo)  # finalize reuses it while ctx.mesh is this mesh (saves ~0.5 s)
    r = ctx.row
    if cfg.store_mesh:
        r["mesh_vertices"] = np.asarray(out.vertices, dtype=np.float32)
        r["mesh_faces"] = np.asarray(out.faces, dtype=np.int32)
    r["watertight_num_components"] = int(topo["num_components"])
    r["watertight_num_specks"] = int(topo["num_specks"])
    r["volume"] = volume
    r["mesh_area"] = float(out.area)
    r["chamfer_to_input_l1_mean"] = float(d_to.mean())
    r["chamfer_from_input_l1_mean"] = float(d_from.mean())
    r["chamfer_l1_sym"] = 0.5 * float(d_to.mean() + d_from.mean())
    r["dist_to_input_max"] = float(d_to.max())
    r["watertight_kept_input"] = kept
    r["watertight_holes_patched"] = int(info["holes_patched"])
    r["watertight_handles_closed"] = int(info["handles_closed"])
    r["input_duplicate_faces"] = int(info["input_duplicate_faces"])
    r["watertight_double_layer_faces"] = int(info["double_layer_faces"])
    r["watertight_gap_bridges"] = int(info["gap_bridges"])
    r["watertight_mc_faces"] = int(info["faces_marching_cubes"])
    r["watertight_decimation"] = str(info["decimation"])


def columns(cfg: WatertightConfig) -> list[Column]:
    mesh = [
        Column("mesh_vertices", "float32", (-1, 3), doc="watertight mesh vertices (normalised frame)"),
        Column("mesh_faces", "int32", (-1, 3), doc="watertight mesh triangles, outward oriented"),
    ]
    return (mesh if cfg.store_mesh else []) + [
        Column("watertight_num_components", "int64", doc="components of the watertight mesh (specks dropped)"),
        Column("watertight_num_specks", "int64", doc="components below speck_voxels ignored by the counts"),
        Column("volume", "float64", doc="enclosed volume of the watertight mesh (frame units³)"),
        Column("mesh_area", "float64", doc="surface area of the watertight mesh (frame units²)"),
        Column("chamfer_to_input_l1_mean", "float64",
               doc="mean unsquared distance, watertight-surface samples → input surface"),
        Column("chamfer_from_input_l1_mean", "float64",
               doc="mean unsquared distance, input-surface samples → watertight surface"),
        Column("chamfer_l1_sym", "float64", doc="(chamfer_to_input_l1_mean + chamfer_from_input_l1_mean) / 2"),
        Column("dist_to_input_max", "float64", doc="max distance, watertight-surface samples → input surface"),
        Column("watertight_kept_input", "bool", doc="keep_if_closed kept the input mesh as it was"),
        Column("watertight_holes_patched", "int64", doc="small boundary loops patched before the distance field"),
        Column("watertight_handles_closed", "int64",
               doc="tunnels sealed by the closing (genus of the plain fill's solid minus the result's; 0 when off)"),
        Column("input_duplicate_faces", "int64",
               doc="input faces that repeat another face's vertices (either orientation; double-sided models)"),
        Column("watertight_double_layer_faces", "int64",
               doc="faces dropped as near copies of another (a zero-thickness double layer kept as one sheet)"),
        Column("watertight_gap_bridges", "int64",
               doc="bridge triangles spanning cracks between patches narrower than the closing width"),
        Column("watertight_mc_faces", "int64", doc="marching-cubes faces before decimation"),
        Column("watertight_decimation", "string", doc="none | ok | partial | skipped"),
    ]


register_stage(StageSpec("watertight", WatertightConfig, run, columns,
                         doc="solid watertight mesh: narrow-band distance, flood fill, marching cubes, decimation"))
