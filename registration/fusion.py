"""The fused point cloud: a voxel-downsampled coloured cloud of every registered view.

It is map_points.ply beside the TSDF mesh of :mod:`supportmap.registration.tsdf` (map.ply), and the
coarse cloud the gravity step fits the support plane to. (The TSDF once looked empty with open3d-cpu
0.20: metric float depth had been given with Open3D's default ``depth_scale=1000``, for millimetres.)
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from supportmap.datasets.types import View


def grid_world_points(view: View, pose: np.ndarray | None, sel: np.ndarray, stride: int) -> np.ndarray:
    """World-frame points (row-major) of the pixels ``sel`` selects on ``view``'s ``stride`` pixel grid
    (``sel`` has the grid's shape); camera-frame points when ``pose`` is None."""
    v, u = np.nonzero(sel)
    z = view.depth[::stride, ::stride][v, u].astype(np.float64)
    k = view.intrinsics
    p = np.stack([(u * stride - k.cx) * z / k.fx, (v * stride - k.cy) * z / k.fy, z], axis=1)
    return p if pose is None else p @ pose[:3, :3].T + pose[:3, 3]


def fuse_map(views: list[View], poses: list[np.ndarray | None], voxel_size: float = 0.005,
             stride: int = 1, max_depth: float = 4.0, max_points: int = 2_000_000) -> o3d.geometry.PointCloud:
    """World-frame coloured point cloud of all views with a pose, averaged in ``voxel_size`` voxels.

    Up to ``max_points`` points (~50 MB per copy) the views are concatenated into one preallocated
    buffer and Open3D voxel-averages them; beyond, the same voxel grid is averaged view by view
    (``_stream_voxels``) so that memory does not grow with the number of views.
    """
    used = [(view, pose) for view, pose in zip(views, poses) if pose is not None]
    sels = [(view.depth[::stride, ::stride] > 0) & (view.depth[::stride, ::stride] < max_depth) for view, _ in used]
    sizes = [int(s.sum()) for s in sels]
    cloud = o3d.geometry.PointCloud()
    if not used:
        return cloud
    n = sum(sizes)
    if n > max_points:
        return _stream_voxels(used, sels, stride, voxel_size, max(1, max_points // 4))
    starts = np.concatenate([[0], np.cumsum(sizes)])
    pts = np.empty((n, 3), np.float64)
    for (view, pose), sel, a, b in zip(used, sels, starts[:-1], starts[1:]):
        v, u = np.nonzero(sel)
        z = view.depth[::stride, ::stride][v, u].astype(np.float64)
        k = view.intrinsics
        p = np.stack([(u * stride - k.cx) * z / k.fx, (v * stride - k.cy) * z / k.fy, z], axis=1)
        pts[a:b] = p @ pose[:3, :3].T + pose[:3, 3]
    cloud.points = o3d.utility.Vector3dVector(pts)
    del pts
    cols = np.empty((n, 3), np.float64)
    for (view, _), sel, a, b in zip(used, sels, starts[:-1], starts[1:]):
        cols[a:b] = view.color[::stride, ::stride][sel] / 255.0
    cloud.colors = o3d.utility.Vector3dVector(cols)
    del cols
    return cloud.voxel_down_sample(voxel_size)


def _stream_voxels(used: list, sels: list[np.ndarray], stride: int, voxel_size: float,
                   chunk_points: int) -> o3d.geometry.PointCloud:
    """Open3D's voxel_down_sample (same grid: cells from the cloud's min bound minus half a voxel, mean
    point and colour per cell) computed in chunks of views; cells come out sorted by their index."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for (view, pose), sel in zip(used, sels):
        if sel.any():
            p = grid_world_points(view, pose, sel, stride)
            lo, hi = np.minimum(lo, p.min(0)), np.maximum(hi, p.max(0))
    origin = lo - voxel_size * 0.5
    dims = np.floor((hi - origin) / voxel_size).astype(np.int64) + 1
    state = {"keys": np.zeros(0, np.int64), "sums": np.zeros((0, 7))}   # sums: x y z r g b count
    batch: list[np.ndarray] = []
    batch_keys: list[np.ndarray] = []
    held = 0

    def reduce() -> None:
        """Fold the batch into the cells; the old cells and the batch are freed before the new ones exist."""
        k = np.concatenate([state.pop("keys"), *batch_keys])
        vals = np.concatenate([state.pop("sums"), *batch])
        batch.clear()
        batch_keys.clear()
        uniq, inv = np.unique(k, return_inverse=True)
        del k
        out = np.empty((len(uniq), 7))              # column by column: one copy of the cells, not two
        for c in range(7):
            out[:, c] = np.bincount(inv, weights=vals[:, c], minlength=len(uniq))
        state["keys"], state["sums"] = uniq, out

    for (view, pose), sel in zip(used, sels):
        if not sel.any():
            continue
        p = grid_world_points(view, pose, sel, stride)
        idx = np.floor((p - origin) / voxel_size).astype(np.int64)
        batch_keys.append((idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2])
        batch.append(np.concatenate([p, view.color[::stride, ::stride][sel] / 255.0, np.ones((len(p), 1))], axis=1))
        held += len(p)
        if held >= chunk_points:
            reduce()
            held = 0
    if batch:
        reduce()
    sums = state.pop("sums")
    state.clear()
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(sums[:, :3] / sums[:, 6:])
    cloud.colors = o3d.utility.Vector3dVector(sums[:, 3:6] / sums[:, 6:])
    return cloud
