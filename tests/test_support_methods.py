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


# ---------------------------------------------------------------- pruning pairs by feature bounds

def _tiny_model() -> dict:
    """A 1-input, 1-hidden-unit MLP: the hidden unit is sigmoid(x), logit(below) - logit(none) = 4 h - 2."""
    from supportmap.inference.features import PAIR_FEATURES

    n = len(PAIR_FEATURES)
    w1 = np.zeros((n, 1))
    w1[0, 0] = 1.0
    return {"w1": w1, "b1": np.zeros(1), "w2": np.array([[0.0, 4.0, 0.0, 0.0]]), "b2": np.array([0.0, -2.0, -9, -9]),
            "mean": np.zeros(n), "scale": np.ones(n), "classes": np.arange(4)}


def test_mlp_interval_bound_on_a_tiny_model():
    from supportmap.inference.hierarchical import mlp_margins, mlp_probabilities, mlp_surely_unrelated

    m = _tiny_model()
    n = m["w1"].shape[0]
    lo, hi = np.zeros((3, n)), np.zeros((3, n))
    lo[:, 0], hi[:, 0] = [-3.0, -3.0, 1.0], [-1.0, 1.0, 2.0]  # h < 1/2 on the first row only
    assert mlp_surely_unrelated(m, lo, hi).tolist() == [True, False, False]
    # the margin is exact at the worst corner: 2 - 4 sigmoid(-1)
    assert mlp_margins(m, lo, hi)[0, 0] == pytest.approx(2 - 4 / (1 + np.exp(1.0)))
    # sampled feature vectors inside a proven box all come out "not related"
    x = np.zeros((50, n))
    x[:, 0] = np.linspace(-3.0, -1.0, 50)
    assert (mlp_probabilities(m, x).argmax(axis=1) == 0).all()


def _pairwise_reference(regions, classes, model):
    """The classifier over all pairs with every feature computed (no pruning)."""
    from supportmap.inference.features import FLOOR
    from supportmap.inference.hierarchical import floor_region, pair_probabilities

    floor = floor_region(classes, regions)
    out = []
    for i in sorted(regions):
        c = classes.get(i, StructureClass.PROP)
        if c == StructureClass.FLOOR:
            continue
        if c != StructureClass.PROP:
            out.append(SupportRelation(i, floor, SupportType.BELOW))
            continue
        cands = [j for j in sorted(regions) if j != i] + ([FLOOR] if floor == FLOOR else [])
        prob = pair_probabilities(regions, [(i, j) for j in cands], model)
        found = [(j, int(p.argmax())) for j, p in zip(cands, prob) if p.argmax() != 0]
        if not found:
            k = int((1.0 - prob[:, 0]).argmax())
            found = [(cands[k], 1 + int(prob[k, 1:].argmax()))]
        score = {j: 1.0 - prob[cands.index(j), 0] for j, _ in found}
        out += [SupportRelation(i, j, SupportType(t)) for j, t in sorted(found, key=lambda jt: -score[jt[0]])]
    return out


def test_pruned_pairs_are_unrelated_and_results_unchanged(circular_scene):
    from supportmap.inference.hierarchical import pair_probabilities, pairwise_support, related_probabilities
    from supportmap.inference.structure import classify_structure

    model = load_model("support_mlp")
    seq = read_sequence(circular_scene)
    pruned = 0
    for view in seq.views[:2]:
        regions = compute_regions(view, view.labels)
        classes = classify_structure(regions)
        pairs = [(a, b) for a in sorted(regions) for b in sorted(regions) if a != b]
        prob, exact, p0_low = related_probabilities(regions, pairs, model)
        full = pair_probabilities(regions, pairs, model)
        assert np.array_equal(prob.argmax(axis=1), full.argmax(axis=1))
        assert np.allclose(prob[exact], full[exact], atol=1e-12)
        assert np.all(p0_low <= full[:, 0] + 1e-12)
        pruned += int((~exact).sum())
        assert pairwise_support(regions, classes, model)[0] == _pairwise_reference(regions, classes, model)
    assert pruned > 0


def test_load_models_reads_a_trained_folder_and_rejects_a_missing_one(tmp_path):
    from supportmap.datasets.errors import NotBuiltError
    from supportmap.inference.structure import MODELS
    from supportmap.inference.support import load_models

    assert load_models(None) == (None, None)
    with pytest.raises(ConfigError, match="not a folder"):
        load_models(tmp_path / "absent")
    with pytest.raises(NotBuiltError, match="support_mlp.npz"):
        load_models(tmp_path)
    for name in ("support_mlp", "structure"):
        (tmp_path / f"{name}.npz").write_bytes((MODELS / f"{name}.npz").read_bytes())
    support, structure = load_models(tmp_path)
    shipped = load_model("support_mlp")
    assert set(support) == set(shipped) and all(np.array_equal(support[k], shipped[k]) for k in shipped)
    assert "coef" in structure


def test_rule_thresholds_reach_procedure_2(scenes):
    seq, view, _ = scenes["leaning_book"]
    default = infer_view_support(view, view.labels, method="rules").relations
    assert any(r.type == SupportType.SIDE for r in default)  # the book leans on its neighbour
    # f_depth never reaches 2: no region is in contact from the side, the rest is unchanged
    no_side = infer_view_support(view, view.labels, method="rules", rule_thresholds={"depth_min": 2.0}).relations
    assert not any(r.type == SupportType.SIDE for r in no_side)
    assert [r for r in default if r.type != SupportType.SIDE] == no_side
    # None: the default, for beta1 and beta2 the shipped model's learned f_depth logistic
    same = infer_view_support(view, view.labels, method="rules", rule_thresholds={"beta1": None, "beta2": None,
                                                                                  "depth_min": None}).relations
    assert same == default


def test_rule_thresholds_unknown_name_is_a_config_error(scenes):
    _, view, _ = scenes["stack3"]
    with pytest.raises(ConfigError, match=r"'overlap_mni'.*overlap_min, gap_tol"):
        infer_view_support(view, view.labels, method="rules", rule_thresholds={"overlap_mni": 0.2})
