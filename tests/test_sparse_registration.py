"""Sparse captures: views 90 degrees and more apart register by the levelled wide-baseline search, or are named."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from supportmap.registration import register_sequence
from supportmap.registration.metrics import pose_errors


@pytest.fixture(scope="module")
def circle4(tmp_path_factory):
    """A generated 4-view circle, 90 degrees between views (SIFT registers at most one neighbour pair)."""
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.synthetic import generate_sequence

    return read_sequence(generate_sequence(tmp_path_factory.mktemp("c4") / "scene", seed=3, n_views=4, templates=0))


@pytest.fixture(scope="module")
def sparse_scene(tmp_path_factory):
    """Scene 0 of the sparse domain's tuning set (dataset seed 5200): 7 views 34-115 degrees apart."""
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.synthetic import generate_sequence
    from supportmap.datasets.synthetic.writer import scene_seed

    out = generate_sequence(tmp_path_factory.mktemp("sparse") / "scene", seed=scene_seed(5200, 0), n_views=8,
                            domain="sparse", templates=0)
    return read_sequence(out)


def _within(res, views, deg: float = 1.0, metres: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    rot, trans = pose_errors(res.poses, [v.pose for v in views])
    assert rot.max() < deg and trans.max() < metres, (rot, trans)
    return rot, trans


def test_four_views_90_degrees_apart_all_register(circle4):
    views = circle4.views
    res = register_sequence(views, circle4.circular)
    assert res.failed_views == [], res.warnings
    # measured: max 0.20 deg / 3.6 mm; 3 of the 4 neighbour pairs by the levelled search
    _within(res, views)
    assert any(p.method.startswith("levelled") and not p.failed for p in res.pairs)


def test_sparse_domain_scene_registers_within_limits(sparse_scene):
    res = register_sequence(sparse_scene.views, sparse_scene.circular)
    assert res.failed_views == [], res.warnings
    _within(res, sparse_scene.views)   # measured: max 0.09 deg / 1.4 mm


def test_biased_wide_pairs_are_pulled_into_place_by_the_global_refinement(tmp_path):
    """Tune scene 5 (seed 5200): 5 views, wide SIFT pairs biased by centimetres (before the global
    refinement: every view kept, worst 0.85 deg / 2.1 cm off)."""
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.synthetic import generate_sequence
    from supportmap.datasets.synthetic.writer import scene_seed

    seq = read_sequence(generate_sequence(tmp_path / "scene", seed=scene_seed(5200, 5), n_views=8, domain="sparse",
                                          templates=0))
    res = register_sequence(seq.views, seq.circular)
    assert res.failed_views == [] and res.left_out == {}, res.warnings
    assert "global_refine" in res.seconds and "view_check" in res.seconds
    _within(res, seq.views)   # measured: max 0.50 deg / 0.71 cm


def test_a_view_of_another_scene_is_left_out_by_name(circle4, sparse_scene):
    foreign = dataclasses.replace(sparse_scene.views[0], name="foreign-view")
    views = [*circle4.views[:2], foreign, *circle4.views[2:]]
    res = register_sequence(views, True)
    assert res.failed_views == [2], res.warnings
    assert any("foreign-view" in w and "left out" in w for w in res.warnings), res.warnings
    # and its measured cause follows its name (measured: its SIFT pairs found no RANSAC inlier)
    assert any(w.startswith("view foreign-view could not be registered and is left out of the map: it had too "
                            "little overlap") for w in res.warnings), res.warnings
    kept = [k for k in range(len(views)) if k != 2]
    rot, trans = pose_errors([res.poses[k] for k in kept], [views[k].pose for k in kept])
    assert rot.max() < 1.0 and trans.max() < 0.01, (rot, trans)
