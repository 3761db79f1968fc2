"""Region geometry of one view (thesis 2.5): 3D points in a gravity-aligned frame, hull, boundary, baseline.

Every region of a label image becomes a ``Region`` holding what the pairwise
support features need: subsampled 3D points with +z up, centroid and
circumscribing radius (f_p, eq. 2.1), 3D convex hull (f_cnt, eq. 2.4), the
visible boundary with each image neighbour (f_br, eq. 2.3; f_depth, eq. 2.2)
and the baseline, the lowest points (f_stab, eq. 2.5).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.types import View

# points more than 2 cm above a region's 95th height percentile are the segmentation fringe of
# objects resting on it (a couple of boundary pixels), not part of its body
FRINGE_TOP = 0.02

log = logging.getLogger(__name__)


@dataclass
class Region:
    """One image region with its geometry in the gravity-aligned frame (+z up)."""

    id: int
    n_pixels: int
    bbox: tuple[int, int, int, int]  # row0, col0, row1, col1 (exclusive ends)
    pixels: np.ndarray  # flat pixel indices of the region (all, with or without depth)
    points: np.ndarray  # Nx3 subsampled 3D points, gravity frame
    centroid: np.ndarray
    radius: float  # circumscribing sphere radius about the centroid
    perimeter: int  # number of visible boundary pixels, perim(i) of eq. 2.3
    boundary_length: dict[int, int]  # L(i, j): boundary pixels of i touching region j
    border: dict[int, np.ndarray]  # 3D points of i's boundary pixels touching j
    band: dict[int, np.ndarray]  # 3D points of i within a few pixels of the boundary with j
    baseline: np.ndarray  # Kx3 lowest points
    z_min: float
    z_max: float
    ground_z: float  # lowest height of the whole view (floor or lowest surface)
    normal: np.ndarray  # mean surface normal, unit, +z component >= 0 when horizontal
    planarity: float  # 1 - 3 * smallest eigenvalue / trace of the point covariance
    extent: np.ndarray  # (major, minor) horizontal extent and vertical extent, metres
    image_centroid: np.ndarray  # (row, col) divided by (height, width)
    touches_border: bool  # region reaches the image border
    image_shape: tuple[int, int] = (0, 0)
    camera: np.ndarray = field(default_factory=lambda: np.zeros(3))  # camera centre, gravity frame
    extra: dict = field(default_factory=dict)

    @property
    def hull(self) -> ConvexHull | None:
        """3D convex hull of the body points (of at most 500 of them), None when degenerate; computed once."""
        if "hull" not in self.extra:
            pts = self.points[self.points[:, 2] <= self.body_top] if len(self.points) else self.points
            self.extra["hull"] = _hull(pts[:: max(1, len(pts) // 500)])
        return self.extra["hull"]

    @property
    def body_top(self) -> float:
        """Top of the region's body: its 95th height percentile plus 2 cm (FRINGE_TOP); higher points
        are a fringe of the objects resting on it that segmentation left in the region."""
        if "body_top" not in self.extra:
            self.extra["body_top"] = float(np.percentile(self.points[:, 2], 95)) + FRINGE_TOP \
                if len(self.points) else np.inf
        return self.extra["body_top"]

    @property
    def height(self) -> float:
        """Centroid height above the lowest point of the view."""
        return float(self.centroid[2] - self.ground_z)


def estimate_up(view: View, *, seed: int = 0, iterations: int = 256, threshold: float = 0.015,
                max_points: int = 6000, n_planes: int = 3, max_tilt_deg: float = 60.0) -> np.ndarray:
    """Gravity direction (+z up) in the camera frame from the dominant supporting plane (RANSAC).

    Up to ``n_planes`` planes are extracted in turn; the largest one whose normal is within
    ``max_tilt_deg`` of the image's up direction (-y of the camera) wins, so a wall behind
    the pile does not pass for the floor. The normal is oriented toward the camera.
    threshold: 1.5 cm inlier band, about the Kinect v1 depth noise at 2 m.
    """
    pts = view.points()
    if len(pts) < 3:
        raise DataFormatError(view.name or "<view>", "no depth readings to estimate gravity from")
    rng = np.random.default_rng(seed)
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(np.int64)]
    cam_up = np.array([0.0, -1.0, 0.0])
    best, best_count = None, 0
    remaining = pts
    for _ in range(n_planes):
        if len(remaining) < 50:
            break
        normal, inliers = _ransac_plane(remaining, rng, iterations, threshold)
        if normal is None:
            break
        if normal @ remaining[inliers].mean(axis=0) > 0:  # orient toward the camera at the origin
            normal = -normal
        tilt = np.degrees(np.arccos(np.clip(normal @ cam_up, -1.0, 1.0)))
        if tilt <= max_tilt_deg and inliers.sum() > best_count:
            best, best_count = normal, int(inliers.sum())
        remaining = remaining[~inliers]
    if best is None:
        log.warning("view %s: no near-horizontal plane found; assuming the camera is upright", view.name)
        return cam_up
    return best


def _ransac_plane(pts: np.ndarray, rng: np.random.Generator, iterations: int,
                  threshold: float) -> tuple[np.ndarray | None, np.ndarray]:
    """Vectorised RANSAC plane: unit normal (refined by SVD on inliers) and the inlier mask."""
    idx = rng.integers(0, len(pts), size=(iterations, 3))
    a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    if not ok.any():
        return None, np.zeros(len(pts), bool)
    n, a = n[ok] / norm[ok, None], a[ok]
    d = -(n * a).sum(axis=1)
    sub = pts[:: max(1, len(pts) // 2000)]
    counts = (np.abs(sub @ n.T + d) < threshold).sum(axis=0)
    k = int(np.argmax(counts))
    inliers = np.abs(pts @ n[k] + d[k]) < threshold
    q = pts[inliers]
    _, _, vt = np.linalg.svd(q - q.mean(axis=0), full_matrices=False)
    normal = vt[2]
    inliers = np.abs((pts - q.mean(axis=0)) @ normal) < threshold
    return normal, inliers


def gravity_rotation(up: np.ndarray) -> np.ndarray:
    """Rotation taking camera coordinates to a frame whose +z is ``up`` (x stays near the camera x)."""
    z = np.asarray(up, float) / np.linalg.norm(up)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 0.0, 1.0]) - z[2] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def compute_regions(view: View, labels: np.ndarray, up: np.ndarray | None = None, *,
                    max_points: int = 2000, boundary_px: int = 2, band_px: int = 6,
                    baseline_tol: float = 0.01, min_pixels: int = 20) -> dict[int, Region]:
    """Geometry of every positive label of ``labels`` (int HxW), in the gravity frame.

    The frame comes from ``view.pose`` when set, else from ``up`` (camera-frame gravity
    vector), else from ``estimate_up(view)``. max_points: points kept per region (speed);
    boundary_px: two regions touch when their pixels are this close (bridges depth holes);
    band_px: width of the strip beside a shared boundary used to fit the planes of eq. 2.2;
    baseline_tol: 1 cm above the lowest point counts as baseline.
    """
    labels = np.asarray(labels)
    h, w = view.shape
    if labels.shape != (h, w):
        raise DataFormatError(view.name or "<labels>", f"label image {labels.shape} does not match view {(h, w)}")
    # the gravity-aligned frame: registered pose, else the given or estimated up vector
    if view.pose is not None:
        rot, trans = view.pose[:3, :3], view.pose[:3, 3]
    else:
        rot, trans = gravity_rotation(estimate_up(view) if up is None else up), np.zeros(3)
    flat_lab = labels.reshape(-1).astype(np.int64)
    z = view.depth.reshape(-1)
    valid = z > 0
    k = view.intrinsics
    fx, fy, cx, cy = k.fx, k.fy, k.cx, k.cy

    def world(p: np.ndarray) -> np.ndarray:  # gravity-frame points of flat pixels, back-projected on demand
        zz = z[p].astype(np.float64)
        x, y = (p % w - cx) * zz / fx, (p // w - cy) * zz / fy
        # explicit broadcasting: a BLAS matmul with a 3-wide inner dimension is slower here
        return x[:, None] * rot[:, 0] + y[:, None] * rot[:, 1] + zz[:, None] * rot[:, 2] + trans

    ids, starts, groups = _group_pixels(flat_lab)
    contacts = _contacts(labels, world, valid, boundary_px, band_px)

    regions: dict[int, Region] = {}
    ground_z = np.inf
    for rid, pix in zip(ids, groups):
        pix_valid = pix[valid[pix]]
        if len(pix_valid) < min_pixels:
            continue
        sel = pix_valid if len(pix_valid) <= max_points else \
            pix_valid[np.linspace(0, len(pix_valid) - 1, max_points).astype(np.int64)]
        pts = world(sel)
        ground_z = min(ground_z, float(np.percentile(pts[:, 2], 1)))
        centroid = pts.mean(axis=0)
        radius = float(np.sqrt(((pts - centroid) ** 2).sum(axis=1).max()))
        zlo, zhi = np.percentile(pts[:, 2], [1, 99])
        rows, cols = pix // w, pix % w
        nrm = _pixel_normals(world, valid, flat_lab, h, w, sel[:: max(1, len(sel) // 500)])
        mean_n = nrm.mean(axis=0) if len(nrm) else np.array([0.0, 0.0, 1.0])
        mean_n /= max(np.linalg.norm(mean_n), 1e-9)
        cont = contacts.get(int(rid), {})
        regions[int(rid)] = Region(
            id=int(rid), n_pixels=int(len(pix)),
            bbox=(int(rows.min()), int(cols.min()), int(rows.max()) + 1, int(cols.max()) + 1),
            pixels=pix, points=pts, centroid=centroid, radius=radius,
            perimeter=int(cont.get("perimeter", 0)),
            boundary_length=cont.get("length", {}), border=cont.get("border", {}), band=cont.get("band", {}),
            baseline=pts[pts[:, 2] <= zlo + baseline_tol], z_min=float(zlo), z_max=float(zhi),
            ground_z=0.0, normal=mean_n, planarity=_planarity(pts), extent=_extent(pts),
            image_centroid=np.array([rows.mean() / h, cols.mean() / w]),
            touches_border=bool(rows.min() == 0 or cols.min() == 0 or rows.max() == h - 1 or cols.max() == w - 1),
            image_shape=(h, w), camera=np.asarray(trans, float),
        )
    for r in regions.values():  # the lowest point of the view: floor, or the lowest visible surface
        r.ground_z = ground_z
    return regions


def _group_pixels(flat_lab: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Flat pixel indices of every positive label, grouped by label (one argsort)."""
    order = np.argsort(flat_lab, kind="stable")
    sorted_lab = flat_lab[order]
    ids, starts = np.unique(sorted_lab, return_index=True)
    ends = np.append(starts[1:], len(sorted_lab))
    keep = ids > 0
    groups = [order[s:e] for s, e in zip(starts[keep], ends[keep])]
    return ids[keep], starts[keep], groups


def _pixel_normals(world, valid: np.ndarray, lab: np.ndarray, h: int, w: int,
                   pix: np.ndarray) -> np.ndarray:
    """Normals at flat pixels ``pix`` from central differences inside the same region (undefined dropped)."""
    r, c = pix // w, pix % w
    ok = (r > 0) & (r < h - 1) & (c > 0) & (c < w - 1)
    pix = pix[ok]
    nb = [pix + 1, pix - 1, pix + w, pix - w]
    same = np.ones(len(pix), bool)
    for q in nb:
        same &= valid[q] & (lab[q] == lab[pix])
    pix = pix[same]
    p = world(np.concatenate([pix + 1, pix - 1, pix + w, pix - w])).reshape(4, len(pix), 3)  # one call
    n = np.cross(p[0] - p[1], p[2] - p[3])
    norm = np.linalg.norm(n, axis=1)
    n = n[norm > 1e-12] / norm[norm > 1e-12, None]
    n[n[:, 2] < 0] *= -1  # sign ambiguity: horizontal surfaces point up, others keep |n_z|
    return n


def _contacts(labels: np.ndarray, world, valid: np.ndarray, boundary_px: int,
              band_px: int) -> dict[int, dict]:
    """Visible boundary of every region: perimeter, L(i, j), border and band points per neighbour."""
    h, w = labels.shape
    lab16 = labels.astype(np.uint16)
    size = 2 * boundary_px + 1
    kern = np.ones((size, size), np.uint8)
    hi = cv2.dilate(lab16, kern)
    lo = cv2.erode(lab16, kern)
    cand = np.flatnonzero((lab16 > 0) & ((hi != lab16) | (lo != lab16)))
    if len(cand) == 0:
        return {}
    flat = labels.reshape(-1).astype(np.int64)
    r, c = cand // w, cand % w
    own = flat[cand]
    # perimeter: 4-neighbour differs (or image border)
    edge = (r == 0) | (r == h - 1) | (c == 0) | (c == w - 1)
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        rr, cc = np.clip(r + dr, 0, h - 1), np.clip(c + dc, 0, w - 1)
        edge |= flat[rr * w + cc] != own
    out: dict[int, dict] = {}
    perim_ids, perim_counts = np.unique(own[edge], return_counts=True)
    for i, n in zip(perim_ids, perim_counts):
        out.setdefault(int(i), {"length": {}, "border": {}, "band": {}})["perimeter"] = int(n)
    # touching pairs: (boundary pixel of i, label j) within boundary_px
    cand, r, c, own = cand[edge], r[edge], c[edge], own[edge]
    base = int(flat.max()) + 1
    pairs = []
    for dr in range(-boundary_px, boundary_px + 1):
        for dc in range(-boundary_px, boundary_px + 1):
            if dr == 0 and dc == 0:
                continue
            rr, cc = r + dr, c + dc
            inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            nb = np.zeros_like(own)
            nb[inside] = flat[rr[inside] * w + cc[inside]]
            hit = np.flatnonzero((nb > 0) & (nb != own))
            pairs.append(hit * base + nb[hit])
    code = np.concatenate(pairs)
    if len(code) == 0:
        return out
    if len(cand) * base <= 50_000_000:  # unique (candidate, neighbour) codes through a bitmap: no sort
        seen = np.zeros(len(cand) * base, bool)
        seen[code] = True
        code = np.flatnonzero(seen)
    else:
        code = np.unique(code)
    pairs = np.stack([cand[code // base], code % base], axis=1)
    owner = flat[pairs[:, 0]]
    key = owner * base + pairs[:, 1]
    order = np.argsort(key, kind="stable")
    key, pairs, owner = key[order], pairs[order], owner[order]
    uniq, starts = np.unique(key, return_index=True)
    ends = np.append(starts[1:], len(key))
    kern_band = np.ones((2 * band_px + 1, 2 * band_px + 1), np.uint8)
    valid2d = valid.reshape(h, w)
    wanted: list[tuple[dict, int, np.ndarray]] = []  # (border or band dict, neighbour, pixels)
    for s, e in zip(starts, ends):
        i, j = int(owner[s]), int(pairs[s, 1])
        pix = pairs[s:e, 0]
        entry = out.setdefault(i, {"length": {}, "border": {}, "band": {}, "perimeter": 0})
        entry["length"][j] = int(len(pix))
        wanted.append((entry["border"], j, pix[valid[pix]]))
        # band: pixels of i within band_px of its border with j (cropped dilation)
        pr, pc = pix // w, pix % w
        r0, r1 = max(pr.min() - band_px, 0), min(pr.max() + band_px + 1, h)
        c0, c1 = max(pc.min() - band_px, 0), min(pc.max() + band_px + 1, w)
        m = np.zeros((r1 - r0, c1 - c0), np.uint8)
        m[pr - r0, pc - c0] = 1
        m = cv2.dilate(m, kern_band).astype(bool) & (labels[r0:r1, c0:c1] == i) & valid2d[r0:r1, c0:c1]
        br, bc = np.nonzero(m)
        wanted.append((entry["band"], j, (br + r0) * w + (bc + c0)))
    # back-project every border and band in one call
    pts = world(np.concatenate([p for _, _, p in wanted])) if wanted else np.empty((0, 3))
    cuts = np.cumsum([len(p) for _, _, p in wanted])[:-1]
    for (dest, j, _), chunk in zip(wanted, np.split(pts, cuts)):
        dest[j] = chunk
    return out


def _hull(pts: np.ndarray) -> ConvexHull | None:
    """3D convex hull, or None for (near-)degenerate point sets."""
    if len(pts) < 5:
        return None
    try:
        return ConvexHull(pts)
    except (QhullError, ValueError):
        return None


def _planarity(pts: np.ndarray) -> float:
    """1 for a perfect plane, toward 0 for a volumetric blob."""
    if len(pts) < 3:
        return 0.0
    ev = np.linalg.eigvalsh(np.cov(pts.T))
    return float(1.0 - 3.0 * max(ev[0], 0.0) / max(ev.sum(), 1e-12))


def _extent(pts: np.ndarray) -> np.ndarray:
    """Major and minor horizontal extent (PCA of x, y) and vertical extent, 2-98 percentile spans."""
    xy = pts[:, :2] - pts[:, :2].mean(axis=0)
    if len(pts) >= 3:
        _, vecs = np.linalg.eigh(np.cov(xy.T))
        proj = xy @ vecs[:, ::-1]
    else:
        proj = xy
    lo, hi = np.percentile(np.column_stack([proj, pts[:, 2]]), [2, 98], axis=0)
    return hi - lo
