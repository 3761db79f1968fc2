"""Region-mapping table T_R over N views (thesis 4.3.2): rows = views, columns = global regions.

T_R is initialised from the first view; each view is mapped to the previous one
and new regions open new columns; a circular capture is cross-checked last ->
first and duplicated columns are merged. With registered views, columns that
never share a view but occupy the same space are merged too, so an object that
reappears after being hidden keeps one global id.

region_table.csv (FORMAT.md): a header row ``view,1,2,...,n`` naming the global
region ids, then one row per view ``i,c_1,...,c_n`` where c_g is the region's
local id in view i, 0 if the view does not show it.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from supportmap.datasets.errors import ConfigError, DataFormatError
from supportmap.datasets.types import View
from supportmap.multiview.mapping import (
    DEFAULT_EVIDENCE,
    image_shifts,
    map_two_views,
    project,
    region_cues,
    sorted_unique,
)

log = logging.getLogger(__name__)


@dataclass
class RegionTable:
    """T_R: ``table[view, gid - 1]`` = local id of global region ``gid`` in ``view`` (0 = not seen).

    ``aliases`` holds further local ids of a global region in a view where it was
    split into several regions ((view, local) -> gid); the table cell keeps the smallest.
    """

    table: np.ndarray
    aliases: dict[tuple[int, int], int] = field(default_factory=dict)
    log: list[str] = field(default_factory=list)

    @property
    def n_views(self) -> int:
        """Number of rows (views)."""
        return int(self.table.shape[0])

    @property
    def n_global(self) -> int:
        """Number of columns (global regions)."""
        return int(self.table.shape[1])

    @property
    def global_ids(self) -> list[int]:
        """All global region ids, 1..n."""
        return list(range(1, self.n_global + 1))

    def global_of(self, view: int, local: int) -> int:
        """Global id of local region ``local`` of ``view`` (0 when unknown)."""
        if local == 0:
            return 0
        hit = np.nonzero(self.table[view] == local)[0]
        if len(hit):
            return int(hit[0]) + 1
        return int(self.aliases.get((view, local), 0))

    def local_of(self, view: int, gid: int) -> int:
        """Local id of global region ``gid`` in ``view`` (0 when the view does not show it)."""
        if not 1 <= gid <= self.n_global:
            return 0
        return int(self.table[view, gid - 1])

    def views_of(self, gid: int) -> list[int]:
        """Views that show global region ``gid``."""
        if not 1 <= gid <= self.n_global:
            return []
        return [int(v) for v in np.nonzero(self.table[:, gid - 1])[0]]

    def lookup(self, view: int) -> np.ndarray:
        """Array mapping every local id of ``view`` (index) to its global id."""
        top = max(int(self.table[view].max(initial=0)),
                  max((loc for (v, loc) in self.aliases if v == view), default=0))
        lut = np.zeros(top + 1, dtype=np.int32)
        for g, loc in enumerate(self.table[view]):
            if loc:
                lut[loc] = g + 1
        for (v, loc), g in self.aliases.items():
            if v == view:
                lut[loc] = g
        return lut

    def relabel(self, view: int, labels: np.ndarray) -> np.ndarray:
        """Local label image of ``view`` -> global region-id image (unmapped locals become 0)."""
        lut = self.lookup(view)
        labels = np.asarray(labels).astype(np.int64)
        out = np.zeros(labels.shape, dtype=np.int32)
        ok = (labels > 0) & (labels < len(lut))
        out[ok] = lut[labels[ok]]
        return out

    def to_csv(self, path: str | Path) -> Path:
        """Write region_table.csv: header ``view,1,...,n``, then one row per view."""
        path = Path(path)
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["view"] + [str(g) for g in self.global_ids])
            for i, row in enumerate(self.table):
                w.writerow([i] + [int(c) for c in row])
        return path

    @classmethod
    def from_csv(cls, path: str | Path) -> "RegionTable":
        """Read region_table.csv as written by ``to_csv`` (aliases of split regions are not stored)."""
        path = Path(path)
        if not path.is_file():
            raise DataFormatError(path, "file does not exist")
        rows = [r for r in csv.reader(path.read_text().splitlines()) if r]
        if not rows or rows[0][0].strip() != "view":
            raise DataFormatError(path, "first row must be the header 'view,1,2,...'")
        try:
            gids = [int(x) for x in rows[0][1:]]
            body = np.array([[int(x) for x in r] for r in rows[1:]], dtype=np.int64).reshape(-1, len(gids) + 1)
        except ValueError as exc:
            raise DataFormatError(path, f"cells must be integers with one per column ({exc})") from None
        if gids != list(range(1, len(gids) + 1)):
            raise DataFormatError(path, "header must name global regions 1..n in order")
        if list(body[:, 0]) != list(range(len(body))):
            raise DataFormatError(path, "rows must be views 0..n-1 in order")
        if (body[:, 1:] < 0).any():
            raise DataFormatError(path, "local ids must be >= 0")
        return cls(table=body[:, 1:].astype(np.int32))


class _Components:
    """Union-find over (view, local) regions that refuses to join two objects seen apart in one view."""

    def __init__(self, nodes: list[tuple[int, int]], neighbours: list[set[tuple[int, int]]]) -> None:
        self.parent = {n: n for n in nodes}
        self.members = {n: [n] for n in nodes}
        self.neighbours = neighbours

    def find(self, n: tuple[int, int]) -> tuple[int, int]:
        while self.parent[n] != n:
            self.parent[n] = self.parent[self.parent[n]]
            n = self.parent[n]
        return n

    def compatible(self, ra: tuple[int, int], rb: tuple[int, int]) -> bool:
        """Two components may join when, in every view showing both, they touch (a split region)."""
        va: dict[int, list[int]] = {}
        for v, loc in self.members[ra]:
            va.setdefault(v, []).append(loc)
        for v, loc in self.members[rb]:
            if v in va and not any(tuple(sorted((loc, o))) in self.neighbours[v] for o in va[v]):
                return False
        return True

    def union(self, a: tuple[int, int], b: tuple[int, int]) -> bool:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return True
        if not self.compatible(ra, rb):
            return False
        if rb < ra:
            ra, rb = rb, ra
        self.parent[rb] = ra
        self.members[ra] += self.members.pop(rb)
        return True


def _merge_by_overlap(comps: _Components, cues: list, min_overlap: float, notes: list[str]) -> None:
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


class _Clouds:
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


def _merge_reappearing(comps: _Components, cues: list, notes: list[str], max_gap: float,
                       query_cap: int = 300, clouds: _Clouds | None = None) -> None:
    """Join a region of view b absent from view b-1 to a region of an earlier, non-adjacent view that left
    when their 3D points lie together (10th percentile of nearest-neighbour gaps under ``max_gap``), mutually.

    Views far apart may see disjoint faces of one object, so co-visibility gives no evidence;
    nearness does, and only regions that are absent from b-1 and b are candidates. Gaps are
    searched only up to the distance that can still bring the percentile under ``max_gap``
    (regions whose boxes lie farther apart are not searched): beyond it a gap only has to lose.
    ``clouds``: the regions' points (``_Clouds``), when already grouped.
    """
    def views_of(node: tuple[int, int]) -> set[int]:
        return {v for v, _ in comps.members[comps.find(node)]}

    clouds = _Clouds([_grouped(c) for c in cues]) if clouds is None else clouds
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


def _points_by_region(c) -> dict[int, np.ndarray]:
    """A view's world points grouped by local region id (one stable sort, no per-region scan)."""
    return _grouped(c)[0]


def _grouped(c) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """``_points_by_region`` and each region's box (2x3: min, max corner) from the same sort."""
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


def _component_luts(comps: _Components, cues: list) -> tuple[list, list[np.ndarray]]:
    """Current component roots and, per view, an array local id -> component index."""
    roots = sorted({comps.find(n) for n in comps.parent})
    rid = {r: k for k, r in enumerate(roots)}
    luts = []
    for v, c in enumerate(cues):
        top = max(int(np.max(c.ids, initial=0)), int(c.point_labels.max(initial=0)) if c.points is not None else 0)
        lut = np.full(top + 1, -1, dtype=np.int64)
        for loc in c.ids:
            lut[loc] = rid[comps.find((v, int(loc)))]
        luts.append(lut)
    return roots, luts


def _dense_lut(c) -> np.ndarray:
    """Array local id -> dense index (1..n in ``c.ids`` order, 0 = not a region) for every label a view holds."""
    top = max(int(np.max(c.ids, initial=0)), int(c.point_labels.max(initial=0)) if c.points is not None else 0)
    lut = np.zeros(top + 1, dtype=np.int64)
    lut[c.ids] = np.arange(1, len(c.ids) + 1)
    return lut


def covisible_counts(cues: list, v: int, tolerance: float = 0.02, search: int = 12, cell: int = 3, step: int = 2,
                     neighbours: int = 16) -> list[tuple[int, np.ndarray]]:
    """Per other view o: (1+n_v)x(1+n_o) votes of o's points for view ``v``'s regions, by o's region.

    A point votes for the region ``v`` sees where it projects when ``v``'s depth agrees
    (co-visibility, as ``projective_counts``). Where ``v`` has a region but no depth reading
    (thin or dark objects lose their depth), the front-most projected point of each
    ``cell`` x ``cell`` pixel block of that region votes instead: what ``v`` sees there is the
    nearest surface the other views saw along the same rays. Every ``step``-th point votes. Only
    the ``neighbours`` views whose cameras are nearest vote (all of them up to 17 views), so the
    pass grows linearly, not quadratically, with long captures. Rows and columns are dense
    indices (``c.ids`` order, 0 = no region); the counts depend on geometry only, not on the table.
    """
    c = cues[v]
    if c.depth is None or c.pose is None:
        return []
    h, w = c.depth.shape
    flat_d, flat_l = c.depth.ravel(), c.labels.ravel()
    lab_idx = np.zeros(int(np.max(c.ids, initial=0)) + 1, dtype=np.int64)
    lab_idx[c.ids] = np.arange(1, len(c.ids) + 1)
    others = [o for o, co in enumerate(cues) if o != v and co.points is not None and len(co.points)
              and co.pose is not None]
    if len(others) > neighbours:
        gap = [float(np.linalg.norm(cues[o].pose[:3, 3] - c.pose[:3, 3])) for o in others]
        others = sorted(o for _, o in sorted(zip(gap, others))[:neighbours])
    projections = [project(cues[o].half_points if step == 2 and cues[o].half_points is not None
                           else cues[o].points[::step], c.pose, c.intrinsics) for o in others]
    padded = np.pad(c.depth, search) if search > 0 else None
    shifts = image_shifts(projections, c.depth, tolerance, search, padded=padded)
    out, holes = [], []
    for k, (o, (u, vv, z), (du, dv)) in enumerate(zip(others, projections, shifts)):
        co = cues[o]
        if du or dv:
            u, vv = u + du, vv + dv
        # negative pixels read as huge unsigned ones: one comparison per axis
        inside = (z > 0) & (u.view(np.uint64) < w) & (vv.view(np.uint64) < h)
        dense = co.half_index if step == 2 and co.half_index is not None else _dense_lut(co)[co.point_labels[::step]]
        pix, z, dl = vv[inside] * w + u[inside], z[inside], dense[inside]
        lab, zb = flat_l[pix], flat_d[pix]
        ok = (lab > 0) & (dl > 0)
        seen = ok & (zb > 0) & (np.abs(zb - z) < tolerance + 0.01 * z)
        n_o = len(co.ids) + 1
        cells = lab_idx[lab[seen]] * n_o + dl[seen]
        out.append((o, np.bincount(cells, minlength=(len(c.ids) + 1) * n_o).reshape(-1, n_o)))
        hole = ok & (zb == 0)
        holes.append((pix[hole], z[hole], dl[hole], np.full(int(hole.sum()), k)))
    if holes and sum(len(x[0]) for x in holes):
        pix, z, dl, src = (np.concatenate(x) for x in zip(*holes))
        lab = flat_l[pix]
        block = (lab.astype(np.int64) * (h // cell + 1) + (pix // w) // cell) * (w // cell + 1) + (pix % w) // cell
        order = np.lexsort((z, block))  # by block, nearest first
        first = order[np.concatenate([[True], block[order][1:] != block[order][:-1]])]
        for k in np.unique(src[first]):
            sel = first[src[first] == k]
            np.add.at(out[k][1], (lab_idx[lab[sel]], dl[sel]), 1)
    return out


def _votes(counts: list[tuple[int, np.ndarray]], cues: list, luts: list[np.ndarray], n_rows: int,
           n_comp: int) -> np.ndarray:
    """(n_rows)x(n_comp) votes: ``covisible_counts`` with the other views' regions summed by their component."""
    out = np.zeros((n_rows, n_comp), dtype=np.int64)
    for o, m in counts:
        np.add.at(out.T, luts[o][cues[o].ids], m[:, 1:].T)
    return out


def covisible_votes(cues: list, luts: list[np.ndarray], n_comp: int, v: int, tolerance: float = 0.02,
                    search: int = 12, cell: int = 3, step: int = 2, neighbours: int = 16) -> np.ndarray:
    """(1+n_v)x(n_comp) votes of the other views' points for view ``v``'s regions, by their component."""
    counts = covisible_counts(cues, v, tolerance, search, cell, step, neighbours)
    return _votes(counts, cues, luts, len(cues[v].ids) + 1, n_comp)


def _merge_covisible(comps: _Components, cues: list, notes: list[str], min_points: int = 10,
                     min_share: float = 0.5, own_ratio: float = 0.5, tolerance: float = 0.02,
                     search: int = 12, counts: Callable[[int], list] | None = None) -> None:
    """Join a region of one view to another component that the other views' points place on it.

    Pairwise mapping of neighbouring views misses an object whose faces seen by two adjacent
    views differ, or a sliver too small there. Here every view is checked against all the
    others at once (``covisible_votes``): region j of view v joins component K when K is j's
    best other component (>= ``min_points`` votes, >= ``min_share`` of j's votes for other
    components, >= ``own_ratio`` of the votes j's own component gives it) and j takes
    >= ``min_share`` of K's votes in v (mutual), and the union is consistent with every view.
    ``counts``: view -> its ``covisible_counts``, when computed elsewhere.
    """
    size = None
    for v in range(len(cues)):
        if size != len(comps.members):  # a join changes the components; otherwise the lookups stay
            roots, luts = _component_luts(comps, cues)
            size = len(comps.members)
        cv = counts(v) if counts is not None else covisible_counts(cues, v, tolerance, search)
        votes = _votes(cv, cues, luts, len(cues[v].ids) + 1, len(roots))
        if votes.shape[0] < 2:
            continue
        own = luts[v][cues[v].ids]
        rows = np.arange(1, len(cues[v].ids) + 1)
        own_votes = votes[rows, own]
        other = votes[1:].copy()
        other[rows - 1, own] = 0
        best = np.argmax(other, axis=1)
        n = other[rows - 1, best]
        col = votes[1:, :].sum(axis=0)
        ok = (n >= min_points) & (n >= min_share * other.sum(axis=1)) & (n >= own_ratio * own_votes) \
            & (n >= min_share * col[best])
        for r in np.nonzero(ok)[0]:
            j, k = int(cues[v].ids[r]), roots[int(best[r])]
            if comps.union(k, (v, j)):
                notes.append(f"region {j} of view {v} joined {k}: {int(n[r])} co-visible points of other views")


def _merge_orphans(comps: _Components, cues: list, notes: list[str], orphan_gap: float,
                   clouds: _Clouds | None = None) -> None:
    """Join a region seen by one view only to the one component whose 3D points it lies on.

    A sliver of an object (mostly hidden in its view) often has too little co-visible evidence
    for pairwise mapping; registered, its points still lie on that object's surface as other
    views saw it. Joined when the median nearest-neighbour gap to the best component is under
    ``orphan_gap`` and under half the gap to the second best, and the two never share a view.
    Gaps are searched up to 4 ``orphan_gap``, region by region of the component: a median
    under 2 ``orphan_gap`` (all the test needs exactly) has both middle gaps under 4.
    """
    clouds = _Clouds([_grouped(c) for c in cues]) if clouds is None else clouds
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


def build_region_table(views: list[View], labels: list[np.ndarray], circular: bool = False,
                       evidence: str = DEFAULT_EVIDENCE, poses: list[np.ndarray | None] | None = None,
                       nonadjacent: bool = True, min_overlap: float = 0.5, max_gap: float = 0.08,
                       voxel_size: float = 0.02, min_matches: int = 4, min_points: int = 10,
                       min_share: float = 0.5, depth_tolerance: float = 0.02, split_share: float = 0.8,
                       search: int = 12, seed: int = 0, features: list | None = None, orphan_gap: float = 0.02,
                       covisible: bool = True, covisible_points: int = 10, workers: int = 2,
                       **params) -> RegionTable:
    """Build T_R over N views (thesis 4.3.2) from each view's local label image.

    ``poses`` (camera-to-world) override the views' own. Pairs of views are matched by
    ``map_two_views`` (min_matches, min_points, min_share, depth_tolerance, split_share, search and
    ``params`` are its thresholds). With poses, ``nonadjacent`` also joins columns of regions
    from views that are not neighbours: ``min_overlap`` is the shared-voxel fraction of the
    smaller region (a majority: 0.5); ``max_gap`` the 3D gap (10th percentile of
    nearest-neighbour distances) under which a region that reappears joins one that left
    (8 cm: opposite faces of a small prop); ``orphan_gap`` the median 3D gap under which a region
    seen by one view only joins the component it lies on (1 cm ~ Kinect noise; 0 = off);
    ``covisible`` checks every view against all the others (``_merge_covisible``), a region
    joining another component on ``covisible_points`` co-visible points (every second point
    of the other views: 10 ~ the pairwise ``min_points``; measured on 20 generated scenes).
    ``features``: per-view SIFT features to reuse. ``workers``: threads (the caller's included) for
    the work that needs no table (cues, pair matches, co-visible counts); the table does not depend on it.
    """
    params = dict(params, min_matches=min_matches, min_points=min_points, min_share=min_share,
                  depth_tolerance=depth_tolerance, split_share=split_share, search=search, seed=seed)
    if len(views) != len(labels):
        raise ConfigError(f"{len(views)} views but {len(labels)} label images")
    if poses is not None:
        views = [dataclasses.replace(v, pose=p) for v, p in zip(views, poses)]
    pool = ThreadPoolExecutor(workers - 1, thread_name_prefix="mapping") if workers > 1 and len(views) > 1 else None
    try:
        return _build(views, labels, circular, evidence, nonadjacent, min_overlap, max_gap, voxel_size,
                      features, orphan_gap, covisible, covisible_points, params, pool)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


class _Jobs:
    """Work that needs no table, run in order by a helper thread and by the caller while it waits for a result."""

    def __init__(self, pool: ThreadPoolExecutor | None) -> None:
        self.pool, self.jobs, self.futures, self.done = pool, [], [], {}

    def add(self, job: Callable[[], object]) -> int:
        """Queue ``job``; its number for ``result``."""
        self.jobs.append(job)
        self.futures.append(self.pool.submit(job) if self.pool is not None else None)
        return len(self.jobs) - 1

    def result(self, k: int) -> object:
        """Result of job ``k``; while it runs on the helper, the caller runs the next jobs not begun."""
        while k not in self.done:
            f = self.futures[k]
            if f is None or f.cancel():
                self.done[k] = self.jobs[k]()
            elif f.done():
                return f.result()
            else:
                later = next((j for j in range(k + 1, len(self.jobs)) if j not in self.done
                              and self.futures[j] is not None and self.futures[j].cancel()), None)
                if later is None:
                    return f.result()
                self.done[later] = self.jobs[later]()
        return self.done[k]


def _build(views: list[View], labels: list[np.ndarray], circular: bool, evidence: str, nonadjacent: bool,
           min_overlap: float, max_gap: float, voxel_size: float, features: list | None, orphan_gap: float,
           covisible: bool, covisible_points: int, params: dict, pool: ThreadPoolExecutor | None) -> RegionTable:
    """``build_region_table`` once its arguments are checked; the work that needs no table shared with ``pool``."""
    n = len(views)
    depth_tolerance, search, min_share = params["depth_tolerance"], params["search"], params["min_share"]
    jobs = _Jobs(pool)
    first = [jobs.add(lambda i=i: region_cues(views[i], labels[i], evidence, voxel_size,
                                              features=None if features is None else features[i]))
             for i in range(n)]
    cues = [jobs.result(k) for k in first]
    pairs = [(i - 1, i) for i in range(1, n)]
    if circular and n > 2:
        pairs.append((n - 1, 0))  # cross-check last -> first
    extra = nonadjacent and evidence != "sift" and n > 2
    # queued in the order they are needed: pair matches, co-visible counts per view, points per region
    matching = [jobs.add(lambda a=a, b=b: map_two_views(cues[a], None, cues[b], None, evidence=evidence,
                                                        voxel_size=voxel_size, **params)) for a, b in pairs]
    counting = [jobs.add(lambda v=v: covisible_counts(cues, v, depth_tolerance, search)) for v in range(n)] \
        if extra and covisible else []
    grouping = [jobs.add(lambda c=c: _grouped(c)) for c in cues] if extra else []
    nodes = [(i, int(loc)) for i, c in enumerate(cues) for loc in c.ids]
    comps = _Components(nodes, [c.neighbours for c in cues])
    notes: list[str] = []
    for (a, b), k in zip(pairs, matching):
        match = jobs.result(k)
        notes += [f"views {a}->{b}: {m}" for m in match.log]
        for i, j in match.pairs:
            if not comps.union((a, i), (b, j)):
                notes.append(f"views {a}->{b}: region {i} -> {j} inconsistent with the table; not joined")
    if extra:
        _merge_by_overlap(comps, cues, min_overlap, notes)
        if covisible:
            _merge_covisible(comps, cues, notes, covisible_points, min_share, tolerance=depth_tolerance, search=search,
                             counts=lambda v: jobs.result(counting[v]))
        clouds = _Clouds([jobs.result(k) for k in grouping])
        _merge_reappearing(comps, cues, notes, max_gap, clouds=clouds)
        if orphan_gap > 0:
            _merge_orphans(comps, cues, notes, orphan_gap, clouds=clouds)
    return _table_from(comps, nodes, n, notes)


def _table_from(comps: _Components, nodes: list[tuple[int, int]], n_views: int, notes: list[str]) -> RegionTable:
    """Columns in order of first appearance (view, local id); smallest local id of a split in the cell."""
    roots = sorted({comps.find(x) for x in nodes}, key=lambda r: min(comps.members[r]))
    table = np.zeros((n_views, len(roots)), dtype=np.int32)
    aliases: dict[tuple[int, int], int] = {}
    for g, r in enumerate(roots, start=1):
        for v, loc in sorted(comps.members[r]):
            if table[v, g - 1] == 0:
                table[v, g - 1] = loc
            else:
                aliases[(v, loc)] = g
    for note in notes:
        log.debug("region table: %s", note)
    return RegionTable(table=table, aliases=aliases, log=notes)
