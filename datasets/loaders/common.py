"""Helpers shared by the external-format loaders: depth conversion, pose checks, file discovery."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.native import check_rigid, depth_to_metres, read_depth_u16

log = logging.getLogger(__name__)

# External captures store rotations with a few decimals (TUM: 4) or accumulate drift
# (7-Scenes KinectFusion poses: |R R^T - I| up to 4e-4 here); within this tolerance a
# rotation is snapped to the nearest orthonormal one, beyond it the file is rejected.
LOOSE_ORTHONORMAL_TOL = 1e-2


def nearest_rotation(r: np.ndarray) -> np.ndarray:
    """The orthonormal matrix closest to ``r`` in Frobenius norm (SVD projection)."""
    u, _, vt = np.linalg.svd(r)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def clean_pose(pose: np.ndarray, where: Path, what: str, tol: float = LOOSE_ORTHONORMAL_TOL) -> np.ndarray:
    """Check a 4x4 camera-to-world pose and snap its rotation to orthonormal; DataFormatError when far off."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise DataFormatError(where, f"{what}: pose must be a finite 4x4 matrix")
    r = pose[:3, :3]
    if np.abs(r @ r.T - np.eye(3)).max() > tol or np.linalg.det(r) < 0:
        raise DataFormatError(where, f"{what}: rotation is not orthonormal")
    out = pose.copy()
    out[:3, :3] = nearest_rotation(r)
    out[3] = (0.0, 0.0, 0.0, 1.0)
    check_rigid(out, where, what)
    return out


def read_depth_metres(path: Path, depth_scale: float, invalid: tuple[int, ...] = (65535,)) -> np.ndarray:
    """A 16-bit depth PNG as float32 metres, 0 = no reading (``invalid`` raw values also become 0)."""
    raw = read_depth_u16(path)
    if invalid:
        raw = np.where(np.isin(raw, np.asarray(invalid, dtype=np.uint16)), np.uint16(0), raw)
    return depth_to_metres(raw, depth_scale)


def check_same_size(color: np.ndarray, depth: np.ndarray, depth_path: Path, color_path: Path) -> None:
    """Raise DataFormatError when a colour image and its depth image differ in size."""
    if color.shape[:2] != depth.shape[:2]:
        raise DataFormatError(depth_path, f"size {depth.shape[1]}x{depth.shape[0]} differs from its colour image "
                                          f"{color_path.name} ({color.shape[1]}x{color.shape[0]})")


def select(items: list, stride: int = 1, max_views: int | None = None) -> list:
    """Every ``stride``-th item, at most ``max_views`` of them (for loading part of a long capture)."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    out = items[::stride]
    return out if max_views is None else out[:max_views]
