"""The physics check's model made robust to the segmentation's errors (multiview/physics_model.py): detached
pieces left out of a prop's points, table fragments made static, overlapping hulls cut apart at the plane
between their points, fragments of one object joined into one body; and the check's grouping of fragments with
their table and of a joined body's relations (multiview/physics.py)."""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.datasets.types import SupportType
from supportmap.multiview.fusion import FusedRelation
from supportmap.multiview.physics import _coplanar_piece, _group_graph, _with_fragments
from supportmap.multiview.physics_model import (
    BodyShape, ReconstructionModel, clip_hull, cut_overlaps, join_fragments, main_part, separating_plane,
    surface_fragment,
)


def _box(lo, hi, n=1500, seed=0) -> np.ndarray:
    """Points filling an axis-aligned box."""
    rng = np.random.default_rng(seed)
    return rng.uniform(lo, hi, size=(n, 3))


def _table() -> BodyShape:
    """A static table top at z = 0.75, 1 m x 0.6 m, centred at the origin."""
    slab = (np.array([0.0, 0.0, 0.74]), np.array([0.5, 0.3, 0.01]), 0.0)
    return BodyShape(4, "furniture", False, boxes=[slab], top_z=0.75, bottom_z=0.73)


def test_main_part_leaves_out_a_small_detached_piece():
    body = _box([0.0, 0.0, 0.80], [0.08, 0.08, 0.90])
    stray = _box([0.30, 0.0, 0.745], [0.32, 0.02, 0.75], n=40, seed=1)   # table pixels given to the region
    out = main_part(np.concatenate([body, stray]))
    assert len(out) == len(body)
    assert out[:, 2].min() >= 0.80 and out[:, 0].max() <= 0.08


def test_main_part_keeps_an_object_seen_in_two_parts():
    left = _box([0.0, 0.0, 0.75], [0.03, 0.1, 0.85])
    right = _box([0.07, 0.0, 0.75], [0.1, 0.1, 0.85], seed=1)   # the middle hidden behind a bottle
    assert len(main_part(np.concatenate([left, right]))) == 3000


def test_table_fragment_is_found_and_a_box_on_the_table_is_not():
    static = {4: _table()}
    fragment = _box([0.2, 0.1, 0.745], [0.35, 0.25, 0.752])
    assert surface_fragment(fragment, static) == 4
    box = _box([0.2, 0.1, 0.75], [0.3, 0.2, 0.80])
    assert surface_fragment(box, static) is None
    beside = _box([0.7, 0.1, 0.745], [0.8, 0.2, 0.752])   # as thin, but off the table's top
    assert surface_fragment(beside, static) is None


def test_separating_plane_of_a_stack_is_horizontal_at_the_interface():
    upper = _box([0.0, 0.0, 0.85], [0.1, 0.1, 0.95])
    lower = np.concatenate([_box([0.0, 0.0, 0.75], [0.1, 0.1, 0.85], seed=1),
                            _box([0.0, 0.0, 0.85], [0.1, 0.1, 0.87], n=60, seed=2)])   # bled into the upper one
    n, t, wrong = separating_plane(upper, lower)
    assert np.allclose(n, [0.0, 0.0, 1.0])
    assert 0.845 <= t <= 0.875 and wrong < 0.05


def test_clip_hull_keeps_the_side_of_the_normal():
    cube = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)])
    out = clip_hull(cube, np.array([0.0, 0.0, 1.0]), 0.25)
    assert out is not None and len(out) == 8
    assert out[:, 2].min() == pytest.approx(0.25) and out[:, 2].max() == pytest.approx(1.0)
    assert clip_hull(cube, np.array([0.0, 0.0, 1.0]), 1.0) is None   # nothing left but a face


def test_cut_overlaps_makes_overlapping_hulls_touch():
    upper = _box([0.0, 0.0, 0.85], [0.1, 0.1, 0.95])
    lower = _box([0.0, 0.0, 0.75], [0.1, 0.1, 0.85], seed=1)
    bodies = {10: BodyShape(10, "prop", True, hull=lower.copy()), 11: BodyShape(11, "prop", True, hull=upper.copy())}
    bodies[10].hull = np.concatenate([lower, [[0.05, 0.05, 0.90]]])   # the lower hull reaches 5 cm into the upper
    model = ReconstructionModel(bodies, "", points={10: lower, 11: upper})
    assert cut_overlaps(model, [(10, 11)]) == []
    assert bodies[10].hull[:, 2].max() <= bodies[11].hull[:, 2].min() + 1e-6
    assert bodies[10].hull[:, 2].max() >= 0.84 and bodies[11].top_z == pytest.approx(upper[:, 2].max())
    # a pair no plane separates (one region's points all over the other's) stays uncut
    mixed = _box([0.0, 0.0, 0.75], [0.1, 0.1, 0.95], seed=3)
    same = {1: BodyShape(1, "prop", True, hull=mixed.copy()), 2: BodyShape(2, "prop", True, hull=mixed.copy())}
    assert cut_overlaps(ReconstructionModel(same, "", points={1: mixed, 2: mixed[::-1]}), [(1, 2)]) == [(1, 2)]


def test_fragments_join_their_table_group_and_are_not_added_on_it():
    groups = _with_fragments({4: (7,), 7: (4,)}, {20: 4})
    assert groups[20] == (4, 7) and groups[4] == (7, 20) and groups[7] == (4, 20)
    shapes = {4: _table(), 20: BodyShape(20, "prop", True, top_z=0.752, bottom_z=0.745),
              21: BodyShape(21, "prop", True, top_z=0.80, bottom_z=0.75)}
    assert _coplanar_piece(20, 4, shapes)
    assert not _coplanar_piece(21, 4, shapes)   # a box on the table rests on it


def test_points_below_the_table_a_prop_stands_on_are_left_out():
    from supportmap.multiview.physics_model import above_support

    box = _box([0.2, 0.1, 0.75], [0.3, 0.2, 0.85])
    leg = _box([0.28, 0.18, 0.05], [0.3, 0.2, 0.75], n=200, seed=1)   # the table's leg joined to the box
    out = above_support(np.concatenate([box, leg]), {4: _table()})
    assert out[:, 2].min() >= 0.745 and len(out) >= len(box)
    under = _box([0.2, 0.1, 0.55], [0.3, 0.2, 0.70], seed=2)   # a box under the table keeps its points
    assert len(above_support(under, {4: _table()})) == len(under)


def _props(**pts) -> tuple[dict[int, BodyShape], dict[int, np.ndarray]]:
    """Bodies (hull = the points) and points of props given as p<id>=points."""
    points = {int(k[1:]): v for k, v in pts.items()}
    bodies = {g: BodyShape(g, "prop", True, hull=p.copy(), top_z=float(p[:, 2].max()), bottom_z=float(p[:, 2].min()))
              for g, p in points.items()}
    return bodies, points


def test_a_top_face_segmented_apart_is_joined_into_its_object():
    body = _box([0.0, 0.0, 0.75], [0.1, 0.1, 0.83])
    face = _box([0.0, 0.0, 0.83], [0.1, 0.1, 0.84], n=300, seed=1)   # its top face, a region of its own
    bodies, points = _props(p10=body, p11=face)
    joined = join_fragments(bodies, points, [(11, 10, "below", 2)])   # inferred "on top" with a 1 cm step
    assert joined == {11: 10}
    assert sorted(bodies) == [10]
    assert bodies[10].top_z == pytest.approx(face[:, 2].max()) and bodies[10].bottom_z == pytest.approx(0.75, abs=1e-3)


def test_a_box_on_another_is_not_joined():
    lower = _box([0.0, 0.0, 0.75], [0.1, 0.1, 0.85])
    upper = _box([0.02, 0.02, 0.85], [0.08, 0.08, 0.92], seed=1)   # smaller: together they are not convex
    bodies, points = _props(p10=lower, p11=upper)
    assert join_fragments(bodies, points) == {} and sorted(bodies) == [10, 11]
    same = _box([0.0, 0.0, 0.85], [0.1, 0.1, 0.95], seed=2)   # as wide: convex together, but seen on top of it
    bodies, points = _props(p10=lower, p11=same)
    assert join_fragments(bodies, points, [(11, 10, "below", 1)]) == {}
    far = _box([0.3, 0.0, 0.75], [0.4, 0.1, 0.85], seed=3)   # apart on the table
    bodies, points = _props(p10=lower, p12=far)
    assert join_fragments(bodies, points) == {}


def test_a_joined_body_s_relations_go_to_each_of_its_fragments():
    below = SupportType.BELOW
    rels = [FusedRelation(12, 11, below, 3), FusedRelation(10, 4, below, 5), FusedRelation(11, 10, below, 2)]
    out = {(r.supported, r.supporter) for r in _group_graph(rels, {11: 10})}
    # what rests on fragment 11 rests on 10 too; 11 stands on the table with 10; 11 before 10 when 10 is picked
    assert out == {(12, 11), (12, 10), (10, 4), (11, 4), (11, 10)}
    assert {(r.supported, r.supporter) for r in _group_graph(rels, {})} == {(12, 11), (10, 4), (11, 10)}
