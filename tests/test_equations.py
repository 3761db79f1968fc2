"""Each thesis equation (eqs. 2.1-2.5) in one function, and the bounded and batched forms agree with it.

The bounds (features.pair_bounds) are checked to hold, widened by their tolerance, never to equal the
scalar features bit for bit; the batched d_perp (features.prepare_sides) to agree with the one-side one.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_features import FLOOR_BOX, box_points, region_from_points, render_boxes

from supportmap.datasets.errors import ConfigError, DataFormatError
from supportmap.inference import features as F
from supportmap.inference.regions import compute_regions


# ---------------------------------------------------------------- the equations on plain numbers

def test_f_p_is_distance_over_summed_radii_on_floats_and_arrays():
    assert F.f_p(3.5, 0.5, 1.0) == pytest.approx(3.5 / 1.5)
    np.testing.assert_allclose(F.f_p(np.array([1.0, 3.0]), np.array([0.5, 1.0]), np.array([0.5, 2.0])), [1.0, 1.0])
    a = region_from_points(1, [[0, 0, 0], [1, 0, 0]])  # centroid (0.5, 0, 0), radius 0.5
    b = region_from_points(2, [[3, 0, 0], [5, 0, 0]])  # centroid (4, 0, 0), radius 1
    assert F.proximity(a, b) == pytest.approx(F.f_p(3.5, 0.5, 1.0))


def test_f_depth_is_the_logistic_of_d_perp_with_its_midpoint_at_3_cm():
    # the defaults: beta1 d + beta2 = 0 at d = 4.5 / 150 = 3 cm
    assert F.f_depth(0.03) == pytest.approx(0.5)
    assert F.f_depth(0.0) == pytest.approx(1 / (1 + np.exp(-4.5)))
    d = np.linspace(0.0, 0.2, 21)
    f = F.f_depth(d, -100.0, 4.0)
    assert np.all(np.diff(f) < 0) and f[0] > 0.98 and f[-1] < 1e-6  # contact near 1, depth edge near 0
    np.testing.assert_allclose(f, [F.f_depth(float(x), -100.0, 4.0) for x in d], rtol=1e-12)
    assert F.depth_betas(None) == (F.DEPTH_BETA1, F.DEPTH_BETA2) == (-150.0, 4.5)
    assert F.depth_betas({"beta1": np.float64(-90.0), "beta2": np.float64(3.0)}) == (-90.0, 3.0)


def test_f_stab_table_on_flags_and_arrays():
    assert [int(F.f_stab(i, j)) for i, j in ((True, False), (False, True), (True, True), (False, False))] == \
        [-1, 1, 0, 0]
    np.testing.assert_array_equal(F.f_stab(np.array([True, False, True, False]), np.array([False, True, True, False])),
                                  [-1, 1, 0, 0])


def leaning_slab():
    """A slab whose base is at x in [0, 0.05] but whose mass leans out to x = 0.6: unstable."""
    base = box_points((0.025, 0, 0.005), (0.025, 0.05, 0.005), n=5)
    arm = box_points((0.4, 0, 0.3), (0.2, 0.05, 0.05), n=8)
    return region_from_points(2, np.concatenate([base, arm]))


def test_region_features_call_the_equations():
    upright = region_from_points(1, box_points((0, 0, 0.2), (0.1, 0.1, 0.2)))
    leaning = leaning_slab()
    for a, b in ((upright, leaning), (leaning, upright), (upright, upright)):
        assert F.relative_stability(a, b) == F.f_stab(F.is_stable(a), F.is_stable(b))
    assert F.relative_stability(leaning, upright) == 1


def test_is_stable_cache_keeps_margin_and_sweep_apart():
    leaning = leaning_slab()  # its centroid ~0.3 m beyond its base
    assert not F.is_stable(leaning)
    assert F.is_stable(leaning, margin=1.0)  # a 1 m tolerance takes it in: not the value cached above
    assert not F.is_stable(leaning)
    assert F.relative_stability(leaning, leaning, margin=1.0) == 0


def test_vertical_gap_cache_keeps_max_points_apart():
    cup = region_from_points(1, box_points((0, 0, 0.35), (0.04, 0.04, 0.05), n=6))
    # a stand whose points under the cup rise from 0 to 0.3 m: with few points thinned the gap differs
    z = np.linspace(0.0, 0.3, 400)
    stand = region_from_points(2, np.column_stack([np.zeros_like(z), np.zeros_like(z), z]))
    coarse = F.vertical_gap(cup, stand, max_points=2)  # 2 thinned points: fewer than 3 near, so b's z_max
    fine = F.vertical_gap(cup, stand, max_points=600)  # the 95th percentile of the heights under the cup
    assert coarse == pytest.approx(0.0, abs=1e-9)
    assert fine == pytest.approx(0.3 - np.percentile(z, 95), abs=1e-3)  # 1.5 cm, not the cached 0
    assert F.vertical_gap(cup, stand, max_points=2) == coarse


# ---------------------------------------------------------------- the support feature vector, by name

def test_feature_vector_is_built_by_name_and_refuses_missing_or_unknown_names():
    values = {name: float(k) for k, name in enumerate(F.PAIR_FEATURES)}
    shuffled = dict(reversed(list(values.items())))
    np.testing.assert_array_equal(F.feature_vector(shuffled), np.arange(len(F.PAIR_FEATURES)))
    del values["touching"]
    with pytest.raises(ValueError, match=r"missing \['touching'\], unknown \['touchng'\]"):
        F.feature_vector({**values, "touchng": 1.0})
    assert F.COLUMN["depth_boundary"] == F.PAIR_FEATURES.index("depth_boundary")


def test_support_features_of_the_unseen_floor_by_name():
    cup = region_from_points(1, box_points((0, 0, 0.05), (0.04, 0.04, 0.05), n=6))
    x = dict(zip(F.PAIR_FEATURES, F.support_features({1: cup}, 1, F.FLOOR)))
    assert x["proximity"] == F.FP_CAP and x["virtual_floor"] == 1.0 and x["depth_boundary"] == 0.0
    assert x["vertical_gap"] == pytest.approx(cup.z_min - cup.ground_z) and x["touching"] == 1.0


def test_depth_boundary_is_f_depth_of_d_perp(scene_regions):
    pairs = [(a, b) for a in scene_regions for b in scene_regions[a].boundary_length if b in scene_regions]
    assert len(pairs) > 3
    for a, b in pairs:
        ra, rb = scene_regions[a], scene_regions[b]
        d = F.d_perp(ra, rb)
        want = 0.0 if d is None else F.f_depth(d, -100.0, 4.0)
        assert F.depth_boundary(ra, rb, beta1=-100.0, beta2=4.0) == pytest.approx(want, rel=1e-12, abs=1e-15)


# ---------------------------------------------------------------- the bounds and the batched d_perp

@pytest.fixture(scope="module")
def scene_regions(circular_scene) -> dict:
    """Regions of the first view of the generated circular scene (ground-truth labels)."""
    from supportmap.datasets.native import read_sequence

    view = read_sequence(circular_scene).views[0]
    return compute_regions(view, view.labels)


def test_pair_bounds_hold_the_features_of_every_pair(scene_regions):
    regions = scene_regions
    pairs = [(a, b) for a in sorted(regions) for b in sorted(regions) + [F.FLOOR] if a != b]
    lo, hi = F.pair_bounds(regions, pairs, beta1=-100.0, beta2=4.0)
    x = np.stack([F.support_features(regions, a, b, beta1=-100.0, beta2=4.0) for a, b in pairs])
    # the bounds hold by construction: widened outward beyond the last-bit differences between the
    # vectorised arithmetic of the bounds and the scalar one of the features (norms, logs: by CPU)
    assert np.all(lo <= x) and np.all(x <= hi)
    p = F.PAIR_FEATURES.index("proximity")  # widened well beyond rounding even where it is exact
    assert np.all(x[:, p] - lo[:, p] > 1e-12 * x[:, p]) and np.all(hi[:, p] - x[:, p] > 1e-12 * x[:, p])
    tight = np.flatnonzero(np.all(hi - lo <= 1e-6 * (1 + np.abs(x)), axis=1))
    assert 0 < len(tight) < len(pairs)  # far pairs and the unseen floor are exact, near ones are not
    np.testing.assert_allclose(lo[tight], x[tight], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(hi[tight], x[tight], rtol=1e-8, atol=1e-10)
    # the costly features of near pairs are open, the cheap ones (f_p, heights, f_br, f_stab) exact
    cheap = [F.PAIR_FEATURES.index(n) for n in ("proximity", "boundary_ratio_ab", "relative_stability",
                                               "height_difference", "touching")]
    np.testing.assert_allclose(lo[:, cheap], x[:, cheap], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(hi[:, cheap], x[:, cheap], rtol=1e-8, atol=1e-10)
    open_rows = np.setdiff1d(np.arange(len(pairs)), tight)
    assert np.all((hi - lo)[open_rows].max(axis=1) > 1e-3)  # what is open is open by far more than the slack


def test_box_bounds_of_containment_overlap_and_vertical_gap(scene_regions):
    regions = scene_regions
    closer = 0
    for a in regions.values():
        for b in regions.values():
            if a.id == b.id:
                continue
            assert F.containment(a, b) <= F.containment_bound(a, b)
            assert F.horizontal_overlap(a, b) <= F.overlap_bound(a, b)
            g_lo, g_hi = F.vertical_gap_bounds(a, b)
            assert g_lo <= F.vertical_gap(a, b) <= g_hi
            closer += g_hi - g_lo < 0.05
    assert closer > 0  # the bounds are tight for some pairs, or they would save nothing
    # a box resting on another: contained nowhere, gap within the bounds around zero
    view = render_boxes([FLOOR_BOX, (4, (0.0, 0.3, 0.1), (0.1, 0.1, 0.1)), (3, (0.0, 0.3, 0.25), (0.06, 0.06, 0.05))])
    r = compute_regions(view, view.labels)
    assert F.containment_bound(r[3], r[4]) < 0.2
    g_lo, g_hi = F.vertical_gap_bounds(r[3], r[4])
    assert g_lo <= 0.015 and g_hi >= -0.015


def test_prepare_sides_gives_the_one_side_values(circular_scene):
    from supportmap.datasets.native import read_sequence

    view = read_sequence(circular_scene).views[0]
    one, many = compute_regions(view, view.labels), compute_regions(view, view.labels)
    pairs = sorted({(min(i, j), max(i, j)) for i in one for j in one[i].boundary_length if j in one})
    assert len(pairs) > 3
    F.prepare_sides([(many[i], many[j]) for i, j in pairs])
    computed = 0
    for i, j in pairs:
        for r, o in ((i, j), (j, i)):
            key = ("side", o, 0.25, 12, 200)
            assert key in many[r].extra  # cached by the batch: d_perp does no further work
            # border and band points fetched in one batch are those of the lazy access
            np.testing.assert_allclose(many[r].border[o], one[r].border[o], rtol=0, atol=1e-12)
            np.testing.assert_allclose(many[o].band[r], one[o].band[r], rtol=0, atol=1e-12)
            want, got = F._side(one[r], one[o], 0.25, 12, 200), many[r].extra[key]
            assert (want is None) == (got is None)
            if want is not None:
                computed += 1
                assert got == pytest.approx(want, abs=1e-12)
        assert F.d_perp(many[i], many[j]) == pytest.approx(F.d_perp(one[i], one[j]), abs=1e-12)
    assert computed > 3


# ---------------------------------------------------------------- models and Procedure 2's thresholds by name

def test_shipped_models_read_the_features_this_version_computes():
    from supportmap.inference.structure import STRUCTURE_FEATURES, load_model

    assert tuple(load_model("support_mlp")["features"].tolist()) == F.PAIR_FEATURES
    assert tuple(load_model("structure")["features"].tolist()) == STRUCTURE_FEATURES


def test_model_with_other_feature_names_is_refused_naming_file_and_column(tmp_path):
    from supportmap.inference.structure import load_model

    shipped = load_model("support_mlp")
    swapped = list(F.PAIR_FEATURES)
    swapped[0], swapped[1] = swapped[1], swapped[0]
    path = tmp_path / "support_mlp.npz"
    np.savez(path, **{**shipped, "features": np.asarray(swapped)})
    with pytest.raises(DataFormatError, match=r"support_mlp\.npz.*column 0 is 'depth_boundary' where this "
                                              r"version has 'proximity'"):
        load_model("support_mlp", path)
    renamed = tmp_path / "renamed" / "support_mlp.npz"
    renamed.parent.mkdir()
    np.savez(renamed, **{**shipped, "features": np.asarray(["f_p"] + list(F.PAIR_FEATURES[1:]))})
    with pytest.raises(DataFormatError, match=r"lacks \['proximity'\].*has \['f_p'\]"):
        load_model("support_mlp", renamed)


def test_model_without_names_is_checked_by_its_width(tmp_path):
    from supportmap.inference.structure import load_model

    shipped = {k: v for k, v in load_model("support_mlp").items() if k != "features"}
    ok = tmp_path / "ok" / "support_mlp.npz"
    ok.parent.mkdir()
    np.savez(ok, **shipped)
    assert load_model("support_mlp", ok)["w1"].shape[0] == len(F.PAIR_FEATURES)
    narrow = tmp_path / "narrow" / "support_mlp.npz"
    narrow.parent.mkdir()
    np.savez(narrow, **{**shipped, "mean": shipped["mean"][:-1]})
    with pytest.raises(DataFormatError, match=r"narrow/support_mlp\.npz.*reads 18 features where this version "
                                              r"computes 19"):
        load_model("support_mlp", narrow)


def test_rule_thresholds_are_procedure_2s_names():
    from supportmap.inference import rules

    assert tuple(rules.RULE_THRESHOLDS) == (
        "overlap_min", "gap_tol", "prox_max", "br_keep", "cnt_min", "depth_min", "sink_min", "sink_overlap",
        "beta1", "beta2", "lean_planarity", "lean_tilt", "lean_min")
    assert rules.RULE_THRESHOLDS["beta1"] is None and rules.RULE_THRESHOLDS["cnt_min"] == rules.CNT_MIN  # None: learned, else the thesis values
    assert rules.check_rule_thresholds({"cnt_min": 0.3}) == {"cnt_min": 0.3}
    assert rules.check_rule_thresholds({"beta1": None, "beta2": None, "gap_tol": 0.02}) == {"gap_tol": 0.02}
    with pytest.raises(ConfigError, match="'cnt_mn'"):
        rules.check_rule_thresholds({"cnt_mn": 0.3})


def test_fit_depth_logistic_falls_back_to_the_defaults_on_one_class():
    pytest.importorskip("sklearn")
    from supportmap.inference.training import fit_depth_logistic

    assert fit_depth_logistic(np.array([0.01, 0.02]), np.array([1, 1])) == (F.DEPTH_BETA1, F.DEPTH_BETA2)
    d = np.concatenate([np.linspace(0.0, 0.02, 20), np.linspace(0.06, 0.1, 20)])
    beta1, beta2 = fit_depth_logistic(d, np.r_[np.ones(20, int), np.zeros(20, int)])
    assert beta1 < 0 and F.f_depth(0.0, beta1, beta2) > 0.5 > F.f_depth(0.1, beta1, beta2)


def test_newly_trained_support_model_stores_its_feature_names(tmp_path):
    pytest.importorskip("sklearn")
    from supportmap.inference.hierarchical import train_support_mlp
    from supportmap.inference.structure import load_model

    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, len(F.PAIR_FEATURES)))
    model = train_support_mlp(x, (x[:, F.COLUMN["proximity"]] < 0).astype(int), max_iter=50)
    path = tmp_path / "support_mlp.npz"
    np.savez(path, **model)
    assert tuple(load_model("support_mlp", path)["features"].tolist()) == F.PAIR_FEATURES
