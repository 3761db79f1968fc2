"""SIFT keypoints per view, lifted to 3D through the depth image, and ratio-test matching.

``start_features`` begins the SIFT of a capture's views on a thread of its own as soon as they are loaded,
and ``view_features`` (registration's per-view preparation) takes the results: ``supportmap register`` spends
its first second importing open3d and scipy on one core, and OpenCV's SIFT, which releases the GIL, fills
the other core meanwhile.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from supportmap.datasets.types import View


@dataclass
class ViewFeatures:
    """SIFT keypoints of one view that have a depth reading: pixels, camera-frame 3D points, descriptors."""

    uv: np.ndarray  # Nx2 float, full-resolution pixel coordinates
    points: np.ndarray  # Nx3 float64, camera frame, metres
    descriptors: np.ndarray  # Nx128 float32


def lift_pixels(view: View, uv: np.ndarray, max_depth_step: float = 0.05,
                min_neighbours: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """3D camera-frame points of pixels ``uv`` (Nx2) and a mask of those with a reliable depth.

    A pixel is unreliable when it has no reading or its 3x3 neighbourhood spans more
    than ``max_depth_step`` (relative), i.e. it sits on a depth edge. A missing reading in
    the neighbourhood also rejects a pixel (holes gather at depth edges), unless that would
    reject most pixels: on a holey depth map (30 % missing leaves only 4 % of pixels with all
    9 readings) ``min_neighbours`` readings around the pixel are enough.
    """
    h, w = view.depth.shape
    u = np.clip(np.rint(uv[:, 0]).astype(int), 1, w - 2)
    v = np.clip(np.rint(uv[:, 1]).astype(int), 1, h - 2)
    off = np.array([-1, 0, 1])
    patch = view.depth[(v[:, None, None] + off[None, :, None]), (u[:, None, None] + off[None, None, :])]
    patch = patch.reshape(len(u), 9)
    z = patch[:, 4].astype(np.float64)
    seen = patch > 0
    spread = np.where(seen, patch, -np.inf).max(axis=1) - np.where(seen, patch, np.inf).min(axis=1)
    flat = spread <= max_depth_step * np.maximum(z, 1e-6)
    ok = seen.all(axis=1) & flat
    if ok.sum() < 0.5 * seen[:, 4].sum():
        ok = seen[:, 4] & (seen.sum(axis=1) >= min_neighbours) & flat
    k = view.intrinsics
    pts = np.stack([(uv[:, 0] - k.cx) * z / k.fx, (uv[:, 1] - k.cy) * z / k.fy, z], axis=1)
    return pts, ok


def extract_features(view: View, n_features: int = 1500, scale: float = 0.5,
                     contrast_threshold: float = 0.02) -> ViewFeatures:
    """SIFT on the (downscaled) grey image, keeping keypoints with a reliable depth reading."""
    # scale 0.5: OpenCV's SIFT doubles the image first, so half resolution keeps the
    # native-scale octave at a quarter of the cost; contrast 0.02 (half of Lowe's 0.04)
    # restores the keypoint count lost by downscaling.
    grey = cv2.cvtColor(view.color, cv2.COLOR_RGB2GRAY)
    if scale != 1.0:
        grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    sift = cv2.SIFT_create(nfeatures=n_features, contrastThreshold=contrast_threshold)
    kps, desc = sift.detectAndCompute(grey, None)
    if not kps:
        return ViewFeatures(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, 128), np.float32))
    uv = (np.array([kp.pt for kp in kps], dtype=np.float64) + 0.5) / scale - 0.5
    pts, ok = lift_pixels(view, uv)
    return ViewFeatures(uv[ok], pts[ok], np.ascontiguousarray(desc[ok], dtype=np.float32))


def match_features(a: ViewFeatures, b: ViewFeatures, ratio: float = 0.75) -> np.ndarray:
    """Mx2 index pairs (into a, into b) passing Lowe's ratio test, one match per keypoint of b."""
    if len(a.descriptors) < 2 or len(b.descriptors) < 2:
        return np.zeros((0, 2), dtype=int)
    # brute-force L2 nearest two (as OpenCV's BFMatcher) by one matrix product: |x - y|^2 = |x|^2 + |y|^2 - 2 x.y,
    # where |x|^2 is the same along a row and is added only to the two chosen entries
    da, db = a.descriptors, b.descriptors
    s = np.einsum("ij,ij->i", db, db)[None, :] - 2.0 * (da @ db.T)
    rows = np.arange(len(da))
    first = s.argmin(axis=1)
    best = s[rows, first]
    s[rows, first] = np.inf
    second = s.argmin(axis=1)
    norm_a = np.einsum("ij,ij->i", da, da)
    dist1 = np.sqrt(np.maximum(best + norm_a, 0.0))
    dist2 = np.sqrt(np.maximum(s[rows, second] + norm_a, 0.0))
    keep = dist1 < ratio * dist2
    pairs = np.column_stack([rows[keep], first[keep], dist1[keep]])
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=int)
    # keep the best match per target keypoint (many-to-one matches are ambiguous)
    order = np.argsort(pairs[:, 2])
    _, first_of = np.unique(pairs[order, 1], return_index=True)
    pairs = pairs[order[first_of]]
    return pairs[:, :2].astype(int)


# (id(colour), id(depth), keywords) -> (view, future of its features); the view keeps both arrays alive, so
# their ids are not reused while an entry waits
_early: dict[tuple, tuple[View, Future]] = {}


def _early_key(view: View, keywords: dict) -> tuple:
    return id(view.color), id(view.depth), tuple(sorted(keywords.items()))


def start_features(views: list[View], **keywords) -> None:
    """Begin ``extract_features(view, **keywords)`` of every view on one background thread, in order.

    The thread runs only OpenCV and numpy code imported before it starts (it never imports beside the main
    thread). A result is used by :func:`view_features` for a view with the very same colour and depth arrays
    and intrinsics, so a view changed in between (screened depth) is simply computed again.
    """
    pool = ThreadPoolExecutor(1, thread_name_prefix="sift")
    for v in views:
        _early[_early_key(v, keywords)] = (v, pool.submit(extract_features, v, **keywords))
    pool.shutdown(wait=False)


def view_features(view: View, **keywords) -> ViewFeatures:
    """``extract_features(view, **keywords)``: the result begun by :func:`start_features`, when there is one."""
    entry = _early.pop(_early_key(view, keywords), None)
    if entry is not None:
        early, job = entry
        if early.color is view.color and early.depth is view.depth and early.intrinsics == view.intrinsics:
            return job.result()
    return extract_features(view, **keywords)


def drop_early_features() -> None:
    """Forget the results of :func:`start_features` not taken (a cached registration needs none); those not
    begun yet are cancelled."""
    for _, job in _early.values():
        job.cancel()
    _early.clear()
