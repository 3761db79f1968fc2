"""Projection of the global order to each view: local ids and hidden objects."""

from __future__ import annotations

import numpy as np

from supportmap.datasets.types import SupportRelation as R
from supportmap.datasets.types import SupportType
from supportmap.inference.order import support_order
from supportmap.multiview.fusion import fuse_support
from supportmap.multiview.projection import hidden_in_view, project_order
from supportmap.multiview.region_table import RegionTable

B = SupportType.BELOW


def test_hidden_object_marked_not_visible():
    # global 1 = target box, 2 = book on it, 3 = cup on the book; view 1 cannot see the book.
    table = RegionTable(table=np.array([[4, 2, 7], [1, 0, 3], [5, 6, 0]], dtype=np.int32))
    fused = fuse_support([[R(2, 1, B), R(3, 2, B)], [R(3, 1, B)], [R(2, 1, B)]])
    order = support_order(fused.support, 1, weights=fused.weights)
    assert order.order == [3, 2]
    proj = project_order(order, table)
    assert proj[0] == {"view": 0, "steps": [{"region": 3, "local": 7, "visible": True},
                                            {"region": 2, "local": 2, "visible": True}]}
    assert proj[1]["steps"][1] == {"region": 2, "local": 0, "visible": False}
    assert hidden_in_view(proj, 1) == [2]
    assert hidden_in_view(proj, 2) == [3]
    assert [p["view"] for p in proj] == [0, 1, 2]


def test_visibility_override():
    table = RegionTable(table=np.array([[1, 2]], dtype=np.int32))
    order = support_order([R(2, 1, B)], 1)
    assert project_order(order, table, visible=[{1}])[0]["steps"] == [{"region": 2, "local": 2, "visible": False}]


def test_table_csv_round_trip_and_lookups(tmp_path):
    table = RegionTable(table=np.array([[1, 2, 0], [3, 0, 1]], dtype=np.int32), aliases={(0, 5): 2})
    path = table.to_csv(tmp_path / "region_table.csv")
    assert path.read_text().splitlines()[0] == "view,1,2,3"
    back = RegionTable.from_csv(path)
    assert np.array_equal(back.table, table.table)
    assert table.global_of(1, 1) == 3 and table.global_of(0, 5) == 2 and table.global_of(0, 9) == 0
    assert table.local_of(1, 2) == 0 and table.views_of(1) == [0, 1]
    img = np.array([[0, 1], [2, 5]])
    assert table.relabel(0, img).tolist() == [[0, 1], [2, 2]]


def test_bad_csv_rejected(tmp_path):
    import pytest

    from supportmap.datasets.errors import DataFormatError

    p = tmp_path / "t.csv"
    p.write_text("view,1,2\n0,1\n")
    with pytest.raises(DataFormatError):
        RegionTable.from_csv(p)
    p.write_text("1,2\n0,1\n")
    with pytest.raises(DataFormatError, match="header"):
        RegionTable.from_csv(p)


def test_leaning_object_seen_by_two_views_is_hidden_step_of_the_others():
    # global 1 = table, 2 = target box, 3 = book leaning on the box; twenty views show table and box,
    # the book shows in views 0-13 but only views 0 and 1 see its lean (side); views 14-19 do not show it.
    S = SupportType.SIDE
    n = 20
    table = RegionTable(table=np.array([[1, 2, 3 if v < 14 else 0] for v in range(n)], dtype=np.int32))
    per_view = [[R(2, 1, B)] + ([R(3, 1, B)] if v < 14 else []) + ([R(3, 2, S)] if v < 2 else []) for v in range(n)]
    shown = [{1, 2, 3} if v < 14 else {1, 2} for v in range(n)]
    fused = fuse_support(per_view, visible=shown, min_share=0.2)
    assert R(3, 2, S) in fused.support and R(3, 1, B) in fused.support
    order = support_order(fused.support, 2, removable={2, 3}, weights=fused.weights)
    assert order.order == [3]
    proj = project_order(order, table)
    assert [hidden_in_view(proj, v) for v in range(n)] == [[]] * 14 + [[3]] * 6
    assert proj[17]["steps"] == [{"region": 3, "local": 0, "visible": False}]
    # with the rare rule applied to side support as to any pair, the book would be lost
    strict = fuse_support(per_view, visible=shown, min_share=0.2, side_factor=1.0)
    assert support_order(strict.support, 2, removable={2, 3}).order == []
