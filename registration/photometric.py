"""Sparse direct photometric refinement of a registered pair (colour and depth pixel-aligned).

Geometric ICP aligns the two depth clouds; where the depth itself is warped (Kinect v1 depth bends by
millimetres across the image) the clouds' best fit is a slightly wrong motion. The intensity edges
of the colour image do not share that error. This module refines a pair's transform by
Gauss-Newton on the intensity differences of a few thousand high-gradient pixels of one view
projected into the other (direct sparse alignment, as in DSO / semi-dense visual odometry), with
an affine brightness change between the views, Huber weights and a coarse-to-fine image pyramid.

It needs colour and depth registered pixel to pixel: where they are not (7-Scenes, whose colour and
depth come from two cameras a few centimetres apart), colour edges sit 10-25 pixels off the depth
edges and the refinement pulls the pose away from the truth. ``register_sequence`` runs it only on
sequences whose colour and depth are registered.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from supportmap.datasets.types import View
from supportmap.registration.metrics import rotation_angle_deg

# 640x480 views, one thread: a source's preparation ~6 ms (register_sequence does it beside SIFT), one
# refinement ~10 ms (about 12 Gauss-Newton steps on ~2000 points over the three levels)


@dataclass
class PhotometricResult:
    """The refined transform (view j in view i's frame), whether it is kept, and its fit."""

    transform: np.ndarray
    kept: bool
    points: int = 0  # source points used in the last step
    rmse: float = 0.0  # intensity RMSE of the inliers (0-1 grey scale) after the last step
    reason: str = ""


def grey(view: View) -> np.ndarray:
    """The view's colour as float32 grey values in [0, 1]."""
    return cv2.cvtColor(view.color, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


def select_pixels(view: View, max_points: int = 3000, max_depth: float = 4.0, cell: int = 8,
                  min_gradient: float = 0.02, edge_margin: float = 0.03,
                  blurred: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """High-gradient pixels with depth, spread over the image: (pixel rows, pixel cols).

    The strongest gradient of each ``cell`` x ``cell`` block above ``min_gradient`` (grey levels per
    pixel), skipping pixels within 2 of a depth discontinuity (readings in the 5 x 5 window more than
    ``edge_margin`` of the depth apart, where a pixel's depth may belong to the other surface; pixels
    without a reading are ignored: excluding their neighbours too raised the generated scenes' median
    ATE from 0.86 to 1.14 mm); the strongest ``max_points`` blocks are kept. ``blurred``: the view's
    level 0 of ``pyramid`` when already at hand.
    """
    g = pyramid(view, 1)[0] if blurred is None else blurred
    mag = cv2.magnitude(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3, scale=0.125),
                        cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3, scale=0.125))
    z = view.depth
    box = np.ones((5, 5), np.uint8)
    # no step between the readings of the 5 x 5 window
    ok = (z > 0) & (z <= max_depth)
    ok &= (cv2.dilate(z, box) - cv2.erode(np.where(z > 0, z, np.inf), box)) <= edge_margin * z
    ok[:4], ok[-4:], ok[:, :4], ok[:, -4:] = False, False, False, False
    score = np.where(ok, mag, 0.0)
    h, w = score.shape
    hc, wc = h // cell, w // cell
    blocks = score[:hc * cell, :wc * cell].reshape(hc, cell, wc, cell).transpose(0, 2, 1, 3).reshape(hc, wc, -1)
    arg = blocks.argmax(axis=2)
    best = np.take_along_axis(blocks, arg[..., None], axis=2)[..., 0]
    by, bx = np.nonzero(best > min_gradient)
    if len(by) > max_points:
        keep = np.argsort(-best[by, bx], kind="stable")[:max_points]
        by, bx = by[keep], bx[keep]
    a = arg[by, bx]
    return by * cell + a // cell, bx * cell + a % cell


def _sample(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``img`` (H x W or H x W x C, float32) bilinearly sampled at pixel coordinates (u = column, v = row): N x C."""
    if len(u) == 0:
        return np.zeros((0, 1 if img.ndim == 2 else img.shape[2]))
    out = cv2.remap(img, u.astype(np.float32).reshape(-1, 1), v.astype(np.float32).reshape(-1, 1),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(u), -1).astype(np.float64)


def pyramid(view: View, levels: int) -> list[np.ndarray]:
    """Grey image pyramid (level 0 blurred by 1 pixel, each next level halved), float32 in [0, 1]."""
    out = [cv2.GaussianBlur(grey(view), (0, 0), 1.0)]
    for _ in range(levels - 1):
        out.append(cv2.pyrDown(out[-1]))
    return out


def _with_gradients(img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The intensity image and its x and y derivatives (per pixel)."""
    return (img, cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=0.125),
            cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=0.125))


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    """4x4 transform of the twist (translation, rotation vector), first order in translation."""
    t, w = xi[:3], xi[3:]
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(w.reshape(3, 1))[0]
    out[:3, 3] = t
    return out


@dataclass
class PhotometricSource:
    """A view's side of the refinement as the moving view: its selected points and their intensities."""

    points: np.ndarray  # N x 3, the view's camera frame
    refs: list[np.ndarray]  # per pyramid level, the N points' intensities at that level


def prepare_source(view: View, levels: int = 3, max_points: int = 3000, max_depth: float = 4.0) -> PhotometricSource:
    """``select_pixels`` lifted with the view's depth, and their intensities on each pyramid level."""
    pyr = pyramid(view, levels)
    rows, cols = select_pixels(view, max_points, max_depth, blurred=pyr[0])
    k = view.intrinsics
    z = view.depth[rows, cols].astype(np.float64)
    points = np.stack([(cols - k.cx) * z / k.fx, (rows - k.cy) * z / k.fy, z], axis=1)
    refs = []
    for level, img in enumerate(pyr):
        s = 0.5 ** level
        refs.append(_sample(img, (cols + 0.5) * s - 0.5, (rows + 0.5) * s - 0.5)[:, 0])
    return PhotometricSource(points, refs)


def photometric_refine_sparse(view_i: View, view_j: View, init: np.ndarray, *, max_points: int = 3000,
                              max_depth: float = 4.0, levels: int = 3, iterations: int = 5,
                              max_shift: float = 0.02, max_turn_deg: float = 2.0, min_points: int = 200,
                              occlusion: float = 0.05, stop: tuple[float, float] = (5e-5, 3e-4),
                              source: PhotometricSource | None = None) -> PhotometricResult:
    """Refine ``init`` (view j in view i's frame, P_j = P_i T) by direct sparse photometric alignment.

    The selected pixels of view j (``select_pixels``) are lifted with j's depth, moved by the current
    transform and projected into view i; Gauss-Newton on the 6 pose parameters plus an affine
    brightness change (a, b: I_i = a I_j + b) minimises the Huber-weighted intensity differences,
    on an image pyramid of ``levels`` levels, coarse to fine, at most ``iterations`` steps each.
    A point is dropped where view i's depth is more than ``occlusion`` metres nearer (it is hidden there).
    The result is kept only when it moves less than ``max_shift`` metres and ``max_turn_deg`` from
    ``init`` (direct alignment converges only from close) and at least ``min_points`` points took part.
    A level ends when a step moves less than ``stop`` (metres, radians; twice that per coarser level)
    on every axis (20 generated scenes: median ATE 0.86 mm with 8 steps and (2e-5, 1e-4), 0.84 mm with
    these defaults at 0.8 times the time). ``source``: view j's ``prepare_source`` when already at hand;
    it then fixes the pyramid depth, and ``levels``, ``max_points`` and ``max_depth`` are not used.
    """
    init = np.asarray(init, dtype=np.float64)
    src = prepare_source(view_j, levels, max_points, max_depth) if source is None else source
    levels = len(src.refs)
    if len(src.points) < min_points:
        return PhotometricResult(init, False, len(src.points),
                                 reason=f"only {len(src.points)} textured pixels with depth")
    ki = view_i.intrinsics
    pyr_i = pyramid(view_i, levels)
    depth_i = view_i.depth
    t = init.copy()
    a, b = 1.0, 0.0
    used, rmse = 0, 0.0
    for level in range(levels - 1, -1, -1):
        s = 0.5 ** level
        img, gx, gy = _with_gradients(pyr_i[level])
        h, w = img.shape
        fx, fy, cx, cy = ki.fx * s, ki.fy * s, (ki.cx + 0.5) * s - 0.5, (ki.cy + 0.5) * s - 0.5
        refs = src.refs[level]
        for _ in range(iterations):
            p = src.points @ t[:3, :3].T + t[:3, 3]
            zc = p[:, 2]
            front = zc > 0.05
            zs = np.where(front, zc, 1.0)
            u, v = fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy
            idx = np.nonzero(front & (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1))[0]
            zi = depth_i[np.minimum(((v[idx] + 0.5) / s).astype(np.int64), depth_i.shape[0] - 1),
                         np.minimum(((u[idx] + 0.5) / s).astype(np.int64), depth_i.shape[1] - 1)]
            idx = idx[(zi <= 0) | (zi > zc[idx] - occlusion)]
            if len(idx) < min_points:
                return PhotometricResult(init, False, len(idx), reason=f"only {len(idx)} points land in view i")
            ui, vi = u[idx], v[idx]
            ref = refs[idx]
            r = _sample(img, ui, vi)[:, 0] - (a * ref + b)
            mad = np.median(np.abs(r - np.median(r))) * 1.4826
            huber = max(1.345 * mad, 1e-3)
            wgt = np.minimum(1.0, huber / np.maximum(np.abs(r), 1e-12))
            x, y, zz = p[idx].T
            iz = 1.0 / zz
            # d(intensity)/d(point in i's frame), then by the left twist [I | -[p]x]
            jx, jy = _sample(gx, ui, vi)[:, 0] * fx * iz, _sample(gy, ui, vi)[:, 0] * fy * iz
            jz = -(jx * x + jy * y) * iz
            jac = np.column_stack([jx, jy, jz, jz * y - jy * zz, jx * zz - jz * x, jy * x - jx * y,
                                   -ref, -np.ones(len(idx))])
            jw = jac * wgt[:, None]
            hess = jw.T @ jac
            hess[np.diag_indices(8)] += 1e-9
            try:
                step = -np.linalg.solve(hess, jw.T @ r)
            except np.linalg.LinAlgError:
                return PhotometricResult(init, False, len(idx), reason="singular normal equations")
            t = _exp_se3(step[:6]) @ t
            a, b = a + step[6], b + step[7]
            used, rmse = len(idx), float(np.sqrt(np.mean((r[wgt >= 1.0]) ** 2)))
            if np.abs(step[:3]).max() < stop[0] / s and np.abs(step[3:6]).max() < stop[1] / s:
                break
    d = np.linalg.inv(init) @ t
    shift, turn = float(np.linalg.norm(d[:3, 3])), float(rotation_angle_deg(d[:3, :3]))
    if shift > max_shift or turn > max_turn_deg:
        return PhotometricResult(init, False, used, rmse,
                                 reason=f"moved {100 * shift:.1f} cm / {turn:.2f} deg from the ICP start")
    return PhotometricResult(t, True, used, rmse)
