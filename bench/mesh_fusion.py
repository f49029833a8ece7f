"""Reference watertighting in the style of Occupancy Networks' mesh-fusion (Stutz & Geiger), with open3d.

Usage (normally imported by bench/watertight.py): .venv/bin/python bench/mesh_fusion.py MESH [--resolution 256]

The pipeline of davidstutz/mesh-fusion (``1_scale.py`` + ``2_fusion.py``, the one Occupancy Networks
used on ShapeNet), re-written here on open3d, with its published settings:

1. scale the mesh into [-0.5, 0.5]^3 with a relative padding of 0.1 on each side (longest side 1/1.2);
2. render 100 depth maps, cameras on a Fibonacci sphere at distance 1 from the centre, looking at it,
   640 x 640 pixels, focal length 640, principal point (320, 320), clipping planes 0.25 and 1.75;
   pixels with no hit keep the far plane (an OpenGL depth buffer cleared to 1) so they carve free space;
3. offset each map towards the camera by 1.5 voxels and grey-erode it with a 3 x 3 window: both thicken
   the shape (mesh-fusion's own measure against thin parts vanishing in the fusion);
4. fuse the maps into a TSDF on a 256^3 grid over the cube (voxel 1/256, truncation 10 voxels);
5. marching cubes at level 0, then back to the input's frame (undo the padding).

Here depth maps come from ``open3d.t.geometry.RaycastingScene`` (no OpenGL, no display) and the fusion
is ``open3d.pipelines.integration.UniformTSDFVolume``. Differences from the original, on purpose: the
marching-cubes vertices sit at voxel centres (the original puts voxel i at i/256 - 0.5, half a voxel
off), and the camera roll about the viewing axis differs (irrelevant for depth fusion).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

N_VIEWS = 100
IMAGE_SIZE = 640
FOCAL = 640.0
PRINCIPAL = 320.0
PADDING = 0.1
RESOLUTION = 256
DEPTH_OFFSET_VOXELS = 1.5
TRUNCATION_VOXELS = 10.0
Z_NEAR, Z_FAR = 0.25, 1.75


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) float64 unit vectors, evenly spread by the golden-angle spiral (mesh-fusion's view set)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    i = np.arange(n, dtype=np.float64)
    y = (i + 0.5) * (2.0 / n) - 1.0
    r = np.sqrt(np.maximum(1.0 - y * y, 0.0))
    phi = ((i + 1.0) % n) * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([np.cos(phi) * r, y, np.sin(phi) * r], axis=1)


def view_rotations(n: int) -> np.ndarray:
    """(n, 3, 3) float64 world-to-camera rotations; camera k sits at -R[k].T @ (0, 0, 1), distance 1.

    The camera looks along its +z axis at the origin (x_cam = R x_world + (0, 0, 1)), from the points
    of :func:`fibonacci_sphere`.
    """
    pts = fibonacci_sphere(n)
    rots = np.empty((n, 3, 3))
    for k, p in enumerate(pts):
        z = -p  # viewing direction: from the camera at p towards the centre
        up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(up, z)
        x /= np.linalg.norm(x)
        rots[k] = np.stack([x, np.cross(z, x), z])
    return rots


def _pixel_directions(size: int, focal: float, principal: float) -> np.ndarray:
    """(size, size, 3) float64 camera-frame ray directions with z = 1 (so a hit's t is its depth).

    Pixel (row v, column u) looks through (u - cx) / f, (v - cy) / f: open3d's integration rounds a
    projected voxel to the nearest pixel, so the ray must pass through the pixel's integer position.
    """
    u = (np.arange(size, dtype=np.float64) - principal) / focal
    uu, vv = np.meshgrid(u, u, indexing="xy")
    return np.stack([uu, vv, np.ones_like(uu)], axis=-1)


def render_depths(vertices: np.ndarray, faces: np.ndarray, rotations: np.ndarray, *, size: int = IMAGE_SIZE,
                  focal: float = FOCAL, principal: float = PRINCIPAL, voxel: float = 1.0 / RESOLUTION,
                  depth_offset_voxels: float = DEPTH_OFFSET_VOXELS) -> np.ndarray:
    """(n_views, size, size) float32 depth maps of a mesh already in the padded frame.

    vertices (V, 3) float, faces (F, 3) int, rotations (n_views, 3, 3) from :func:`view_rotations`.
    Hits outside [Z_NEAR, Z_FAR] and misses read Z_FAR; every map is then moved towards the camera
    by ``depth_offset_voxels * voxel`` and grey-eroded with a 3 x 3 window (as mesh-fusion does).
    """
    import open3d as o3d
    from scipy import ndimage

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    d_cam = _pixel_directions(size, focal, principal).reshape(-1, 3)
    out = np.empty((len(rotations), size, size), np.float32)
    for k, rot in enumerate(rotations):
        origin = -rot.T @ np.array([0.0, 0.0, 1.0])
        rays = np.empty((len(d_cam), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = d_cam @ rot  # rows of R^T d: camera frame → world
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(size, size)
        t = np.where((t >= Z_NEAR) & (t <= Z_FAR), t, Z_FAR)
        out[k] = ndimage.grey_erosion(t - depth_offset_voxels * voxel, size=(3, 3))
    return out


def fuse_depths(depths: np.ndarray, rotations: np.ndarray, *, resolution: int = RESOLUTION,
                truncation_voxels: float = TRUNCATION_VOXELS, focal: float = FOCAL,
                principal: float = PRINCIPAL) -> np.ndarray:
    """(resolution,) * 3 float32 fused TSDF over [-0.5, 0.5]^3 (index i ↔ voxel centre (i + 0.5) / res - 0.5).

    depths (n_views, H, W) float32 from :func:`render_depths`, rotations (n_views, 3, 3). open3d's
    uniform volume averages the truncated distances of the views that see a voxel within the band or
    in front of the surface. A voxel none of them updated (weight 0) lies behind the surface in every
    view that sees it, or in no view at all: it reads +1 (outside) when it joins the grid's side
    through non-negative or unobserved voxels (a grid corner no camera frames), else -1 (inside: the
    solid interior, sealed by the negative band), so the zero level set is closed.
    """
    from scipy import ndimage

    import open3d as o3d

    n_views, height, width = depths.shape
    vol = o3d.pipelines.integration.UniformTSDFVolume(
        length=1.0, resolution=int(resolution), sdf_trunc=float(truncation_voxels) / resolution,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor, origin=np.full((3, 1), -0.5))
    intr = o3d.camera.PinholeCameraIntrinsic(width, height, focal, focal, principal, principal)
    color = o3d.geometry.Image(np.zeros((height, width, 3), np.uint8))
    for k in range(n_views):
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            color, o3d.geometry.Image(np.ascontiguousarray(depths[k])), depth_scale=1.0, depth_trunc=10.0,
            convert_rgb_to_intensity=False)
        ext = np.eye(4)
        ext[:3, :3] = rotations[k]
        ext[:3, 3] = (0.0, 0.0, 1.0)
        vol.integrate(rgbd, intr, ext)
    tw = np.asarray(vol.extract_volume_tsdf(), np.float32)  # (res^3, 2): tsdf, weight; x slowest
    shape = (int(resolution),) * 3
    tsdf, seen = tw[:, 0].reshape(shape), tw[:, 1].reshape(shape) > 0
    # 6-connected components of {not negative}, through a one-voxel frame that joins every side
    labels, _ = ndimage.label(np.pad(~seen | (tsdf >= 0), 1, constant_values=True))
    outside = (labels == labels[0, 0, 0])[1:-1, 1:-1, 1:-1]
    return np.where(seen, tsdf, np.where(outside, 1.0, -1.0)).astype(np.float32)


def mesh_fusion(mesh, *, resolution: int = RESOLUTION, n_views: int = N_VIEWS, padding: float = PADDING,
                image_size: int = IMAGE_SIZE):
    """Watertight mesh of ``mesh`` by depth-map fusion (mesh-fusion's pipeline, module docstring).

    mesh : trimesh.Trimesh (or anything with ``vertices`` (V, 3) float and ``faces`` (F, 3) int)
    resolution, n_views, padding : mesh-fusion's 256, 100, 0.1 by default
    image_size : depth-map side in pixels (640); focal length and principal point scale with it, so
        the field of view stays mesh-fusion's (smaller maps are for quick tests)
    Returns (trimesh.Trimesh in the input's frame, float64 vertices / int64 faces, outward normals;
    info dict with ``seconds_render``, ``seconds_fuse``, ``seconds_marching_cubes``, ``scale``).
    Raises ValueError for an empty mesh, a non-positive padding or a resolution below 8.
    """
    import trimesh
    from skimage.measure import marching_cubes

    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    if len(f) == 0 or len(v) == 0:
        raise ValueError(f"mesh has no faces (got {len(v)} vertices, {len(f)} faces)")
    if int(resolution) < 8:
        raise ValueError(f"resolution must be >= 8, got {resolution}")
    if int(image_size) < 8:
        raise ValueError(f"image_size must be >= 8, got {image_size}")
    if int(n_views) < 1:
        raise ValueError(f"n_views must be >= 1, got {n_views}")
    if not 0 <= padding < 0.5:
        raise ValueError(f"padding must be in [0, 0.5), got {padding}")
    lo, hi = v.min(0), v.max(0)
    center = (lo + hi) / 2
    side = float((hi - lo).max())
    if not side > 0:
        raise ValueError(f"mesh has zero extent (bounding box {lo} .. {hi})")
    scale = 1.0 / (side * (1.0 + 2.0 * padding))
    info = {"scale": scale}
    rots = view_rotations(n_views)
    t = time.perf_counter()
    size = int(image_size)
    focal, principal = FOCAL * size / IMAGE_SIZE, PRINCIPAL * size / IMAGE_SIZE
    depths = render_depths((v - center) * scale, f, rots, size=size, focal=focal, principal=principal,
                           voxel=1.0 / resolution)
    info["seconds_render"] = time.perf_counter() - t
    t = time.perf_counter()
    tsdf = fuse_depths(depths, rots, resolution=resolution, focal=focal, principal=principal)
    info["seconds_fuse"] = time.perf_counter() - t
    t = time.perf_counter()
    # a frame of "outside" so that a shape touching the grid's side still closes
    phi = np.pad(tsdf, 1, constant_values=1.0)
    verts, faces, _, _ = marching_cubes(-phi, level=0.0, allow_degenerate=False)  # inside = higher
    info["seconds_marching_cubes"] = time.perf_counter() - t
    verts = ((verts - 1.0 + 0.5) / resolution - 0.5) / scale + center
    out = trimesh.Trimesh(verts.astype(np.float64), faces.astype(np.int64), process=False, validate=False)
    if out.volume < 0:  # skimage orients faces by the field's gradient; keep the outward ones
        out = trimesh.Trimesh(out.vertices, out.faces[:, ::-1].copy(), process=False, validate=False)
    return out, info


def main():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from gem3d_bench.geometry.io import load_mesh
    from gem3d_bench.geometry.topology import mesh_topology

    ap = argparse.ArgumentParser()
    ap.add_argument("mesh")
    ap.add_argument("--resolution", type=int, default=RESOLUTION)
    ap.add_argument("--out", help="write the result here (any format trimesh writes)")
    a = ap.parse_args()
    m = load_mesh(a.mesh)
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    out, info = mesh_fusion(m, resolution=a.resolution)
    print(f"{len(out.faces)} faces, {time.perf_counter() - t_wall:.2f} s wall, {time.process_time() - t_cpu:.2f} s cpu,"
          f" genus {mesh_topology(out, merge=False)['genus']}, " + ", ".join(
              f"{k} {v:.3f}" for k, v in info.items()))
    if a.out:
        out.export(a.out)


if __name__ == "__main__":
    main()
