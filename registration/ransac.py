"""Rigid fits: batched Kabsch (SVD) and vectorised RANSAC over 3-point samples."""

from __future__ import annotations

import numpy as np


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """4x4 rigid T minimising sum w |T src - dst|^2 (Kabsch / Umeyama without scale)."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    h = (src - cs).T @ ((dst - cd) * w[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = cd - r @ cs
    return t


def kabsch_batch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations Bx3x3 and translations Bx3 of the rigid fits of B point sets (BxKx3 each)."""
    cs, cd = src.mean(axis=1), dst.mean(axis=1)
    h = np.einsum("bki,bkj->bij", src - cs[:, None], dst - cd[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", vt, u)))  # det(V U^T)
    fix = np.ones((len(src), 3))
    fix[:, 2] = d
    r = np.einsum("bji,bj,bkj->bik", vt, fix, u)  # V diag(1,1,d) U^T
    t = cd - np.einsum("bij,bj->bi", r, cs)
    return r, t


def ransac_rigid(src: np.ndarray, dst: np.ndarray, iterations: int = 1000, threshold: float = 0.02,
                 seed: int = 0, batch: int = 500) -> tuple[np.ndarray, np.ndarray]:
    """Robust rigid T (src -> dst) from putative 3D matches; returns (4x4, inlier mask).

    Samples of 3 matches whose pairwise distances disagree by more than
    2*threshold are discarded before fitting (a rigid motion preserves lengths).
    """
    n = len(src)
    best_t, best_mask = np.eye(4), np.zeros(n, dtype=bool)
    if n < 3:
        return best_t, best_mask
    rng = np.random.default_rng(seed)
    best_count = -1
    for start in range(0, iterations, batch):
        b = min(batch, iterations - start)
        idx = rng.integers(0, n, size=(b, 3))
        s, d = src[idx], dst[idx]
        ls = np.linalg.norm(s - np.roll(s, 1, axis=1), axis=2)
        ld = np.linalg.norm(d - np.roll(d, 1, axis=1), axis=2)
        good = (np.abs(ls - ld).max(axis=1) < 2 * threshold) & (ls.min(axis=1) > 2 * threshold)
        if not good.any():
            continue
        r, t = kabsch_batch(s[good], d[good])
        res = src @ r.transpose(0, 2, 1) + (t[:, None] - dst[None])  # BxNx3 residuals (matmul: 3x einsum's speed)
        res *= res
        counts = (res.sum(axis=2) < threshold * threshold).sum(axis=1)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count = int(counts[k])
            best_t = np.eye(4)
            best_t[:3, :3], best_t[:3, 3] = r[k], t[k]
    if best_count < 3:
        return np.eye(4), np.zeros(n, dtype=bool)
    # refine on the inliers (two rounds of least squares)
    mask = np.zeros(n, dtype=bool)
    for _ in range(2):
        res = src @ best_t[:3, :3].T + best_t[:3, 3] - dst
        new = np.einsum("ni,ni->n", res, res) < threshold * threshold
        if new.sum() < 3:
            break
        mask = new
        best_t = kabsch(src[mask], dst[mask])
    return best_t, mask


def ransac_rigid_models(src: np.ndarray, dst: np.ndarray, iterations: int = 1000, threshold: float = 0.02,
                        seed: int = 0, max_models: int = 3,
                        min_inliers: int = 10) -> list[tuple[np.ndarray, np.ndarray]]:
    """Up to ``max_models`` rigid fits (src -> dst) by sequential RANSAC; all but the first need ``min_inliers``.

    After each fit its inliers are removed and RANSAC runs again on the rest: a repeated
    texture (tiled floor, a row of equal boxes) gives a consistent but wrong consensus that
    can outnumber the true one, so the caller scores every model geometrically.
    Returns [(4x4, inlier mask over all matches)], most inliers first; the first fit is always
    returned (it may have fewer than ``min_inliers``, for the caller to report).
    """
    models = []
    left = np.ones(len(src), dtype=bool)
    for k in range(max_models):
        idx = np.flatnonzero(left)
        if k > 0 and len(idx) < max(3, min_inliers):
            break
        t, mask = ransac_rigid(src[idx], dst[idx], iterations, threshold, seed + 104729 * k)
        if k > 0 and mask.sum() < min_inliers:
            break
        full = np.zeros(len(src), dtype=bool)
        full[idx[mask]] = True
        models.append((t, full))
        left &= ~full
    return models
