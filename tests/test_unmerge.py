"""Splitting global regions that join objects of different structure classes (multiview/unmerge.py)."""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.config import load_config
from supportmap.datasets.errors import ConfigError
from supportmap.datasets.types import CameraIntrinsics, SupportRelation, SupportType, View
from supportmap.multiview.region_table import RegionTable
from supportmap.multiview.unmerge import (
    mixed_class_views,
    region_centroids,
    region_members,
    split_mixed_regions,
    split_stacked_regions,
)

B = SupportType.BELOW


def floor_table_joined() -> tuple[RegionTable, list[dict[int, str]]]:
    """Three views: floor (local 1) and table (local 2) joined into global 1; a box (local 3) is global 2.

    View 2 saw floor and table as one region (local 1, classified floor), which is how they got joined.
    """
    table = np.array([[1, 3], [1, 3], [1, 3]], dtype=np.int32)
    aliases = {(0, 2): 1, (1, 2): 1}
    classes = [{1: "floor", 2: "furniture", 3: "prop"}, {1: "floor", 2: "furniture", 3: "prop"},
               {1: "floor", 3: "prop"}]
    return RegionTable(table=table, aliases=aliases), classes


def test_members_include_aliases():
    rt, classes = floor_table_joined()
    members = region_members(rt)
    assert members == {1: [(0, 1), (0, 2), (1, 1), (1, 2), (2, 1)], 2: [(0, 3), (1, 3), (2, 3)]}
    assert mixed_class_views(members[1], classes) == 2
    assert mixed_class_views(members[2], classes) == 0


def test_floor_and_table_split_into_two_global_regions():
    rt, classes = floor_table_joined()
    out = split_mixed_regions(rt, classes, min_views=2)
    # the floor is seen in every view: it keeps id 1; the table becomes the new region 3
    assert out.n_global == 3
    assert out.table.tolist() == [[1, 3, 2], [1, 3, 2], [1, 3, 0]]
    assert out.aliases == {}
    assert out.global_of(0, 2) == 3 and out.global_of(2, 1) == 1
    labels = np.array([[1, 2], [3, 0]])
    assert out.relabel(0, labels).tolist() == [[1, 3], [2, 0]]
    assert any("split" in note for note in out.log)


def test_one_mixed_view_is_not_enough_by_default():
    rt, classes = floor_table_joined()
    classes[1] = {1: "floor", 2: "floor", 3: "prop"}  # only view 0 still tells the table apart
    out = split_mixed_regions(rt, classes, min_views=2)
    assert out is rt
    assert split_mixed_regions(rt, classes, min_views=1).n_global == 3


def test_untouched_regions_keep_cells_and_aliases():
    # global 1 = floor + table (split); global 2 = a box split in two pieces in view 0 (alias kept)
    table = np.array([[1, 3], [1, 3]], dtype=np.int32)
    aliases = {(0, 2): 1, (1, 2): 1, (0, 4): 2}
    classes = [{1: "floor", 2: "furniture", 3: "prop", 4: "prop"}, {1: "floor", 2: "furniture", 3: "prop"}]
    out = split_mixed_regions(RegionTable(table=table, aliases=aliases), classes)
    assert out.table[:, 1].tolist() == [3, 3]
    assert out.aliases == {(0, 4): 2}
    assert out.table[:, 2].tolist() == [2, 2]


def test_bad_arguments_raise():
    rt, classes = floor_table_joined()
    with pytest.raises(ConfigError, match="min_views"):
        split_mixed_regions(rt, classes, min_views=0)
    with pytest.raises(ConfigError, match="classes for 2"):
        split_mixed_regions(rt, classes[:2])


def test_config_key_defaults_on_and_can_be_off():
    assert load_config().fusion.split_mixed_min_views == 2
    assert load_config().fusion.split_stacked_min_views == 2
    assert load_config().fusion.min_covisible_views == 2
    assert load_config(fusion={"split_mixed_min_views": 0}).fusion.split_mixed_min_views == 0
    with pytest.raises(ConfigError):
        load_config(fusion={"split_mixed_min_views": -1})


def stacked_boxes() -> tuple[RegionTable, list[list[SupportRelation]], list[dict[int, np.ndarray]]]:
    """Three views of a box (local 2, z 0.15 m) on a box (local 1, z 0.05 m) on the table (local 3).

    View 2 saw both boxes as one region (local 1, centroid nearer the upper box): T_R joined them as global 1.
    """
    table = np.array([[1, 3], [1, 3], [1, 3]], dtype=np.int32)
    aliases = {(0, 2): 1, (1, 2): 1}
    rels = [[SupportRelation(2, 1, B), SupportRelation(1, 3, B)]] * 2 + [[SupportRelation(1, 3, B)]]
    c = lambda z: np.array([0.0, 0.0, z])  # noqa: E731
    cents = [{1: c(0.05), 2: c(0.15), 3: c(0.0)}] * 2 + [{1: c(0.13), 3: c(0.0)}]
    return RegionTable(table=table, aliases=aliases), rels, cents


def test_stacked_boxes_split_and_merged_view_goes_to_nearest_part():
    rt, rels, cents = stacked_boxes()
    out = split_stacked_regions(rt, rels, cents, min_views=2)
    # the upper box is seen in all three views (view 2's merged region is nearest to it): it keeps id 1
    assert out.table.tolist() == [[2, 3, 1], [2, 3, 1], [1, 3, 0]]
    assert out.aliases == {}
    assert any("resting on one another" in note for note in out.log)
    # the relation that was a self-loop in global ids is now a relation between two global regions
    lut = out.lookup(0)
    assert (lut[2], lut[1]) == (1, 3)


def test_stack_seen_apart_by_too_few_views_stays_joined():
    rt, rels, cents = stacked_boxes()
    assert split_stacked_regions(rt, rels, cents, min_views=3) is rt
    with pytest.raises(ConfigError, match="min_views"):
        split_stacked_regions(rt, rels, cents, min_views=0)


def test_region_centroids_in_world_frame():
    k = CameraIntrinsics(width=8, height=4, fx=4.0, fy=4.0, cx=3.5, cy=1.5)
    depth = np.full((4, 8), 2.0, np.float32)
    labels = np.zeros((4, 8), np.int32)
    labels[:, :4] = 1
    labels[:, 4:] = 2
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 0.0, 0.5]
    view = View(color=np.zeros((4, 8, 3), np.uint8), depth=depth, intrinsics=k, pose=pose)
    (cents,) = region_centroids([view], [labels], stride=1)
    assert sorted(cents) == [1, 2]
    np.testing.assert_allclose(cents[1], [1.0 + (1.5 - 3.5) * 2.0 / 4.0, 0.0, 2.5], atol=1e-9)
    np.testing.assert_allclose(cents[2], [1.0 + (5.5 - 3.5) * 2.0 / 4.0, 0.0, 2.5], atol=1e-9)
