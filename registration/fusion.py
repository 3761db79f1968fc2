"""The fused map: a voxel-downsampled coloured cloud (or a TSDF surface) of every registered view."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from supportmap.datasets.types import View


def fuse_map(views: list[View], poses: list[np.ndarray | None], voxel_size: float = 0.005,
             method: str = "cloud", stride: int = 1, max_depth: float = 4.0) -> o3d.geometry.PointCloud:
    """World-frame coloured point cloud of all views with a pose; ``method`` "cloud" or "tsdf"."""
    if method == "tsdf":
        return _fuse_tsdf(views, poses, voxel_size, max_depth)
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


def _fuse_tsdf(views: list[View], poses: list[np.ndarray | None], voxel_size: float,
               max_depth: float) -> o3d.geometry.PointCloud:
    """ScalableTSDFVolume integration; the surface is extracted as a coloured cloud."""
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel_size, sdf_trunc=4 * voxel_size,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    for view, pose in zip(views, poses):
        if pose is None:
            continue
        k = view.intrinsics
        intr = o3d.camera.PinholeCameraIntrinsic(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(view.color)),
            o3d.geometry.Image(np.ascontiguousarray(view.depth.astype(np.float32))),
            depth_scale=1.0, depth_trunc=max_depth, convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intr, np.linalg.inv(pose))
    return vol.extract_point_cloud()
