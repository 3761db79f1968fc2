"""The fused map: a voxel-downsampled coloured cloud of every registered view.

(Open3D's TSDF volumes integrate nothing in the open3d-cpu 0.20 build this project
installs — both ScalableTSDFVolume and UniformTSDFVolume extract empty surfaces —
so the map is the coloured cloud, voxel-averaged.)
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from supportmap.datasets.types import View


def fuse_map(views: list[View], poses: list[np.ndarray | None], voxel_size: float = 0.005,
             stride: int = 1, max_depth: float = 4.0) -> o3d.geometry.PointCloud:
    """World-frame coloured point cloud of all views with a pose, averaged in ``voxel_size`` voxels.

    Points are written straight into one preallocated buffer and each buffer is freed once Open3D
    has copied it, so the peak memory is about three copies of the points instead of five.
    """
    used = [(view, pose) for view, pose in zip(views, poses) if pose is not None]
    sels = [(view.depth[::stride, ::stride] > 0) & (view.depth[::stride, ::stride] < max_depth) for view, _ in used]
    sizes = [int(s.sum()) for s in sels]
    cloud = o3d.geometry.PointCloud()
    if not used:
        return cloud
    n = sum(sizes)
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
