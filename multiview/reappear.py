"""Passes of T_R that join regions of non-adjacent views by where they lie in space.

Columns that never share a view but fill the same voxels, a region that reappears
after being hidden, and a region seen by one view only that lies on another's points.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from supportmap.multiview.components import RegionComponents
from supportmap.multiview.mapping import sorted_unique


def merge_by_overlap(comps: RegionComponents, cues: list, min_overlap: float, notes: list[str]) -> None:
    """Join components never seen in one view whose voxels overlap (an object that reappears later)."""
    keys, owner = [], []
    roots = sorted({comps.find(n) for n in comps.parent})
    rid = {r: k for k, r in enumerate(roots)}
    for v, c in enumerate(cues):
        if c.voxels is None:
            continue
        vox = c.voxels[c.voxels[:, 1] > 0]
        # a region without depth has no voxels but still an id: size the table by both
        lut = np.zeros(max(int(vox[:, 1].max(initial=0)), int(np.max(c.ids, initial=0))) + 1, dtype=np.int64)
        for loc in c.ids:
            lut[loc] = rid[comps.find((v, int(loc)))]
        keys.append(vox[:, 0])
        owner.append(lut[vox[:, 1]])
    if not keys:
        return
    packed = sorted_unique((np.concatenate(keys) << 20) | np.concatenate(owner))  # < 2^20 components
    kv = np.stack([packed >> 20, packed & ((1 << 20) - 1)], axis=1)
    size = np.bincount(kv[:, 1], minlength=len(roots))
    # pairs of components sharing a voxel: consecutive rows with the same key
    same = kv[1:, 0] == kv[:-1, 0]
    pa, pb = kv[:-1, 1][same], kv[1:, 1][same]
    if not len(pa):
        return
    code, shared = np.unique(np.minimum(pa, pb) * len(roots) + np.maximum(pa, pb), return_counts=True)
    pair = np.stack([code // len(roots), code % len(roots)], axis=1)
    score = shared / np.minimum(size[pair[:, 0]], size[pair[:, 1]])
    for k in np.argsort(-score, kind="stable"):
        if score[k] < min_overlap:
            break
        a, b = roots[pair[k, 0]], roots[pair[k, 1]]
        va = {v for v, _ in comps.members.get(comps.find(a), [])}
        vb = {v for v, _ in comps.members.get(comps.find(b), [])}
        if va & vb:
            continue  # seen together in one view: two objects
        if comps.union(a, b):
            notes.append(f"regions {a} and {b} joined: same place in space (overlap {score[k]:.2f})")


class RegionClouds:
    """Each (view, local id) region's world points and their box, for nearest-neighbour gaps between regions."""

    def __init__(self, grouped: list[tuple[dict[int, np.ndarray], dict[int, np.ndarray]]]) -> None:
        self.groups = [g for g, _ in grouped]
        self.boxes = [b for _, b in grouped]
        self.columns: dict[tuple[int, int], np.ndarray] = {}  # 3xN copies of the points, made when first asked
        self._nodes: list[tuple[int, int]] | None = None
        self._lo = self._hi = _NO_POINTS

    def points(self, node: tuple[int, int]) -> np.ndarray:
        """Nx3 points of ``node`` (none: 0x3)."""
        return self.groups[node[0]].get(node[1], _NO_POINTS)

    def within(self, box: np.ndarray, reach: float) -> set[tuple[int, int]]:
        """Regions with points whose box comes within ``reach`` of ``box`` (2x3): all others are farther."""
        if self._nodes is None:
            self._nodes = [(v, i) for v, b in enumerate(self.boxes) for i in b]
            self._lo = np.array([self.boxes[v][i][0] for v, i in self._nodes]).reshape(-1, 3)
            self._hi = np.array([self.boxes[v][i][1] for v, i in self._nodes]).reshape(-1, 3)
        apart = np.maximum(0.0, np.maximum(box[0] - self._hi, self._lo - box[1]))
        close = np.sqrt((apart ** 2).sum(axis=1)) <= reach * (1 + 1e-9)
        return {self._nodes[k] for k in np.nonzero(close)[0]}

    def gaps(self, node: tuple[int, int], q: np.ndarray, reach: float) -> np.ndarray:
        """Nearest-neighbour distance of each of ``q`` to ``node``'s points, exact under ``reach`` (else inf).

        Only the points within ``reach`` of ``q``'s box can be nearer than ``reach``: the tree holds those.
        """
        p = self.points(node)
        if np.isfinite(reach):
            lo, hi = q.min(axis=0) - reach, q.max(axis=0) + reach
            if node not in self.columns:
                self.columns[node] = np.ascontiguousarray(p.T)
            x, y, z = self.columns[node]
            p = p[(x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2])]
        if not len(p):
            return np.full(len(q), np.inf)
        return cKDTree(p, balanced_tree=False, compact_nodes=False).query(q, k=1, distance_upper_bound=reach)[0]


_NO_POINTS = np.zeros((0, 3))


def merge_reappearing(comps: RegionComponents, cues: list, notes: list[str], max_gap: float,
                       query_cap: int = 300, clouds: RegionClouds | None = None) -> None:
    """Join a region of view b absent from view b-1 to a region of an earlier, non-adjacent view that left
    when their 3D points lie together (10th percentile of nearest-neighbour gaps under ``max_gap``), mutually.

    Views far apart may see disjoint faces of one object, so co-visibility gives no evidence;
    nearness does, and only regions that are absent from b-1 and b are candidates. Gaps are
    searched only up to the distance that can still bring the percentile under ``max_gap``
    (regions whose boxes lie farther apart are not searched): beyond it a gap only has to lose.
    ``clouds``: the regions' points (``RegionClouds``), when already grouped.
    """
    def views_of(node: tuple[int, int]) -> set[int]:
        return {v for v, _ in comps.members[comps.find(node)]}

    clouds = RegionClouds([points_and_boxes(c) for c in cues]) if clouds is None else clouds
    for b in range(2, len(cues)):
        if cues[b].points is None:
            continue
        new_b = [int(loc) for loc in cues[b].ids if b - 1 not in views_of((b, int(loc)))]
        for k in range(b - 2, -1, -1):
            if not new_b:
                break
            if cues[k].points is None:
                continue
            gone_k = [int(loc) for loc in cues[k].ids if not views_of((k, int(loc))) & {b - 1, b}]
            if not gone_k:
                continue
            gap = np.full((len(new_b), len(gone_k)), np.inf)
            for r, j in enumerate(new_b):
                q = clouds.points((b, j))
                if not len(q):
                    continue
                q = q[np.linspace(0, len(q) - 1, min(len(q), query_cap)).astype(np.int64)]
                reach = _percentile_reach(len(q), 10.0, max_gap)
                qbox = np.stack([q.min(axis=0), q.max(axis=0)])
                # a region whose box is beyond reach has every gap beyond it: its percentile cannot win
                close = clouds.within(qbox, reach)
                cols = [c for c, i in enumerate(gone_k) if (k, i) in close]
                if cols:
                    d = np.stack([clouds.gaps((k, gone_k[c]), q, reach) for c in cols])
                    gap[r, cols] = _percentile_rows(np.where(np.isfinite(d), d, _FAR), 10)
            for r, j in enumerate(new_b):
                c = int(np.argmin(gap[r]))
                i = gone_k[c]
                if gap[r, c] < max_gap and int(np.argmin(gap[:, c])) == r and \
                        not views_of((b, j)) & views_of((k, i)) and comps.union((k, i), (b, j)):
                    notes.append(f"region {j} of view {b} is region {i} of view {k} seen again "
                                 f"(gap {gap[r, c] * 100:.1f} cm)")
            new_b = [j for j in new_b if b - 1 not in views_of((b, j))]


_FAR = 1e9  # metres: a gap beyond the search distance, finite so that interpolating with it stays ordered


def _percentile_reach(n: int, q: float, limit: float) -> float:
    """Distance beyond which a gap cannot bring the ``q``-th percentile (linear, of ``n`` gaps) under ``limit``.

    The percentile interpolates its two neighbouring order statistics with weight t on the upper one,
    so it is at least t times that one: gaps beyond limit / t (1 % margin for rounding) only ever add up
    to a percentile over ``limit``. Weights under 1 % leave the search unbounded.
    """
    vi = (n - 1) * (q / 100.0)  # numpy's virtual index of the linear method
    t = vi - np.floor(vi)
    return float(limit * 1.01 / t) if t >= 0.01 else (float(limit) * 1.01 if t == 0 else np.inf)


def points_and_boxes(c) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """A view's world points grouped by local region id and each region's box (2x3: min, max corner).

    One stable sort of the points by label, no per-region scan; the input of ``RegionClouds``.
    """
    if c.points is None or not len(c.points):
        return {}, {}
    order = np.argsort(c.point_labels, kind="stable")
    lab = c.point_labels[order]
    ids, start = np.unique(lab, return_index=True)
    ends = np.append(start[1:], len(lab))
    pts = c.points[order]
    lo, hi = np.minimum.reduceat(pts, start, axis=0), np.maximum.reduceat(pts, start, axis=0)
    return ({int(i): pts[s:e] for i, s, e in zip(ids, start, ends)},
            {int(i): np.stack([lo[k], hi[k]]) for k, i in enumerate(ids)})


def _percentile_rows(d: np.ndarray, q: float) -> np.ndarray:
    """``np.percentile(d, q, axis=1)`` (linear) of a 2-D array, the same arithmetic without its overhead."""
    n = d.shape[1]
    vi = (n - 1) * np.true_divide(q, 100)  # numpy's virtual index of the linear method
    lo = np.floor(vi)
    t = vi - lo
    i, j = (n - 1, n - 1) if vi >= n - 1 else (max(int(lo), 0), max(int(lo), 0) + 1)
    if vi < 0:
        i, j = 0, 0
    part = np.partition(d, (i, j) if i != j else (i,), axis=1)
    a, b = part[:, i], part[:, j]
    diff = b - a
    out = a + diff * t
    if t >= 0.5:
        out = b - diff * (1 - t)
    return out


def merge_orphans(comps: RegionComponents, cues: list, notes: list[str], orphan_gap: float,
                   clouds: RegionClouds | None = None) -> None:
    """Join a region seen by one view only to the one component whose 3D points it lies on.

    A sliver of an object (mostly hidden in its view) often has too little co-visible evidence
    for pairwise mapping; registered, its points still lie on that object's surface as other
    views saw it. Joined when the median nearest-neighbour gap to the best component is under
    ``orphan_gap`` and under half the gap to the second best, and the two never share a view.
    Gaps are searched up to 4 ``orphan_gap``, region by region of the component: a median
    under 2 ``orphan_gap`` (all the test needs exactly) has both middle gaps under 4.
    """
    clouds = RegionClouds([points_and_boxes(c) for c in cues]) if clouds is None else clouds
    roots = sorted({comps.find(n) for n in comps.parent})
    orphans = [r for r in roots if len(comps.members[r]) == 1 and len(clouds.points(comps.members[r][0]))]
    # the components as they are before any join here; one without points has no gap
    others = {r: list(comps.members[r]) for r in roots if len(comps.members[r]) > 1
              and any(len(clouds.points(n)) for n in comps.members[r])}
    if not orphans or not others:
        return
    reach = 4.0 * orphan_gap
    for o in orphans:
        (v, loc), = comps.members[o]
        p = clouds.points((v, loc))
        box = np.stack([p.min(axis=0), p.max(axis=0)])
        gaps = []
        close = clouds.within(box, reach)
        for r, members in others.items():
            if v in {w for w, _ in comps.members[comps.find(r)]}:
                continue
            d = np.full(len(p), np.inf)
            for n in members:
                if n in close:
                    np.minimum(d, clouds.gaps(n, p, reach), out=d)
            gaps.append((float(np.median(d)), r))
        gaps.sort()
        if not gaps or gaps[0][0] >= orphan_gap or (len(gaps) > 1 and gaps[0][0] >= 0.5 * gaps[1][0]):
            continue
        if comps.union(gaps[0][1], o):
            notes.append(f"region {loc} of view {v}, seen there only, lies on region {gaps[0][1]} "
                         f"(median gap {gaps[0][0] * 100:.1f} cm): joined")
