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
    """World-frame coloured point cloud of all views with a pose, averaged in ``voxel_size`` voxels."""
    pts, cols = [], []
    for view, pose in zip(views, poses):
        if pose is None:
            continue
        d = view.depth[::stride, ::stride]
        sel = (d > 0) & (d < max_depth)
        v, u = np.nonzero(sel)
        z = d[v, u].astype(np.float64)
        k = view.intrinsics
        p = np.stack([(u * stride - k.cx) * z / k.fx, (v * stride - k.cy) * z / k.fy, z], axis=1)
        pts.append(p @ pose[:3, :3].T + pose[:3, 3])
        cols.append(view.color[::stride, ::stride][v, u])
    cloud = o3d.geometry.PointCloud()
    if not pts:
        return cloud
    cloud.points = o3d.utility.Vector3dVector(np.concatenate(pts))
    cloud.colors = o3d.utility.Vector3dVector(np.concatenate(cols).astype(np.float64) / 255.0)
    return cloud.voxel_down_sample(voxel_size)
