"""Support order (thesis 3.2, 4.5): tree of support rooted at the target, reverse level-order traversal.

The objects a target supports, directly or through others, must be taken away
before it can be lifted. A tree of support is built with the target at its root
(children = the objects a node supports); an object reached at several depths
keeps only its deepest parent edges (case 2, Fig. 3.4(b)); contained objects
leave with their container and are skipped (case 3, Fig. 3.5), as is anything
resting only on objects that leave with a container. Reverse level-order
traversal of the tree gives the removal order (Fig. 3.6).

Predicted graphs may hold cycles; they are broken before the tree is built,
weakest relation first (lowest weight, then side < below < containment, then
ids), and every broken relation is reported.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import networkx as nx

from supportmap.datasets.types import SupportRelation, SupportType

log = logging.getLogger(__name__)

# Cycle breaking drops the weakest relation first. Side support is the least
# certain kind (thesis 4.4.2 links it with instability), containment the most
# physically constraining, so it is kept longest.
CYCLE_STRENGTH = {SupportType.SIDE: 0, SupportType.BELOW: 1, SupportType.CONTAINMENT: 2}
# When one pair carries several types, the thesis' tie rule (4.4.2) prefers
# side > below > containment: removing an extra contained object is harmless.
TYPE_PREFERENCE = {SupportType.SIDE: 2, SupportType.BELOW: 1, SupportType.CONTAINMENT: 0}


@dataclass
class SupportOrder:
    """The removal order for one target: ``levels`` deepest first, ``order`` flattened."""

    target: int
    levels: list[list[int]] = field(default_factory=list)
    order: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    broken_cycles: list[SupportRelation] = field(default_factory=list)
    tree: list[SupportRelation] = field(default_factory=list)

    def as_dict(self) -> dict:
        """JSON-ready form (ids only, types as their FORMAT.md names)."""
        return {
            "target": int(self.target),
            "order": [int(i) for i in self.order],
            "levels": [[int(i) for i in lvl] for lvl in self.levels],
            "skipped": [int(i) for i in self.skipped],
            "broken_cycles": [r.as_triplet() for r in self.broken_cycles],
        }


def _weight(rel: SupportRelation, weights: Mapping | None) -> float:
    """Weight (e.g. frequency f_o) of a relation, looked up by relation then by (supported, supporter)."""
    if not weights:
        return 1.0
    if rel in weights:
        return float(weights[rel])
    return float(weights.get((rel.supported, rel.supporter), 1.0))


def strength_key(rel: SupportRelation, weights: Mapping | None = None) -> tuple:
    """Sort key, weakest first: weight, then side < below < containment, then ids."""
    return (_weight(rel, weights), CYCLE_STRENGTH[rel.type], rel.supported, rel.supporter)


def one_type_per_pair(relations: Iterable[SupportRelation],
                      weights: Mapping | None = None) -> dict[tuple[int, int], SupportRelation]:
    """Collapse relations to one per (supporter, supported): highest weight, ties side > below > containment."""
    best: dict[tuple[int, int], SupportRelation] = {}
    for rel in sorted(set(relations)):
        key = (rel.supporter, rel.supported)
        old = best.get(key)
        if old is None or ((_weight(rel, weights), TYPE_PREFERENCE[rel.type])
                           > (_weight(old, weights), TYPE_PREFERENCE[old.type])):
            best[key] = rel
    return best


def break_cycles(relations: Iterable[SupportRelation],
                 weights: Mapping | None = None) -> tuple[list[SupportRelation], list[SupportRelation]]:
    """Make a support graph acyclic: drop self-loops, then the weakest relation on any cycle, repeatedly.

    Returns (kept, broken), both sorted. Independent of the input order.
    """
    pairs = one_type_per_pair(relations, weights)
    broken = sorted(r for r in pairs.values() if r.supported == r.supporter)
    g = nx.DiGraph()
    for (s, r), rel in sorted(pairs.items()):
        if s != r:
            g.add_edge(s, r, rel=rel)
    while True:
        on_cycle = []
        for comp in nx.strongly_connected_components(g):
            if len(comp) > 1:
                on_cycle.extend(d["rel"] for u, v, d in g.subgraph(comp).edges(data=True))
        if not on_cycle:
            break
        weakest = min(on_cycle, key=lambda rel: strength_key(rel, weights))
        g.remove_edge(weakest.supporter, weakest.supported)
        broken.append(weakest)
    if broken:
        log.debug("broke %d support cycle relation(s): %s", len(broken), [r.as_triplet() for r in broken])
    kept = sorted(d["rel"] for _, _, d in g.edges(data=True))
    return kept, sorted(broken)


def _graph(relations: Iterable[SupportRelation], target: int, removable: set[int] | None,
           weights: Mapping | None) -> tuple[nx.DiGraph, list[SupportRelation]]:
    """Acyclic supporter->supported graph restricted to removable objects (and the target)."""
    kept, broken = break_cycles(relations, weights)
    g = nx.DiGraph()
    for rel in kept:
        # Support by a region that may not be removed (table, floor) is never a
        # reason to remove anything, and such a region is never removed itself.
        if removable is not None and not ({rel.supporter, rel.supported} <= (set(removable) | {target})):
            continue
        g.add_edge(rel.supporter, rel.supported, type=rel.type)
    return g, broken


def _carriers(sub: nx.DiGraph, target: int, topo: list[int]) -> dict[int, int | None]:
    """For each node below the target: the node it leaves with (container), or None when it must be removed."""
    carrier: dict[int, int | None] = {target: target}
    for y in topo:
        if y == target:
            continue
        via = set()
        for p in sub.predecessors(y):
            if p == target or carrier[p] is None:  # p is lifted or removed by itself
                via.add(p if sub.edges[p, y]["type"] == SupportType.CONTAINMENT else None)
            else:  # p leaves with its container, and so does what rests on it
                via.add(carrier[p])
        carrier[y] = via.pop() if len(via) == 1 and None not in via else None
    return carrier


def support_order(relations: Iterable[SupportRelation], target: int, removable: set[int] | None = None,
                  weights: Mapping | None = None) -> SupportOrder:
    """Support order for ``target`` by reverse level-order traversal of its tree of support (thesis 3.2.2)."""
    g, broken = _graph(relations, target, removable, weights)
    if target not in g:
        return SupportOrder(target=target, broken_cycles=broken)
    below = nx.descendants(g, target)
    sub = g.subgraph(below | {target})
    topo = list(nx.lexicographical_topological_sort(sub))
    # Depth = longest path from the target: an object supported at several
    # depths keeps only its deepest parents (case 2, Fig. 3.4(b)).
    depth = {target: 0}
    for y in topo[1:]:  # the target is the only source of ``sub``, so it comes first
        depth[y] = max(depth[p] + 1 for p in sub.predecessors(y))
    carrier = _carriers(sub, target, topo)
    # Level order as a breadth-first traversal would visit it: by first deepest parent, then id.
    by_depth: dict[int, list[int]] = {}
    for y in below:
        by_depth.setdefault(depth[y], []).append(y)
    position = {target: 0}
    forward: list[list[int]] = []
    for d in sorted(by_depth):
        nodes = sorted(by_depth[d], key=lambda y: (min(position[p] for p in sub.predecessors(y)
                                                      if depth[p] == d - 1), y))
        position.update({y: i for i, y in enumerate(nodes)})
        forward.append(nodes)
    levels = [[y for y in reversed(lvl) if carrier[y] is None] for lvl in reversed(forward)]
    levels = [lvl for lvl in levels if lvl]
    tree = sorted(SupportRelation(v, u, sub.edges[u, v]["type"]) for u, v in sub.edges if depth[u] == depth[v] - 1)
    return SupportOrder(
        target=target,
        levels=levels,
        order=[y for lvl in levels for y in lvl],
        skipped=sorted(y for y in below if carrier[y] is not None),
        broken_cycles=broken,
        tree=tree,
    )


def is_valid_order(order: Iterable[int], relations: Iterable[SupportRelation], target: int,
                   removable: set[int] | None = None, weights: Mapping | None = None) -> bool:
    """True when removing ``order`` one by one never takes away support from an object left behind,
    and the target can then be lifted (everything resting on it is gone; contained objects may stay).

    Objects inside a removed container leave with it (and so does what rests only on them);
    cycles are broken as in ``support_order``.
    """
    order = list(order)
    if target in order or len(set(order)) != len(order):
        return False
    g, _ = _graph(relations, target, removable, weights)
    g.add_node(target)
    below = nx.descendants(g, target)
    sub = g.subgraph(below | {target})
    topo = list(nx.lexicographical_topological_sort(sub))
    gone: set[int] = set()
    for x in order + [target]:
        if x in gone:
            return False  # already removed, or carried away inside a container
        if x not in sub:
            # Not below the target: fine only if nothing still rests on it.
            kids = [y for y in g.successors(x)] if x in g else []
            if any(y not in gone and g.edges[x, y]["type"] != SupportType.CONTAINMENT for y in kids):
                return False
            gone |= {x} | {y for y in kids if g.edges[x, y]["type"] == SupportType.CONTAINMENT}
            continue
        leaving = {x}
        for y in topo:
            if y in gone or y in leaving or y == target:
                continue
            sups = [p for p in sub.predecessors(y) if p not in gone]
            if not any(p in leaving for p in sups):
                continue
            carried = all(p in leaving and (p != x or sub.edges[p, y]["type"] == SupportType.CONTAINMENT)
                          for p in sups)
            if not carried:
                return False  # y would lose a supporter while staying behind
            leaving.add(y)
        gone |= leaving
    return True
