"""Region-mapping table T_R over N views (thesis 4.3.2): rows = views, columns = global regions.

T_R is initialised from the first view; each view is mapped to the previous one
and new regions open new columns; a circular capture is cross-checked last ->
first and duplicated columns are merged. With registered views, columns that
never share a view but occupy the same space are merged too, so an object that
reappears after being hidden keeps one global id.

region_table.csv (FORMAT.md): a header row ``view,1,2,...,n`` naming the global
region ids, then one row per view ``i,c_1,...,c_n`` where c_g is the region's
local id in view i, 0 if the view does not show it.

The table's data class and its building live here; the union-find is in
``components``, the passes over non-adjacent views in ``covisible`` and ``reappear``, the
threads that run the table-free work in ``executor``. ``region_table`` is T_R as the pipeline
fuses it: built, then the global regions that join different objects split (``unmerge``).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import logging
import threading
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from supportmap.datasets.errors import ConfigError, DataFormatError
from supportmap.datasets.types import View
from supportmap.multiview.components import RegionComponents
from supportmap.multiview.covisible import covisible_counts, merge_covisible
from supportmap.multiview.executor import Tasks
from supportmap.multiview.mapping import DEFAULT_EVIDENCE, RegionMatch, map_two_views, region_cues
from supportmap.multiview.reappear import (
    RegionClouds,
    merge_by_overlap,
    merge_orphans,
    merge_reappearing,
    points_and_boxes,
)

log = logging.getLogger(__name__)


class MappingMemo:
    """What T_R computes per view and per pair of views, kept between builds (``supportmap watch``, ``run --resume``).

    Entries are keyed by ``view_digest`` of the views involved (labels, depth, pose, camera) and the settings
    that shape them, so a build over a grown sequence recomputes only the new view's cues, the pairs with it
    and the co-visible votes it casts or receives; the table is the same as without the memo. A key's first
    element is its kind ("cues", "grouped": a view's points by region, "match", "covisible"); each kind keeps
    its ``sizes`` most recently used entries (the cues hold a view's depth and points: few of them). Safe to
    share between the build's threads.
    """

    SIZES = {"cues": 32, "grouped": 32, "match": 4096, "covisible": 8192}

    def __init__(self, sizes: dict[str, int] | None = None) -> None:
        self.sizes = dict(self.SIZES, **(sizes or {}))
        self._items: dict[str, OrderedDict] = {kind: OrderedDict() for kind in self.sizes}
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0
        self.last_keys: list[str] = []  # the view digests of the latest build that used the memo

    def get(self, key):
        """The value stored under ``key`` (marked as recently used), or None."""
        with self._lock:
            items = self._items[key[0]]
            value = items.get(key)
            if value is None:
                self.misses += 1
                return None
            items.move_to_end(key)
            self.hits += 1
            return value

    def put(self, key, value) -> None:
        """Store ``value`` under ``key``, dropping its kind's least recently used entries beyond its size."""
        with self._lock:
            items = self._items[key[0]]
            items[key] = value
            items.move_to_end(key)
            while len(items) > self.sizes[key[0]]:
                items.popitem(last=False)

    def items(self, kind: str) -> list:
        """(key, value) of the entries of one kind, least recently used first."""
        with self._lock:
            return list(self._items[kind].items())

    def clear(self) -> None:
        """Forget every entry (a new process starts with none)."""
        with self._lock:
            for items in self._items.values():
                items.clear()
            self.hits = self.misses = 0


MEMO = MappingMemo()  # the process's memo, as the pipeline passes it


def view_digest(view: View, labels: np.ndarray) -> str:
    """sha256 over what a view's region cues are made of: its labels, depth, pose and camera."""
    h = hashlib.sha256()
    for arr in (labels, view.depth, view.pose):
        if arr is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(arr)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(repr(view.intrinsics).encode())
    return h.hexdigest()[:32]


def memo_entry(memo: MappingMemo, keys: list[str]) -> tuple[dict[str, np.ndarray], dict]:
    """The pair matches and co-visible votes among the views ``keys`` as a cache entry (arrays, info), so a later
    process (``run --resume``) starts from them (``memo_load``); the cues are left out (a view's depth and points:
    recomputed for less than reading them back)."""
    wanted = set(keys)
    matches = [[list(k[1:]), [list(p) for p in m.pairs], m.omitted, m.new,
                [[i, j, float(v)] for (i, j), v in m.scores.items()], m.log]
               for k, m in memo.items("match") if k[1] in wanted and k[2] in wanted]
    votes = [(k, v) for k, v in memo.items("covisible") if k[1] in wanted and k[2] in wanted]
    flat = [v[0].ravel() for _, v in votes]
    arrays = {"counts": np.concatenate(flat).astype(np.int64) if flat else np.zeros(0, np.int64),
              "shapes": np.array([v[0].shape for _, v in votes], dtype=np.int64).reshape(-1, 2),
              "hole_len": np.array([len(v[1]) for _, v in votes], dtype=np.int64),
              "hole_pix": np.concatenate([v[1] for _, v in votes]).astype(np.int64) if votes else np.zeros(0, np.int64),
              "hole_z": np.concatenate([v[2] for _, v in votes]).astype(np.float64) if votes else np.zeros(0),
              "hole_dense": (np.concatenate([v[3] for _, v in votes]).astype(np.int64) if votes
                             else np.zeros(0, np.int64))}
    return arrays, {"match": matches, "covisible": [list(k[1:]) for k, _ in votes]}


def memo_load(memo: MappingMemo, arrays: dict[str, np.ndarray], info: dict) -> int:
    """Put a ``memo_entry``'s matches and votes into ``memo``; how many entries were loaded."""
    for k, pairs, omitted, new, scores, notes in info["match"]:
        memo.put(("match", *k), RegionMatch(pairs=[tuple(p) for p in pairs], omitted=list(omitted), new=list(new),
                                            scores={(int(i), int(j)): float(v) for i, j, v in scores}, log=list(notes)))
    sizes = np.prod(arrays["shapes"], axis=1) if len(arrays["shapes"]) else np.zeros(0, np.int64)
    at = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    hat = np.concatenate([[0], np.cumsum(arrays["hole_len"])]).astype(np.int64)
    for n, k in enumerate(info["covisible"]):
        m = arrays["counts"][at[n]:at[n + 1]].reshape(tuple(arrays["shapes"][n]))
        sl = slice(hat[n], hat[n + 1])
        memo.put(("covisible", k[0], k[1], float(k[2]), int(k[3]), int(k[4]), k[5]),
                 (m, arrays["hole_pix"][sl], arrays["hole_z"][sl], arrays["hole_dense"][sl]))
    return len(info["match"]) + len(info["covisible"])


def _settings_digest(**settings) -> str:
    """A short digest of the settings that shape a memo entry."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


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


def build_region_table(views: list[View], labels: list[np.ndarray], circular: bool = False,
                       evidence: str = DEFAULT_EVIDENCE, poses: list[np.ndarray | None] | None = None,
                       nonadjacent: bool = True, min_overlap: float = 0.5, max_gap: float = 0.08,
                       voxel_size: float = 0.02, min_matches: int = 4, min_points: int = 10,
                       min_share: float = 0.5, depth_tolerance: float = 0.02, split_share: float = 0.8,
                       search: int = 12, seed: int = 0, features: list | None = None, orphan_gap: float = 0.02,
                       covisible: bool = True, covisible_points: int = 10, workers: int = 2,
                       memo: MappingMemo | None = None, **params) -> RegionTable:
    """Build T_R over N views (thesis 4.3.2) from each view's local label image.

    ``poses`` (camera-to-world) override the views' own. Pairs of views are matched by
    ``map_two_views`` (min_matches, min_points, min_share, depth_tolerance, split_share, search and
    ``params`` are its thresholds). With poses, ``nonadjacent`` also joins columns of regions
    from views that are not neighbours: ``min_overlap`` is the shared-voxel fraction of the
    smaller region (a majority: 0.5); ``max_gap`` the 3D gap (10th percentile of
    nearest-neighbour distances) under which a region that reappears joins one that left
    (8 cm: opposite faces of a small prop); ``orphan_gap`` the median 3D gap under which a region
    seen by one view only joins the component it lies on (1 cm ~ Kinect noise; 0 = off);
    ``covisible`` checks every view against all the others (``merge_covisible``), a region
    joining another component on ``covisible_points`` co-visible points (every second point
    of the other views: 10 ~ the pairwise ``min_points``; measured on 20 generated scenes).
    ``features``: per-view SIFT features to reuse. ``workers``: threads (the caller's included) for
    the work that needs no table (cues, pair matches, co-visible counts; ``executor.Tasks``); the table
    does not depend on it. ``memo``: the per-view cues, pair matches and co-visible votes of earlier builds
    (``MappingMemo``; None: computed afresh); the table does not depend on it either.
    """
    params = dict(params, min_matches=min_matches, min_points=min_points, min_share=min_share,
                  depth_tolerance=depth_tolerance, split_share=split_share, search=search, seed=seed)
    if len(views) != len(labels):
        raise ConfigError(f"{len(views)} views but {len(labels)} label images")
    if poses is not None:
        views = [dataclasses.replace(v, pose=p) for v, p in zip(views, poses)]
    helpers = workers - 1 if workers > 1 and len(views) > 1 else 0
    with Tasks(helpers, name="mapping") as tasks:
        # with given features the cues depend on more than the digest covers: no memo
        keys = None if memo is None or features is not None else \
            [t.result() for t in tasks.map(lambda i: view_digest(views[i], labels[i]), range(len(views)))]
        if keys is not None:
            memo.last_keys = keys
        return _build(views, labels, circular, evidence, nonadjacent, min_overlap, max_gap, voxel_size,
                      features, orphan_gap, covisible, covisible_points, params, tasks,
                      None if keys is None else memo, keys)


def _build(views: list[View], labels: list[np.ndarray], circular: bool, evidence: str, nonadjacent: bool,
           min_overlap: float, max_gap: float, voxel_size: float, features: list | None, orphan_gap: float,
           covisible: bool, covisible_points: int, params: dict, tasks: Tasks,
           memo: MappingMemo | None = None, keys: list[str] | None = None) -> RegionTable:
    """``build_region_table`` once its arguments are checked; the work that needs no table queued on ``tasks``
    (``memo`` and ``keys``, the views' digests, given together: what earlier builds computed is reused)."""
    n = len(views)
    depth_tolerance, search, min_share = params["depth_tolerance"], params["search"], params["min_share"]
    cue_set = _settings_digest(evidence=evidence, voxel_size=voxel_size)
    match_set = _settings_digest(evidence=evidence, voxel_size=voxel_size, **params)

    def cues_of(i: int):
        key = None if memo is None else ("cues", keys[i], cue_set)
        got = None if key is None else memo.get(key)
        if got is None:
            got = region_cues(views[i], labels[i], evidence, voxel_size,
                              features=None if features is None else features[i])
            if key is not None:
                memo.put(key, got)
        return got

    def match_of(a: int, b: int) -> RegionMatch:
        key = None if memo is None else ("match", keys[a], keys[b], match_set)
        got = None if key is None else memo.get(key)
        if got is None:
            got = map_two_views(cues[a], None, cues[b], None, evidence=evidence, voxel_size=voxel_size, **params)
            if key is not None:
                memo.put(key, got)
        return dataclasses.replace(got, pairs=list(got.pairs), log=list(got.log))

    def grouped_of(i: int):
        key = None if memo is None else ("grouped", keys[i], cue_set)
        got = None if key is None else memo.get(key)
        if got is None:
            got = points_and_boxes(cues[i])
            if key is not None:
                memo.put(key, got)
        return got

    # 1. each view's region cues: labels, depth points, voxels, neighbouring regions (and SIFT features)
    cues = [t.result() for t in tasks.map(cues_of, range(n))]
    # 2. the pairs mapped (thesis 4.3.1): each view to the previous one; a circular capture also last -> first
    pairs = [(i - 1, i) for i in range(1, n)] + ([(n - 1, 0)] if circular and n > 2 else [])
    nonadjacent = nonadjacent and evidence != "sift" and n > 2
    # the work that needs no table, queued in the order it is needed: pair matches, co-visible counts, region points
    matches = tasks.map(lambda ab: match_of(*ab), pairs)
    pair_memo = None if memo is None else _CovisibleMemo(memo, cue_set)
    counts = tasks.map(lambda v: covisible_counts(cues, v, depth_tolerance, search, memo=pair_memo, keys=keys),
                       range(n)) if nonadjacent and covisible else []
    grouped = tasks.map(grouped_of, range(n)) if nonadjacent else []
    # 3. T_R from the first view on: matched regions share a column, the others open new ones
    nodes = [(i, int(loc)) for i, c in enumerate(cues) for loc in c.ids]
    comps = RegionComponents(nodes, [c.neighbours for c in cues])
    notes: list[str] = []
    for (a, b), match in zip(pairs, matches):
        notes += _join_matched(comps, a, b, match.result())
    # 4. registered views: columns of non-adjacent views joined by where their regions lie in space
    if nonadjacent:
        merge_by_overlap(comps, cues, min_overlap, notes)
        if covisible:
            merge_covisible(comps, cues, notes, covisible_points, min_share, tolerance=depth_tolerance, search=search,
                            counts=lambda v: counts[v].result())
        clouds = RegionClouds([t.result() for t in grouped])
        merge_reappearing(comps, cues, notes, max_gap, clouds=clouds)
        if orphan_gap > 0:
            merge_orphans(comps, cues, notes, orphan_gap, clouds=clouds)
    # 5. one column per component
    return _table_from(comps, nodes, n, notes)


class _CovisibleMemo:
    """``covisible_counts``'s view of a ``MappingMemo``: its pair keys, tagged with their kind and the cue settings."""

    def __init__(self, memo: MappingMemo, cue_set: str) -> None:
        self.memo, self.cue_set = memo, cue_set

    def get(self, key):
        return self.memo.get(("covisible", *key, self.cue_set))

    def put(self, key, value) -> None:
        self.memo.put(("covisible", *key, self.cue_set), value)


def _join_matched(comps: RegionComponents, a: int, b: int, match: RegionMatch) -> list[str]:
    """Join the regions ``map_two_views`` matched between views ``a`` and ``b``; the notes of the mapping."""
    notes = [f"views {a}->{b}: {m}" for m in match.log]
    for i, j in match.pairs:
        if not comps.union((a, i), (b, j)):
            notes.append(f"views {a}->{b}: region {i} -> {j} inconsistent with the table; not joined")
    return notes


def region_table(views: list[View], labels: list[np.ndarray], classes: Sequence[Mapping[int, str]],
                 relations: Sequence[Sequence], split_mixed_min_views: int = 2, split_stacked_min_views: int = 2,
                 **mapping) -> RegionTable:
    """T_R as the pipeline fuses it: ``build_region_table`` (``mapping``: its keyword arguments), then the
    global regions that join different objects split, by structure class then stacks (thesis 4.3.2).

    ``classes``: per view, local id -> structure class (``split_mixed_regions``, skipped when
    ``split_mixed_min_views`` is 0); ``relations``: per view, support relations in local ids
    (``split_stacked_regions`` on the regions' world centroids, skipped when ``split_stacked_min_views``
    is 0). The defaults are config's ``fusion.split_mixed_min_views`` and ``fusion.split_stacked_min_views``.
    """
    from supportmap.multiview import unmerge  # unmerge builds on RegionTable: imported when called

    table = build_region_table(views, labels, **mapping)
    if split_mixed_min_views:
        table = unmerge.split_mixed_regions(table, classes, min_views=split_mixed_min_views)
    if split_stacked_min_views:
        poses = mapping.get("poses")
        posed = views if poses is None else [dataclasses.replace(v, pose=p) for v, p in zip(views, poses)]
        table = unmerge.split_stacked_regions(table, relations, unmerge.region_centroids(posed, labels),
                                              min_views=split_stacked_min_views)
    return table


def place_regions(grid: np.ndarray, aliases: dict[tuple[int, int], int],
                  cells: Iterable[tuple[tuple[int, int], int]]) -> None:
    """Enter each ((view, local id), global id) of ``cells`` into T_R's ``grid`` in place: the first local
    region of a global region in a view fills its cell, later ones (give them in local-id order) become aliases."""
    for (v, loc), g in cells:
        if grid[v, g - 1] == 0:
            grid[v, g - 1] = loc
        else:
            aliases[(v, loc)] = g


def _table_from(comps: RegionComponents, nodes: list[tuple[int, int]], n_views: int, notes: list[str]) -> RegionTable:
    """Columns in order of first appearance (view, local id); smallest local id of a split in the cell."""
    roots = sorted({comps.find(x) for x in nodes}, key=lambda r: min(comps.members[r]))
    table = np.zeros((n_views, len(roots)), dtype=np.int32)
    aliases: dict[tuple[int, int], int] = {}
    place_regions(table, aliases, ((m, g) for g, r in enumerate(roots, start=1) for m in sorted(comps.members[r])))
    for note in notes:
        log.debug("region table: %s", note)
    return RegionTable(table=table, aliases=aliases, log=notes)
