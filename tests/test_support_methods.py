"""The three support inference methods recover the support graphs of the hand-built scenes."""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.datasets.errors import ConfigError
from supportmap.datasets.native import read_sequence
from supportmap.datasets.types import StructureClass, SupportRelation, SupportType
from supportmap.inference.hierarchical import hierarchical_support
from supportmap.inference.regions import compute_regions
from supportmap.inference.structure import load_model
from supportmap.inference.support import infer_support, infer_support_calls, infer_view_support

SCENES = ("stack3", "plate_on_two_boxes", "leaning_book", "basket_two_bottles")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> dict:
    """The four hand-built scenes (one frontal view each), read back with their regions."""
    from supportmap.datasets.synthetic import hand_built

    root = tmp_path_factory.mktemp("handbuilt")
    out = {}
    for name in SCENES:
        seq = read_sequence(hand_built(name, root / name, n_views=1))
        view = seq.views[0]
        out[name] = (seq, view, compute_regions(view, view.labels))
    return out


def prop_truth(seq) -> set[tuple[int, int, int]]:
    """Ground-truth triplets whose supported object is a prop."""
    props = {o.id for o in seq.annotations.objects if o.cls == StructureClass.PROP}
    return {tuple(r.as_triplet()) for r in seq.annotations.support if r.supported in props}


def prop_relations(rels: list[SupportRelation], seq) -> set[tuple[int, int, int]]:
    """Predicted triplets of the props."""
    props = {o.id for o in seq.annotations.objects if o.cls == StructureClass.PROP}
    return {tuple(r.as_triplet()) for r in rels if r.supported in props}


@pytest.mark.parametrize("name", SCENES)
def test_rules_recover_hand_built_graph(scenes, name):
    seq, view, _ = scenes[name]
    vs = infer_view_support(view, view.labels, method="rules")
    assert prop_relations(vs.relations, seq) == prop_truth(seq)
    # Procedure 2: the table (furniture) stands on the visible floor
    assert SupportRelation(4, 1, SupportType.BELOW) in vs.relations


@pytest.mark.parametrize("name", SCENES)
def test_hierarchical_all_pairs_recovers_hand_built_graph(scenes, name):
    seq, view, regions = scenes[name]
    classes = {o.id: o.cls for o in seq.annotations.objects if o.id in regions}
    rels, calls = infer_support_calls(regions, classes, "hierarchical")
    assert prop_relations(rels, seq) == prop_truth(seq)
    n_props = sum(c == StructureClass.PROP for c in classes.values())
    assert calls == n_props * (len(regions) - 1)


@pytest.mark.parametrize("name", SCENES)
def test_map_picks_one_true_supporter_per_region(scenes, name):
    seq, view, regions = scenes[name]
    classes = {o.id: o.cls for o in seq.annotations.objects if o.id in regions}
    rels = infer_support(regions, classes, "map")
    truth = prop_truth(seq)
    props = {a for a, _, _ in truth}
    got = prop_relations(rels, seq)
    assert {a for a, _, _ in got} == props and len(got) == len(props)  # one supporter each
    assert got <= truth


def test_hierarchical_breadth_first_from_target(scenes):
    seq, view, regions = scenes["stack3"]
    classes = {o.id: o.cls for o in seq.annotations.objects if o.id in regions}
    rels, calls = hierarchical_support(regions, classes, 10, load_model("support_mlp"))
    assert set(rels) == {SupportRelation(11, 10, SupportType.BELOW), SupportRelation(12, 11, SupportType.BELOW)}
    # 10 vs {11, 12}; 11 vs {12} (its parent 10 excluded); 12 vs {} (parent 11, grandparent 10)
    assert calls == 3


def test_hierarchical_finds_contents_of_basket(scenes):
    seq, view, regions = scenes["basket_two_bottles"]
    classes = {o.id: o.cls for o in seq.annotations.objects if o.id in regions}
    rels = infer_support(regions, classes, "hierarchical", target=10)
    assert set(rels) == {SupportRelation(11, 10, SupportType.CONTAINMENT),
                         SupportRelation(12, 10, SupportType.CONTAINMENT)}


def test_unknown_method_is_a_config_error(scenes):
    _, _, regions = scenes["stack3"]
    with pytest.raises(ConfigError, match="unknown support inference method"):
        infer_support(regions, {i: StructureClass.PROP for i in regions}, "magic")


def test_view_support_without_pose_uses_dominant_plane(scenes):
    seq, view, _ = scenes["stack3"]
    up = view.pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    no_pose = type(view)(view.color, view.depth, view.intrinsics, None, None, view.name)
    vs = infer_view_support(no_pose, view.labels, method="rules", up=up)
    assert prop_relations(vs.relations, seq) == prop_truth(seq)
    assert vs.classes[1] == StructureClass.FLOOR and vs.classes[4] == StructureClass.FURNITURE


@pytest.mark.parametrize("method", ["rules", "hierarchical", "map"])
def test_real_osd_stack_box_on_box_on_table(shared_data, method):
    from supportmap.datasets.loaders.osd import read_osd_view

    view = read_osd_view(shared_data / "osd" / "test18.pcd")  # no pose: gravity from the dominant plane
    vs = infer_view_support(view, view.labels, method=method)
    props = {i for i, c in vs.classes.items() if c == StructureClass.PROP}
    assert props == {2, 3}
    got = {tuple(r.as_triplet()) for r in vs.relations if r.supported in props}
    assert got == {(2, 1, 1), (3, 2, 1)}  # the table (1) holds box 2, box 2 holds box 3


def test_rules_bottle_showing_above_basket_rim_is_contained():
    from supportmap.inference import features as F
    from supportmap.inference.regions import Region, _extent, _planarity
    from supportmap.inference.rules import rules_support

    def region(rid, pts):
        c = pts.mean(axis=0)
        return Region(rid, len(pts), (0, 0, 1, 1), np.arange(len(pts)), pts, c,
                      float(np.linalg.norm(pts - c, axis=1).max()), 0, {}, {}, {},
                      pts[pts[:, 2] <= pts[:, 2].min() + 0.01], float(pts[:, 2].min()), float(pts[:, 2].max()),
                      0.0, np.array([0.0, 0.0, 1.0]), _planarity(pts), _extent(pts), np.zeros(2), False)

    def box(centre, half, n=8):
        axes = [np.linspace(c - h, c + h, n) for c, h in zip(centre, half)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    rng = np.random.default_rng(1)
    walls = np.concatenate([box((0, 0, 0.005), (0.1, 0.1, 0.005))] +
                           [box((x, 0, 0.08), (0.0, 0.1, 0.08)) for x in (-0.1, 0.1)] +
                           [box((0, y, 0.08), (0.1, 0.0, 0.08)) for y in (-0.1, 0.1)])
    basket = region(1, rng.permutation(walls))  # rim at 0.16 m
    bottle = region(2, box((0, 0, 0.2), (0.03, 0.03, 0.055)))  # visible from 0.145 m: mostly above the rim
    regions = {1: basket, 2: bottle}
    assert F.containment(bottle, basket) < 0.25  # f_cnt alone would call it "below"
    rels = rules_support(regions, {1: StructureClass.PROP, 2: StructureClass.PROP})
    assert SupportRelation(2, 1, SupportType.CONTAINMENT) in rels
    # the same bottle standing on a closed box of the basket's size rests on it from below
    lid = region(3, rng.permutation(np.concatenate([walls, box((0, 0, 0.16), (0.1, 0.1, 0.0))])))
    on_lid = region(2, box((0, 0, 0.215), (0.03, 0.03, 0.055)))
    rels = rules_support({3: lid, 2: on_lid}, {3: StructureClass.PROP, 2: StructureClass.PROP})
    assert SupportRelation(2, 3, SupportType.BELOW) in rels


def _slab_region(rid: int, pts: np.ndarray):
    from supportmap.inference.regions import Region, _extent, _planarity

    c = pts.mean(axis=0)
    return Region(rid, len(pts), (0, 0, 1, 1), np.arange(len(pts)), pts, c,
                  float(np.linalg.norm(pts - c, axis=1).max()), 0, {}, {}, {},
                  pts[pts[:, 2] <= pts[:, 2].min() + 0.01], float(pts[:, 2].min()), float(pts[:, 2].max()),
                  0.0, np.array([1.0, 0.0, 0.0]), _planarity(pts), _extent(pts), np.zeros(2), False)


def _face(theta: float, x0: float = 0.0, w: float = 0.06, h: float = 0.16, n: int = 12) -> np.ndarray:
    """Points of a book's face tilted by ``theta`` from vertical about the y axis, foot at x = x0, top toward +x."""
    s, t = np.meshgrid(np.linspace(0, h, n), np.linspace(-w, w, n), indexing="ij")
    return np.stack([x0 + s.ravel() * np.sin(theta), t.ravel(), s.ravel() * np.cos(theta)], axis=1)


def test_rules_leaning_slab_detected_only_toward_what_it_leans_on():
    from supportmap.inference.rules import _leans_on

    box = _slab_region(2, np.array([[0.12, 0.0, 0.07], [0.2, 0.0, 0.07], [0.16, 0.05, 0.0], [0.16, -0.05, 0.14]]))
    behind = _slab_region(3, np.array([[-0.12, 0.0, 0.07], [-0.2, 0.0, 0.07], [-0.16, 0.05, 0.0],
                                       [-0.16, -0.05, 0.14]]))
    book = _slab_region(1, _face(0.32))  # tilted about 18 degrees, its top toward the box
    lean = (0.9, (0.15, 0.6), 0.015)
    assert _leans_on(book, box, *lean)
    assert not _leans_on(book, behind, *lean)  # it leans away from that one
    upright = _slab_region(4, _face(0.0))
    flat = _slab_region(5, _face(np.pi / 2 - 0.05))  # a plate lying (almost) flat: support from below
    assert not _leans_on(upright, box, *lean) and not _leans_on(flat, box, *lean)
