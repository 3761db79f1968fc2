"""Pairwise support features (thesis 2.5, eqs. 2.1-2.5) plus geometric support features of Silberman et al.

Convention: ``a`` is the candidate supported region, ``b`` the candidate supporter.
The id ``FLOOR`` (0) stands for the floor when no floor region is visible: a
horizontal plane at the lowest height of the view.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from supportmap.inference.regions import Region, sorted_percentile, sorted_quantile

FLOOR = 0

PAIR_FEATURES = (
    "proximity", "depth_boundary", "boundary_ratio_ab", "boundary_ratio_ba", "containment_ab",
    "containment_ba", "relative_stability", "height_difference", "vertical_gap", "overlap_ab",
    "overlap_ba", "bottom_difference", "top_difference", "horizontal_distance", "virtual_floor",
    "log_size_ratio", "supporter_horizontal", "supported_horizontal", "touching",
)
FAR = 3.0  # f_p beyond which two regions cannot touch; the costly features are skipped


def proximity(a: Region, b: Region) -> float:
    """f_p (eq. 2.1): centroid distance over the sum of circumscribing radii (< 1 means close)."""
    return float(np.linalg.norm(a.centroid - b.centroid) / max(a.radius + b.radius, 1e-9))


def boundary_ratio(a: Region, b: Region) -> float:
    """f_br (eq. 2.3): L(a, b) / perim(a), the share of a's visible boundary that touches b."""
    return float(a.boundary_length.get(b.id, 0) / max(a.perimeter, 1))


def _side_distance(border: np.ndarray, band: np.ndarray, k: int, max_points: int) -> np.ndarray:
    """Distance of each border point of one region to the plane fitted to the other region's band
    points nearest to it (one local plane per border point, batched SVD)."""
    if len(border) > max_points:
        border = border[np.linspace(0, len(border) - 1, max_points).astype(np.int64)]
    k = min(k, len(band))
    _, idx = cKDTree(band, balanced_tree=False, compact_nodes=False).query(border, k=k)  # faster build
    nb = band[idx.reshape(len(border), k)]
    centre = nb.mean(axis=1, keepdims=True)
    # plane of the neighbours: the scatter's eigenvector of the smallest eigenvalue (= the SVD's last
    # right singular vector, singular values = sqrt(eigenvalues)); batched 3x3 eigh is the cheaper route
    q = nb - centre
    ev, vec = np.linalg.eigh(q.transpose(0, 2, 1) @ q)
    normal = vec[:, :, 0]
    s = np.sqrt(np.maximum(ev[:, ::-1], 0.0))
    dist = np.abs(((border - centre[:, 0]) * normal).sum(axis=1))
    # a line of neighbours fixes no plane: fall back to the point distance
    line = s[:, 1] < 0.05 * np.maximum(s[:, 0], 1e-12)
    dist[line] = np.linalg.norm(border[line] - centre[line, 0], axis=1)
    return dist


def boundary_distance(a: Region, b: Region, *, quantile: float = 0.25, k: int = 12,
                      max_points: int = 200) -> float | None:
    """d_perp of eq. 2.2 (metres): the boundary pixels' distance to the planes fitted on both sides of
    the a-b boundary, averaged over the two sides; None when a and b share no boundary.

    Planes are fitted locally (to the k band points nearest each boundary point) so that a bent
    boundary still gets a plane. quantile: the thesis takes the maximum; one view's boundary is
    usually part contact, part occlusion, so a contact anywhere (lower quartile) counts.
    """
    if b.id not in a.boundary_length and a.id not in b.boundary_length:
        return None
    d = []
    for r, o in ((a, b), (b, a)):
        key = ("side", o.id, quantile, k, max_points)  # one side's value serves a-b and b-a alike
        if key not in r.extra:
            border, band = r.border.get(o.id), o.band.get(r.id)
            r.extra[key] = None if border is None or band is None or len(border) == 0 or len(band) < 3 else \
                float(sorted_quantile(np.sort(_side_distance(border, band, k, max_points)), quantile))
        if r.extra[key] is not None:
            d.append(r.extra[key])
    return float(np.mean(d)) if d else None


def depth_boundary(a: Region, b: Region, *, beta1: float = -150.0, beta2: float = 4.5,
                   quantile: float = 0.25) -> float:
    """f_depth (eq. 2.2): 1 / (1 + exp(-(beta1 d_perp + beta2))); near 1 = contact, near 0 = depth edge.

    beta1, beta2: learned by `supportmap train` (models/support_mlp.npz); the defaults put the
    midpoint at d_perp = 3 cm: one view rarely sees the contact itself, only surfaces a few cm
    from it (measured on the hand-built leaning book). 0 when no shared boundary.
    """
    d = boundary_distance(a, b, quantile=quantile)
    if d is None:
        return 0.0
    return float(1.0 / (1.0 + np.exp(-(beta1 * d + beta2))))


def _inside_hull(eq: np.ndarray, pts: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Points inside a convex hull given its facet equations (n . x + d <= 0 for every facet)."""
    return (pts @ eq[:, :-1].T + eq[:, -1]).max(axis=1) <= tol


def _share_inside(eq: np.ndarray, pts: np.ndarray) -> float:
    """Share of ``pts`` inside the convex hull with facet equations ``eq``."""
    return float(np.count_nonzero(_inside_hull(eq, pts))) / len(pts) if len(pts) else 0.0


def _aabb(r: Region) -> tuple[float, ...]:
    """Axis-aligned bounding box of the region's points, (x0, y0, z0, x1, y1, z1) as plain floats (cached)."""
    box = r.extra.get("aabb")
    if box is None:
        box = r.extra["aabb"] = tuple(np.concatenate([r.points.min(axis=0), r.points.max(axis=0)]).tolist()) \
            if len(r.points) else (np.inf,) * 3 + (-np.inf,) * 3
    return box


def _boxes_apart(a: Region, b: Region, dims: int, pad: float = 0.0) -> bool:
    """True when the bounding boxes of a and b (first ``dims`` axes, grown by ``pad``) do not meet."""
    ba, bb = _aabb(a), _aabb(b)
    for k in range(dims):
        if ba[k] - pad > bb[k + 3] or bb[k] - pad > ba[k + 3]:
            return True
    return False


def _hull_box(r: Region) -> tuple[np.ndarray, np.ndarray] | None:
    """Box of the points the region's 3D hull is built on, grown by 1 um (cached); None when too few."""
    if "hull_box" not in r.extra:
        p = r.hull_points
        r.extra["hull_box"] = (p.min(axis=0) - 1e-6, p.max(axis=0) + 1e-6) if len(p) >= 5 else None
    return r.extra["hull_box"]


def containment(a: Region, b: Region, *, max_points: int = 500) -> float:
    """f_cnt (eq. 2.4): fraction of a's points inside the 3D convex hull of b (on <= max_points of a)."""
    key = ("cnt", b.id, max_points)
    if key not in a.extra:
        a.extra[key] = 0.0
        box = _hull_box(b)
        if len(a.points) and box is not None and not _boxes_apart(a, b, 3):
            # only a's points within the box of b's hull points can be inside the hull: none, no hull needed
            pts = a.points[:: max(1, len(a.points) // max_points)]
            near = pts[np.all((pts >= box[0]) & (pts <= box[1]), axis=1)]
            if len(near) and b.hull is not None:
                a.extra[key] = float(np.count_nonzero(_inside_hull(b.hull.equations, near))) / len(pts)
    return a.extra[key]


def is_stable(a: Region, *, margin: float = 0.015, sweep: bool = True) -> bool:
    """Stability of eq. 2.5: the centroid's horizontal projection lies in the 2D hull of the baseline.

    One view sees only the front of the baseline; with ``sweep`` the visible baseline is
    extended away from the camera by the region's visible depth, where its hidden part lies.
    margin: 1.5 cm tolerance, about the depth noise of the baseline points.
    """
    if "stable" in a.extra:
        return a.extra["stable"]
    base = a.baseline[:, :2]
    c = a.centroid[:2]
    if sweep:
        view = c - a.camera[:2]
        n = np.linalg.norm(view)
        if n > 1e-6:
            view /= n
            depth = np.ptp(a.points[:, :2] @ view) if len(a.points) else 0.0
            base = np.concatenate([base, base + depth * view])
    stable = _inside_2d(c, base, margin)
    a.extra["stable"] = stable
    return stable


def _inside_2d(p: np.ndarray, pts: np.ndarray, margin: float) -> bool:
    """Point within ``margin`` of the 2D convex hull of ``pts`` (a segment or a point when degenerate)."""
    if len(pts) == 0:
        return False
    if len(pts) >= 3:
        try:
            hull = ConvexHull(pts)
            return bool((hull.equations[:, :2] @ p + hull.equations[:, 2]).max() <= margin)
        except (QhullError, ValueError):
            pass
    c = pts.mean(axis=0)
    q = pts - c
    _, _, vt = np.linalg.svd(q, full_matrices=False) if len(pts) > 1 else (None, None, np.eye(2))
    t = q @ vt[0]
    s = (p - c) @ vt[0]
    perp = abs((p - c) @ vt[1]) if vt.shape[0] > 1 else 0.0
    return bool(perp <= margin and t.min() - margin <= s <= t.max() + margin)


def relative_stability(a: Region, b: Region, **kw) -> int:
    """f_stab (eq. 2.5): -1 if a stable and b unstable, +1 if a unstable and b stable, else 0."""
    sa, sb = is_stable(a, **kw), is_stable(b, **kw)
    return -1 if (sa and not sb) else (1 if (sb and not sa) else 0)


# ---------------------------------------------------------------- Silberman et al. geometric features

def _hull_xy(r: Region) -> np.ndarray | None:
    """Facet equations of the region's horizontal footprint (2D convex hull), cached."""
    if "hull_xy" not in r.extra:
        try:
            r.extra["hull_xy"] = ConvexHull(r.points[:: max(1, len(r.points) // 500), :2]).equations
        except (QhullError, ValueError):
            r.extra["hull_xy"] = None
    return r.extra["hull_xy"]


def horizontal_overlap(a: Region, b: Region, *, max_points: int = 500) -> float:
    """Fraction of a's points whose horizontal projection falls in b's footprint (2D hull)."""
    key = ("ovl", b.id, max_points)
    if key not in a.extra:
        hull = None if _boxes_apart(a, b, 2) else _hull_xy(b)
        a.extra[key] = 0.0 if hull is None else \
            _share_inside(hull, a.points[:: max(1, len(a.points) // max_points), :2])
    return a.extra[key]


def height_difference(a: Region, b: Region) -> float:
    """Centroid height of a minus that of b (metres)."""
    return float(a.centroid[2] - b.centroid[2])


def vertical_gap(a: Region, b: Region, *, reach: float = 0.03, max_points: int = 600) -> float:
    """a's bottom minus b's top next to a (b's points within ``reach`` horizontally of a), metres.

    reach: 3 cm, a couple of Kinect pixels at 2 m plus the hidden strip under a's edge.
    """
    key = ("gap", b.id, reach)
    if key in a.extra:
        return a.extra[key]
    if _boxes_apart(a, b, 2, pad=reach):
        top = b.z_max  # b nowhere near a horizontally
    else:
        tree = a.extra.get("kd_xy")
        if tree is None:
            tree = a.extra["kd_xy"] = cKDTree(a.points[:, :2], balanced_tree=False, compact_nodes=False)
        pts = b.points[:: max(1, len(b.points) // max_points)]
        box = _aabb(a)  # only b's points within reach of a's box can be within reach of a point of a
        pts = pts[(pts[:, 0] >= box[0] - reach) & (pts[:, 0] <= box[3] + reach)
                  & (pts[:, 1] >= box[1] - reach) & (pts[:, 1] <= box[4] + reach)]
        dist, _ = tree.query(pts[:, :2], k=1, distance_upper_bound=reach)
        near = pts[np.isfinite(dist), 2]
        top = min(float(sorted_percentile(np.sort(near), 95.0)), b.body_top) if len(near) >= 3 else b.z_max
    a.extra[key] = gap = float(a.z_min - top)
    return gap


def pair_features(regions: dict[int, Region], a: int, b: int, *, beta1: float = -150.0,
                  beta2: float = 4.5) -> np.ndarray:
    """The feature vector (PAIR_FEATURES order) of "b supports a"; b = FLOOR is the unseen floor."""
    ra = regions[a]
    f = np.zeros(len(PAIR_FEATURES))
    if b == FLOOR:
        gap = ra.z_min - ra.ground_z
        f[:] = [10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, ra.height, gap, 1.0, 1.0, gap, ra.z_max - ra.ground_z,
                0.0, 1.0, 3.0, 1.0, abs(ra.normal[2]), float(gap < 0.03)]
        return f
    rb = regions[b]
    fp = proximity(ra, rb)
    touching = b in ra.boundary_length or a in rb.boundary_length
    f[0] = min(fp, 10.0)
    f[7] = height_difference(ra, rb)
    f[11] = ra.z_min - rb.z_min
    f[12] = ra.z_max - rb.z_max
    f[13] = float(np.linalg.norm(ra.centroid[:2] - rb.centroid[:2]))
    f[15] = float(np.log(max(rb.radius, 1e-3) / max(ra.radius, 1e-3)))
    f[16] = abs(rb.normal[2])
    f[17] = abs(ra.normal[2])
    f[18] = float(touching)
    if fp > FAR and not touching:
        f[8] = ra.z_min - rb.z_max
        return f
    f[1] = depth_boundary(ra, rb, beta1=beta1, beta2=beta2)
    f[2] = boundary_ratio(ra, rb)
    f[3] = boundary_ratio(rb, ra)
    f[4] = containment(ra, rb)
    f[5] = containment(rb, ra)
    f[6] = relative_stability(ra, rb)
    f[8] = vertical_gap(ra, rb)
    f[9] = horizontal_overlap(ra, rb)
    f[10] = horizontal_overlap(rb, ra)
    return f
