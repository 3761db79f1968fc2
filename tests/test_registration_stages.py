"""Registration stages one by one: each on a small generated scene or on pairs with a known pose."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from supportmap.datasets.errors import ConfigError
from supportmap.datasets.native import read_sequence
from supportmap.registration.diagnosis import ViewEvidence, registration_warnings
from supportmap.registration.fallbacks import fallback_pairs
from supportmap.registration.gravity import find_support_plane, rotation_between
from supportmap.registration.pairwise import PairReport
from supportmap.registration.posegraph import pose_graph_poses
from supportmap.registration.prepare import prepare_views
from supportmap.registration.consistency import misplaced_views, view_fits
from supportmap.registration.refine import joint_refine, refine_pairs
from supportmap.registration.sequence import align_gravity, candidate_pairs, register_pairs, register_sequence
from supportmap.registration.settings import RegistrationSettings, pair_keywords


from conftest import rigid  # noqa: E402 - shared test helpers
from conftest import transform_error as error  # noqa: E402


def truth(views, i: int, j: int) -> np.ndarray:
    """The ground-truth pose of view j in view i's camera frame."""
    return np.linalg.inv(views[i].pose) @ views[j].pose


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The first 3 views of a generated 10-view circle, 36 degrees apart (ground-truth poses known)."""
    from supportmap.datasets.synthetic import generate_sequence

    out = generate_sequence(tmp_path_factory.mktemp("stages") / "scene", seed=1, n_views=10, templates=0)
    return read_sequence(out).views[:3]


@pytest.fixture(scope="module")
def prepared(scene):
    return prepare_views(scene, RegistrationSettings(workers=1))


# settings


def test_settings_factory_refuses_an_unknown_keyword_and_names_the_near_one():
    with pytest.raises(ConfigError, match=r"'voxel_sise' \(did you mean 'voxel_size'\?\)"):
        RegistrationSettings.from_keywords(voxel_sise=0.02)
    with pytest.raises(ConfigError, match="unknown keyword 'voxel_sise'"):
        register_sequence([], False, voxel_sise=0.02)
    assert RegistrationSettings.from_keywords(voxel_size=0.02).voxel_size == 0.02


def test_settings_refuse_a_backend_or_solver_that_does_not_exist():
    with pytest.raises(ConfigError, match="unknown registration backend 'nope'"):
        RegistrationSettings(backend="nope")
    with pytest.raises(ConfigError, match="photometric must be true, false or 'auto'"):
        RegistrationSettings(photometric="sometimes")


def test_register_sequence_shows_every_setting_as_a_keyword_with_its_default():
    params = inspect.signature(register_sequence).parameters
    for f in dataclasses.fields(RegistrationSettings):
        assert params[f.name].default == f.default, f.name
    assert list(params)[:3] == ["views", "circular", "backend"]


def test_pair_keywords_name_the_settings_they_come_from():
    kw = pair_keywords(RegistrationSettings(ratio_test=0.6, min_inliers=7, backend="kiss-icp"))
    assert kw["ratio_test"] == 0.6 and kw["min_inliers"] == 7 and kw["icp_backend"] == "kiss-icp"


# 1. per-view preparation


def test_prepare_views_measures_what_each_view_brings(scene):
    blank = dataclasses.replace(scene[1], depth=np.zeros_like(scene[1].depth))
    prep = prepare_views([scene[0], blank], RegistrationSettings(workers=1))
    e = prep.evidence
    assert e.cloud_points[0] > 1000 and e.cloud_points[1] == 0
    assert e.problems[0] == "" and "too few valid depth points" in e.problems[1]
    assert prep.unusable == {1} and e.judged == [0]
    assert e.n_features[0] >= e.min_features == 30


# 2. candidate pairs and pairwise registration


def test_candidate_pairs_close_the_loop():
    assert candidate_pairs(4, False, extra_edges=0) == [(0, 1), (1, 2), (2, 3)]
    assert candidate_pairs(4, True, extra_edges=0) == [(0, 1), (1, 2), (2, 3), (3, 0)]
    assert candidate_pairs(4, True, extra_edges=1) == [(0, 1), (1, 2), (2, 3), (0, 2), (1, 3), (3, 0), (2, 0), (3, 1)]


def test_register_pairs_recovers_the_known_relative_poses(scene, prepared):
    pairs, cache = register_pairs(scene, prepared, False, RegistrationSettings(workers=1))
    assert [(p.i, p.j) for p in pairs] == [(0, 1), (1, 2)]
    for p in pairs:
        assert not p.failed, p.reason
        deg, metres = error(p.transform, truth(scene, p.i, p.j))
        assert deg < 1.0 and metres < 0.01, (p.i, p.j, deg, metres)
    assert {id(p) for p in pairs} == set(cache)   # colour scores computed as the pairs registered


# 3. fallbacks


def test_fallbacks_recover_a_failed_neighbour_by_relaxed_matching(scene, prepared):
    failed = [PairReport(0, 1, reason="no match"), PairReport(1, 2, reason="no match")]
    s = RegistrationSettings(workers=1, global_fallback=False, levelled_views=0)
    pairs = fallback_pairs(scene, prepared, failed, False, s)
    got = {(p.i, p.j): p for p in pairs if not p.failed}
    assert (0, 1) in got and got[0, 1].method == "sift-icp-relaxed"
    deg, metres = error(got[0, 1].transform, truth(scene, 0, 1))
    assert deg < 1.0 and metres < 0.01, (deg, metres)


# 4. refinement


def test_refinement_pulls_a_perturbed_neighbour_back_to_the_truth(scene, prepared):
    t = truth(scene, 0, 1)
    off = t @ rigid([0.0, 0.004, 0.0], [0.006, -0.004, 0.0])
    p = PairReport(0, 1, transform=off, failed=False)
    s = RegistrationSettings(workers=1, photometric=True, levelled_views=0)
    prep = prepare_views(scene[:2], s)
    refine_pairs(scene[:2], prep, [p], s)
    before, after = error(off, t), error(p.transform, t)
    assert p.method.endswith("-photometric")
    assert after[1] < 0.5 * before[1] and after[1] < 0.003, (before, after)


# 5. pose graph with the edge check


def test_pose_graph_fails_the_one_wrong_edge_and_keeps_the_true_poses():
    poses = [rigid([0, 0.3 * k, 0], [0.4 * k, 0, 0.05 * k]) for k in range(4)]
    info = np.diag([1e4] * 3 + [1e5] * 3)

    def edge(i, j, wrong=None, fitness=0.4):
        t = np.linalg.inv(poses[i]) @ poses[j]
        return PairReport(i, j, transform=t if wrong is None else t @ wrong, information=info, failed=False,
                          fitness=fitness)

    pairs = [edge(0, 1), edge(1, 2), edge(2, 3), edge(0, 2), edge(1, 3),
             edge(0, 3, wrong=rigid([0, 0.17, 0], [0.05, 0, 0]), fitness=0.2)]
    raw, out = pose_graph_poses([None] * 4, pairs, [], [], overlap_edges=0)
    assert [(p.i, p.j) for p in out if p.failed] == [(0, 3)]
    assert out[-1].reason.startswith("disagrees with the other pairs by")
    for k in range(4):
        deg, metres = error(raw[k], poses[k])
        assert deg < 0.1 and metres < 0.001, (k, deg, metres)


# 6. gravity


def test_gravity_finder_levels_a_tilted_plane_with_boxes_on_it():
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-0.5, 0.5, (6000, 2)), rng.normal(0, 0.002, 6000)]
    box = np.c_[rng.uniform(-0.1, 0.1, (1500, 2)), rng.uniform(0.0, 0.2, 1500)]   # a column on the table
    world = np.r_[table, box]
    tilt = rigid([0.35, 0.0, 0.1], [0.0, 0.0, 1.5])[:3, :3]      # about 20 degrees off the camera's up
    up = np.array([0.0, -1.0, 0.0])                             # the camera's image up
    to_cam = rotation_between(np.array([0.0, 0.0, 1.0]), up)
    pts = world @ (tilt @ to_cam).T + np.array([0.0, 0.3, 1.5])
    true_up = tilt @ to_cam @ np.array([0.0, 0.0, 1.0])
    found = find_support_plane(pts, up, np.zeros(3))
    assert found is not None and found.area > 0.5
    n = found.plane[:3]
    assert np.degrees(np.arccos(np.clip(n @ true_up, -1, 1))) < 1.0
    level = rotation_between(n, np.array([0.0, 0.0, 1.0]))
    assert np.allclose(level @ n, [0.0, 0.0, 1.0], atol=1e-9)


def test_align_gravity_from_a_given_down_vector_and_off():
    raw = [np.eye(4), rigid([0, 0.5, 0], [1, 0, 0])]
    g = align_gravity([], raw, gravity_vector=(0.0, 1.0, 0.0))   # down is the camera's +y
    assert np.allclose(g[:3, :3] @ np.array([0.0, -1.0, 0.0]), [0.0, 0.0, 1.0])
    assert np.array_equal(align_gravity([], raw, enabled=False), np.eye(4))


# warnings


def test_warnings_are_written_from_the_measured_facts(scene):
    turned = PairReport(0, 1, transform=rigid([0, np.radians(80), 0], [0.5, 0, 0]), failed=False)
    lost = PairReport(1, 2, reason="too few RANSAC inliers (3 of 40 matches, 10 needed)", matches=40, inliers=3)
    evidence = ViewEvidence(["", "", ""], [5000] * 3, [500] * 3, [0, 1, 2], 100, 30)
    graph = [np.eye(4), np.eye(4), None]
    w = registration_warnings(scene, False, [turned, lost], graph, graph, evidence=evidence, min_inliers=10,
                              wide_angle_deg=60.0, focal=[("fx", 1.3, 90, 40)])
    assert any(x.startswith(f"views {scene[0].name} and {scene[1].name} are 80 degrees apart") for x in w)
    assert any(x.startswith("camera intrinsics look wrong: registration residuals are lowest with fx x 1.30")
               for x in w)
    assert f"pair {scene[1].name} -> {scene[2].name} failed: too few RANSAC inliers (3 of 40 matches, 10 needed)" in w
    # the lost view's measured cause follows its name: its one pair failed RANSAC
    assert any(x.startswith(f"view {scene[2].name} could not be registered and is left out of the map: it had "
                            "too little overlap with the other views") for x in w), w
    assert not any(x.startswith("kept ") for x in w)          # 2 of 3 kept: no loss summary
    w = registration_warnings(scene, False, [lost], [np.eye(4), None, None], [np.eye(4), None, None],
                              evidence=evidence, min_inliers=10, wide_angle_deg=60.0)
    assert w[0].startswith("kept 1 of 3 views"), w[0]


def test_warnings_name_a_view_the_per_view_check_left_out_and_why(scene):
    evidence = ViewEvidence(["", "", ""], [5000] * 3, [500, 500, 40], [0, 1, 2], 100, 30)
    kept = PairReport(0, 1, transform=truth(scene, 0, 1), failed=False)
    graph = [np.eye(4), truth(scene, 0, 1), None]
    why = "its depth contradicts view 000000's at the final poses (40% ...): placed wrong"
    w = registration_warnings(scene, False, [kept], graph, graph, evidence=evidence, min_inliers=10,
                              wide_angle_deg=60.0, left_out={2: why})
    msg = next(x for x in w if x.startswith(f"view {scene[2].name} "))
    assert "left out of the map by the per-view check" in msg and why in msg, msg
    assert "few SIFT features with depth (40, 30 needed)" in msg, msg


# global refinement and the per-view check (views far apart)

@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """A generated 4-view circle, 90 degrees between views, and its ground-truth poses from view 0."""
    from supportmap.datasets.synthetic import generate_sequence

    out = generate_sequence(tmp_path_factory.mktemp("wide") / "scene", seed=3, n_views=4, templates=0)
    views = read_sequence(out).views
    return views, {k: truth(views, 0, k) for k in range(len(views))}


def test_joint_refinement_pulls_a_view_centimetres_off_back(wide):
    views, poses = wide
    start = dict(poses)
    start[3] = poses[3] @ rigid([np.radians(0.7), 0.0, 0.0], [0.0, 0.015, 0.01])   # 0.7 degrees / 1.8 cm off
    assert error(start[3], poses[3])[1] > 0.015
    fit = joint_refine(views, start, 0)
    # measured: view 3 back within 0.15 deg / 1 mm, the others within 0.3 deg / 6 mm (from the truth the
    # views settle within 0.2 deg / 4 mm of it: the geometric term's floor)
    assert error(fit.poses[3], poses[3])[0] < 0.4 and error(fit.poses[3], poses[3])[1] < 0.005
    for k in (1, 2):
        deg, metres = error(fit.poses[k], poses[k])
        assert deg < 0.6 and metres < 0.01, (k, deg, metres)


def test_per_view_check_leaves_out_a_misplaced_view_and_keeps_the_true_ones(wide):
    views, poses = wide
    true_fits = view_fits(views, poses)
    assert misplaced_views(views, poses, keep={0}, fits=true_fits) == {}
    assert max(true_fits[3].violation.values()) < 0.15
    moved = dict(poses)
    moved[3] = rigid([0.0, 0.0, np.radians(2.0)], [0.03, 0.0, 0.0]) @ poses[3]   # 2 degrees / 3 cm off
    fits = view_fits(views, moved)
    # measured: 0.17-0.20 of the points it shares with views 0 and 2 in their free space (tune scenes: 0.4-0.8
    # at 3-5 cm; at most 0.11 when right)
    assert sum(v > 0.15 for v in fits[3].violation.values()) >= 2, fits[3]
    out = misplaced_views(views, moved, keep={0}, fits=fits)
    assert list(out) == [3] and "placed wrong" in out[3], out
