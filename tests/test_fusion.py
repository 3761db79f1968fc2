"""Global support matrix (thesis 4.4.2): each conflict rule on hand-built per-view relation sets."""

from __future__ import annotations

import pytest

from supportmap.datasets.errors import ConfigError
from supportmap.datasets.types import SupportRelation as R
from supportmap.datasets.types import SupportType
from supportmap.multiview.fusion import FusedRelation, fuse_support

B, S, C = SupportType.BELOW, SupportType.SIDE, SupportType.CONTAINMENT


def rules(fused, rule):
    return [e for e in fused.log if e["rule"] == rule]


def test_redundant_relations_merged_with_frequency():
    fused = fuse_support([[R(2, 1, B), R(2, 1, B)], [R(2, 1, B)], [R(3, 2, S)], []])
    assert fused.relations == [FusedRelation(2, 1, B, 2), FusedRelation(3, 2, S, 1)]
    assert fused.log == []
    assert fused.weights[R(2, 1, B)] == 2


def test_type_conflict_highest_frequency_wins():
    fused = fuse_support([[R(2, 1, B)], [R(2, 1, B)], [R(2, 1, C)]])
    assert fused.support == [R(2, 1, B)]
    (e,) = rules(fused, "type_conflict")
    assert e["kept"] == [[2, 1, 1]] and e["dropped"] == [[2, 1, 3]]


@pytest.mark.parametrize("types,winner", [((B, S), S), ((C, B), B), ((C, S), S), ((C, B, S), S)])
def test_type_conflict_tie_side_over_below_over_containment(types, winner):
    fused = fuse_support([[R(5, 4, t)] for t in types])
    assert fused.support == [R(5, 4, winner)]
    assert "tie broken" in rules(fused, "type_conflict")[0]["reason"]


def test_rival_supporters_highest_frequency_kept():
    views = [[R(9, 7, B)], [R(9, 7, B)], [R(9, 7, B)], [R(9, 8, B)]]
    fused = fuse_support(views)
    assert fused.support == [R(9, 7, B)]
    (e,) = rules(fused, "rival_supporters")
    assert e["dropped"] == [[9, 8, 1]]


def test_near_equal_rivals_are_partial_support():
    views = [[R(9, 7, B), R(9, 8, B)]] * 4 + [[R(9, 7, B)]]  # f_o 5 and 4: within 20 %
    fused = fuse_support(views, margin=0.2)
    assert fused.relations == [FusedRelation(9, 7, B, 5, True), FusedRelation(9, 8, B, 4, True)]
    assert rules(fused, "partial_support")
    # with a tighter margin the weaker supporter is dropped
    fused = fuse_support(views, margin=0.1)
    assert fused.support == [R(9, 7, B)]


def test_two_cycle_loop_resolved_by_frequency():
    views = [[R(2, 1, B)], [R(2, 1, B)], [R(1, 2, B)]]
    fused = fuse_support(views)
    assert fused.support == [R(2, 1, B)]
    (e,) = rules(fused, "loop")
    assert e["dropped"] == [[1, 2, 1]]


def test_longer_loop_resolved_weakest_dropped():
    views = [[R(2, 1, B), R(3, 2, B), R(1, 3, B)], [R(2, 1, B), R(3, 2, B)]]
    fused = fuse_support(views)
    assert fused.support == [R(2, 1, B), R(3, 2, B)]
    assert rules(fused, "loop")[0]["dropped"] == [[1, 3, 1]]


def test_self_loops_and_unknown_ids_dropped_and_logged():
    fused = fuse_support([[R(2, 2, B), R(3, 1, B), R(40, 1, S)]], known_ids={1, 2, 3})
    assert fused.support == [R(3, 1, B)]
    assert rules(fused, "self_loop")[0]["dropped"] == [[2, 2, 1]]
    assert rules(fused, "unknown_id")[0]["dropped"] == [[40, 1, 2]]


def test_view_order_does_not_matter():
    views = [[R(2, 1, B), R(1, 2, S)], [R(2, 1, S), R(3, 2, B)], [R(3, 1, B), R(2, 3, C)]]
    a = fuse_support(views)
    b = fuse_support([list(reversed(v)) for v in reversed(views)])
    assert a.relations == b.relations and a.log == b.log


def test_bad_margin_rejected():
    with pytest.raises(ConfigError):
        fuse_support([], margin=1.5)


def test_rare_pair_dropped_relative_to_covisibility():
    # 10 views show regions 1, 2, 3; 3 on 1 in all ten; 3 on 2 (side) in one view only; 2 on 1 in three
    views = [[R(3, 1, B)] + ([R(3, 2, S)] if v == 0 else []) + ([R(2, 1, B)] if v < 3 else []) for v in range(10)]
    shown = [{1, 2, 3}] * 10
    fused = fuse_support(views, visible=shown, min_share=0.2)
    assert fused.support == [R(2, 1, B), R(3, 1, B)]
    (e,) = rules(fused, "rare")
    assert e["dropped"] == [[3, 2, 2]] and "1 of the 10 views" in e["reason"]
    # the thesis' rule (no share) keeps it
    assert R(3, 2, S) in fuse_support(views).support


def test_rare_counts_views_showing_both_not_all_views():
    # region 4 is shown by two of ten views; both infer 4 on 1: kept at any share
    views = [[R(4, 1, B)] if v < 2 else [] for v in range(10)]
    shown = [{1, 4} if v < 2 else {1} for v in range(10)]
    assert fuse_support(views, visible=shown, min_share=0.5).support == [R(4, 1, B)]
    with pytest.raises(ConfigError):
        fuse_support(views, visible=shown[:3], min_share=0.5)
