"""Photometric refinement: a perturbed pose pulled back to the truth, bad starts refused, when it runs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from supportmap.datasets.errors import ConfigError, DataFormatError
from supportmap.datasets.native import read_sequence
from supportmap.registration import register_sequence
from supportmap.registration.photometric import photometric_refine_sparse, select_pixels
from test_registration import rigid as _rigid
from test_registration import transform_error as error


def rigid(rotvec_deg, t) -> np.ndarray:
    """4x4 rigid transform from a rotation vector in degrees and a translation."""
    return _rigid(np.radians(rotvec_deg), t)


@pytest.fixture(scope="module")
def pair(circular_scene):
    """Views 0 and 1 of the generated circular scene (60 degrees apart) and the true pose of 1 in 0's frame."""
    views = read_sequence(circular_scene).views
    return views[0], views[1], np.linalg.inv(views[0].pose) @ views[1].pose


def test_perturbed_start_is_pulled_back_to_the_true_motion(pair):
    a, b, truth = pair
    start = truth @ rigid([0.5, -0.4, 0.3], [0.006, -0.004, 0.005])  # 0.7 deg, 8.8 mm off
    r0, t0 = error(start, truth)
    res = photometric_refine_sparse(a, b, start)
    assert res.kept, res.reason
    rot, trans = error(res.transform, truth)
    assert rot < 0.15 and trans < 0.0035, (rot, trans, r0, t0)  # measured 0.05 deg, 2.3 mm (views 60 deg apart)
    assert res.points >= 500 and 0 < res.rmse < 0.1


def test_brightness_change_between_views_is_absorbed(pair):
    a, b, truth = pair
    darker = dataclasses.replace(b, color=np.clip(b.color.astype(np.float32) * 0.75 + 12, 0, 255).astype(np.uint8))
    start = truth @ rigid([0.3, 0.3, -0.2], [0.004, 0.003, -0.004])
    res = photometric_refine_sparse(a, darker, start)
    assert res.kept, res.reason
    rot, trans = error(res.transform, truth)
    assert rot < 0.15 and trans < 0.0035, (rot, trans)


def test_a_move_beyond_the_bounds_is_refused_and_the_start_returned(pair):
    a, b, truth = pair
    start = truth @ rigid([0.5, -0.4, 0.3], [0.006, -0.004, 0.005])
    res = photometric_refine_sparse(a, b, start, max_shift=0.002)  # it would move ~9 mm
    assert not res.kept and "moved" in res.reason
    np.testing.assert_array_equal(res.transform, start)


def test_untextured_view_is_refused(pair):
    a, b, truth = pair
    flat = dataclasses.replace(b, color=np.full_like(b.color, 128))
    assert len(select_pixels(flat)[0]) == 0
    res = photometric_refine_sparse(a, flat, truth)
    assert not res.kept and "textured" in res.reason


def test_selected_pixels_have_depth_and_avoid_depth_edges(pair):
    _, b, _ = pair
    rows, cols = select_pixels(b, max_points=800)
    assert 100 < len(rows) <= 800
    assert np.all(b.depth[rows, cols] > 0)
    # no selected pixel has a neighbour reading more than 3 % of its depth away (the other side of an edge)
    z = b.depth
    for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0), (2, 2), (-2, 2)):
        nz, z0 = z[rows + dr, cols + dc], z[rows, cols]
        assert np.all((nz == 0) | (np.abs(nz - z0) <= 0.03 * z0 + 1e-6))
    # depth edges exist (their pixels have the strongest colour gradients), and none of them is selected
    near = np.minimum(z[:, 1:], z[:, :-1])
    edges = (np.abs(np.diff(z, axis=1)) > 0.05 * near) & (near > 0)
    assert edges.sum() > 100 and not np.any(edges[rows, cols] | edges[rows, cols - 1])


def test_auto_runs_only_where_colour_and_depth_are_registered(pair, shared_data):
    from supportmap.datasets.loaders.sevenscenes import load_sevenscenes

    a, b, _ = pair
    assert a.intrinsics.depth_registered  # native sequences: one camera for colour and depth
    assert "photometric" in register_sequence([a, b], False, gravity=False).seconds
    assert "photometric" not in register_sequence([a, b], False, gravity=False, photometric=False).seconds
    kitchen = load_sevenscenes(shared_data / "sevenscenes-kitchen", max_views=2).views
    assert not kitchen[0].intrinsics.depth_registered  # the data set's colour and depth are not registered
    res = register_sequence(kitchen, False, gravity=False)
    assert not res.failed_views and "photometric" not in res.seconds
    assert "photometric" in register_sequence(kitchen, False, gravity=False, photometric=True).seconds


def test_bad_photometric_settings_are_config_errors(pair):
    a, b, _ = pair
    with pytest.raises(ConfigError, match="photometric"):
        register_sequence([a, b], False, photometric="sometimes")
    with pytest.raises(ConfigError, match="photometric solver"):
        register_sequence([a, b], False, photometric_solver="dense")


def test_unregistered_colour_and_depth_survive_conversion_to_native(tmp_path, shared_data):
    import json

    from supportmap.datasets.loaders.sevenscenes import load_sevenscenes
    from supportmap.datasets.native import read_camera, write_camera

    intr = load_sevenscenes(shared_data / "sevenscenes-kitchen", max_views=1).intrinsics
    write_camera(tmp_path / "camera.json", intr, False)
    assert json.loads((tmp_path / "camera.json").read_text())["depth_registered"] is False
    back, _ = read_camera(tmp_path / "camera.json")
    assert back == intr and not back.depth_registered
    write_camera(tmp_path / "camera.json", dataclasses.replace(intr, depth_registered=True), False)
    assert "depth_registered" not in json.loads((tmp_path / "camera.json").read_text())  # FORMAT.md's keys only
    assert read_camera(tmp_path / "camera.json")[0].depth_registered
    (tmp_path / "camera.json").write_text(json.dumps({**json.loads((tmp_path / "camera.json").read_text()),
                                                      "depth_registered": "no"}))
    with pytest.raises(DataFormatError, match="depth_registered"):
        read_camera(tmp_path / "camera.json")
