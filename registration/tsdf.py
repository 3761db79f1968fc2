"""The fused map as a surface: TSDF fusion of the registered views into a coloured, labelled triangle mesh.

:func:`build_map` integrates every posed view into Open3D's tensor ``VoxelBlockGrid`` (a hashed grid of
8^3-voxel blocks holding a truncated signed distance, a weight and a colour) and extracts the zero
crossing with marching cubes; the mesh's own vertices are the point cloud kept beside it (``map_points.ply``;
the voxel-averaged pixels of :func:`fusion.fuse_map` with ``points_from="pixels"``, a second pass over every
pixel that cost a third of the TSDF's time on 12 7-Scenes frames). :func:`label_map` then gives every mesh vertex the global region id that most views
see at its pixel.

Depth is ``View.depth``: float32 metres, so Open3D's ``depth_scale`` is 1 (its default 1000 is for uint16
millimetres; with metric depth it puts every reading within a millimetre of the camera and nothing is
integrated, which is why an earlier map was the point cloud alone). Poses are camera-to-world; the grid
wants world-to-camera extrinsics.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import open3d.core as o3c

from supportmap.datasets.errors import SupportMapError
from supportmap.datasets.types import View

# Chosen on generated seeds 5000-5002 with ground-truth poses (tools/bench_map.py --tune).
VOXEL_SIZE = 0.008       # metres; on generated piles as accurate as 6 mm (median 1.5 mm against 2.0) at 60% of the cost
TRUNC_VOXELS = 3.0       # truncation in voxels (24 mm): above the sensor noise at the pile, below thin props
DEPTH_MAX = 2.5          # metres; farther readings (Kinect noise grows as z^2) are left out. 2.0 m is 0.5 mm better
                         # on generated piles but drops 46% of the 7-Scenes kitchen's depth (2.5 m: 20%)
WEIGHT_THRESHOLD = 0.0   # a vertex needs more than this many views: 0 keeps what one view alone sees (a frontal
                         # capture's whole surface; 99% of the seen surface within 1 cm against 83% for 1)
LABEL_DEPTH_TOL = 0.02   # a vertex takes a view's region only where its depth agrees with that view's reading
BLOCK_RESOLUTION = 8
MAX_BLOCKS = 40_000       # blocks allocated up front at most (240 MB); more are added as needed


@dataclass
class FusedMap:
    """The map of a capture: a triangle mesh (world frame) and the voxel-averaged point cloud beside it.

    ``regions`` is the global region id of every vertex (0 = none): zeros until :func:`label_map` runs.
    """

    vertices: np.ndarray                 # (N, 3) float32
    triangles: np.ndarray                # (M, 3) int32 indices into vertices
    colors: np.ndarray                   # (N, 3) uint8 RGB
    regions: np.ndarray | None = None    # (N,) int32, 0 = none
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))   # (P, 3) float32
    point_colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))  # (P, 3) uint8

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, np.float32).reshape(-1, 3)
        self.triangles = np.asarray(self.triangles, np.int32).reshape(-1, 3)
        self.colors = np.asarray(self.colors, np.uint8).reshape(-1, 3)
        self.regions = (np.zeros(len(self.vertices), np.int32) if self.regions is None
                        else np.asarray(self.regions, np.int32).reshape(-1))
        self.points = np.asarray(self.points, np.float32).reshape(-1, 3)
        self.point_colors = np.asarray(self.point_colors, np.uint8).reshape(-1, 3)
        n = len(self.vertices)
        if len(self.colors) != n or len(self.regions) != n:
            raise SupportMapError(f"map: {n} vertices but {len(self.colors)} colours and {len(self.regions)} "
                                  f"region ids")
        if len(self.point_colors) != len(self.points):
            raise SupportMapError(f"map: {len(self.points)} points but {len(self.point_colors)} colours")
        if len(self.triangles) and (self.triangles.min() < 0 or self.triangles.max() >= n):
            raise SupportMapError(f"map: triangle indices outside the {n} vertices")

    @classmethod
    def empty(cls) -> "FusedMap":
        """A map of nothing (no view registered, or the map turned off)."""
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))


def _check_views(views: list[View], poses: list[np.ndarray | None]) -> list[tuple[View, np.ndarray]]:
    """The (view, pose) pairs with a pose; a clear error for no views, a pose count that differs or bad poses."""
    if len(views) == 0:
        raise SupportMapError("map: no views to fuse")
    if len(poses) != len(views):
        raise SupportMapError(f"map: {len(views)} views but {len(poses)} poses")
    used = []
    for i, (view, pose) in enumerate(zip(views, poses)):
        if pose is None:
            continue
        pose = np.asarray(pose, np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise SupportMapError(f"map: the pose of view {i} is not a finite 4x4 matrix (shape {pose.shape})")
        used.append((view, pose))
    return used


def _intrinsic_tensor(view: View) -> o3c.Tensor:
    k = view.intrinsics
    return o3c.Tensor(np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]]), o3c.float64)


def integrate_views(used: list[tuple[View, np.ndarray]], voxel_size: float = VOXEL_SIZE,
                    trunc_voxels: float = TRUNC_VOXELS, depth_max: float = DEPTH_MAX) -> o3d.t.geometry.VoxelBlockGrid:
    """A VoxelBlockGrid (tsdf, weight, colour 0..255) holding every (view, camera-to-world pose) of ``used``.

    A block of 8^3 voxels takes 6 KB (float32 distance, uint16 weight and colour); the capacity is
    allocated up front (12 7-Scenes kitchen frames fill 9600 blocks of 8 mm voxels, 10 views of a generated
    pile 8000 of 6 mm) and Open3D grows it, at the cost of a rehash, if a capture needs more.
    """
    block_count = int(min(max(4096, 1000 * len(used)), MAX_BLOCKS))
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.uint16, o3c.uint16),
        attr_channels=((1), (1), (3)), voxel_size=float(voxel_size), block_resolution=BLOCK_RESOLUTION,
        block_count=block_count, device=o3c.Device("CPU:0"))
    for view, pose in used:
        depth = np.ascontiguousarray(view.depth, dtype=np.float32)
        if not ((depth > 0) & (depth < depth_max)).any():   # Open3D raises when a view touches no block
            continue
        k = _intrinsic_tensor(view)
        ext = o3c.Tensor(np.linalg.inv(pose), o3c.float64)   # world-to-camera
        d = o3d.t.geometry.Image(o3c.Tensor(depth))
        c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(view.color, dtype=np.float32)))
        blocks = grid.compute_unique_block_coordinates(d, k, ext, depth_scale=1.0, depth_max=float(depth_max),
                                                       trunc_voxel_multiplier=float(trunc_voxels))
        grid.integrate(blocks, d, c, k, ext, depth_scale=1.0, depth_max=float(depth_max),
                       trunc_voxel_multiplier=float(trunc_voxels))
    return grid


def build_map(views: list[View], poses: list[np.ndarray | None], voxel_size: float = VOXEL_SIZE,
              trunc_voxels: float = TRUNC_VOXELS, depth_max: float = DEPTH_MAX,
              weight_threshold: float = WEIGHT_THRESHOLD,
              points: bool = True, points_from: str = "mesh", points_voxel_size: float = 0.005,
              points_stride: int = 3, points_max_depth: float = 4.0,
              points_max_points: int = 2_000_000) -> FusedMap:
    """The TSDF mesh of ``views`` at camera-to-world ``poses`` (views without a pose are skipped: an empty map
    when none has one, as registration leaves views it could not place without a pose).

    ``voxel_size`` metres, truncation ``trunc_voxels`` voxels, readings beyond ``depth_max`` metres ignored;
    a vertex needs more than ``weight_threshold`` views to see it. With ``points`` the map's point cloud is set
    too: ``points_from="mesh"`` the mesh's vertices and colours (no further work); ``"pixels"`` the
    voxel-averaged cloud of :func:`fuse_map` (``points_voxel_size``, every ``points_stride``-th pixel, readings
    within ``points_max_depth``, at most ``points_max_points`` points), which passes over every pixel again.
    """
    if points_from not in ("mesh", "pixels"):
        raise SupportMapError(f"map: points_from must be 'mesh' or 'pixels', got {points_from!r}")
    used = _check_views(views, poses)
    if voxel_size <= 0 or trunc_voxels <= 0 or depth_max <= 0:
        raise SupportMapError(f"map: voxel size {voxel_size}, truncation {trunc_voxels} voxels and depth cut "
                              f"{depth_max} m must be positive")
    grid = integrate_views(used, voxel_size, trunc_voxels, depth_max) if used else None
    if grid is None or grid.hashmap().size() == 0:
        fused = FusedMap.empty()
    else:
        mesh = grid.extract_triangle_mesh(weight_threshold=float(weight_threshold))
        if "positions" in mesh.vertex and "indices" in mesh.triangle and len(mesh.triangle.indices):
            fused = FusedMap(mesh.vertex.positions.numpy(), mesh.triangle.indices.numpy(),
                             np.clip(mesh.vertex.colors.numpy() + 0.5, 0, 255))
        else:   # no voxel seen often enough
            fused = FusedMap.empty()
    if points and points_from == "mesh":
        fused.points, fused.point_colors = fused.vertices.copy(), fused.colors.copy()
    elif points and used:
        from supportmap.registration.fusion import fuse_map

        cloud = fuse_map([v for v, _ in used], [p for _, p in used], voxel_size=points_voxel_size,
                         stride=points_stride, max_depth=points_max_depth, max_points=points_max_points)
        fused.points = np.asarray(cloud.points, np.float32)
        fused.point_colors = np.clip(np.asarray(cloud.colors) * 255 + 0.5, 0, 255).astype(np.uint8)
    return fused


def label_map(fused: FusedMap, views: list[View], regions: list[np.ndarray],
              poses: list[np.ndarray | None] | None = None, depth_tol: float = LABEL_DEPTH_TOL) -> None:
    """Set ``fused.regions``: per vertex the global region id most views see at its pixel (0 where none).

    A view votes for a vertex that projects inside it, in front of the camera, where its depth reading is
    within ``depth_tol`` metres of the vertex (not hidden behind something nearer) and its region image is
    not 0. Ties go to the smaller id. ``poses`` default to the views' own.
    """
    poses = [v.pose for v in views] if poses is None else poses
    if len(regions) != len(views):
        raise SupportMapError(f"map labels: {len(views)} views but {len(regions)} region images")
    used = [(v, p, r) for v, p, r in zip(views, _pose_list(views, poses), regions) if p is not None]
    n = len(fused.vertices)
    keys: list[np.ndarray] = []
    for i, (view, pose, reg) in enumerate(used):
        reg = np.asarray(reg)
        if reg.shape != view.depth.shape:
            raise SupportMapError(f"map labels: region image of shape {reg.shape} for a view of depth shape "
                                  f"{view.depth.shape}")
        if n == 0:
            continue
        x, y, z = _camera_frame(fused.vertices, np.linalg.inv(pose))
        k = view.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(x / z * k.fx + k.cx)
            v = np.rint(y / z * k.fy + k.cy)
        h, w = view.depth.shape
        inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.nonzero(inside)[0]
        ui, vi = u[idx].astype(np.intp), v[idx].astype(np.intp)
        d = view.depth[vi, ui]
        ids = reg[vi, ui].astype(np.int64)
        ok = (d > 0) & (np.abs(d - z[idx]) < depth_tol) & (ids > 0)
        keys.append(idx[ok].astype(np.int64) << 32 | ids[ok])
    labels = np.zeros(n, np.int32)
    if keys:
        votes, counts = np.unique(np.concatenate(keys), return_counts=True)
        vertex, ids = votes >> 32, votes & 0xFFFFFFFF
        order = np.lexsort((ids, -counts, vertex))            # per vertex: most votes first, then the smaller id
        vertex, ids = vertex[order], ids[order]
        first = np.ones(len(vertex), bool)
        first[1:] = vertex[1:] != vertex[:-1]
        labels[vertex[first]] = ids[first]
    fused.regions = labels


def _camera_frame(points: np.ndarray, w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame x, y, z of world ``points`` (element-wise, without BLAS: its threads stall on a busy machine)."""
    r, t = w2c[:3, :3].astype(np.float32), w2c[:3, 3].astype(np.float32)
    px, py, pz = points[:, 0], points[:, 1], points[:, 2]
    return tuple(px * r[i, 0] + py * r[i, 1] + pz * r[i, 2] + t[i] for i in range(3))


def _pose_list(views: list[View], poses: list[np.ndarray | None]) -> list[np.ndarray | None]:
    if len(poses) != len(views):
        raise SupportMapError(f"map labels: {len(views)} views but {len(poses)} poses")
    return [None if p is None else np.asarray(p, np.float64) for p in poses]
