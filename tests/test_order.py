"""Support order (thesis 3.2): the Fig. 3.6 example, the three cases, cycles, removable regions, validity."""

from __future__ import annotations

from supportmap.datasets.types import SupportRelation as R
from supportmap.datasets.types import SupportType
from supportmap.inference.order import break_cycles, is_valid_order, support_order

B, S, C = SupportType.BELOW, SupportType.SIDE, SupportType.CONTAINMENT
O = 10  # the object of interest of Fig. 3.6; O1..O9 keep their numbers


def fig_3_6() -> list[R]:
    """Fig. 3.6(a): {O,O1,O2,O3} multiple hierarchy, {O4,O5,O6} containment, {O7,O8,O9} joint support."""
    return [
        R(1, O, B), R(4, O, B), R(7, O, B), R(8, O, B),   # layer 1 rests on O
        R(2, 1, B), R(3, 2, B),                           # O3 on O2 on O1 ...
        R(3, 1, S), R(3, O, S),                           # ... and O3 also touches O1 and O
        R(5, 4, C), R(6, 4, C),                           # O5, O6 inside O4
        R(9, 7, B), R(9, 8, B),                           # O9 held by O7 and O8 together
    ]


def test_fig_3_6_order_matches_thesis():
    res = support_order(fig_3_6(), target=O)
    assert res.levels == [[3], [9, 2], [8, 7, 4, 1]]
    assert res.order == [3, 9, 2, 8, 7, 4, 1]  # O3 -> O9 -> O2 -> O8 -> O7 -> O4 -> O1 (-> O)
    assert res.skipped == [5, 6]
    assert res.broken_cycles == []
    # O3 keeps only its deepest parent edge (to O2); the edges to O1 and O are pruned.
    assert [r for r in res.tree if r.supported == 3] == [R(3, 2, B)]
    assert is_valid_order(res.order, fig_3_6(), O)


def test_fig_3_6_wrong_orders_are_invalid():
    rels = fig_3_6()
    assert not is_valid_order([2, 3, 9, 8, 7, 4, 1], rels, O)   # O2 removed while O3 still on it
    assert not is_valid_order([3, 9, 2, 8, 7, 4], rels, O)      # O1 still rests on the target
    assert not is_valid_order([3, 2, 8, 7, 9, 4, 1], rels, O)   # O7/O8 removed under O9
    assert not is_valid_order([3, 9, 2, 8, 7, 4, 1, O], rels, O)
    assert is_valid_order([3, 2, 9, 1, 4, 7, 8], rels, O)        # any order inside a level is fine
    assert not is_valid_order([3, 9, 2, 8, 7, 4, 5, 1], rels, O)  # O5 left with O4 already


def test_containment_cases_fig_3_5():
    rels = [R(20, 1, B), R(21, 20, C), R(22, 20, C)]  # board 1, basket 20, bottles 21, 22
    assert support_order(rels, 20).order == []          # (a) the basket is lifted with its bottles
    assert support_order(rels, 21).order == []          # (b) a bottle supports nothing
    res = support_order(rels, 1)                        # (c) the basket goes first, bottles stay in it
    assert res.order == [20] and res.skipped == [21, 22]
    assert is_valid_order([20], rels, 1)
    assert not is_valid_order([21, 20, 22], rels + [R(23, 1, B)], 1)  # 23 still on the board


def test_object_on_a_contained_object_and_outside_is_removed_first():
    # 30 lies inside basket 20 and on top of box 2, which also rests on the target.
    rels = [R(20, 1, B), R(30, 20, C), R(2, 1, B), R(30, 2, B)]
    res = support_order(rels, 1)
    assert 30 in res.order and res.order.index(30) < res.order.index(2)
    assert is_valid_order(res.order, rels, 1)
    assert not is_valid_order([2, 20], rels, 1)


def test_cycle_broken_weakest_first_and_reported():
    rels = [R(2, 1, B), R(3, 2, B), R(1, 3, S)]  # 1 -> 2 -> 3 -> 1, the side relation is weakest
    res = support_order(rels, 1)
    assert res.broken_cycles == [R(1, 3, S)]
    assert res.order == [3, 2]
    # with weights, the least frequent relation goes instead
    res = support_order(rels, 1, weights={R(2, 1, B): 1, R(3, 2, B): 5, R(1, 3, S): 5})
    assert res.broken_cycles == [R(2, 1, B)]
    assert res.order == []  # nothing rests on 1 any more


def test_self_loop_and_unknown_target():
    kept, broken = break_cycles([R(4, 4, B), R(5, 4, B)])
    assert kept == [R(5, 4, B)] and broken == [R(4, 4, B)]
    assert support_order([R(5, 4, B)], 99).order == []


def test_non_removable_regions_are_never_a_reason_to_remove():
    table, floor = 100, 101
    rels = [R(table, floor, B), R(1, table, B), R(2, table, B), R(3, 1, B), R(2, 1, S)]
    res = support_order(rels, 1, removable={1, 2, 3})
    assert sorted(res.order) == [2, 3]
    res = support_order(rels, table, removable={1, 2, 3})  # lifting the table: everything on it
    assert res.levels == [[3, 2], [1]]  # 2 leans on 1, so it sits one level deeper than 1
    assert is_valid_order(res.order, rels, table, removable={1, 2, 3})
    # a wrong relation "the prop supports the table" must not make the table removable
    res = support_order(rels + [R(table, 3, S)], 3, removable={1, 2, 3})
    assert res.order == []


def test_relations_given_in_any_order_give_the_same_result():
    rels = fig_3_6()
    a = support_order(rels, O)
    b = support_order(list(reversed(rels)), O)
    assert (a.levels, a.skipped, a.tree) == (b.levels, b.skipped, b.tree)
