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

import functools
import logging

import cv2
import numpy as np

from supportmap.datasets.errors import DataFormatError, NotBuiltError
from supportmap.datasets.types import Sequence, View
from supportmap.inference.merge import (FEATURES, boundary_pixels, fit_merge_classifier, gbt_probability,
                                        load_merge_model, merge_boundary, merge_pairs, merge_roots, merged_sums,
                                        pair_features, pixel_channels, region_sums)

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


def _planes_of(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    X, Y, Z = _planes_of(pts)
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


# ---------------------------------------------------------------- support planes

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
    X, Y, Z = _planes_of(pts)  # channel planes: fast full-grid tests
    NX, NY, NZ = _planes_of(normals)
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


# ---------------------------------------------------------------- over-segmentation

def _flat_pairs(h: int, w: int, dv: int, du: int) -> tuple[slice, slice]:
    """Flat slices (p, q) of an h x w grid pairing pixel i with i + dv w + du (dv >= 0, dv w + du > 0).

    Contiguous, hence fast; pairs whose partner wraps into another row are dropped by ``_mark_pairs``.
    """
    o = dv * w + du
    n = max(h * w - o, 0)
    return slice(0, n), slice(o, o + n)


def _mark_pairs(edge: np.ndarray, cut: np.ndarray, h: int, w: int, dv: int, du: int) -> None:
    """Mark both ends of the cut pairs of ``_flat_pairs`` on the flat ``edge`` (wrapping pairs are not pairs)."""
    if du:
        full = np.zeros(h * w, bool)
        full[:cut.size] = cut
        cols = full.reshape(h, w)
        if du > 0:
            cols[:, max(w - du, 0):] = False
        else:
            cols[:, :min(-du, w)] = False
        cut = full[:cut.size]
    p, q = _flat_pairs(h, w, dv, du)
    edge[p] |= cut
    edge[q] |= cut


def color_edges(color: np.ndarray, valid: np.ndarray, step: int = 2, chroma: float = 14.0,
                blur: int = 5) -> np.ndarray:
    """Pixels where the chroma (CIE a*, b*) changes by more than ``chroma`` over ``step`` pixels.

    Chroma rather than brightness: shading and the texture of one surface change
    brightness mostly; two objects differ in hue (ΔE ~ 10-15 is a clearly visible
    difference, Sharma 2003).
    """
    rgb = cv2.blur(color, (blur, blur)).astype(np.float32)
    rgb /= 255.0
    _, ca, cb = cv2.split(cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab))
    h, w = valid.shape
    ca, cb, valid = ca.ravel(), cb.ravel(), np.ascontiguousarray(valid).ravel()
    edge = np.zeros(h * w, bool)
    for dv, du in ((0, step), (step, 0)):
        p, q = _flat_pairs(h, w, dv, du)
        da, db = ca[q] - ca[p], cb[q] - cb[p]
        da *= da
        db *= db
        da += db
        cut = np.sqrt(da, out=da) > chroma
        cut &= valid[p]
        cut &= valid[q]
        _mark_pairs(edge, cut, h, w, dv, du)
    return edge.reshape(h, w)


def crease_edges(pts: np.ndarray, normals: np.ndarray, ok: np.ndarray, step: int = 2,
                 jump_rel: float = 0.02, jump_abs: float = 0.006, concave: float = 0.2,
                 step_abs: float = 0.008, step_rel: float = 0.004, n_directions: int = 2,
                 sigma: np.ndarray | None = None) -> np.ndarray:
    """Pixels at a depth discontinuity or a concave crease (boolean grid).

    A pair p, q ``step`` pixels apart is concave when (n_q - n_p) . (x_q - x_p) / |x_q - x_p|
    < -``concave`` (local convexity, Stein et al. 2014); a jump when |z_q - z_p| >
    ``jump_rel`` z + ``jump_abs`` (Kinect noise grows ~ z^2; 2 % covers grazing table views);
    a step when two nearly parallel normals see an offset along them above ``step_abs`` +
    ``step_rel`` z (about three times Kinect's depth noise at 1 m, Khoshelham & Elberink 2012).
    ``sigma``: kinect_sigma of the grid's depths when already computed.
    """
    h, w = ok.shape
    X, Y, Z = (a.ravel() for a in _planes_of(pts))  # flat: pairs are contiguous slices (_flat_pairs)
    NX, NY, NZ = (a.ravel() for a in _planes_of(normals))
    ok = np.ascontiguousarray(ok).ravel()
    edge = np.zeros(h * w, bool)
    directions = ((0, step), (step, 0), (step, step), (step, -step))
    sig = kinect_sigma(Z) if sigma is None else np.ascontiguousarray(sigma).ravel()
    # normals get noisier with depth relative to the pixel spacing: scale the crease test with it
    crease = -concave * np.maximum(1.0, (sig / np.maximum(Z, 1e-3)) / kinect_sigma(np.float32(1.0)))
    jump_floor = 6.0 * sig
    step_thr = np.maximum(step_abs + step_rel * Z, 3.0 * sig)
    for dv, du in directions[:n_directions]:
        p, q = _flat_pairs(h, w, dv, du)  # pairs whose partner falls outside the grid are never cut
        z, zq = Z[p], Z[q]
        both = (z > 0) & (zq > 0)
        dz = zq - z
        jump = np.maximum(z, zq)
        jump *= jump_rel
        jump += jump_abs
        jump = np.abs(dz) > np.maximum(jump, jump_floor[p], out=jump)
        jump &= both
        dx, dy = X[q] - X[p], Y[q] - Y[p]
        nx, ny, nz, mx, my, mz = NX[p], NY[p], NZ[p], NX[q], NY[q], NZ[q]
        dn = dx * dx
        dn += dy * dy
        dn += dz * dz
        dn = np.maximum(np.sqrt(dn, out=dn), 1e-9, out=dn)
        c = (mx - nx) * dx
        c += (my - ny) * dy
        c += (mz - nz) * dz
        c /= dn
        okpq = ok[p] & ok[q]
        conc = c < crease[p]
        conc &= okpq
        conc &= ~jump
        # a step between parallel faces (a flat box on a flat box): offset along the shared normal
        sx, sy, sz = nx + mx, ny + my, nz + mz
        off = sx * dx
        off += sy * dy
        off += sz * dz
        np.abs(off, out=off)
        sn = sx * sx
        sn += sy * sy
        sn += sz * sz
        off /= np.maximum(np.sqrt(sn, out=sn), 1e-9, out=sn)
        par = nx * mx
        par += ny * my
        par += nz * mz
        stepped = par > 0.9
        stepped &= okpq
        stepped &= off > step_thr[p]
        cut = jump | conc
        cut |= stepped
        _mark_pairs(edge, cut, h, w, dv, du)  # both ends of the pair
    return edge.reshape(h, w)


def over_segment(depth: np.ndarray, plane_grid: np.ndarray, edges: np.ndarray,
                 min_segment: int = 15) -> np.ndarray:
    """Connected parts of the non-edge, non-plane pixels, plus the planes; every valid pixel labelled.

    Planes keep labels 1..k; segments follow. Edge pixels and tiny parts take the
    label of the nearest labelled pixel.
    """
    valid = depth > 0
    k = int(plane_grid.max())
    free = plane_grid == 0
    free &= valid
    free &= ~edges
    n, lab = cv2.connectedComponents(free.view(np.uint8), connectivity=4)
    big = np.bincount(lab.ravel(), minlength=n) >= min_segment
    big[0] = False
    remap = np.zeros(n, np.int32)
    remap[big] = np.arange(1, int(big.sum()) + 1) + k
    seg = remap[lab]
    np.copyto(seg, plane_grid, where=plane_grid > 0, casting="unsafe")
    return fill_nearest(seg, valid)


def fill_nearest(seg: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """Give every unlabelled valid pixel the label of the nearest labelled pixel (0 off ``valid``; None = all valid).

    Nearest as scipy's exact Euclidean feature transform picks it: among equally near
    pixels the one in the leftmost column, then the topmost row.
    """
    hole = seg == 0
    if hole.all():
        return seg
    seg = np.array(seg, np.int32)
    if hole.any():
        want = np.flatnonzero(hole if valid is None else hole & valid)
        near = _ring_nearest(seg, hole, want)
        if near is None:  # pixels far from any label: the full transform
            from scipy import ndimage

            iv, iu = ndimage.distance_transform_edt(hole, return_distances=False, return_indices=True)
            iv *= seg.shape[1]
            iv += iu
            seg = np.take(seg, iv)  # flat indices into seg
        else:
            seg.ravel()[want] = near
    if valid is not None:
        seg *= np.asarray(valid, bool)
    return seg


@functools.lru_cache(maxsize=8)
def _ring_offsets(r2: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (dv, du) with 0 < dv^2 + du^2 <= ``r2``, by distance, then column, then row."""
    r = int(np.sqrt(r2))
    dv, du = (a.ravel() for a in np.mgrid[-r:r + 1, -r:r + 1])
    d2 = dv * dv + du * du
    keep = (d2 > 0) & (d2 <= r2)
    order = np.lexsort((dv[keep], du[keep], d2[keep]))
    return dv[keep][order], du[keep][order]


def _ring_nearest(seg: np.ndarray, hole: np.ndarray, want: np.ndarray, stages: tuple = (2, 8, 32, 72),
                  budget: int = 160_000) -> np.ndarray | None:
    """Labels of the nearest non-hole pixels of the flat pixels ``want`` (scipy's tie order), searched in
    growing discs; None when a disc would test over ``budget`` pixels (the full transform is cheaper then)."""
    h, w = seg.shape
    r = int(np.sqrt(stages[-1]))
    W = w + 2 * r  # padded by the largest disc's radius: no bounds tests
    feature = np.zeros((h + 2 * r, W), bool)
    feature[r:r + h, r:r + w] = ~hole
    labels = np.zeros((h + 2 * r, W), np.int32)
    labels[r:r + h, r:r + w] = seg
    feature, labels = feature.ravel(), labels.ravel()
    v, u = np.divmod(want, w)
    base = ((v + r) * W + (u + r)).astype(np.int32)
    out = np.zeros(want.size, np.int32)
    todo = np.arange(want.size)
    for r2 in stages:
        dv, du = _ring_offsets(r2)
        if todo.size * dv.size > budget:
            return None
        at = base[todo, None] + (dv * W + du).astype(np.int32)
        hit = feature[at]
        first = np.argmax(hit, axis=1)  # the first offset in tie order holding a label, if any
        rows = np.arange(todo.size)
        found = hit[rows, first]
        out[todo[found]] = labels[at[rows[found], first[found]]]
        todo = todo[~found]
        if todo.size == 0:
            return out
    return None


def relabel_sequential(seg: np.ndarray) -> np.ndarray:
    """Labels renumbered 1..n in raster order of first appearance (0 stays 0)."""
    flat = seg.ravel()
    if flat.size == 0:
        return np.zeros(seg.shape, np.int32)
    # a label first appears at the start of a run of equal labels: order the runs' labels instead of the pixels
    starts = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.concatenate([flat[:1], flat[starts]])
    ids, first = np.unique(runs, return_index=True)
    ids = ids[np.argsort(first)]
    ids = ids[ids != 0]
    lut = np.zeros(int(flat.max()) + 1, np.int32)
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
    sigma = kinect_sigma(depth)
    planes, eqs = find_planes(pts, normals, ok, focal, up=upc, seed=seed, **{"sigma": sigma, **plane_params})
    edges = crease_edges(pts, normals, ok, **{"sigma": sigma, **edge_params})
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
        boundary = boundary_pixels(seg, channels)
        for _ in range(merge_rounds):
            pairs, X = pair_features(seg, g["pts"], g["normals"], g["ok"], g["color"], g["n_planes"],
                                     channels=channels, sums=sums, boundary=boundary)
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
            boundary = merge_boundary(boundary, roots)
    # tiny regions join their nearest neighbour
    area = np.bincount(seg.ravel())
    small = area < max(min_pixels // (factor * factor), 1)
    small[0] = True
    if small[seg].all():
        small[:] = False
        small[0] = True
    # every half-resolution cell gets a label (full-resolution readings next to holes keep one)
    seg = relabel_sequential(fill_nearest(np.where(small[seg], 0, seg), None))
    full = cv2.resize(seg, (view.shape[1], view.shape[0]), interpolation=cv2.INTER_NEAREST)
    full *= view.valid  # 0 where no depth (a product: cheaper than a masked store)
    top = int(seg.max())
    # a region keeps a pixel when one of its cells' own sample (full[factor v, factor u]) has depth
    exact = view.shape == (factor * seg.shape[0], factor * seg.shape[1])
    if not (exact and np.count_nonzero(np.bincount(seg[g["depth"] > 0], minlength=top + 1)[1:]) == top) \
            and np.count_nonzero(np.bincount(full.ravel(), minlength=top + 1)[1:]) != top:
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
