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
    # 10 views show regions 1, 2, 3; 3 on 1 in all ten; 3 on 2 (below) in one view only; 2 on 1 in three
    views = [[R(3, 1, B)] + ([R(3, 2, B)] if v == 0 else []) + ([R(2, 1, B)] if v < 3 else []) for v in range(10)]
    shown = [{1, 2, 3}] * 10
    fused = fuse_support(views, visible=shown, min_share=0.2)
    assert fused.support == [R(2, 1, B), R(3, 1, B)]
    (e,) = rules(fused, "rare")
    assert e["dropped"] == [[3, 2, 1]] and "1 of the 10 views" in e["reason"]
    # the thesis' rule (no share) lets it through to rival resolution instead
    thesis = fuse_support(views)
    assert not rules(thesis, "rare") and rules(thesis, "rival_supporters")[0]["dropped"] == [[3, 2, 1]]


def test_side_support_seen_in_profile_by_two_views_is_kept():
    # a book (3) on the table (1) leans on a box (2): only two of twenty views see the lean (side)
    views = [[R(3, 1, B), R(2, 1, B)] + ([R(3, 2, S)] if v < 2 else []) for v in range(20)]
    shown = [{1, 2, 3}] * 20
    fused = fuse_support(views, visible=shown, min_share=0.2)
    assert fused.support == [R(2, 1, B), R(3, 1, B), R(3, 2, S)]
    assert not rules(fused, "rare")
    # without the side allowance it is dropped as rare like any other pair
    strict = fuse_support(views, visible=shown, min_share=0.2, side_factor=1.0)
    assert R(3, 2, S) not in strict.support and rules(strict, "rare")[0]["dropped"] == [[3, 2, 2]]
    # one view alone is not enough, even for side support
    one = [[R(3, 1, B), R(2, 1, B)] + ([R(3, 2, S)] if v == 0 else []) for v in range(10)]
    assert R(3, 2, S) not in fuse_support(one, visible=shown[:10], min_share=0.2).support
    with pytest.raises(ConfigError):
        fuse_support(views, visible=shown, min_share=0.2, side_factor=2.0)


def test_rival_seen_by_most_views_showing_it_is_partial_support():
    # region 5 rests on the table (1) in all 9 views and on a box (2) in the 4 views that show the box
    views = [[R(5, 1, B)] + ([R(5, 2, B)] if v < 4 else []) for v in range(9)]
    shown = [{1, 2, 5} if v < 4 else {1, 5} for v in range(9)]
    fused = fuse_support(views, visible=shown, min_share=0.2)
    assert fused.support == [R(5, 1, B), R(5, 2, B)]
    assert all(r.partial for r in fused.relations)
    (e,) = rules(fused, "partial_support")
    assert "4 (f_o=4)" not in e["reason"] and "2 (f_o=4)" in e["reason"]
    # without visibility the thesis' rule keeps only the most frequent supporter
    assert fuse_support(views).support == [R(5, 1, B)]
    # a rival inferred by few of the views that show both regions is still dropped
    few = [[R(5, 1, B)] + ([R(5, 2, B)] if v < 2 else []) for v in range(9)]
    out = fuse_support(few, visible=[{1, 2, 5}] * 9, min_share=0.2)
    assert out.support == [R(5, 1, B)] and rules(out, "rival_supporters")[0]["dropped"] == [[5, 2, 1]]


def test_rare_counts_views_showing_both_not_all_views():
    # region 4 is shown by two of ten views; both infer 4 on 1: kept at any share
    views = [[R(4, 1, B)] if v < 2 else [] for v in range(10)]
    shown = [{1, 4} if v < 2 else {1} for v in range(10)]
    assert fuse_support(views, visible=shown, min_share=0.5).support == [R(4, 1, B)]
    with pytest.raises(ConfigError):
        fuse_support(views, visible=shown[:3], min_share=0.5)


def test_pair_shown_together_by_one_view_only_dropped_with_min_views():
    # a fragment (9) that one view of ten cut off the box (2) and saw on the table (1)
    views = [[R(2, 1, B)] + ([R(9, 1, B)] if v == 0 else []) for v in range(10)]
    shown = [{1, 2, 9} if v == 0 else {1, 2} for v in range(10)]
    kept = fuse_support(views, visible=shown, min_share=0.2, min_views=1)
    assert kept.support == [R(2, 1, B), R(9, 1, B)]  # 1 of the 1 views showing both: not rare
    fused = fuse_support(views, visible=shown, min_share=0.2, min_views=2)
    assert fused.support == [R(2, 1, B)]
    (e,) = rules(fused, "few_views")
    assert e["dropped"] == [[9, 1, 1]] and "only 1 view(s)" in e["reason"]
    # two views showing both are enough
    shown2 = [{1, 2, 9} if v < 2 else {1, 2} for v in range(10)]
    assert R(9, 1, B) in fuse_support(views, visible=shown2, min_share=0.2, min_views=2).support
    # a single view keeps its own relations (the requirement never exceeds the number of views)
    assert fuse_support(views[:1], visible=shown[:1], min_views=2).support == [R(2, 1, B), R(9, 1, B)]
    with pytest.raises(ConfigError, match="co-visible views"):
        fuse_support(views, visible=shown, min_views=0)
