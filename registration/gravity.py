"""Gravity alignment: the dominant horizontal support plane (floor or table) of the fused cloud becomes z = const, +z up."""

from __future__ import annotations

import logging

import numpy as np
import open3d as o3d

log = logging.getLogger(__name__)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest 3x3 rotation taking unit vector ``a`` onto unit vector ``b`` (Rodrigues)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-9:  # opposite: rotate by pi about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through Nx3 points: unit normal n and offset d with n.x + d = 0."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[2]
    return n, float(-n @ c)


def camera_up_prior(poses: list[np.ndarray]) -> np.ndarray:
    """Mean of the cameras' image-up directions (-y of each camera) in the world frame."""
    ups = np.array([-p[:3, 1] for p in poses if p is not None])
    up = ups.sum(axis=0)
    return up / np.linalg.norm(up)


def estimate_gravity(cloud: o3d.geometry.PointCloud, poses: list[np.ndarray | None], max_planes: int = 4,
                     distance_threshold: float = 0.01, max_tilt_deg: float = 50.0, min_points: int = 500,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """4x4 rotation G (world -> gravity-aligned world) and the support plane (a, b, c, d) in the old frame.

    RANSAC planes are peeled off the fused cloud; among those within ``max_tilt_deg``
    of the cameras' mean up direction the one with most inliers is the support plane,
    its normal turned toward the cameras and rotated onto +z. Without such a plane the
    cameras' up direction is used (and a warning logged).
    """
    # 1 cm: Kinect depth noise at 1-2 m; 50 degrees: hand-held cameras tilt down toward a pile
    centres = np.array([p[:3, 3] for p in poses if p is not None])
    prior = camera_up_prior(poses)
    rest = cloud
    best, best_count = None, 0
    o3d.utility.random.seed(int(seed))
    for _ in range(max_planes):
        if len(rest.points) < min_points:
            break
        plane, idx = rest.segment_plane(distance_threshold, 3, 300)
        if len(idx) < min_points:
            break
        n, d = fit_plane(np.asarray(rest.points)[idx])
        if np.mean(centres @ n + d) < 0:  # the cameras are above the support plane
            n, d = -n, -d
        tilt = np.degrees(np.arccos(np.clip(n @ prior, -1, 1)))
        if tilt <= max_tilt_deg and len(idx) > best_count:
            best, best_count = np.append(n, d), len(idx)
        rest = rest.select_by_index(idx, invert=True)
    g = np.eye(4)
    if best is None:
        log.warning("no horizontal support plane found; gravity taken from the cameras' up direction")
        g[:3, :3] = rotation_between(prior, np.array([0.0, 0.0, 1.0]))
        return g, None
    g[:3, :3] = rotation_between(best[:3], np.array([0.0, 0.0, 1.0]))
    return g, best
