"""Pairwise support features (thesis 2.5, eqs. 2.1-2.5) plus geometric support features of Silberman et al.

Convention: ``a`` is the candidate supported region, ``b`` the candidate supporter.
The id ``FLOOR`` (0) stands for the floor when no floor region is visible: a
horizontal plane at the lowest height of the view.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from supportmap.inference.regions import Region, prefetch_pair_points, sorted_percentile, sorted_quantile

FLOOR = 0

# the support feature vector of a pair (a, b), "b supports a", by name and in this order: the thesis' features
# of 2.5 (eqs. 2.1-2.5), then the geometric ones of Silberman et al.; support_mlp.npz stores these names
PAIR_FEATURES = (
    "proximity", "depth_boundary", "boundary_ratio_ab", "boundary_ratio_ba", "containment_ab",
    "containment_ba", "relative_stability", "height_difference", "vertical_gap", "overlap_ab",
    "overlap_ba", "bottom_difference", "top_difference", "horizontal_distance", "virtual_floor",
    "log_size_ratio", "supporter_horizontal", "supported_horizontal", "touching",
)
COLUMN = {name: k for k, name in enumerate(PAIR_FEATURES)}  # a feature's column in the vector
FAR = 3.0  # f_p beyond which two regions cannot touch; the costly features are skipped
FP_CAP = 10.0  # f_p as a feature is capped here (and the unseen floor gets it): far is far
# f_depth's logistic (eq. 2.2) before training: the midpoint at d_perp = 3 cm, since one view rarely sees the
# contact itself, only surfaces a few cm from it (measured on the hand-built leaning book); `supportmap train`
# learns beta_1, beta_2 into models/support_mlp.npz
DEPTH_BETA1 = -150.0
DEPTH_BETA2 = 4.5


# ---------------------------------------------------------------- the thesis' equations on plain numbers
# Each works on floats and numpy arrays alike: the region functions below and the batched pair bounds call them.

def f_p(dist: float | np.ndarray, r_i: float | np.ndarray, r_j: float | np.ndarray) -> float | np.ndarray:
    """Proximity f_p (Eq. 2.1): dist(C_i, C_j) / (r_i + r_j); below 1 for regions close to each other."""
    return dist / np.maximum(r_i + r_j, 1e-9)


def f_depth(d_perp: float | np.ndarray, beta1: float = DEPTH_BETA1,
            beta2: float = DEPTH_BETA2) -> float | np.ndarray:
    """Depth boundary f_depth (Eq. 2.2): 1 / (1 + exp(-(beta_1 d_perp + beta_2))); near 1 = contact,
    near 0 = a depth edge (d_perp in metres)."""
    return 1.0 / (1.0 + np.exp(-(beta1 * d_perp + beta2)))


def f_stab(stable_i: bool | np.ndarray, stable_j: bool | np.ndarray) -> int | np.ndarray:
    """Relative stability f_stab (Eq. 2.5): -1 if i stable and j unstable, +1 if i unstable and j stable,
    else 0 (from the two regions' stability flags, see ``is_stable``)."""
    si, sj = np.asarray(stable_i, bool), np.asarray(stable_j, bool)
    return np.where(si & ~sj, -1, np.where(sj & ~si, 1, 0))


def depth_betas(model: dict | None) -> tuple[float, float]:
    """beta_1, beta_2 of f_depth (eq. 2.2): those a support model learned, else the defaults."""
    if model is not None and "beta1" in model:
        return float(model["beta1"]), float(model["beta2"])
    return DEPTH_BETA1, DEPTH_BETA2


# ---------------------------------------------------------------- the thesis' features of two regions

def proximity(a: Region, b: Region) -> float:
    """f_p (eq. 2.1) of regions a and b: ``f_p`` of their centroids and circumscribing radii."""
    return float(f_p(np.linalg.norm(a.centroid - b.centroid), a.radius, b.radius))


def boundary_ratio(a: Region, b: Region) -> float:
    """Boundary ratio f_br (Eq. 2.3): L(a, b) / perim(a), the share of a's visible boundary that touches b."""
    return float(a.boundary_length.get(b.id, 0) / max(a.perimeter, 1))


def _side_distance(border: np.ndarray, band: np.ndarray, k: int, max_points: int) -> np.ndarray:
    """Distance of each border point of one region to the plane fitted to the other region's band
    points nearest to it (one local plane per border point, batched eigen decomposition)."""
    border = _thin(border, max_points)
    k = min(k, len(band))
    _, idx = cKDTree(band, balanced_tree=False, compact_nodes=False).query(border, k=k)  # faster build
    return _local_plane_distance(border, band[idx.reshape(len(border), k)])


def _thin(border: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` of the border points, evenly spaced."""
    if len(border) > max_points:
        border = border[np.linspace(0, len(border) - 1, max_points).astype(np.int64)]
    return border


def _local_plane_distance(border: np.ndarray, nb: np.ndarray) -> np.ndarray:
    """Distance of each border point to the plane of its neighbours ``nb`` (n x k x 3), or to their centre
    when they lie on a line. Rows are independent: stacking the points of many sides gives the same values."""
    centre = nb.mean(axis=1, keepdims=True)
    # plane of the neighbours: the scatter's eigenvector of the smallest eigenvalue (= the SVD's last
    # right singular vector, singular values = sqrt(eigenvalues)), in closed form for all rows at once
    q = nb - centre
    ev, normal = _plane_eigen(q.transpose(0, 2, 1) @ q)
    s = np.sqrt(np.maximum(ev[:, ::-1], 0.0))
    dist = np.abs(((border - centre[:, 0]) * normal).sum(axis=1))
    # a line of neighbours fixes no plane: fall back to the point distance
    line = s[:, 1] < 0.05 * np.maximum(s[:, 0], 1e-12)
    dist[line] = np.linalg.norm(border[line] - centre[line, 0], axis=1)
    return dist


def _plane_eigen(a: np.ndarray, *, min_gap: float = 1e-2) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending) and the unit eigenvector of the smallest one of stacked symmetric 3x3
    matrices ``a`` (n x 3 x 3), in closed form (trigonometric solution of the characteristic cubic,
    eigenvector as the longest cross product of two rows of a - lambda_0 I).

    min_gap: rows whose two smallest eigenvalues are closer than this share of the largest (an
    ill-defined normal), or non-finite ones, go to np.linalg.eigh.
    """
    a00, a11, a22, a01, a02, a12 = a[:, 0, 0], a[:, 1, 1], a[:, 2, 2], a[:, 0, 1], a[:, 0, 2], a[:, 1, 2]
    m = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - m, a11 - m, a22 - m
    p = (b00 ** 2 + b11 ** 2 + b22 ** 2 + 2 * (a01 ** 2 + a02 ** 2 + a12 ** 2)) / 6
    det = b00 * (b11 * b22 - a12 ** 2) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    sp = np.sqrt(p)
    with np.errstate(invalid="ignore", divide="ignore"):
        phi = np.arccos(np.clip(det / 2 / sp ** 3, -1.0, 1.0)) / 3
    e2 = m + 2 * sp * np.cos(phi)
    e0 = m + 2 * sp * np.cos(phi + 2 * np.pi / 3)
    ev = np.stack([e0, 3 * m - e2 - e0, e2], axis=1)
    rows = a - e0[:, None, None] * np.eye(3)
    c = np.stack([np.cross(rows[:, 0], rows[:, 1]), np.cross(rows[:, 0], rows[:, 2]),
                  np.cross(rows[:, 1], rows[:, 2])], axis=1)
    nrm = (c ** 2).sum(axis=2)
    pick = nrm.argmax(axis=1)
    at = np.arange(len(a))
    with np.errstate(invalid="ignore", divide="ignore"):
        vec = c[at, pick] / np.sqrt(nrm[at, pick])[:, None]
        bad = ~((ev[:, 1] - ev[:, 0]) >= min_gap * np.abs(ev[:, 2])) | ~np.isfinite(vec).all(axis=1)
    if bad.any():
        ev_b, vec_b = np.linalg.eigh(a[bad])
        ev[bad], vec[bad] = ev_b, vec_b[:, :, 0]
    return ev, vec


def prepare_sides(pairs: list[tuple[Region, Region]], *, quantile: float = 0.25, k: int = 12,
                  max_points: int = 200) -> None:
    """Compute and cache both sides of ``d_perp`` (eq. 2.2) for many region pairs at once.

    The nearest band points of every side come from one k-d tree over all bands, each side's
    points lifted by its own offset along a fourth axis (0 within a side, so distances and
    neighbours are those of the side's own tree); then one batched plane fit. Sides whose band
    has fewer than k points go the one-side route. Same values as ``_side`` (up to rounding: tested), less overhead.
    """
    prefetch_pair_points([(m, j) for a, b in pairs for m, j in ((a.border, b.id), (b.border, a.id), (a.band, b.id),
                                                                  (b.band, a.id))])
    todo, seen = [], set()
    for a, b in pairs:
        for r, o in ((a, b), (b, a)):
            key = _side_key(o, quantile, k, max_points)
            if key in r.extra or (id(r), o.id) in seen:
                continue
            seen.add((id(r), o.id))
            side = _side_points(r, o)
            if side is None:
                r.extra[key] = None
            elif len(side[1]) < k:
                _side(r, o, quantile, k, max_points)
            else:
                todo.append((r, key, _thin(side[0], max_points), side[1]))
    if not todo:
        return
    lift = 1e4  # metres along the fourth axis between sides: far beyond any scene
    borders = np.concatenate([x[2] for x in todo])
    bands = np.concatenate([x[3] for x in todo])
    nb_side = np.repeat(np.arange(len(todo)) * lift, [len(x[2]) for x in todo])
    nd_side = np.repeat(np.arange(len(todo)) * lift, [len(x[3]) for x in todo])
    tree = cKDTree(np.column_stack([bands, nd_side]), balanced_tree=False, compact_nodes=False)
    _, idx = tree.query(np.column_stack([borders, nb_side]), k=k)
    dist = _local_plane_distance(borders, bands[idx])
    for (r, key, border, _), d in zip(todo, np.split(dist, np.cumsum([len(x[2]) for x in todo])[:-1])):
        r.extra[key] = _side_term(d, quantile)


def d_perp(a: Region, b: Region, *, quantile: float = 0.25, k: int = 12, max_points: int = 200) -> float | None:
    """d_perp of Eq. 2.2 (metres): the boundary pixels' distance to the planes fitted on both sides of
    the a-b boundary, averaged over the two sides; None when a and b share no boundary.

    Planes are fitted locally (to the k band points nearest each boundary point) so that a bent
    boundary still gets a plane. quantile: the thesis takes the maximum; one view's boundary is
    usually part contact, part occlusion, so a contact anywhere (lower quartile) counts.
    ``prepare_sides`` computes the sides of many pairs at once (tests/test_equations.py: the same values).
    """
    if b.id not in a.boundary_length and a.id not in b.boundary_length:
        return None
    d = [x for x in (_side(a, b, quantile, k, max_points), _side(b, a, quantile, k, max_points)) if x is not None]
    return float(np.mean(d)) if d else None


def _side_key(o: Region, quantile: float, k: int, max_points: int) -> tuple:
    """Region.extra key of one side of d_perp towards ``o``, with every parameter its value depends on."""
    return ("side", o.id, quantile, k, max_points)


def _side_points(r: Region, o: Region) -> tuple[np.ndarray, np.ndarray] | None:
    """One side of d_perp: r's border points with o and o's band points along r; None when the side has
    no border points or too few band points for a plane."""
    border, band = r.border.get(o.id), o.band.get(r.id)
    if border is None or band is None or len(border) == 0 or len(band) < 3:
        return None
    return border, band


def _side_term(dist: np.ndarray, quantile: float) -> float:
    """One side's term of d_perp (eq. 2.2) from its border points' plane distances: their ``quantile``."""
    return float(sorted_quantile(np.sort(dist), quantile))


def _side(r: Region, o: Region, quantile: float, k: int, max_points: int) -> float | None:
    """One side of d_perp: r's border points with o against the planes of o's band (cached: it serves
    the pairs r-o and o-r alike); None when that side has no points."""
    key = _side_key(o, quantile, k, max_points)
    if key not in r.extra:
        side = _side_points(r, o)
        r.extra[key] = None if side is None else _side_term(_side_distance(*side, k, max_points), quantile)
    return r.extra[key]


def depth_boundary(a: Region, b: Region, *, beta1: float = DEPTH_BETA1, beta2: float = DEPTH_BETA2,
                   quantile: float = 0.25) -> float:
    """f_depth (eq. 2.2) of regions a and b: ``f_depth`` of their ``d_perp``; 0 when they share no boundary.

    beta1, beta2: learned by `supportmap train` (models/support_mlp.npz); defaults DEPTH_BETA1, DEPTH_BETA2.
    """
    d = d_perp(a, b, quantile=quantile)
    if d is None:
        return 0.0
    return float(f_depth(d, beta1, beta2))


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


def _containment_candidates(a: Region, b: Region, max_points: int) -> tuple[np.ndarray | None, int]:
    """a's thinned points that may lie in b's 3D hull (those in the box of its hull points; None: no hull
    possible) and the number of thinned points; cached."""
    key = ("cnt_near", b.id, max_points)
    if key not in a.extra:
        near, n = None, 0
        box = _hull_box(b)
        if len(a.points) and box is not None and not _boxes_apart(a, b, 3):
            # only a's points within the box of b's hull points can be inside the hull
            pts = a.points[:: max(1, len(a.points) // max_points)]
            near, n = pts[np.all((pts >= box[0]) & (pts <= box[1]), axis=1)], len(pts)
        a.extra[key] = (near, n)
    return a.extra[key]


def containment_bound(a: Region, b: Region, *, max_points: int = 500) -> float:
    """An upper bound of ``containment(a, b)`` that needs no hull: the share of a's points in its box."""
    near, n = _containment_candidates(a, b, max_points)
    return len(near) / n if near is not None and n else 0.0


def containment(a: Region, b: Region, *, max_points: int = 500) -> float:
    """Containment f_cnt (Eq. 2.4): fraction of a's points inside the 3D convex hull of b (on <= max_points of a)."""
    key = ("cnt", b.id, max_points)
    if key not in a.extra:
        a.extra[key] = 0.0
        near, n = _containment_candidates(a, b, max_points)
        if near is not None and len(near) and b.hull is not None:  # none near: no hull needed
            a.extra[key] = float(np.count_nonzero(_inside_hull(b.hull.equations, near))) / n
    return a.extra[key]


def is_stable(a: Region, *, margin: float = 0.015, sweep: bool = True) -> bool:
    """Stability, the test behind f_stab (Eq. 2.5, 2.5.5): the centroid's horizontal projection lies in
    the 2D convex hull of the baseline points' horizontal projections.

    One view sees only the front of the baseline; with ``sweep`` the visible baseline is
    extended away from the camera by the region's visible depth, where its hidden part lies.
    margin: 1.5 cm tolerance, about the depth noise of the baseline points.
    """
    key = ("stable", margin, sweep)
    if key in a.extra:
        return a.extra[key]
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
    a.extra[key] = stable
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


def relative_stability(a: Region, b: Region, *, margin: float = 0.015, sweep: bool = True) -> int:
    """f_stab (eq. 2.5) of regions a and b, ``f_stab`` of their ``is_stable`` flags: +1 when a needs b's
    support from the side (a unstable, b stable), -1 the other way round, else 0."""
    return int(f_stab(is_stable(a, margin=margin, sweep=sweep), is_stable(b, margin=margin, sweep=sweep)))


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


def overlap_bound(a: Region, b: Region, *, max_points: int = 500) -> float:
    """An upper bound of ``horizontal_overlap(a, b)`` that needs no hull: the share of the same points of a
    in the horizontal bounding box of b's points (which holds b's footprint hull)."""
    if _boxes_apart(a, b, 2):
        return 0.0
    box = _aabb(b)
    pts = a.points[:: max(1, len(a.points) // max_points), :2]
    inside = (pts[:, 0] >= box[0] - 1e-6) & (pts[:, 0] <= box[3] + 1e-6) & (pts[:, 1] >= box[1] - 1e-6) \
        & (pts[:, 1] <= box[4] + 1e-6)
    return float(np.count_nonzero(inside)) / len(pts) if len(pts) else 0.0


def height_difference(a: Region, b: Region) -> float:
    """Centroid height of a minus that of b (metres)."""
    return float(a.centroid[2] - b.centroid[2])


def _gap_candidates(a: Region, b: Region, reach: float, max_points: int) -> np.ndarray | None:
    """b's thinned points within ``reach`` of a's box (a superset of those next to a point of a), or None
    when b is nowhere near a horizontally; cached."""
    key = ("gap_near", b.id, reach, max_points)
    if key not in a.extra:
        pts = None
        if not _boxes_apart(a, b, 2, pad=reach):
            pts = b.points[:: max(1, len(b.points) // max_points)]
            box = _aabb(a)  # only b's points within reach of a's box can be within reach of a point of a
            pts = pts[(pts[:, 0] >= box[0] - reach) & (pts[:, 0] <= box[3] + reach)
                      & (pts[:, 1] >= box[1] - reach) & (pts[:, 1] <= box[4] + reach)]
        a.extra[key] = pts
    return a.extra[key]


def vertical_gap_bounds(a: Region, b: Region, *, reach: float = 0.03, max_points: int = 600) -> tuple[float, float]:
    """Lower and upper bound of ``vertical_gap(a, b)`` without the nearest-neighbour search."""
    pts = _gap_candidates(a, b, reach, max_points)
    if pts is None or len(pts) < 3:  # fewer than 3 near points: b's z_max
        return a.z_min - b.z_max, a.z_min - b.z_max
    z = pts[:, 2]  # the 95th percentile of some of these heights capped at the body top, or z_max
    tops = (b.z_max, min(float(z.min()), b.body_top), min(float(z.max()), b.body_top))
    return a.z_min - max(tops), a.z_min - min(tops)


def vertical_gap(a: Region, b: Region, *, reach: float = 0.03, max_points: int = 600) -> float:
    """a's bottom minus b's top next to a (b's points within ``reach`` horizontally of a), metres.

    reach: 3 cm, a couple of Kinect pixels at 2 m plus the hidden strip under a's edge.
    """
    key = ("gap", b.id, reach, max_points)
    if key in a.extra:
        return a.extra[key]
    pts = _gap_candidates(a, b, reach, max_points)
    if pts is None:
        top = b.z_max  # b nowhere near a horizontally
    else:
        tree = a.extra.get("kd_xy")
        if tree is None:
            tree = a.extra["kd_xy"] = cKDTree(a.points[:, :2], balanced_tree=False, compact_nodes=False)
        dist, _ = tree.query(pts[:, :2], k=1, distance_upper_bound=reach)
        near = pts[np.isfinite(dist), 2]
        top = min(float(sorted_percentile(np.sort(near), 95.0)), b.body_top) if len(near) >= 3 else b.z_max
    a.extra[key] = gap = float(a.z_min - top)
    return gap


def feature_vector(values: dict[str, float]) -> np.ndarray:
    """The support feature vector (PAIR_FEATURES order) of one pair from its features by name."""
    if values.keys() != COLUMN.keys():
        missing, extra = sorted(COLUMN.keys() - values.keys()), sorted(values.keys() - COLUMN.keys())
        raise ValueError(f"pair features: missing {missing}, unknown {extra} (the names are PAIR_FEATURES)")
    return np.array([values[name] for name in PAIR_FEATURES], float)


def support_features(regions: dict[int, Region], a: int, b: int, *, beta1: float = DEPTH_BETA1,
                     beta2: float = DEPTH_BETA2) -> np.ndarray:
    """The feature vector (PAIR_FEATURES order) of "b supports a"; b = FLOOR is the unseen floor.

    A far pair (f_p > FAR, no shared boundary) gets 0 for the costly features and b's top for the gap.
    """
    ra = regions[a]
    if b == FLOOR:
        gap = ra.z_min - ra.ground_z
        return feature_vector({
            "proximity": FP_CAP, "depth_boundary": 0.0, "boundary_ratio_ab": 0.0, "boundary_ratio_ba": 0.0,
            "containment_ab": 0.0, "containment_ba": 0.0, "relative_stability": 0.0, "height_difference": ra.height,
            "vertical_gap": gap, "overlap_ab": 1.0, "overlap_ba": 1.0, "bottom_difference": gap,
            "top_difference": ra.z_max - ra.ground_z, "horizontal_distance": 0.0, "virtual_floor": 1.0,
            "log_size_ratio": 3.0, "supporter_horizontal": 1.0, "supported_horizontal": abs(ra.normal[2]),
            "touching": float(gap < 0.03)})
    rb = regions[b]
    fp = proximity(ra, rb)
    touching = b in ra.boundary_length or a in rb.boundary_length
    f = {
        "proximity": min(fp, FP_CAP),
        "height_difference": height_difference(ra, rb),
        "bottom_difference": ra.z_min - rb.z_min,
        "top_difference": ra.z_max - rb.z_max,
        "horizontal_distance": float(np.linalg.norm(ra.centroid[:2] - rb.centroid[:2])),
        "virtual_floor": 0.0,
        "log_size_ratio": float(np.log(max(rb.radius, 1e-3) / max(ra.radius, 1e-3))),
        "supporter_horizontal": abs(rb.normal[2]),
        "supported_horizontal": abs(ra.normal[2]),
        "touching": float(touching),
    }
    if fp > FAR and not touching:
        costly = ("depth_boundary", "boundary_ratio_ab", "boundary_ratio_ba", "containment_ab", "containment_ba",
                  "relative_stability", "overlap_ab", "overlap_ba")
        return feature_vector({**f, **dict.fromkeys(costly, 0.0), "vertical_gap": ra.z_min - rb.z_max})
    f.update({
        "depth_boundary": depth_boundary(ra, rb, beta1=beta1, beta2=beta2),
        "boundary_ratio_ab": boundary_ratio(ra, rb),
        "boundary_ratio_ba": boundary_ratio(rb, ra),
        "containment_ab": containment(ra, rb),
        "containment_ba": containment(rb, ra),
        "relative_stability": relative_stability(ra, rb),
        "vertical_gap": vertical_gap(ra, rb),
        "overlap_ab": horizontal_overlap(ra, rb),
        "overlap_ba": horizontal_overlap(rb, ra),
    })
    return feature_vector(f)


# ---------------------------------------------------------------- cheap bounds of the pair features

def _region_table(regions: dict[int, Region], ids: list[int]) -> dict[str, np.ndarray]:
    """Per-region scalars the pair bounds need, one row per id of ``ids`` (FLOOR rows are unused)."""
    rs = [regions.get(i) or next(iter(regions.values())) for i in ids]
    box = np.array([_aabb(r) for r in rs])
    return {"centroid": np.array([r.centroid for r in rs]), "radius": np.array([r.radius for r in rs]),
            "z_min": np.array([r.z_min for r in rs]), "z_max": np.array([r.z_max for r in rs]),
            "normal_z": np.array([abs(r.normal[2]) for r in rs]), "box": box,
            "stable": np.array([i != FLOOR and is_stable(r) for i, r in zip(ids, rs)])}


def pair_bounds(regions: dict[int, Region], pairs: list[tuple[int, int]], *, beta1: float = DEPTH_BETA1,
                beta2: float = DEPTH_BETA2, reach: float = 0.03, rtol: float = 1e-9,
                atol: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of ``support_features`` for every (a, b) pair, from per-region scalars only.

    Features that are cheap (proximity, heights, sizes, normals, boundary ratios, f_stab) are
    exact up to the slack ``rtol``/``atol``, and so is every feature of a far pair (fp > FAR, not
    touching) and of the unseen floor; the costly ones (f_depth, f_cnt, vertical gap, overlaps) get
    an interval that ``support_features`` provably falls in (0 where bounding boxes do not meet).
    beta1, beta2: f_depth's logistic (eq. 2.2): with beta1 <= 0, d_perp >= 0 caps f_depth at
    1 / (1 + exp(-beta2)).
    reach: vertical_gap's horizontal reach.
    rtol, atol: every interval but those of the integer features (f_stab, touching) is widened outward by
    rtol * |value| + atol, and the proximity and box tests that open the costly features lean the same
    way: the vectorised arithmetic here and the scalar one of ``support_features`` may differ in the last
    bits (norms, logs: by CPU and numpy build, ~1e-16 relative), and a bound that skips a pair must hold
    whatever those bits are. The slack is far below anything the classifier tells apart.
    f_p, f_depth and f_stab come from the equations' functions; tests/test_equations.py checks every bound
    against ``support_features``.
    """
    n = len(pairs)
    lo, hi = np.zeros((n, len(PAIR_FEATURES))), np.zeros((n, len(PAIR_FEATURES)))
    if n == 0:
        return lo, hi
    pa = np.array([p[0] for p in pairs])
    pb = np.array([p[1] for p in pairs])
    ids = sorted(set(pa.tolist()) | set(pb.tolist()))
    t = _region_table(regions, ids)
    ia, ib = np.searchsorted(ids, pa), np.searchsorted(ids, pb)
    real = pb != FLOOR
    ca, cb = t["centroid"][ia], t["centroid"][ib]
    fp = f_p(np.linalg.norm(ca - cb, axis=1), t["radius"][ia], t["radius"][ib])
    touching = np.array([b != FLOOR and (b in regions[a].boundary_length or a in regions[b].boundary_length)
                         for a, b in pairs])
    c = COLUMN
    f = lo  # the exact features first, then copied into hi
    f[:, c["proximity"]] = np.minimum(fp, FP_CAP)
    f[:, c["boundary_ratio_ab"]] = [boundary_ratio(regions[a], regions[b]) if tc else 0.0
                                    for (a, b), tc in zip(pairs, touching)]
    f[:, c["boundary_ratio_ba"]] = [boundary_ratio(regions[b], regions[a]) if tc else 0.0
                                    for (a, b), tc in zip(pairs, touching)]
    f[:, c["height_difference"]] = ca[:, 2] - cb[:, 2]
    f[:, c["bottom_difference"]] = t["z_min"][ia] - t["z_min"][ib]
    f[:, c["top_difference"]] = t["z_max"][ia] - t["z_max"][ib]
    f[:, c["horizontal_distance"]] = np.linalg.norm(ca[:, :2] - cb[:, :2], axis=1)
    f[:, c["log_size_ratio"]] = np.log(np.maximum(t["radius"][ib], 1e-3) / np.maximum(t["radius"][ia], 1e-3))
    f[:, c["supporter_horizontal"]] = t["normal_z"][ib]
    f[:, c["supported_horizontal"]] = t["normal_z"][ia]
    f[:, c["touching"]] = touching
    gap = t["z_min"][ia] - t["z_max"][ib]  # exact where b is nowhere near a horizontally
    f[:, c["vertical_gap"]] = gap
    hi[:] = f
    near = real & ((fp * (1.0 - rtol) - atol <= FAR) | touching)
    box_a, box_b = t["box"][ia], t["box"][ib]

    def meet(dims: int, pad: float = 0.0) -> np.ndarray:  # _boxes_apart, negated (leaning to "meet"), all pairs
        pad = pad + atol
        return np.all((box_a[:, :dims] - pad <= box_b[:, 3:3 + dims]) & (box_b[:, :dims] - pad <= box_a[:, 3:3 + dims]),
                      axis=1)

    meet3, meet2, reach2 = meet(3) & near, meet(2) & near, meet(2, reach) & near
    lo[:, c["relative_stability"]] = hi[:, c["relative_stability"]] = np.where(
        near, f_stab(t["stable"][ia], t["stable"][ib]), 0)
    # f_depth falls with d_perp >= 0 when beta1 <= 0: its value at d_perp = 0 caps it
    hi[:, c["depth_boundary"]] = np.where(touching & near, f_depth(0.0, beta1, beta2) if beta1 <= 0 else 1.0, 0.0)
    hi[:, c["containment_ab"]] = hi[:, c["containment_ba"]] = meet3
    hi[:, c["overlap_ab"]] = hi[:, c["overlap_ba"]] = meet2
    # b's top next to a: a height of b's points (box corners z), or b's z_max
    lo[:, c["vertical_gap"]] = np.where(reach2, t["z_min"][ia] - np.maximum(t["z_max"][ib], box_b[:, 5]), gap)
    hi[:, c["vertical_gap"]] = np.where(reach2, t["z_min"][ia] - np.minimum(t["z_max"][ib], box_b[:, 2]), gap)
    for k in np.flatnonzero(~real):
        lo[k] = hi[k] = support_features(regions, pairs[k][0], FLOOR)
    real_valued = [k for name, k in c.items() if name not in ("relative_stability", "touching")]
    lo[:, real_valued] -= rtol * np.abs(lo[:, real_valued]) + atol
    hi[:, real_valued] += rtol * np.abs(hi[:, real_valued]) + atol
    return lo, hi

