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


def horizontal_plane(points: np.ndarray, prior: np.ndarray, max_tilt_deg: float = 50.0,
                     distance_threshold: float = 0.01, iterations: int = 2000, max_points: int = 10000,
                     seed: int = 0) -> tuple[np.ndarray, int] | None:
    """RANSAC plane with most inliers among planes within ``max_tilt_deg`` of ``prior``: ((a, b, c, d), count).

    Vectorised over batches of 3-point hypotheses; the winner is refit by least squares on its inliers.
    """
    rng = np.random.default_rng(seed)
    if len(points) > max_points:
        points = points[rng.choice(len(points), max_points, replace=False)]
    if len(points) < 3:
        return None
    cos_max = np.cos(np.radians(max_tilt_deg))
    best, best_count = None, 0
    for start in range(0, iterations, 100):
        idx = rng.integers(0, len(points), size=(min(100, iterations - start), 3))
        a, b, c = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 1e-9
        n = n[ok] / norm[ok, None]
        n *= np.sign(n @ prior)[:, None] + (n @ prior == 0)[:, None]
        keep = n @ prior >= cos_max
        if not keep.any():
            continue
        n, d = n[keep], -np.einsum("bi,bi->b", n[keep], a[ok][keep])
        counts = (np.abs(points @ n.T + d) < distance_threshold).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best, best_count = (n[k], d[k]), int(counts[k])
    if best is None:
        return None
    n, d = best
    for _ in range(2):  # least-squares refit on the inliers
        inl = np.abs(points @ n + d) < distance_threshold
        if inl.sum() < 3:
            break
        n2, d2 = fit_plane(points[inl])
        n, d = (n2, d2) if n2 @ n > 0 else (-n2, -d2)
        best_count = int(inl.sum())
    return np.append(n, d), best_count


def estimate_gravity(cloud: o3d.geometry.PointCloud, poses: list[np.ndarray | None], max_tilt_deg: float = 50.0,
                     distance_threshold: float = 0.01, min_points: int = 300, iterations: int = 1000,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """4x4 rotation G (world -> gravity-aligned world) and the support plane (a, b, c, d) in the old frame.

    The support plane is the RANSAC plane with most inliers among planes within
    ``max_tilt_deg`` of the cameras' mean up direction, its normal turned toward the
    cameras and rotated onto +z. Without such a plane the cameras' up direction is
    used (and a warning logged).
    """
    # 1 cm: Kinect depth noise at 1-2 m; 50 degrees: hand-held cameras tilt down toward a pile;
    # 1000 hypotheses: the plane found with 2000 moved by 0.03 degrees on a generated scene, at half the cost
    centres = np.array([p[:3, 3] for p in poses if p is not None])
    prior = camera_up_prior(poses)
    found = horizontal_plane(np.asarray(cloud.points), prior, max_tilt_deg, distance_threshold, iterations,
                             seed=seed)
    g = np.eye(4)
    if found is None or found[1] < min_points:
        log.warning("no horizontal support plane found; gravity taken from the cameras' up direction")
        g[:3, :3] = rotation_between(prior, np.array([0.0, 0.0, 1.0]))
        return g, None
    plane = found[0]
    if np.mean(centres @ plane[:3] + plane[3]) < 0:  # the cameras are above the support plane
        plane = -plane
    g[:3, :3] = rotation_between(plane[:3], np.array([0.0, 0.0, 1.0]))
    return g, plane
