"""Splitting global regions that join different objects (a step after the region table T_R, thesis 4.3.2).

The region mapper joins touching local regions of one view into one global region when another
view shows them as one region (an object split in two by segmentation). With segmented regions the
same rule also joins different objects: a view whose segmentation merges the table with the floor
joins, through T_R, the table and the floor of every other view, and every object on the table
is then fused as resting on the floor. The views themselves tell such pairs apart: where a global
region holds several local regions of one view and the view classifies them into different
structure classes (floor / structure / furniture / prop), they are different objects. When views
say so often enough, the global region is split into one global region per structure class; each
local region goes to the part of its own class. Stacked objects (a box on a box) joined the same
way are told apart by the views that infer one resting on the other (``split_stacked_regions``).
Both steps only ever split: T_R columns that nothing splits keep their cells and aliases.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Mapping, Sequence

import numpy as np

from supportmap.datasets.errors import ConfigError
from supportmap.multiview.region_table import RegionTable, place_regions
from supportmap.registration.fusion import grid_world_points

log = logging.getLogger(__name__)


def region_members(table: RegionTable) -> dict[int, list[tuple[int, int]]]:
    """Every (view, local id) of each global region: the T_R cell and the aliases of split regions."""
    members: dict[int, list[tuple[int, int]]] = defaultdict(list)
    views, cols = np.nonzero(np.asarray(table.table))
    for v, c in zip(views.tolist(), cols.tolist()):
        members[c + 1].append((v, int(table.table[v, c])))
    for (v, local), gid in table.aliases.items():
        members[int(gid)].append((int(v), int(local)))
    return {g: sorted(set(m)) for g, m in members.items()}


def mixed_class_views(members: Sequence[tuple[int, int]], classes: Sequence[Mapping[int, str]]) -> int:
    """Number of views holding two or more local regions of one global region with different classes."""
    per_view: dict[int, set[str]] = defaultdict(set)
    for v, local in members:
        per_view[v].add(str(classes[v].get(local, "prop")))
    return sum(len(c) > 1 for c in per_view.values())


def split_mixed_regions(table: RegionTable, classes: Sequence[Mapping[int, str]],
                        min_views: int = 2) -> RegionTable:
    """T_R with every global region that ``min_views`` views show as regions of different structure
    classes split into one global region per class (the largest part keeps the id, the others are
    appended as new columns). ``classes``: per view, local id -> structure class.

    ``min_views`` 2: on 20 generated 10-view scenes with segmented regions, the table joined to the
    floor shows as separate regions in nearly every view, while a prop misclassified in one view
    must not be torn off its own global region.
    """
    if min_views < 1:
        raise ConfigError(f"min_views of a region split must be >= 1, got {min_views}")
    if len(classes) != table.n_views:
        raise ConfigError(f"{table.n_views} views in the region table but classes for {len(classes)}")
    members = region_members(table)
    owner: dict[tuple[int, int], int] = {}   # (view, local) -> new global id, for the split regions only
    notes: list[str] = []
    n_cols = table.n_global
    for gid in sorted(members):
        ms = members[gid]
        if mixed_class_views(ms, classes) < min_views:
            continue
        parts: dict[str, list[tuple[int, int]]] = defaultdict(list)
        for v, local in ms:
            parts[str(classes[v].get(local, "prop"))].append((v, local))
        # the part seen in most views keeps the id (ties by class name: deterministic)
        order = sorted(parts, key=lambda c: (-len({v for v, _ in parts[c]}), -len(parts[c]), c))
        for k, cls in enumerate(order):
            new = gid if k == 0 else (n_cols := n_cols + 1)
            owner.update({m: new for m in parts[cls]})
            if k:
                notes.append(f"global region {gid} split: its {cls} regions ({len(parts[cls])}) became region {new}")
    if not owner:
        return table
    return _reassign(table, owner, n_cols, notes)


def _reassign(table: RegionTable, owner: Mapping[tuple[int, int], int], n_cols: int,
              notes: list[str]) -> RegionTable:
    """T_R with the (view, local) regions in ``owner`` moved to their new global ids; the smallest local
    id of a global region in a view fills its cell, the others become aliases; other regions unchanged."""
    grid = np.zeros((table.n_views, n_cols), dtype=np.int32)
    grid[:, :table.n_global] = table.table
    moved = {g for g in owner.values()} | {table.global_of(v, loc) for v, loc in owner}
    grid[:, [g - 1 for g in moved if g <= table.n_global]] = 0
    aliases = {k: g for k, g in table.aliases.items() if k not in owner and g not in moved}
    place_regions(grid, aliases, sorted(owner.items()))
    for note in notes:
        log.debug("%s", note)
    return RegionTable(table=grid, aliases=aliases, log=list(table.log) + notes)


def region_centroids(views: Sequence, labels: Sequence[np.ndarray], stride: int = 4) -> list[dict[int, np.ndarray]]:
    """Per view, the world-frame centroid of each local region's depth readings (every ``stride``-th pixel).

    ``stride`` 4: 0.035 CPU s for 10 views of 640x480 (2: 0.14 s); the splits only compare centroids.
    """
    out = []
    for view, lab in zip(views, labels):
        lab = np.asarray(lab)[::stride, ::stride].astype(np.int64)
        ok = (lab > 0) & (view.depth[::stride, ::stride] > 0)
        pose = None if view.pose is None else np.asarray(view.pose, dtype=np.float64)
        world = grid_world_points(view, pose, ok, stride)
        ids = lab[ok]
        n = np.bincount(ids)
        sums = np.stack([np.bincount(ids, weights=world[:, d], minlength=n.size) for d in range(3)], axis=1)
        out.append({int(i): sums[i] / n[i] for i in np.nonzero(n)[0]})
    return out


def split_stacked_regions(table: RegionTable, relations: Sequence[Sequence], centroids: Sequence[Mapping],
                          min_views: int = 2, rounds: int = 3) -> RegionTable:
    """T_R with every global region split whose local regions, in ``min_views`` views, support one another.

    A view whose segmentation merges a box with the box on it joins, through T_R, the two boxes of
    every other view; the views that show them apart infer one on the other (``relations``: per view,
    SupportRelations in local ids). Those views give the parts (supporter / supported); the regions of
    the other views go to the part whose centroid (``centroids``: per view, local id -> world point) is
    nearest. Repeated ``rounds`` times, so a stack of three comes apart too.
    """
    if min_views < 1:
        raise ConfigError(f"min_views of a region split must be >= 1, got {min_views}")
    for _ in range(rounds):
        members = region_members(table)
        owner: dict[tuple[int, int], int] = {}
        notes: list[str] = []
        n_cols = table.n_global
        luts = [table.lookup(v) for v in range(table.n_views)]
        role: dict[int, dict[tuple[int, int], int]] = defaultdict(dict)   # gid -> member -> +1 supported / -1 supporter
        views_with: dict[int, set[int]] = defaultdict(set)
        for v, rels in enumerate(relations):
            lut = luts[v]
            for r in rels:
                a, b = int(r.supported), int(r.supporter)
                if 0 < a < len(lut) and 0 < b < len(lut) and lut[a] == lut[b] and lut[a] > 0:
                    g = int(lut[a])
                    views_with[g].add(v)
                    role[g][(v, a)] = role[g].get((v, a), 0) + 1
                    role[g][(v, b)] = role[g].get((v, b), 0) - 1
        for gid in sorted(views_with):
            if len(views_with[gid]) < min_views:
                continue
            upper = [m for m, s in role[gid].items() if s > 0]
            lower = [m for m, s in role[gid].items() if s <= 0]
            cu = [centroids[v][loc] for v, loc in upper if loc in centroids[v]]
            cl = [centroids[v][loc] for v, loc in lower if loc in centroids[v]]
            if not cu or not cl:
                continue
            cu, cl = np.mean(cu, axis=0), np.mean(cl, axis=0)
            parts: dict[str, list[tuple[int, int]]] = {"upper": list(upper), "lower": list(lower)}
            for m in members[gid]:
                if m in role[gid]:
                    continue
                c = centroids[m[0]].get(m[1])
                near_upper = c is not None and np.linalg.norm(c - cu) < np.linalg.norm(c - cl)
                parts["upper" if near_upper else "lower"].append(m)
            keep = max(parts, key=lambda p: (len({v for v, _ in parts[p]}), p == "lower"))
            n_cols += 1
            for p, ms in parts.items():
                owner.update({m: gid if p == keep else n_cols for m in ms})
            notes.append(f"global region {gid} split: its regions resting on one another in "
                         f"{len(views_with[gid])} views became regions {gid} and {n_cols}")
        if not owner:
            return table
        table = _reassign(table, owner, n_cols, notes)
    return table
