"""A MuJoCo model of the reconstruction: what the cameras saw, made into rigid bodies (the physics check's model).

Support surfaces (floor, furniture) become static slabs at each horizontal level their points show
(a table's top, a shelf's boards), structure (walls) a static convex hull. Each prop becomes one
rigid body on a free joint whose shape is the convex hull of its points from all views, completed
downwards where no camera saw it (the "blocks" assumption): its lowest points are copied down to
the top of whatever lies under it, and when a clear gap is left (an unseen underside), its whole
footprint is. A prop that holds others (an inferred containment) is an open box instead: a bottom plate and
four walls around its gravity-aligned rectangle, so that what is inside has an inside to sit in.
Every prop has the same density and friction (config ``verify``); nothing here knows mass or
material, so hollow objects are too heavy and soft ones too stiff (docs/physics.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError, cKDTree

from supportmap.datasets.types import View
from supportmap.multiview.objects import region_points

STATIC_CLASSES = ("floor", "furniture", "structure")
MAX_HULL_POINTS = 1500   # points per prop given to Qhull (an even subsample; the hull moves by < 1 mm)
MAX_HULL_VERTICES = 48   # MuJoCo's maxhullvert: fewer vertices, faster collisions, a hull within ~1 mm
TRIM = 1.0               # per-axis percentile trimmed at each end (the far points objects.py trims too)
BAND = 0.012             # metres: the lowest band of a prop's points, copied down to what is under it
GAP_FOOTPRINT = 0.006    # metres: a larger gap under the lowest point = unseen underside, the footprint goes down
ERODE = 0.006            # metres: a neighbour's points must lie this far inside a footprint to be "under" it
LEVEL_BIN = 0.005        # metres: height bins for a support surface's horizontal levels
LEVEL_SHARE = 0.12       # a height bin holding this share of a surface's points is a level (a top, a board)
SLAB = 0.02              # metres: thickness of a static slab under a level
WALL = 0.006             # metres: wall and bottom thickness of an open container
UPRIGHT_DEG = 10.0       # degrees: a flattest direction this close to vertical or horizontal = standing upright
PLANAR = 0.03            # metres: a static region this thin across its flattest direction is a wall or panel
MIN_SIZE = 0.004         # metres: a flat hull is thickened to this
SNAP_VERTICAL_DEG = 30.0  # degrees: a cut between two overlapping hulls this close to horizontal is made horizontal
SNAP_HORIZONTAL_DEG = 15.0  # degrees: ... this close to vertical, vertical
CUT_WRONG = 0.25         # overlapping hulls whose points this share cannot separate by a plane are not cut
NOISE = 0.005            # metres: the depth noise of a fused point, kept below a support level
PART_VOXEL = 0.015       # metres: voxels of the connected pieces of a prop's points (at least; ...
PART_SPACING = 3.0       # ... or this many times the points' median spacing) ...
PART_SHARE = 0.2         # ... a piece with fewer points than this share of the largest is left out
SLAB_REACH = 0.01        # metres: a static slab within this of a prop's points ...
SLAB_SHARE = 0.25        # ... under this share of them is what the prop stands on
FRAGMENT_THICK = 0.015   # metres: a "prop" no thicker than this (2nd-98th percentile of z) ...
FRAGMENT_LEVEL = 0.006   # metres: ... whose top is this close to a static level's top ...
FRAGMENT_REACH = 0.02    # metres: ... and whose footprint lies within this of that level's slab is part of it
JOIN_CONTACT = 0.008     # metres: points of two props this close touch (a boundary seen in the views)
JOIN_TOUCH = 0.05        # fragments of one object: this share of the smaller one's points touch the larger ...
JOIN_CONVEX = 1.1        # ... the hull of the two completed shapes at most this times their volumes summed ...
JOIN_INSIDE = 0.8        # ... and the smaller lies within the larger's footprint (this share of its points) ...
JOIN_BOUNDARY = 0.2      # ... or this share of its points touch the larger (a long shared boundary)
JOIN_GROW = 0.005        # metres: the footprint grown by this for "within"
JOIN_STEP = 0.015        # metres: an inferred "on top" between them with tops this close is a fragment's
JOIN_STRONG = 3          # views: an inferred relation between them in this many views keeps them apart, and so
                         # does an inferred "on top" in any view with a step between their tops over JOIN_STEP


@dataclass
class BodyShape:
    """One body of the model: its global id, class, and geoms in the world frame."""

    id: int
    cls: str
    free: bool
    hull: np.ndarray | None = None              # (n, 3) world vertices of a convex mesh
    boxes: list[tuple[np.ndarray, np.ndarray, float]] = field(default_factory=list)  # (centre, half size, yaw)
    plane_z: float | None = None                # an infinite floor plane at this height
    container: bool = False
    inner: tuple[np.ndarray, float, float, float, float] | None = None  # (xy centre, yaw, half x, half y, z0)
    top_z: float = 0.0
    bottom_z: float = 0.0

    @property
    def centre(self) -> np.ndarray:
        """Where the body's frame is put: the middle of its geometry."""
        if self.hull is not None:
            return 0.5 * (self.hull.min(axis=0) + self.hull.max(axis=0))
        if self.boxes:
            return np.mean([c for c, _, _ in self.boxes], axis=0)
        return np.zeros(3)


@dataclass
class ReconstructionModel:
    """The bodies of the reconstruction and the MJCF text that MuJoCo loads."""

    bodies: dict[int, BodyShape]
    xml: str
    skipped: list[int] = field(default_factory=list)   # regions too sparse for a shape
    merged: dict[int, int] = field(default_factory=dict)   # table fragment classed as a prop -> its static surface
    points: dict[int, np.ndarray] = field(default_factory=dict)   # the trimmed world points of each region
    exclude: list[tuple[int, int]] = field(default_factory=list)   # pairs that do not collide (deep overlaps)
    joined: dict[int, int] = field(default_factory=dict)   # a fragment of a joined body -> the body's id

    def body_points(self, gid: int) -> np.ndarray | None:
        """The points of body ``gid``: its region's, with those of the fragments joined into it."""
        parts = [p for g, p in self.points.items() if g == gid or self.joined.get(g) == gid]
        return np.concatenate(parts) if parts else None

    @property
    def props(self) -> list[int]:
        """Ids of the free bodies."""
        return sorted(i for i, b in self.bodies.items() if b.free)


def _trim(p: np.ndarray) -> np.ndarray:
    if len(p) < 20:
        return p
    lo, hi = np.percentile(p, [TRIM, 100.0 - TRIM], axis=0)
    keep = np.all((p >= lo - 0.003) & (p <= hi + 0.003), axis=1)
    return p[keep] if keep.sum() >= 10 else p


def main_part(p: np.ndarray) -> np.ndarray:
    """The points of a prop's region without its small detached pieces (26-connected voxels of PART_VOXEL or
    PART_SPACING times the points' spacing, whichever is larger):
    pixels of another object or of the table the segmentation gave the region, which would stretch its hull
    over them; pieces of at least PART_SHARE of the largest one stay (an object seen in parts behind another)."""
    if len(p) < 50:
        return p
    q = _thin(p, 2000)
    spacing = float(np.median(cKDTree(q).query(q, k=2)[0][:, 1]))   # sparse points need larger voxels
    voxel = max(PART_VOXEL, PART_SPACING * spacing)
    idx = np.floor((p - p.min(axis=0)) / voxel).astype(np.int64)
    if np.any(idx.max(axis=0) > 400):   # a region metres across: not a prop's, left as it is
        return p
    grid = np.zeros(tuple(idx.max(axis=0) + 1), bool)
    grid[tuple(idx.T)] = True
    lab, n = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    if n <= 1:
        return p
    of = lab[tuple(idx.T)]
    counts = np.bincount(of, minlength=n + 1)
    keep = counts >= PART_SHARE * counts[1:].max()
    out = p[keep[of]]
    return out if len(out) >= 30 else p


def _thin(p: np.ndarray, n: int) -> np.ndarray:
    return p if len(p) <= n else p[np.linspace(0, len(p) - 1, n).astype(np.int64)]


def _rect(xy: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """Minimum-area rectangle of 2D points: centre, yaw (radians), half sizes along yaw and across."""
    (cx, cy), (w, h), ang = cv2.minAreaRect(xy.astype(np.float32))
    return np.array([cx, cy]), float(np.deg2rad(ang)), max(w, MIN_SIZE) / 2.0, max(h, MIN_SIZE) / 2.0


def _in_rect(xy: np.ndarray, centre: np.ndarray, yaw: float, hx: float, hy: float, margin: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    d = xy - centre
    u, v = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    return (np.abs(u) <= hx - margin) & (np.abs(v) <= hy - margin)


def _in_polygon(xy: np.ndarray, poly: np.ndarray, erode: float) -> np.ndarray:
    """Points of ``xy`` inside the convex polygon ``poly`` (counter-clockwise) by at least ``erode``."""
    e = np.roll(poly, -1, axis=0) - poly
    n = np.column_stack([-e[:, 1], e[:, 0]]) / np.maximum(np.linalg.norm(e, axis=1), 1e-9)[:, None]  # inward (ccw)
    return np.all(xy @ n.T - np.sum(poly * n, axis=1) >= erode, axis=1)


def _footprint(p: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex polygon of the points seen from above."""
    try:
        h = ConvexHull(p[:, :2])
        return p[h.vertices, :2]
    except (QhullError, ValueError):
        c, yaw, hx, hy = _rect(p[:, :2])
        r = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        return c + np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]) @ r.T


def _levels(p: np.ndarray) -> list[float]:
    """Heights of the horizontal levels of a support surface's points (bins holding LEVEL_SHARE of them)."""
    z = p[:, 2]
    edges = np.arange(z.min() - LEVEL_BIN, z.max() + 2 * LEVEL_BIN, LEVEL_BIN)
    counts, edges = np.histogram(z, edges)
    out = []
    for k in np.nonzero(counts >= max(LEVEL_SHARE * len(z), 30))[0]:
        if k + 1 < len(counts) and counts[k + 1] >= counts[k]:
            continue  # a level spread over two bins counts once, at its upper bin
        sel = (z >= edges[k] - LEVEL_BIN) & (z < edges[k + 1] + LEVEL_BIN)
        out.append(float(np.percentile(z[sel], 90)))
    return out


def _static_shape(gid: int, cls: str, p: np.ndarray) -> BodyShape:
    """A floor plane, furniture slabs at each level, or a wall's hull."""
    shape = BodyShape(gid, cls, False, top_z=float(p[:, 2].max()), bottom_z=float(p[:, 2].min()))
    if cls == "floor":
        shape.plane_z = float(np.percentile(p[:, 2], 60))
        shape.top_z = shape.plane_z
        return shape
    if cls == "furniture":
        for level in _levels(p):
            sel = np.abs(p[:, 2] - level) < 2 * LEVEL_BIN
            c, yaw, hx, hy = _rect(p[sel, :2])
            shape.boxes.append((np.array([c[0], c[1], level - SLAB / 2]), np.array([hx, hy, SLAB / 2]), yaw))
        if shape.boxes:
            shape.top_z = max(b[0][2] + b[1][2] for b in shape.boxes)
            return shape
    if _thickness(p) <= PLANAR:   # a wall (or a board seen edge on): its thin hull
        shape.hull = _hull_points(p)
    return shape  # anything bulkier would be a hull over whatever stands in front of it: left out


def _thickness(p: np.ndarray) -> float:
    """Extent of the points along their flattest direction (2nd-98th percentile), metres."""
    q = _thin(p, 4000)
    q = q - q.mean(axis=0)
    _, v = np.linalg.eigh(q.T @ q)
    lo, hi = np.percentile(q @ v[:, 0], [2, 98])
    return float(hi - lo)


def _hull_points(p: np.ndarray) -> np.ndarray | None:
    """Vertices of the convex hull of ``p`` (thickened when flat), None when there is no volume."""
    p = _thin(p, MAX_HULL_POINTS)
    ext = p.max(axis=0) - p.min(axis=0)
    for axis in np.nonzero(ext < MIN_SIZE)[0]:   # a flat patch: give it a minimum thickness
        q = p.copy()
        q[:, axis] -= MIN_SIZE
        p = np.concatenate([p, q])
    try:
        return p[ConvexHull(p).vertices]
    except (QhullError, ValueError):
        return None


def _height_under(p: np.ndarray, foot: np.ndarray, gid: int, pts: dict[int, np.ndarray],
                  static: dict[int, BodyShape], inside_of: int | None, bodies: dict[int, BodyShape],
                  robust: bool = True) -> float | None:
    """Top of what lies under a prop: static levels and other props' points inside its footprint, below it."""
    z_low = float(p[:, 2].min())
    xy = _thin(p, 400)[:, :2]
    best: float | None = None
    for s in static.values():
        tops = []
        if s.plane_z is not None:
            tops.append(s.plane_z)
        for c, half, yaw in s.boxes:
            # a slab under a share of the footprint (near its edge: a split table's piece, its part under the
            # prop unseen) holds the prop up: it is not completed through the slab to the floor
            if (np.mean(_in_rect(xy, c[:2], yaw, half[0] + SLAB_REACH, half[1] + SLAB_REACH)) >= SLAB_SHARE if robust
                    else _in_rect(foot.mean(axis=0)[None], c[:2], yaw, half[0], half[1])[0]):   # the first: its centre
                tops.append(float(c[2] + half[2]))
        for t in tops:
            if t <= z_low + 0.01 and (best is None or t > best):
                best = t
    if inside_of is not None and inside_of in bodies and bodies[inside_of].inner is not None:
        t = bodies[inside_of].inner[4]
        if t <= z_low + 0.01 and (best is None or t > best):
            best = t
    for other, q in pts.items():
        if other == gid or other in static or other == inside_of:
            continue
        below = q[q[:, 2] <= z_low + 0.004]
        if len(below) < 5:
            continue
        # a prop under another shows its sides or the rim of its top around it (the rest is hidden): either
        # of its points under this footprint or this prop's points over its footprint, and its top is the height
        over = np.count_nonzero(_in_polygon(below[:, :2], foot, ERODE)) >= 5
        if not over:
            other_foot = _footprint(below)
            over = np.mean(_in_polygon(_thin(p, 400)[:, :2], other_foot, ERODE)) > 0.2
        if over:
            t = float(np.percentile(below[:, 2], 99))
            if best is None or t > best:
                best = t
    return best


def above_support(p: np.ndarray, static: dict[int, BodyShape]) -> np.ndarray:
    """A prop's points without those below the static level it stands on (the highest slab with most of the
    points above its top and a share of them over it): pixels of the table's edge or legs the segmentation
    joined to an object standing on it, which would stretch its hull down through the table to the floor."""
    best = None
    xy = p[:, :2]
    for s in static.values():
        for c, half, yaw in s.boxes:
            level = float(c[2] + half[2])
            above = p[:, 2] >= level - NOISE
            if above.all() or above.mean() < 0.5 or (best is not None and level <= best):
                continue
            if np.mean(_in_rect(xy[above], c[:2], yaw, half[0] + SLAB_REACH, half[1] + SLAB_REACH)) >= SLAB_SHARE:
                best = level
    return p if best is None else p[p[:, 2] >= best - NOISE]


def surface_fragment(p: np.ndarray, static: dict[int, BodyShape]) -> int | None:
    """The static surface a thin "prop" is a fragment of (its top coplanar with a level, its footprint on that
    level's slab), else None. The segmentation splits a table's top in pieces and may class one as a prop; as
    a prop it "rests on the table" (an object on itself) and holds what stands on it away from the table."""
    lo, top = np.percentile(p[:, 2], [2, 98])
    if top - lo > FRAGMENT_THICK:
        return None
    xy = _thin(p, 400)[:, :2]
    for gid, s in sorted(static.items()):
        for c, half, yaw in s.boxes:
            if abs(float(c[2] + half[2]) - float(top)) > FRAGMENT_LEVEL:
                continue
            if np.mean(_in_rect(xy, c[:2], yaw, half[0] + FRAGMENT_REACH, half[1] + FRAGMENT_REACH)) > 0.9:
                return gid
    return None


def _containers(pts: dict[int, np.ndarray], containment: set[tuple[int, int]]) -> dict[int, int]:
    """{content: container} from the inferred containment relations between props with points (a guess from
    geometry alone turned every large segment with a fragment over it into a box)."""
    return {a: b for a, b in containment if a in pts and b in pts}


def _open_box(shape: BodyShape, p: np.ndarray, z0: float, floor_z: float) -> None:
    """Bottom plate (its top at ``floor_z``) and four walls around the prop's rectangle, from z0 to its top."""
    c, yaw, hx, hy = _rect(p[:, :2])
    top = float(np.percentile(p[:, 2], 99))
    h = max(top - z0, 2 * WALL) / 2.0
    b = max(floor_z - z0, WALL) / 2.0
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    local = [((0.0, 0.0, b), (hx, hy, b)),
             ((hx - WALL / 2, 0.0, h), (WALL / 2, hy, h)), ((-hx + WALL / 2, 0.0, h), (WALL / 2, hy, h)),
             ((0.0, hy - WALL / 2, h), (hx - WALL, WALL / 2, h)), ((0.0, -hy + WALL / 2, h), (hx - WALL, WALL / 2, h))]
    for (x, y, z), half in local:
        xy = c + rot @ np.array([x, y])
        shape.boxes.append((np.array([xy[0], xy[1], z0 + z]), np.array(half), yaw))
    shape.container = True
    shape.inner = (c, yaw, hx - WALL, hy - WALL, z0 + 2 * b)
    shape.top_z, shape.bottom_z = top, z0


def _upright(p: np.ndarray) -> bool:
    """True when the points' flattest direction is near vertical or horizontal (a box or bottle standing, not a
    book leaning): only then does its footprint reach straight down to what is under it."""
    q = _thin(p, 2000) - p.mean(axis=0)
    w, v = np.linalg.eigh(q.T @ q)
    tilt = np.degrees(np.arccos(min(1.0, abs(float(v[2, 0])))))
    return bool(tilt < UPRIGHT_DEG or tilt > 90.0 - UPRIGHT_DEG or w[0] > 0.5 * w[1])


def _prop_shape(gid: int, p: np.ndarray, z0: float | None) -> BodyShape:
    """A prop's convex hull, its lowest band copied down to z0 (and its footprint too across a clear gap)."""
    extra = []
    z_low = float(p[:, 2].min())
    if z0 is not None and z0 < z_low:
        band = p[p[:, 2] <= z_low + BAND].copy()
        band[:, 2] = z0
        extra.append(band)
        if z_low - z0 > GAP_FOOTPRINT and _upright(p):
            foot = _footprint(p)
            extra.append(np.column_stack([foot, np.full(len(foot), z0)]))
    elif z0 is not None and z0 > z_low:
        p = p.copy()
        p[:, 2] = np.maximum(p[:, 2], z0)   # a few mm into what is under it: measurement noise, cut off
    q = np.concatenate([p, *extra]) if extra else p
    return BodyShape(gid, "prop", True, hull=_hull_points(q), top_z=float(q[:, 2].max()), bottom_z=float(q[:, 2].min()))


def _volume(v: np.ndarray | None) -> float:
    try:
        return float(ConvexHull(v).volume) if v is not None and len(v) >= 4 else 0.0
    except (QhullError, ValueError):
        return 0.0


def pair_evidence(pa: np.ndarray, pb: np.ndarray, ha: np.ndarray, hb: np.ndarray) -> dict:
    """What says two props are fragments of one object, the smaller (fewer points) against the larger: the share
    of its points touching the larger's (within JOIN_CONTACT), the share within the larger's footprint (grown by
    JOIN_GROW), and how convex their union is (the hull of both completed shapes over their volumes summed: 1 or
    less when one fills the other's gaps or overlaps it, more when the union bridges a gap)."""
    small, large = (pa, pb) if len(pa) <= len(pb) else (pb, pa)
    q = _thin(small, 1000)
    d = cKDTree(_thin(large, 3000)).query(q, k=1, distance_upper_bound=JOIN_CONTACT)[0]
    touch = float(np.mean(np.isfinite(d)))
    inside = float(np.mean(_in_polygon(q[:, :2], _footprint(large), -JOIN_GROW)))
    both = _volume(ha) + _volume(hb)
    union = _volume(np.concatenate([ha, hb]))
    lo, top = np.percentile(large[:, 2], [2, 98])
    within = float(np.mean((q[:, 2] <= top + JOIN_STEP) & (q[:, 2] >= lo - JOIN_STEP)))
    step = float(abs(np.percentile(small[:, 2], 98) - top))
    return {"touch": touch, "inside": inside, "convex": union / both if both > 0 else float("inf"),
            "within": within, "step": step}


def _fragments_of_one(ev: dict, rels: list[tuple[str, int, float]]) -> bool:
    """The joining rule: touching, about as convex together as apart, the smaller within the larger's footprint or
    along a long shared boundary, and no inferred relation between them that says otherwise (one seen in
    JOIN_STRONG views or more, or "on top" in any view with a step between their tops over JOIN_STEP)."""
    if ev["touch"] < JOIN_TOUCH or ev["convex"] > JOIN_CONVEX:
        return False
    if ev["inside"] < JOIN_INSIDE and ev["touch"] < JOIN_BOUNDARY:
        return False
    return all(freq < JOIN_STRONG and (kind != "below" or step <= JOIN_STEP) for kind, freq, step in rels)


def join_fragments(bodies: dict[int, BodyShape], pts: dict[int, np.ndarray],
                   relations: list[tuple[int, int, str, int]] = ()) -> dict[int, int]:
    """Props the evidence says are fragments of one object (pair_evidence, _fragments_of_one) joined into one rigid
    body: {fragment: the body's id (its fragment with most points)}; the body's shape is the hull of the
    fragments' completed shapes. The segmentation splits a printed object into several regions; as separate
    bodies they rest on one another, cannot rest (a sliver on a face) or are tested as support between
    themselves. Groups grow pair by pair (most touching first) while the union stays convex; containers and
    their contents are never joined."""
    cand = sorted(g for g, b in bodies.items() if b.free and b.hull is not None and not b.container and g in pts)
    rel: dict[tuple[int, int], list[tuple[str, int, float]]] = {}
    for a, b, kind, freq in relations:
        if a in bodies and b in bodies:
            step = abs(bodies[a].top_z - bodies[b].top_z)
            rel.setdefault((min(a, b), max(a, b)), []).append((kind, int(freq), step))
    pairs = []
    for i, a in enumerate(cand):
        lo_a, hi_a = bodies[a].hull.min(axis=0), bodies[a].hull.max(axis=0)
        for b in cand[i + 1:]:
            lo_b, hi_b = bodies[b].hull.min(axis=0), bodies[b].hull.max(axis=0)
            if np.any(lo_a > hi_b + JOIN_CONTACT) or np.any(lo_b > hi_a + JOIN_CONTACT):
                continue   # their boxes apart: no contact
            if any(kind == "containment" for kind, _, _ in rel.get((a, b), ())):
                continue
            ev = pair_evidence(pts[a], pts[b], bodies[a].hull, bodies[b].hull)
            if _fragments_of_one(ev, rel.get((a, b), [])):
                pairs.append((-ev["touch"], a, b))
    group = {g: {g} for g in cand}
    hull = {g: bodies[g].hull for g in cand}
    for _, a, b in sorted(pairs):
        ga, gb = group[a], group[b]
        if ga is gb:
            continue
        ra, rb = min(ga), min(gb)
        union = _hull_points(np.concatenate([hull[ra], hull[rb]]))
        if union is None or _volume(union) > JOIN_CONVEX * (_volume(hull[ra]) + _volume(hull[rb])):
            continue   # the groups together are not one convex object
        joined = ga | gb
        for g in joined:
            group[g] = joined
        hull[min(joined)] = union
    out = {}
    for g in cand:
        members = group[g]
        if len(members) < 2:
            continue
        rep = max(members, key=lambda x: (len(pts[x]), -x))
        out[g] = rep
    for rep in set(out.values()):
        members = [g for g, r in out.items() if r == rep]
        shape = bodies[rep]
        shape.hull = hull[min(members)]
        shape.top_z, shape.bottom_z = float(shape.hull[:, 2].max()), float(shape.hull[:, 2].min())
        for g in members:
            if g != rep:
                del bodies[g]
    return {g: r for g, r in out.items() if g != r}


def build_model(views: list[View], regions: list[np.ndarray], classes: dict[int, str],
                containment: set[tuple[int, int]] = frozenset(), density: float = 400.0, friction: float = 1.0,
                timestep: float = 0.002, min_points: int = 30, robust: bool = True,
                relations: list[tuple[int, int, str, int]] = (), join: bool = True) -> ReconstructionModel:
    """The reconstruction as rigid bodies: static support surfaces, props as completed convex hulls.

    ``robust``: made robust to the segmentation's errors (a prop's points below the table it stands on and its
    small detached pieces left out, table fragments classed as props made static pieces of their table);
    False = the first model (one hull per region's points). ``join`` (with ``robust``): fragments of one object
    joined into one body (join_fragments; ``relations``: the inferred (supported, supporter, type, frequency)).
    """
    raw, gids = region_points(views, regions)
    pts: dict[int, np.ndarray] = {}
    skipped = []
    for g in np.unique(gids):
        g = int(g)
        if g not in classes:
            continue
        p = _trim(raw[gids == g])
        if len(p) < min_points:
            skipped.append(g)
            continue
        pts[g] = p
    static = {g: _static_shape(g, classes[g], p) for g, p in pts.items() if classes[g] in STATIC_CLASSES}
    props = sorted(g for g in pts if classes[g] not in STATIC_CLASSES)
    merged = {}
    for g in props if robust else ():   # robust subsets: what lies below its table and detached pieces left out
        pts[g] = main_part(above_support(pts[g], static))
    for g in props:   # table fragments classed as props become static pieces of the level they lie in
        surface = surface_fragment(pts[g], static) if robust else None
        if surface is not None:
            merged[g] = surface
            slab = _fragment_slab(pts[g], static[surface])
            static[g] = BodyShape(g, "furniture", False, boxes=[slab], top_z=float(slab[0][2] + SLAB / 2),
                                  bottom_z=float(slab[0][2] - SLAB / 2))
    props = [g for g in props if g not in merged]
    inside = _containers({g: pts[g] for g in props}, set(containment))
    bodies: dict[int, BodyShape] = dict(static)
    # lowest first, containers before their contents: each prop is completed down to what is under it
    for g in sorted(props, key=lambda g: (g in inside, float(pts[g][:, 2].min()))):
        p = pts[g]
        foot = _footprint(p)
        z0 = _height_under(p, foot, g, pts, static, inside.get(g), bodies, robust)
        if g in inside.values():
            shape = BodyShape(g, "prop", True)
            base = z0 if z0 is not None else float(p[:, 2].min())
            # the inside bottom is unseen under the contents: just below the lowest of them
            lowest = min(float(pts[a][:, 2].min()) for a, c in inside.items() if c == g)
            _open_box(shape, p, base, max(base + WALL, lowest - 0.001))
        else:
            shape = _prop_shape(g, p, z0)
        if shape.hull is None and not shape.boxes:
            skipped.append(g)
            continue
        bodies[g] = shape
    for g, shape in static.items():
        if shape.hull is None and not shape.boxes and shape.plane_z is None:
            del bodies[g]
            skipped.append(g)
    joined = join_fragments(bodies, pts, list(relations)) if robust and join else {}
    xml = model_xml(bodies, density, friction, timestep)
    return ReconstructionModel(bodies, xml, sorted(skipped), merged=merged, points=pts, joined=joined)


def _fragment_slab(p: np.ndarray, surface: BodyShape) -> tuple[np.ndarray, np.ndarray, float]:
    """A slab under a table fragment's footprint, its top at the level of the surface it is a piece of."""
    top = float(np.percentile(p[:, 2], 98))
    level = min((float(c[2] + h[2]) for c, h, _ in surface.boxes), key=lambda z: abs(z - top))
    c, yaw, hx, hy = _rect(p[:, :2])
    return np.array([c[0], c[1], level - SLAB / 2]), np.array([hx, hy, SLAB / 2]), yaw


def _f(v) -> str:
    return " ".join(f"{float(x):.5f}" for x in np.ravel(v))


def _yaw_quat(yaw: float) -> str:
    return _f((np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)))


def model_xml(bodies: dict[int, BodyShape], density: float, friction: float, timestep: float,
              exclude: list[tuple[int, int]] = ()) -> str:
    """MJCF text: static bodies without joints, props on free joints, bodies named b<id> (as the generator's)."""
    head = ['<mujoco model="supportmap-reconstruction">',
            f'  <option timestep="{timestep!r}" gravity="0 0 -9.81" cone="elliptic" impratio="10"/>',
            f'  <default><geom friction="{friction!r} 0.01 0.001" condim="4" solref="0.005 1"/></default>',
            "  <asset>"]
    world = ["  <worldbody>"]
    for gid in sorted(bodies):
        b = bodies[gid]
        origin = b.centre if b.free else np.zeros(3)
        world.append(f'    <body name="b{gid}" pos="{_f(origin)}">')
        if b.free:
            world.append(f'      <freejoint name="j{gid}"/>')
        dens = f' density="{density!r}"' if b.free else ""
        if b.plane_z is not None:
            world.append(f'      <geom name="b{gid}g0" type="plane" size="20 20 0.1" pos="0 0 {b.plane_z:.5f}"/>')
        for k, (c, half, yaw) in enumerate(b.boxes):
            world.append(f'      <geom name="b{gid}b{k}" type="box" size="{_f(half)}" pos="{_f(c - origin)}" '
                         f'quat="{_yaw_quat(yaw)}"{dens}/>')
        if b.hull is not None:
            head.append(f'    <mesh name="m{gid}" maxhullvert="{MAX_HULL_VERTICES}" vertex="{_f(b.hull - origin)}"/>')
            world.append(f'      <geom name="b{gid}m" type="mesh" mesh="m{gid}"{dens}/>')
        world.append("    </body>")
    if len(head) == 4:
        head.pop()
    else:
        head.append("  </asset>")
    tail = ["  </worldbody>"]
    if exclude:
        tail += ["  <contact>"] + [f'    <exclude body1="b{a}" body2="b{b}"/>' for a, b in exclude] + ["  </contact>"]
    return "\n".join(head + world + tail + ["</mujoco>"]) + "\n"


def separating_plane(pa: np.ndarray, pb: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The plane between two point sets: unit normal n (towards ``pa``), offset t, and the share of points on
    the wrong side (points of one object in the other's region: segmentation bleeding).

    The normal is Fisher's discriminant of the two sets, made vertical when within 30 degrees of it (one
    object on the other) and horizontal when within 15 degrees (side by side); the offset is where the fewest
    points fall on the wrong side.
    """
    pa, pb = _thin(pa, 2000), _thin(pb, 2000)
    ma, mb = pa.mean(axis=0), pb.mean(axis=0)
    sw = np.cov(pa.T) + np.cov(pb.T) + 1e-6 * np.eye(3)
    n = np.linalg.solve(sw, ma - mb)
    n /= max(float(np.linalg.norm(n)), 1e-12)
    if abs(n[2]) >= np.cos(np.radians(SNAP_VERTICAL_DEG)):
        n = np.array([0.0, 0.0, float(np.sign(n[2]))])
    elif abs(n[2]) <= np.sin(np.radians(SNAP_HORIZONTAL_DEG)):
        n = np.array([n[0], n[1], 0.0]) / max(float(np.hypot(n[0], n[1])), 1e-12)
    ya, yb = pa @ n, pb @ n
    cand = np.sort(np.concatenate([ya, yb]))
    # wrong(t) = #a below t + #b above t, over every candidate offset
    below_a = np.searchsorted(np.sort(ya), cand, side="left")
    wrong = below_a + (len(yb) - np.searchsorted(np.sort(yb), cand, side="right"))
    k = int(np.argmin(wrong))
    return n, float(cand[k]), float(wrong[k]) / (len(ya) + len(yb))


def clip_hull(v: np.ndarray, n: np.ndarray, t: float) -> np.ndarray | None:
    """The convex polytope of vertices ``v`` cut by the plane n.x = t, the side n.x >= t kept; None when
    too little of it is left for a shape."""
    try:
        tri = ConvexHull(v).simplices
    except (QhullError, ValueError):
        return None
    y = v @ n - t
    keep = [v[y >= 0]]
    edges = {tuple(sorted((int(a), int(b)))) for s in tri for a, b in ((s[0], s[1]), (s[1], s[2]), (s[2], s[0]))}
    for a, b in edges:
        if (y[a] < 0) != (y[b] < 0):
            w = y[a] / (y[a] - y[b])
            keep.append((v[a] + w * (v[b] - v[a]))[None])
    out = np.concatenate(keep)
    if len(out) < 4 or np.ptp(out @ n) < MIN_SIZE:
        return None
    return _hull_points(out)


def cut_overlaps(model: ReconstructionModel, pairs: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Hulls that overlap (fragments of one object, an object's points bled into its neighbour's region, hulls
    bridging a gap) cut apart at the plane between their points, so that they touch instead of overlapping
    and their relation can be tested; returns the pairs that cannot be cut (they stay without collisions).

    A pair is cut when both are hulls (props, or a wall's thin hull, which is never cut itself), a plane
    leaves at most CUT_WRONG of their points on the wrong side, and each keeps a shape; pairs are cut in the
    given order, a prop once per neighbour.
    """
    left = []
    for a, b in pairs:
        sa, sb = model.bodies.get(a), model.bodies.get(b)
        if (sa is None or sb is None or sa.hull is None or sb.hull is None or sa.boxes or sb.boxes
                or a not in model.points or b not in model.points):
            left.append((a, b))
            continue
        n, t, wrong = separating_plane(model.body_points(a), model.body_points(b))
        if wrong > CUT_WRONG:
            left.append((a, b))
            continue
        ha = clip_hull(sa.hull, n, t) if sa.free else sa.hull   # a static hull (a wall) is never cut
        hb = clip_hull(sb.hull, -n, -t) if sb.free else sb.hull
        if ha is None or hb is None:
            left.append((a, b))
            continue
        for shape, hull in ((sa, ha), (sb, hb)):
            shape.hull = hull
            shape.top_z, shape.bottom_z = float(hull[:, 2].max()), float(hull[:, 2].min())
    return left
