"""Metrics against hand-computed values on tiny cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from supportmap.datasets.types import SupportRelation, SupportType
from supportmap.evaluation import metrics as m
from supportmap.evaluation import order_metrics as om

# Region 5 is a floor region; 3 has two true supporters; 2 gets a wrong type; 4 a wrong supporter.
TRUE = [[1, 0, 1], [2, 1, 1], [3, 1, 1], [3, 2, 1], [4, 2, 2], [5, 0, 0]]
PRED = [[1, 0, 1], [2, 1, 2], [3, 2, 1], [4, 1, 2], [5, 0, 0], [9, 1, 1]]


def test_support_accuracy_several_supporters_floor_wrong_type():
    c = m.evaluate_support_predictions(TRUE, PRED)
    assert (c.num_match, c.correct_agnostic, c.correct_aware) == (5, 4, 3)  # region 9 has no label: dropped
    assert c.agnostic == pytest.approx(0.8) and c.aware == pytest.approx(0.6)


def test_support_counts_sum_over_images_like_eval_supports():
    a = m.evaluate_support_predictions(TRUE, PRED)
    b = m.evaluate_support_predictions([[1, 0, 1]], [[1, 7, 1]])
    tot = a + b
    assert (tot.num_match, tot.correct_agnostic, tot.correct_aware) == (6, 4, 3)
    assert tot.agnostic == pytest.approx(4 / 6)


def test_abstention_counts_only_in_strict_accuracy():
    # regions 2 and 3 are supported but get no prediction; the floor row (type 0) is bookkeeping
    c = m.evaluate_support_predictions([[1, 0, 1], [2, 1, 1], [3, 1, 2], [5, 0, 0]], [[1, 0, 1], [5, 0, 0]])
    assert (c.num_match, c.correct_aware, c.num_missing) == (2, 2, 2)
    assert c.aware == pytest.approx(1.0)            # Silberman's evaluator does not see the abstentions
    assert c.strict_aware == pytest.approx(0.5)     # 2 right of 4 rows: 1, floor, and the missing 2 and 3
    assert (c + c).num_missing == 4


def test_support_accuracy_accepts_support_relations():
    rel = [SupportRelation(2, 1, SupportType.BELOW)]
    c = m.evaluate_support_predictions(rel, [SupportRelation(2, 1, SupportType.SIDE)])
    assert (c.correct_agnostic, c.correct_aware) == (1, 0)


def test_type_checked_against_first_true_row():
    # the MATLAB evaluator compares the type of the first matching true row only
    c = m.evaluate_support_predictions([[2, 1, 1], [2, 1, 2]], [[2, 1, 2]])
    assert (c.correct_agnostic, c.correct_aware) == (1, 0)


def test_relation_prf():
    agn = m.relation_prf(TRUE, PRED)
    assert (agn["tp"], agn["n_true"], agn["n_pred"]) == (3, 5, 5)
    assert agn["precision"] == pytest.approx(0.6) and agn["recall"] == pytest.approx(0.6)
    assert agn["f1"] == pytest.approx(0.6)
    aware = m.relation_prf(TRUE, PRED, type_aware=True)
    assert aware["tp"] == 2 and aware["f1"] == pytest.approx(0.4)


def test_ground_truth_on_segmented_region_covering_two_objects():
    # objects 1 and 2 on table 3; 4 is the floor (class label 11). Segment 5 covers objects 1 and 2,
    # the table is split into 6 (3 px, IoU .75) and 8 (1 px, IoU .25: not above the threshold).
    gt = np.array([[1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4]])
    seg = np.array([[5, 5, 5, 5, 5, 5, 5, 5, 6, 6, 6, 8, 7, 7]])
    cls = np.array([[5, 5, 5, 5, 5, 5, 5, 5, 7, 7, 7, 7, 11, 11]])
    gt_support = [[1, 3, 1], [2, 3, 1], [3, 0, 1]]
    out = m.ground_truth_on_regions(gt, seg, gt_support, cls, floor_labels=[11])
    assert out.tolist() == [[5, 6, 1], [5, 6, 1], [6, 0, 1], [7, 0, 0]]
    c = m.evaluate_support_predictions(out, [[5, 6, 1], [6, 0, 2], [7, 0, 0], [8, 6, 1]])
    assert (c.num_match, c.correct_agnostic, c.correct_aware) == (3, 3, 2)


def test_floor_rows_only_for_regions_mostly_floor_counting_unlabelled():
    # region 7 is 2 px floor and 3 px unlabelled: its majority label is "missing", so no floor row
    gt = np.array([1, 1, 0, 0, 0, 2, 2, 0, 0, 0])
    seg = np.array([5, 5, 5, 5, 5, 7, 7, 7, 7, 7])
    cls = np.array([3, 3, 0, 0, 0, 11, 11, 0, 0, 0])
    out = m.ground_truth_on_regions(gt, seg, [[1, 0, 1]], cls, floor_labels=[11], threshold=0.0)
    assert out.tolist() == [[5, 0, 1]]
    assert m.majority_labels(seg, cls) == {5: 0, 7: 0}
    assert m.majority_labels(seg, cls, count_missing=False) == {5: 3, 7: 11}


def test_ground_truth_on_identical_regions_is_identity_and_keeps_hidden():
    gt = np.array([[1, 1, 2, 2, 3, 3]])
    out = m.ground_truth_on_regions(gt, gt * 10, [[1, 2, 1], [3, -1, 2]])
    assert out.tolist() == [[10, 20, 1], [30, -1, 2]]


def test_ground_truth_on_regions_across_views_uses_all_pixels():
    # object 1 is only seen in view 1; the two views are counted together
    gt = [np.array([2, 2, 0]), np.array([1, 1, 2])]
    seg = [np.array([4, 4, 0]), np.array([3, 3, 4])]
    out = m.ground_truth_on_regions(gt, seg, [[1, 2, 1]])
    assert out.tolist() == [[3, 4, 1]]


def test_region_overlap_iou():
    ov = m.region_overlap(np.array([1, 1, 1, 1, 2, 2]), np.array([3, 3, 3, 4, 4, 4]))
    assert ov.gt_ids.tolist() == [1, 2] and ov.pred_ids.tolist() == [3, 4]
    np.testing.assert_allclose(ov.iou, [[0.75, 1 / 6], [0.0, 2 / 3]])


def test_segmentation_overlap_weighted_unweighted():
    s = m.segmentation_overlap(np.array([1, 1, 1, 1, 2, 2]), np.array([3, 3, 3, 4, 4, 4]))
    assert s["weighted"] == pytest.approx((4 * 0.75 + 2 * 2 / 3) / 6)
    assert s["unweighted"] == pytest.approx((0.75 + 2 / 3) / 2)


def test_region_mapping_scores():
    gt = [np.array([1, 1, 2, 2]), np.array([1, 1, 2, 2])]
    ok = m.region_mapping_scores([np.array([10, 10, 11, 11]), np.array([10, 10, 11, 11])], gt)
    assert ok["single"] == 1.0 and ok["purity"] == 1.0
    split = m.region_mapping_scores([np.array([10, 10, 11, 11]), np.array([10, 10, 10, 12])], gt)
    assert split["single"] == pytest.approx(0.5)  # object 2 became regions 11 and 12
    assert split["purity"] == pytest.approx(7 / 8)  # region 10 holds one pixel of object 2


def test_structure_class_accuracy():
    r = m.structure_class_accuracy({1: "floor", 2: "prop", 3: "prop", 9: "prop"},
                                   {1: "floor", 2: "furniture", 3: "prop"})
    assert r["n"] == 3 and r["accuracy"] == pytest.approx(2 / 3)


def test_detection_precision_recall():
    r = m.detection_precision_recall({1: {"a", "b"}, 2: {"c"}}, {1: {"a"}, 2: {"c", "d"}})
    assert r["per_object"][1]["precision"] == 0.5 and r["per_object"][1]["recall"] == 1.0
    assert r["mean_precision"] == pytest.approx(0.75) and r["mean_recall"] == pytest.approx(0.75)
    assert r["std_precision"] == pytest.approx(0.25)


def test_baseline_support_and_floor_to_zero():
    base = m.baseline_support({1: "floor", 2: "furniture", 3: "prop", 4: "prop"}, table_id=2)
    assert base.tolist() == [[1, 0, 0], [2, 0, 1], [3, 2, 1], [4, 2, 1]]
    z = m.floor_to_zero([[2, 1, 1], [3, 2, 1]], floor_ids=[1])
    assert z.tolist() == [[2, 0, 1], [3, 2, 1], [1, 0, 0]]
    c = m.evaluate_support_predictions(z, base)
    assert (c.num_match, c.correct_agnostic) == (3, 3)  # region 4 is unlabelled


def test_order_valid_but_different_from_listed_counts():
    prec = [(1, 5), (2, 5)]
    assert om.order_is_feasible([1, 2, 5], [1, 2, 5], prec)
    assert om.order_is_feasible([2, 1, 5], [1, 2, 5], prec)  # not the listed order, still feasible
    assert not om.order_is_feasible([1, 5, 2], [1, 2, 5], prec)  # 2 must go before 5
    assert not om.order_is_feasible([1, 2], [1, 2, 5], prec)  # 5 missing
    assert not om.order_is_feasible([1, 2, 5, 6], [1, 2, 5], prec)  # 6 extra
    assert not om.order_is_feasible([1, 2, 2, 5], [1, 2, 5], prec)  # twice


def test_order_score_and_empty_baseline():
    must = {7: [9, 4], 3: [1, 2, 5], 8: []}
    prec = [(9, 4), (1, 5), (2, 5)]
    s = om.order_score({7: [9, 4], 3: [2, 1, 5], 8: [4]}, must, prec)
    assert (s["correct"], s["n"], s["correct_nonempty"], s["n_nonempty"]) == (2, 3, 2, 2)
    b = om.order_score(om.baseline_orders(must), must, prec)
    assert b["accuracy"] == pytest.approx(1 / 3) and b["accuracy_nonempty"] == 0.0


def test_physics_score_with_replay():
    class R:
        def __init__(self, damaged, displacement):
            self.damaged, self.displacement = damaged, displacement

    calls = []

    def replay(scene, target, order):
        calls.append((target, tuple(order)))
        return R([4] if not order else [], {4: 0.3} if not order else 0.01)

    s = om.physics_score("scene", {7: [9, 4], 8: []}, replay=replay)
    assert calls == [(7, (9, 4)), (8, ())]
    assert s["success"] == 1 and s["success_rate"] == 0.5
    assert s["displacement"] == pytest.approx(0.31)
    assert s["per_target"][8]["success"] is False


def test_nan_when_nothing_matched():
    c = m.evaluate_support_predictions([[1, 0, 1]], [[2, 0, 1]])
    assert c.num_match == 0 and math.isnan(c.agnostic)
