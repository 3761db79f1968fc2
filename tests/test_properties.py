"""Property tests: fusion and support order on random, messy per-view relation sets.

Cycles, self-loops, unknown ids and contradicting types: fusion never crashes,
its graph is acyclic, every order on it is valid, contained objects are skipped,
and nothing depends on the order in which views or relations arrive.
"""

from __future__ import annotations

import networkx as nx
from hypothesis import given, settings
from hypothesis import strategies as st

from supportmap.datasets.types import SupportRelation, SupportType
from supportmap.inference.order import break_cycles, is_valid_order, support_order
from supportmap.multiview.fusion import fuse_support

KNOWN = set(range(1, 8))
ids = st.one_of(st.integers(1, 7), st.integers(1, 7), st.integers(1, 7), st.sampled_from([0, 42]))
relation = st.builds(SupportRelation, ids, ids, st.sampled_from(list(SupportType)))
per_view = st.lists(st.lists(relation, max_size=12), min_size=1, max_size=6)
SETTINGS = settings(max_examples=100, derandomize=True, deadline=None)


def graph(rels) -> nx.DiGraph:
    g = nx.DiGraph()
    g.add_edges_from((r.supporter, r.supported) for r in rels)
    return g


@SETTINGS
@given(per_view, st.floats(0.0, 0.9))
def test_fusion_output_acyclic_known_and_logged(views, margin):
    fused = fuse_support(views, margin=margin, known_ids=KNOWN)
    rels = fused.support
    assert nx.is_directed_acyclic_graph(graph(rels))
    assert all(r.supported != r.supporter and {r.supported, r.supporter} <= KNOWN for r in rels)
    assert len({(r.supported, r.supporter) for r in rels}) == len(rels)  # one type per pair
    n_views = len(views)
    assert all(1 <= r.frequency <= n_views for r in fused.relations)
    kept = {tuple(r.as_triplet()) for r in rels}
    for entry in fused.log:  # nothing logged as dropped is still in the graph
        assert not any(tuple(d) in kept for d in entry["dropped"])


@SETTINGS
@given(per_view, st.randoms(use_true_random=False))
def test_fusion_independent_of_arrival_order(views, rnd):
    a = fuse_support(views, known_ids=KNOWN)
    shuffled = [list(v) for v in views]
    for v in shuffled:
        rnd.shuffle(v)
    rnd.shuffle(shuffled)
    b = fuse_support(shuffled, known_ids=KNOWN)
    assert a.relations == b.relations
    assert a.log == b.log


@SETTINGS
@given(per_view)
def test_every_order_on_the_fused_graph_is_valid(views):
    fused = fuse_support(views, known_ids=KNOWN)
    rels = fused.support
    for target in sorted(KNOWN):
        res = support_order(rels, target, weights=fused.weights)
        assert res.broken_cycles == []  # fusion already left no loop
        assert is_valid_order(res.order, rels, target)
        assert target not in res.order and not set(res.order) & set(res.skipped)
        assert len(set(res.order)) == len(res.order)
        # contained objects with no other support below the target are skipped
        for r in rels:
            if r.supporter == target and r.type == SupportType.CONTAINMENT and \
                    all(q.supporter == target for q in rels if q.supported == r.supported):
                assert r.supported in res.skipped
        # and taking a supporter away before what rests on it is caught
        pos = {x: i for i, x in enumerate(res.order)}
        for r in res.tree:
            if r.type != SupportType.CONTAINMENT and r.supporter in pos and r.supported in pos:
                bad = [x for x in res.order if x != r.supporter]
                bad.insert(bad.index(r.supported), r.supporter)
                assert not is_valid_order(bad, rels, target)


@SETTINGS
@given(st.lists(relation, max_size=20), st.integers(1, 7))
def test_order_on_raw_cyclic_graphs_is_valid_and_deterministic(rels, target):
    res = support_order(rels, target)
    assert is_valid_order(res.order, rels, target)
    kept, broken = break_cycles(rels)
    assert nx.is_directed_acyclic_graph(graph(kept)) and broken == res.broken_cycles
    assert all(r.supported != r.supporter for r in kept)
    again = support_order(list(reversed(rels)), target)
    assert (again.order, again.skipped, again.broken_cycles) == (res.order, res.skipped, res.broken_cycles)
    # every object resting directly on the target (after cycle breaking) is removed or skipped
    for r in res.tree:
        if r.supporter == target:
            assert r.supported in res.order or r.supported in res.skipped
