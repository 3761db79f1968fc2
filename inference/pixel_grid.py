"""Geometry of an organised RGB-D grid: Kinect depth noise, the subsampled grid and its normals."""

from __future__ import annotations

import cv2
import numpy as np

from supportmap.datasets.types import View


def kinect_sigma(z: np.ndarray) -> np.ndarray:
    """Kinect v1 depth noise in metres at depth ``z``: Nguyen et al. 2012 axial sigma
    0.0012 + 0.0019 (z - 0.4)^2 plus half the disparity quantisation step z^2 / 348
    (f = 580 px, b = 0.075 m, 1/8 px; Khoshelham & Elberink 2012)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2 + 0.5 * z ** 2 / 348.0


def half_resolution(view: View, factor: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Subsampled depth, colour and organised points (h x w x 3, camera frame) of ``view``."""
    k = view.intrinsics
    depth = view.depth[::factor, ::factor].astype(np.float32)  # a contiguous copy
    h, w = depth.shape
    color = cv2.resize(view.color, (w, h), interpolation=cv2.INTER_AREA)
    fx, fy, cx, cy = k.fx / factor, k.fy / factor, k.cx / factor, k.cy / factor
    planar = np.empty((3, h, w), np.float32)  # x, y, z planes: every stage reads them one at a time
    np.multiply((np.arange(w, dtype=np.float32) - cx)[None, :], depth, out=planar[0])
    np.multiply((np.arange(h, dtype=np.float32) - cy)[:, None], depth, out=planar[1])
    planar[0] /= fx
    planar[1] /= fy
    planar[2] = depth
    return depth, color, planar.transpose(1, 2, 0)


def channel_planes(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three channel planes of an h x w x 3 array, contiguous (no copy when stored planar)."""
    return tuple(np.ascontiguousarray(a[..., i]) for i in range(3))


def grid_normals(pts: np.ndarray, depth: np.ndarray, step: int = 1, smooth: int = 5,
                 max_jump: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (towards the camera) of an organised cloud by central differences, box-smoothed.

    Returns (normals h x w x 3, ok mask). ``max_jump`` (relative depth step) keeps
    differences from spanning depth discontinuities. Pixels within ``step`` of the
    border have no central difference and are not ok.
    """
    valid = depth > 0
    h, w = depth.shape
    s = step
    X, Y, Z = channel_planes(pts)
    n = np.zeros((3, h, w), np.float32)  # stored planar, returned as an h x w x 3 view
    ok = np.zeros((h, w), bool)
    if h > 2 * s and w > 2 * s:
        # flat rows s .. h-s-1 and their neighbours as contiguous slices (fast); the border columns,
        # whose left or right neighbour wraps into another row, are then refused
        N, o = h * w, s * w
        c, right, left = slice(o, N - o), slice(o + s, N - o + s), slice(o - s, N - o - s)
        down, up = slice(2 * o, N), slice(0, N - 2 * o)
        Xf, Yf, Zf, vf = X.ravel(), Y.ravel(), Z.ravel(), valid.ravel()
        okc = vf[c] & vf[right] & vf[left] & vf[down] & vf[up]
        okc.reshape(h - 2 * s, w)[:, :s] = False
        okc.reshape(h - 2 * s, w)[:, w - s:] = False
        jump = 2 * max_jump * np.maximum(depth.ravel()[c], 1e-6)
        ax, ay, az = Xf[right] - Xf[left], Yf[right] - Yf[left], Zf[right] - Zf[left]
        bx, by, bz = Xf[down] - Xf[up], Yf[down] - Yf[up], Zf[down] - Zf[up]
        okc &= (np.abs(az) < jump) & (np.abs(bz) < jump)
        # n = (right - left) x (down - up), component by component (as np.cross computes it)
        for i, (p, q, r, t) in enumerate(((ay, bz, az, by), (az, bx, ax, bz), (ax, by, ay, bx))):
            m = n[i].ravel()[c]
            np.multiply(p, q, out=m)
            m -= r * t
            np.copyto(m, 0.0, where=~okc)
        ok.ravel()[c] = okc
    if smooth > 1:
        for i in range(3):
            n[i] = cv2.boxFilter(n[i], -1, (smooth, smooth), normalize=False)
    nx, ny, nz = n
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    ok &= norm > 1e-9
    np.maximum(norm, 1e-12, out=norm)
    n /= norm
    flip = (nx * X + ny * Y + nz * Z) > 0  # towards the camera
    np.negative(n, out=n, where=flip)
    np.copyto(n, 0.0, where=~ok)
    return n.transpose(1, 2, 0), ok
