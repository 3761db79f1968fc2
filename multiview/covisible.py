"""The co-visibility pass of T_R: every view's regions checked against all the other views' points at once."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from supportmap.multiview.components import RegionComponents
from supportmap.multiview.mapping import image_shifts, project


def _component_luts(comps: RegionComponents, cues: list) -> tuple[list, list[np.ndarray]]:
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
                     neighbours: int = 16, memo=None, keys: list | None = None) -> list[tuple[int, np.ndarray]]:
    """Per other view o: (1+n_v)x(1+n_o) votes of o's points for view ``v``'s regions, by o's region.

    A point votes for the region ``v`` sees where it projects when ``v``'s depth agrees
    (co-visibility, as ``projective_counts``). Where ``v`` has a region but no depth reading
    (thin or dark objects lose their depth), the front-most projected point of each
    ``cell`` x ``cell`` pixel block of that region votes instead: what ``v`` sees there is the
    nearest surface the other views saw along the same rays. Every ``step``-th point votes. Only
    the ``neighbours`` views whose cameras are nearest vote (all of them up to 17 views), so the
    pass grows linearly, not quadratically, with long captures. Rows and columns are dense
    indices (``c.ids`` order, 0 = no region); the counts depend on geometry only, not on the table.
    ``memo`` (a mapping with ``get``/``put``) and ``keys`` (per view, a digest of its cues' inputs) keep each
    pair's votes and hole candidates, so only the pairs with a new view are projected again.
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
    pair_keys = [None if memo is None or keys is None else (keys[v], keys[o], tolerance, search, step)
                 for o in others]
    done = {k: memo.get(pk) for k, pk in enumerate(pair_keys) if pk is not None}
    todo = [k for k in range(len(others)) if done.get(k) is None]
    projections = [project(cues[others[k]].half_points if step == 2 and cues[others[k]].half_points is not None
                           else cues[others[k]].points[::step], c.pose, c.intrinsics) for k in todo]
    padded = np.pad(c.depth, search) if search > 0 and todo else None
    shifts = image_shifts(projections, c.depth, tolerance, search, padded=padded) if todo else []
    for k, (u, vv, z), (du, dv) in zip(todo, projections, shifts):
        co = cues[others[k]]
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
        hole = ok & (zb == 0)
        done[k] = (np.bincount(cells, minlength=(len(c.ids) + 1) * n_o).reshape(-1, n_o), pix[hole], z[hole], dl[hole])
        if pair_keys[k] is not None:
            memo.put(pair_keys[k], done[k])
    out, holes = [], []
    for k, o in enumerate(others):
        m, hp, hz, hd = done[k]
        out.append((o, m.copy()))  # the hole votes below add to it: the memo keeps its own
        holes.append((hp, hz, hd, np.full(len(hp), k)))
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


def merge_covisible(comps: RegionComponents, cues: list, notes: list[str], min_points: int = 10,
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
