"""Support planes (floor, walls, table top) of a view by normal-guided one-point RANSAC."""

from __future__ import annotations

import cv2
import numpy as np

from supportmap.inference.pixel_grid import channel_planes, kinect_sigma


def find_planes(pts: np.ndarray, normals: np.ndarray, ok: np.ndarray, focal: float, up: np.ndarray | None = None,
                seed: int = 0, max_planes: int = 8, hypotheses: int = 120, sample: int = 1200,
                distance: float = 0.012, normal_angle: float = 20.0, min_area: float = 0.1,
                axis_angle: float = 15.0, sigma: np.ndarray | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """Large planes (floor, walls, table top) as an int label grid (0 = none, 1..k) and their [n, d].

    ``focal`` is fx * fy of the grid (for areas). One-point RANSAC: each hypothesis is a
    pixel's point and smoothed normal. Inliers lie within max(``distance``, 3 kinect_sigma(z))
    (12 mm ~ 3 sigma at 1.2 m) with normals within ``normal_angle`` (loosened beyond 1.5 m);
    ``min_area`` (m^2) separates furniture and room planes from props' faces
    (a 30 x 30 cm box face is 0.09 m^2); with ``up`` known, planes must be
    horizontal or vertical within ``axis_angle`` degrees. ``sigma``: kinect_sigma of the
    grid's depths when already computed.
    """
    rng = np.random.default_rng(seed)
    h, w = ok.shape
    grid = np.zeros(h * w, np.int32)
    planes: list[np.ndarray] = []
    free = ok.copy()
    X, Y, Z = channel_planes(pts)  # channel planes: fast full-grid tests
    NX, NY, NZ = channel_planes(normals)
    flat = [a.ravel() for a in (X, Y, Z, NX, NY, NZ)]
    sig = kinect_sigma(Z) if sigma is None else sigma
    # inlier bands widen with the sensor noise: 3 sigma in distance, normals loosen with depth
    dist_thr = np.maximum(distance, 3.0 * sig).astype(np.float32, copy=False)
    far = Z > 1.5
    cos_grid = np.full(Z.shape, np.cos(np.deg2rad(np.float32(min(normal_angle, 60.0)))), np.float32)
    cos_grid[far] = np.cos(np.deg2rad(np.minimum(normal_angle * (Z[far] / 1.5), 60.0)))
    dflat, cflat = dist_thr.ravel(), cos_grid.ravel()
    buf, tmp = np.empty((h, w), X.dtype), np.empty((h, w), X.dtype)

    def dot(A: np.ndarray, B: np.ndarray, C: np.ndarray, n: np.ndarray) -> np.ndarray:
        np.multiply(A, n[0], out=buf)  # A n0 + B n1 + C n2, in this order (as pts @ n computes it)
        np.add(buf, np.multiply(B, n[1], out=tmp), out=buf)
        return np.add(buf, np.multiply(C, n[2], out=tmp), out=buf)

    def inliers(n: np.ndarray, d: np.float32) -> np.ndarray:  # the same arithmetic as pts @ n + d
        np.add(dot(X, Y, Z, n), d, out=buf)
        inl = np.less(np.abs(buf, out=buf), dist_thr)
        inl &= free
        inl &= np.abs(dot(NX, NY, NZ, n), out=buf) > cos_grid
        return inl

    def rows(idx: np.ndarray, first: int) -> np.ndarray:  # len(idx) x 3 points or normals
        out = np.empty((idx.size, 3), flat[first].dtype)
        for j in range(3):
            out[:, j] = flat[first + j][idx]
        return out

    for _ in range(max_planes):
        idx = np.flatnonzero(free)
        if idx.size < 500:
            break
        sub = idx if idx.size <= sample else rng.choice(idx, sample, replace=False)
        hyp = rng.choice(sub, min(hypotheses, sub.size), replace=False)
        hn, hp = rows(hyp, 3), rows(hyp, 0)
        hd = -np.sum(hn * hp, axis=1)
        if up is not None:
            cu = np.abs(hn @ up)
            keep = (cu > np.cos(np.deg2rad(axis_angle))) | (cu < np.sin(np.deg2rad(axis_angle)))
            if not keep.any():
                break
            hn, hd = hn[keep], hd[keep]
        dist = rows(sub, 0) @ hn.T  # sample x hyp
        dist += hd
        near = np.abs(dist, out=dist) < dflat[sub, None]
        agree = rows(sub, 3) @ hn.T
        near &= np.abs(agree, out=agree) > cflat[sub, None]
        best = int(np.argmax(near.view(np.uint8).sum(axis=0, dtype=np.int32)))  # inliers per hypothesis
        n, d = hn[best], hd[best]
        # refine on the free inliers by least squares (smallest eigenvector of the scatter), then re-test
        for _refine in range(1):
            ii = np.flatnonzero(inliers(n, d))
            if ii.size < 50:
                break
            q = np.empty((3, ii.size))  # x, y, z rows
            for j in range(3):
                q[j] = flat[j][ii]
            c = np.array([np.cumsum(r)[-1] for r in q]) / ii.size  # the mean, summed in order as numpy sums axis 0
            qc = q - c[:, None]
            _, vecs = np.linalg.eigh(qc @ qc.T)
            n2 = vecs[:, 0] * (1 if vecs[:, 0] @ n > 0 else -1)
            n, d = n2.astype(np.float32), np.float32(-(n2 @ c))
        inl = _largest_parts(inliers(n, d), min_fraction=0.05)
        # pixel footprint in m^2 (times 1/|cos| of viewing angle) for area measurements
        px, py, pz = flat[0][inl], flat[1][inl], flat[2][inl]
        rn = np.maximum(np.sqrt(px * px + py * py + pz * pz), 1e-9)  # |cos| of the viewing ray and the normal
        cosv = np.abs((px / rn) * n[0] + (py / rn) * n[1] + (pz / rn) * n[2])
        area = float(np.sum(pz ** 2 / np.maximum(cosv, 0.2))) / focal
        free.ravel()[inl] = False
        if area < min_area:
            break  # RANSAC takes the best-supported plane first: the rest are smaller
        planes.append(np.concatenate([n, [d]]))
        grid[inl] = len(planes)
    return grid.reshape(h, w), planes


def _largest_parts(mask: np.ndarray, min_fraction: float = 0.05) -> np.ndarray:
    """Flat indices of the pixels of ``mask`` in connected parts holding at least ``min_fraction`` of its
    largest part."""
    n, lab = cv2.connectedComponents(np.ascontiguousarray(mask).view(np.uint8), connectivity=8)
    idx = np.flatnonzero(mask)
    if n <= 1:
        return idx
    part = lab.ravel()[idx]
    areas = np.bincount(part, minlength=n)[1:]
    keep = np.concatenate([[False], areas >= max(min_fraction * areas.max(), 20)])
    return idx if keep[1:].all() else idx[keep[part]]
