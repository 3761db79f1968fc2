"""RGB-D segmentation of one view into object regions (thesis 2.3, improved).

The thesis over-segments with gPb superpixels and merges them with a boosted
boundary classifier; it names segmentation as its main weakness. Here:

1. support planes (floor, walls, table top) are found by normal-guided RANSAC
   and become one region each, even when clutter cuts them into pieces;
2. the rest is over-segmented by cutting the pixel grid at depth
   discontinuities and at concave creases (objects touch each other along
   concave edges, while an object's own edges are convex — the
   local-convexity idea of Stein et al., CVPR 2014), at steps between parallel
   faces and at chroma edges (two objects side by side with flush faces);
3. adjacent segments are merged by a learned boundary classifier
   (``supportmap.inference.merge``) trained on generated scenes.

Everything runs at half resolution and is vectorised with numpy/opencv.
Thresholds scale with the Kinect noise model (``kinect_sigma``).
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from supportmap.datasets.errors import DataFormatError, NotBuiltError
from supportmap.datasets.types import Sequence, View
from supportmap.inference.merge import (FEATURES, fit_merge_classifier, gbt_probability, load_merge_model,
                                        merge_pairs, merge_roots, merged_sums, pair_features, pixel_channels,
                                        region_sums)

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- geometry on the pixel grid

def kinect_sigma(z: np.ndarray) -> np.ndarray:
    """Kinect v1 depth noise in metres at depth ``z``: Nguyen et al. 2012 axial sigma
    0.0012 + 0.0019 (z - 0.4)^2 plus half the disparity quantisation step z^2 / 348
    (f = 580 px, b = 0.075 m, 1/8 px; Khoshelham & Elberink 2012)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2 + 0.5 * z ** 2 / 348.0


def half_resolution(view: View, factor: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Subsampled depth, colour and organised points (h x w x 3, camera frame) of ``view``."""
    k = view.intrinsics
    depth = np.ascontiguousarray(view.depth[::factor, ::factor]).astype(np.float32)
    h, w = depth.shape
    color = cv2.resize(view.color, (w, h), interpolation=cv2.INTER_AREA)
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    fx, fy, cx, cy = k.fx / factor, k.fy / factor, k.cx / factor, k.cy / factor
    pts = np.stack([(u - cx) * depth / fx, (v - cy) * depth / fy, depth], axis=-1)
    return depth, color, pts


def grid_normals(pts: np.ndarray, depth: np.ndarray, step: int = 1, smooth: int = 5,
                 max_jump: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (towards the camera) of an organised cloud by central differences, box-smoothed.

    Returns (normals h x w x 3, ok mask). ``max_jump`` (relative depth step) keeps
    differences from spanning depth discontinuities.
    """
    valid = depth > 0
    h, w = depth.shape
    s = step
    X, Y, Z = (np.pad(pts[..., i], s, mode="edge") for i in range(3))
    vpad = np.pad(valid, s, mode="constant")
    right, left = (slice(s, s + h), slice(2 * s, 2 * s + w)), (slice(s, s + h), slice(0, w))
    down, up = (slice(2 * s, 2 * s + h), slice(s, s + w)), (slice(0, h), slice(s, s + w))
    ok = valid & vpad[right] & vpad[left] & vpad[down] & vpad[up]
    z = np.maximum(depth, 1e-6)
    ok &= (np.abs(Z[right] - Z[left]) < 2 * max_jump * z) & (np.abs(Z[down] - Z[up]) < 2 * max_jump * z)
    # n = (right - left) x (down - up), component by component (as np.cross computes it)
    ax, ay, az = X[right] - X[left], Y[right] - Y[left], Z[right] - Z[left]
    bx, by, bz = X[down] - X[up], Y[down] - Y[up], Z[down] - Z[up]
    n = np.empty((h, w, 3), np.float32)
    n[..., 0] = ay * bz - az * by
    n[..., 1] = az * bx - ax * bz
    n[..., 2] = ax * by - ay * bx
    np.copyto(n, 0.0, where=~ok[..., None])
    if smooth > 1:
        n = cv2.boxFilter(n, -1, (smooth, smooth), normalize=False)
    nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    ok &= norm > 1e-9
    n /= np.maximum(norm, 1e-12)[..., None]
    flip = (n[..., 0] * pts[..., 0] + n[..., 1] * pts[..., 1] + n[..., 2] * pts[..., 2]) > 0  # towards the camera
    np.negative(n, out=n, where=flip[..., None])
    np.copyto(n, 0.0, where=~ok[..., None])
    return n, ok


# ---------------------------------------------------------------- support planes

def find_planes(pts: np.ndarray, normals: np.ndarray, ok: np.ndarray, focal: float, up: np.ndarray | None = None,
                seed: int = 0, max_planes: int = 8, hypotheses: int = 120, sample: int = 1200,
                distance: float = 0.012, normal_angle: float = 20.0, min_area: float = 0.1,
                axis_angle: float = 15.0) -> tuple[np.ndarray, list[np.ndarray]]:
    """Large planes (floor, walls, table top) as an int label grid (0 = none, 1..k) and their [n, d].

    ``focal`` is fx * fy of the grid (for areas). One-point RANSAC: each hypothesis is a
    pixel's point and smoothed normal. Inliers lie within max(``distance``, 3 kinect_sigma(z))
    (12 mm ~ 3 sigma at 1.2 m) with normals within ``normal_angle`` (loosened beyond 1.5 m);
    ``min_area`` (m^2) separates furniture and room planes from props' faces
    (a 30 x 30 cm box face is 0.09 m^2); with ``up`` known, planes must be
    horizontal or vertical within ``axis_angle`` degrees.
    """
    rng = np.random.default_rng(seed)
    h, w = ok.shape
    grid = np.zeros((h, w), np.int32)
    planes: list[np.ndarray] = []
    free = ok.copy()
    z = pts[..., 2]
    # inlier bands widen with the sensor noise: 3 sigma in distance, normals loosen with depth
    dist_thr = np.maximum(distance, 3.0 * kinect_sigma(z)).astype(np.float32)
    cos_grid = np.cos(np.deg2rad(np.minimum(normal_angle * np.maximum(1.0, z / 1.5), 60.0))).astype(np.float32)
    dflat, cflat = dist_thr.ravel(), cos_grid.ravel()
    X, Y, Z = (np.ascontiguousarray(pts[..., i]) for i in range(3))  # channel planes: fast full-grid tests
    NX, NY, NZ = (np.ascontiguousarray(normals[..., i]) for i in range(3))

    def inliers(n: np.ndarray, d: np.float32) -> np.ndarray:  # the same arithmetic as pts @ n + d
        return free & (np.abs(X * n[0] + Y * n[1] + Z * n[2] + d) < dist_thr) \
            & (np.abs(NX * n[0] + NY * n[1] + NZ * n[2]) > cos_grid)

    for _ in range(max_planes):
        idx = np.flatnonzero(free)
        if idx.size < 500:
            break
        sub = idx if idx.size <= sample else rng.choice(idx, sample, replace=False)
        hyp = rng.choice(sub, min(hypotheses, sub.size), replace=False)
        P = pts.reshape(-1, 3)
        N = normals.reshape(-1, 3)
        hn, hp = N[hyp], P[hyp]
        hd = -np.sum(hn * hp, axis=1)
        if up is not None:
            cu = np.abs(hn @ up)
            keep = (cu > np.cos(np.deg2rad(axis_angle))) | (cu < np.sin(np.deg2rad(axis_angle)))
            if not keep.any():
                break
            hn, hd = hn[keep], hd[keep]
        dist = np.abs(P[sub] @ hn.T + hd)  # sample x hyp
        agree = np.abs(N[sub] @ hn.T) > cflat[sub, None]
        score = np.sum((dist < dflat[sub, None]) & agree, axis=0)
        best = int(np.argmax(score))
        n, d = hn[best], hd[best]
        # refine on the free inliers by least squares (smallest eigenvector of the scatter), then re-test
        for _refine in range(1):
            inl = inliers(n, d)
            q = np.stack([X[inl], Y[inl], Z[inl]], axis=1).astype(np.float64)
            if q.shape[0] < 50:
                break
            c = q.mean(axis=0)
            qc = q - c
            _, vecs = np.linalg.eigh(qc.T @ qc)
            n2 = vecs[:, 0] * (1 if vecs[:, 0] @ n > 0 else -1)
            n, d = n2.astype(np.float32), np.float32(-(n2 @ c))
        inl = _largest_parts(inliers(n, d), min_fraction=0.05)
        # pixel footprint in m^2 (times 1/|cos| of viewing angle) for area measurements
        px, py, pz = X[inl], Y[inl], Z[inl]
        rn = np.maximum(np.sqrt(px * px + py * py + pz * pz), 1e-9)  # |cos| of the viewing ray and the normal
        cosv = np.abs((px / rn) * n[0] + (py / rn) * n[1] + (pz / rn) * n[2])
        area = float(np.sum(pz ** 2 / np.maximum(cosv, 0.2))) / focal
        free &= ~inl
        if area < min_area:
            break  # RANSAC takes the best-supported plane first: the rest are smaller
        planes.append(np.concatenate([n, [d]]))
        grid[inl] = len(planes)
    return grid, planes


def _largest_parts(mask: np.ndarray, min_fraction: float = 0.05) -> np.ndarray:
    """Keep the connected parts of ``mask`` holding at least ``min_fraction`` of its largest part."""
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)  # stats by bincount: cheaper
    if n <= 1:
        return mask
    areas = np.bincount(lab.ravel(), minlength=n)[1:]
    keep = np.concatenate([[False], areas >= max(min_fraction * areas.max(), 20)])
    return mask if keep[1:].all() else keep[lab]


# ---------------------------------------------------------------- over-segmentation

def _shift(a: np.ndarray, dv: int, du: int, fill=0) -> np.ndarray:
    """``a`` moved so that out[v, u] = a[v + dv, u + du] (``fill`` outside)."""
    out = np.full_like(a, fill)
    h, w = a.shape[:2]
    vs, vd = (slice(dv, h), slice(0, h - dv)) if dv >= 0 else (slice(0, h + dv), slice(-dv, h))
    us, ud = (slice(du, w), slice(0, w - du)) if du >= 0 else (slice(0, w + du), slice(-du, w))
    out[vd, ud] = a[vs, us]
    return out


def _pair_views(h: int, w: int, dv: int, du: int) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Slices (p, q) of an h x w grid pairing each pixel p with q = p + (dv, du) where both exist."""
    pv, qv = (slice(0, h - dv), slice(dv, h)) if dv >= 0 else (slice(-dv, h), slice(0, h + dv))
    pu, qu = (slice(0, w - du), slice(du, w)) if du >= 0 else (slice(-du, w), slice(0, w + du))
    return (pv, pu), (qv, qu)


def color_edges(color: np.ndarray, valid: np.ndarray, step: int = 2, chroma: float = 14.0,
                blur: int = 5) -> np.ndarray:
    """Pixels where the chroma (CIE a*, b*) changes by more than ``chroma`` over ``step`` pixels.

    Chroma rather than brightness: shading and the texture of one surface change
    brightness mostly; two objects differ in hue (ΔE ~ 10-15 is a clearly visible
    difference, Sharma 2003).
    """
    lab = cv2.cvtColor(cv2.blur(color, (blur, blur)).astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    ca, cb = np.ascontiguousarray(lab[..., 1]), np.ascontiguousarray(lab[..., 2])
    h, w = valid.shape
    edge = np.zeros(valid.shape, bool)
    for dv, du in ((0, step), (step, 0)):
        p, q = _pair_views(h, w, dv, du)
        da, db = ca[q] - ca[p], cb[q] - cb[p]
        cut = valid[p] & valid[q] & (np.sqrt(da * da + db * db) > chroma)
        edge[p] |= cut
        edge[q] |= cut
    return edge


def crease_edges(pts: np.ndarray, normals: np.ndarray, ok: np.ndarray, step: int = 2,
                 jump_rel: float = 0.02, jump_abs: float = 0.006, concave: float = 0.2,
                 step_abs: float = 0.008, step_rel: float = 0.004, n_directions: int = 2) -> np.ndarray:
    """Pixels at a depth discontinuity or a concave crease (boolean grid).

    A pair p, q ``step`` pixels apart is concave when (n_q - n_p) . (x_q - x_p) / |x_q - x_p|
    < -``concave`` (local convexity, Stein et al. 2014); a jump when |z_q - z_p| >
    ``jump_rel`` z + ``jump_abs`` (Kinect noise grows ~ z^2; 2 % covers grazing table views);
    a step when two nearly parallel normals see an offset along them above ``step_abs`` +
    ``step_rel`` z (about three times Kinect's depth noise at 1 m, Khoshelham & Elberink 2012).
    """
    h, w = ok.shape
    X, Y, Z = (np.ascontiguousarray(pts[..., i]) for i in range(3))
    NX, NY, NZ = (np.ascontiguousarray(normals[..., i]) for i in range(3))
    edge = np.zeros(ok.shape, bool)
    directions = ((0, step), (step, 0), (step, step), (step, -step))
    sig = kinect_sigma(Z)
    # normals get noisier with depth relative to the pixel spacing: scale the crease test with it
    noise_gain = np.maximum(1.0, (sig / np.maximum(Z, 1e-3)) / kinect_sigma(np.float32(1.0)))
    for dv, du in directions[:n_directions]:
        p, q = _pair_views(h, w, dv, du)  # pairs whose partner falls outside the grid are never cut
        z, zq, sp = Z[p], Z[q], sig[p]
        both = (z > 0) & (zq > 0)
        zz = np.maximum(z, zq)
        jump = both & (np.abs(zq - z) > np.maximum(jump_rel * zz + jump_abs, 6.0 * sp))
        dx, dy, dz = X[q] - X[p], Y[q] - Y[p], zq - z
        nx, ny, nz, mx, my, mz = NX[p], NY[p], NZ[p], NX[q], NY[q], NZ[q]
        dn = np.sqrt(dx * dx + dy * dy + dz * dz)
        c = ((mx - nx) * dx + (my - ny) * dy + (mz - nz) * dz) / np.maximum(dn, 1e-9)
        okpq = ok[p] & ok[q]
        conc = okpq & ~jump & (c < -concave * noise_gain[p])
        # a step between parallel faces (a flat box on a flat box): offset along the shared normal
        sx, sy, sz = nx + mx, ny + my, nz + mz
        off = np.abs(sx * dx + sy * dy + sz * dz) / np.maximum(np.sqrt(sx * sx + sy * sy + sz * sz), 1e-9)
        stepped = okpq & ((nx * mx + ny * my + nz * mz) > 0.9) & (off > np.maximum(step_abs + step_rel * z, 3.0 * sp))
        cut = jump | conc | stepped
        edge[p] |= cut
        edge[q] |= cut  # mark both ends of the pair
    return edge


def over_segment(depth: np.ndarray, plane_grid: np.ndarray, edges: np.ndarray,
                 min_segment: int = 15) -> np.ndarray:
    """Connected parts of the non-edge, non-plane pixels, plus the planes; every valid pixel labelled.

    Planes keep labels 1..k; segments follow. Edge pixels and tiny parts take the
    label of the nearest labelled pixel.
    """
    valid = depth > 0
    k = int(plane_grid.max())
    free = valid & (plane_grid == 0) & ~edges
    n, lab = cv2.connectedComponents(free.astype(np.uint8), connectivity=4)
    big = np.concatenate([[False], np.bincount(lab.ravel(), minlength=n)[1:] >= min_segment])
    remap = np.zeros(n, np.int32)
    remap[big] = np.arange(1, int(big.sum()) + 1) + k
    seg = np.where(plane_grid > 0, plane_grid, remap[lab]).astype(np.int32)
    return fill_nearest(seg, valid)


def fill_nearest(seg: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Give every unlabelled valid pixel the label of the nearest labelled pixel (0 off ``valid``)."""
    from scipy import ndimage

    hole = seg == 0
    if hole.all():
        return seg
    if hole.any():
        _, (iv, iu) = ndimage.distance_transform_edt(hole, return_distances=True, return_indices=True)
        seg = seg[iv, iu]
    return np.where(valid, seg, 0).astype(np.int32)


def relabel_sequential(seg: np.ndarray) -> np.ndarray:
    """Labels renumbered 1..n in raster order of first appearance (0 stays 0)."""
    flat = seg.ravel()
    top = int(flat.max()) if flat.size else 0
    if 0 <= int(flat.min(initial=0)) and top < 65536:  # first appearances by a stable radix sort of the labels
        srt = np.argsort(flat.astype(np.uint16), kind="stable")
        counts = np.bincount(flat, minlength=top + 1)
        ids = np.flatnonzero(counts)
        first = srt[(np.cumsum(counts) - counts)[ids]]
    else:
        ids, first = np.unique(flat, return_index=True)
    order = np.argsort(first)
    ids = ids[order]
    ids = ids[ids != 0]
    lut = np.zeros(top + 1, np.int32)
    lut[ids] = np.arange(1, ids.size + 1, dtype=np.int32)
    return lut[seg]


# ---------------------------------------------------------------- the whole segmentation

_DEFAULT_MODEL: dict | None = None


def _default_model() -> dict | None:
    """The shipped merge model, loaded once; None (with a warning) when it is missing."""
    global _DEFAULT_MODEL
    if _DEFAULT_MODEL is None:
        try:
            _DEFAULT_MODEL = load_merge_model()
        except NotBuiltError as exc:
            log.warning("%s; segments are not merged", exc)
            _DEFAULT_MODEL = {}
    return _DEFAULT_MODEL or None


def _grid(view: View, up: np.ndarray | None, factor: int, seed: int, plane_params: dict, edge_params: dict,
          min_segment: int, chroma: float = 14.0) -> dict:
    """Half-resolution geometry, planes and over-segmentation of ``view``."""
    depth, color, pts = half_resolution(view, factor)
    normals, ok = grid_normals(pts, depth)
    k = view.intrinsics
    focal = (k.fx / factor) * (k.fy / factor)
    upc = None if up is None else np.asarray(up, np.float64) / np.linalg.norm(up)
    planes, eqs = find_planes(pts, normals, ok, focal, up=upc, seed=seed, **plane_params)
    edges = crease_edges(pts, normals, ok, **edge_params)
    if chroma:
        edges |= color_edges(color, depth > 0, chroma=chroma)
    seg = over_segment(depth, planes, edges, min_segment=min_segment)
    return {"depth": depth, "color": color, "pts": pts, "normals": normals, "ok": ok, "seg": seg,
            "n_planes": len(eqs), "planes": eqs}


def segment_view(view: View, up: np.ndarray | None = None, model: dict | None = None, *,
                 factor: int = 2, seed: int = 0, merge_threshold: float = 0.5, merge_rounds: int = 3,
                 min_pixels: int = 200, min_segment: int = 4, chroma: float = 14.0, plane_jump: float = 0.5,
                 min_boundary: int = 4,
                 plane_params: dict | None = None, edge_params: dict | None = None) -> np.ndarray:
    """Int32 label image of ``view``: 0 = no depth, regions 1..n in raster order of first pixel.

    ``up`` is gravity's opposite in the camera frame (optional); ``model`` a merge
    model (default: the shipped one; ``{}`` = no merging). ``min_segment`` (half-resolution
    cells) is the smallest over-segment kept, ``chroma`` the colour-edge threshold (0 = off). ``min_pixels`` (full resolution) is the smallest
    region kept; smaller ones join their nearest neighbour.
    """
    g = _grid(view, up, factor, seed, plane_params or {}, edge_params or {}, min_segment, chroma)
    seg = g["seg"]
    model = model if model is not None else _default_model()
    if model:
        channels = pixel_channels(g["pts"], g["normals"], g["ok"], g["color"])
        sums = region_sums(seg, channels)
        for _ in range(merge_rounds):
            pairs, X = pair_features(seg, g["pts"], g["normals"], g["ok"], g["color"], g["n_planes"],
                                     channels=channels, sums=sums)
            prob = gbt_probability(model, X)
            # a support plane and a surface behind a depth jump along most of their boundary are two
            # objects (wall behind a table top): such pairs are never merged, nor chained together
            cut = (X[:, FEATURES.index("plane_any")] > 0) & (X[:, FEATURES.index("jump_frac")] > plane_jump)
            # nor are segments touching at a few cells only (no boundary evidence to judge by)
            cut |= X[:, FEATURES.index("log_boundary")] < np.log(min_boundary)
            prob[cut] = 0.0
            if not np.any(prob > merge_threshold):
                break
            roots = merge_roots(int(seg.max()) + 1, pairs, prob, merge_threshold)
            seg = roots[seg]
            sums = merged_sums(sums, roots, int(seg.max()) + 1)  # segment sums add up: no pixel pass
    # tiny regions join their nearest neighbour
    area = np.bincount(seg.ravel())
    small = area < max(min_pixels // (factor * factor), 1)
    small[0] = True
    if small[seg].all():
        small[:] = False
        small[0] = True
    # every half-resolution cell gets a label (full-resolution readings next to holes keep one)
    seg = relabel_sequential(fill_nearest(np.where(small[seg], 0, seg), np.ones(seg.shape, bool)))
    full = cv2.resize(seg.astype(np.float32), (view.shape[1], view.shape[0]),
                      interpolation=cv2.INTER_NEAREST).astype(np.int32)
    full[~view.valid] = 0
    if np.count_nonzero(np.bincount(full.ravel(), minlength=int(seg.max()) + 1)[1:]) != int(seg.max()):
        full = relabel_sequential(full)  # a region vanished with the full-resolution holes
    return full


def regions_from_labels(labels: np.ndarray, min_pixels: int = 200) -> tuple[np.ndarray, dict[int, int]]:
    """Ground-truth regions: (labels renumbered 1..n in raster order, {new id: original id}).

    Regions under ``min_pixels`` pixels (default of SegmentationConfig.min_region_pixels) become 0.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise DataFormatError("labels", f"label image must be 2-D, got shape {labels.shape}")
    lab = labels.astype(np.int64)
    ids, counts = np.unique(lab, return_counts=True)
    drop = ids[(counts < min_pixels) | (ids <= 0)]
    lab = np.where(np.isin(lab, drop), 0, lab)
    flat = lab.ravel()
    uid, first = np.unique(flat, return_index=True)
    keep = uid[np.argsort(first)]
    keep = keep[keep != 0]
    out = np.zeros(flat.shape, np.int32)
    sorter = np.argsort(keep)
    nz = flat != 0
    out[nz] = (sorter[np.searchsorted(keep[sorter], flat[nz])] + 1).astype(np.int32)
    mapping = {i + 1: int(o) for i, o in enumerate(keep)}
    return out.reshape(labels.shape), mapping


# ---------------------------------------------------------------- training the merge step

def merge_training_pairs(view: View, up: np.ndarray | None = None, *, factor: int = 2, seed: int = 0,
                         min_segment: int = 4, purity: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """Pair features and same-object labels of one labelled view (over-segmentation and oracle-merged)."""
    if view.labels is None:
        raise DataFormatError(view.name or "view", "has no label image; cannot train the merge step")
    g = _grid(view, up, factor, seed, {}, {}, min_segment)
    gt = view.labels[::factor, ::factor].astype(np.int64)
    seg = g["seg"]
    Xs, ys = [], []
    for _round in range(2):
        k = int(seg.max()) + 1
        m = seg > 0
        key = seg[m].astype(np.int64) * (gt.max() + 1) + gt[m]
        uk, cnt = np.unique(key, return_counts=True)
        sid, gid = uk // (gt.max() + 1), uk % (gt.max() + 1)
        best = np.zeros(k, np.int64)
        best_cnt = np.zeros(k)
        order = np.lexsort((cnt, sid))  # for each segment, its most frequent gt id comes last
        best[sid[order]] = gid[order]
        best_cnt[sid[order]] = cnt[order]
        area = np.bincount(seg.ravel(), minlength=k)
        pure = (best_cnt / np.maximum(area, 1) >= purity) & (best > 0)
        pairs, X = pair_features(seg, g["pts"], g["normals"], g["ok"], g["color"], g["n_planes"])
        if pairs.shape[0] == 0:
            break
        use = pure[pairs[:, 0]] & pure[pairs[:, 1]]
        y = (best[pairs[:, 0]] == best[pairs[:, 1]]).astype(np.int64)
        Xs.append(X[use])
        ys.append(y[use])
        seg = merge_pairs(seg, pairs, (y * use).astype(float), 0.5)  # oracle merge for the next round
    if not Xs:
        return np.zeros((0, len(FEATURES))), np.zeros(0, np.int64)
    return np.concatenate(Xs), np.concatenate(ys)


def train_merge_model(sequences: list[Sequence], seed: int = 0, max_views: int | None = None,
                      dull_colors: bool = True) -> dict[str, np.ndarray]:
    """Train the merge classifier on labelled views of ``sequences`` (deterministic; ``seed`` seeds boosting)."""
    Xs, ys = [], []
    for seq in sequences:
        views = seq.views if max_views is None else seq.views[:max_views]
        for v in views:
            if v.labels is None:
                continue
            X, y = merge_training_pairs(v)  # segmented as segment_view does by default (seed 0)
            Xs.append(X)
            ys.append(y)
    if not Xs:
        raise NotBuiltError("no labelled views to train the merge classifier on")
    return fit_merge_classifier(np.concatenate(Xs), np.concatenate(ys), seed=seed, dull_colors=dull_colors)


# ---------------------------------------------------------------- accuracy

def best_overlap(pred: np.ndarray, truth: np.ndarray, min_pixels: int = 0,
                 valid: np.ndarray | None = None) -> tuple[float, float, dict[int, float]]:
    """Average best overlap of Hoiem et al. (thesis 3.3.1): per ground-truth region, the best IoU
    over predicted regions; returns (unweighted mean, pixel-weighted mean, {truth id: best IoU}).

    Ground-truth regions under ``min_pixels`` pixels are left out; predicted label 0 never matches.
    With ``valid`` (e.g. ``view.valid``) only those pixels count: regions are defined where depth is.
    """
    pred = np.asarray(pred, np.int64).ravel()
    truth = np.asarray(truth, np.int64).ravel()
    if valid is not None:
        truth = np.where(np.asarray(valid).ravel(), truth, 0)
    if pred.shape != truth.shape:
        raise DataFormatError("labels", f"prediction and truth differ in size ({pred.size} vs {truth.size})")
    pa = np.bincount(pred)
    gi, g_inv, ga = np.unique(truth, return_inverse=True, return_counts=True)
    kp = pa.size
    both = (truth > 0) & (pred > 0)
    key = g_inv[both] * kp + pred[both]
    uk, inter = np.unique(key, return_counts=True)
    g_row, p_col = uk // kp, uk % kp
    iou = inter / (ga[g_row] + pa[p_col] - inter)
    best = np.zeros(gi.size)
    np.maximum.at(best, g_row, iou)
    keep = (gi > 0) & (ga >= min_pixels)
    if not keep.any():
        return 0.0, 0.0, {}
    b, a = best[keep], ga[keep]
    return float(b.mean()), float(np.sum(b * a) / a.sum()), {int(i): float(x) for i, x in zip(gi[keep], b)}
