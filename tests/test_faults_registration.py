"""Faults registration must survive: views without depth, impossible intrinsics, tiny views, unrelated captures.

Each fault either stops loading with a DataFormatError naming the file, or leaves the faulty views out
by name while the others are registered near the truth, or raises a RegistrationError saying why.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from supportmap.datasets import load_sequence
from supportmap.datasets.errors import DataFormatError, RegistrationError
from supportmap.datasets.native import read_sequence
from supportmap.datasets.types import CameraIntrinsics, View
from supportmap.registration import register_sequence
from supportmap.registration.metrics import pose_errors
from supportmap.registration.pairwise import register_pair_global, view_cloud


@pytest.fixture(scope="module")
def arc(tmp_path_factory) -> Path:
    """A generated 3-view frontal arc (the views overlap well: every pair registers by SIFT)."""
    from supportmap.datasets.synthetic import generate_sequence

    return generate_sequence(tmp_path_factory.mktemp("faults-registration") / "arc", seed=7, n_views=3,
                             frontal=True, templates=0)


def _without_labels(seq) -> list[View]:
    return [dataclasses.replace(v, labels=None) for v in seq.views]


def _assert_near_truth(res, views: list[View], kept: list[int]) -> None:
    """The kept views are registered and within 1 degree and 2 cm of the truth (measured 0.15 deg, 1.0 cm)."""
    assert [k for k, p in enumerate(res.poses) if p is not None] == kept
    rot, trans = pose_errors([res.poses[k] for k in kept], [views[k].pose for k in kept])
    assert len(rot) == len(kept) and rot.max() < 1.0 and trans.max() < 0.02, (rot, trans)


# ---------------------------------------------------------------- 1. views registration cannot use

def test_view_without_depth_is_left_out_by_name_and_the_rest_registered(arc):
    views = _without_labels(read_sequence(arc))
    views[1] = dataclasses.replace(views[1], depth=np.zeros_like(views[1].depth), name="blank")
    res = register_sequence(views, False)           # crashed in Open3D's FPFH (a cloud without normals)
    assert res.failed_views == [1]
    assert any("blank" in w and "too few valid depth points" in w and "left out" in w for w in res.warnings)
    _assert_near_truth(res, views, [0, 2])


def test_view_with_an_impossible_focal_length_in_memory_is_left_out(arc):
    views = _without_labels(read_sequence(arc))
    k = views[1].intrinsics
    views[1] = dataclasses.replace(views[1], intrinsics=dataclasses.replace(k, fx=1e300, fy=1e300), name="huge")
    res = register_sequence(views, False)
    assert res.failed_views == [1]
    assert any("huge" in w and "fx = 1e+300" in w and "left out" in w for w in res.warnings), res.warnings
    _assert_near_truth(res, views, [0, 2])


def test_global_fallback_refuses_clouds_without_points_or_normals(arc):
    view = read_sequence(arc).views[0]
    good = view_cloud(view)
    empty = o3d.geometry.PointCloud()
    few = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array([[0.0, 0, 1], [0, 0, 1.1], [0, 0, 1.2]])))
    for a, b, bad in ((good, empty, 1), (empty, good, 0), (good, few, 1)):
        rep = register_pair_global(0, 1, a, b, view_i=view)
        assert rep.failed and f"view {bad} has" in rep.reason and "global registration" in rep.reason, rep.reason


def _tiny(view: View, k: int, scale: float = 0.1) -> View:
    """``view`` shrunk to 64x48 pixels (intrinsics scaled with it), with 1 mm of depth noise of its own."""
    i = view.intrinsics
    w, h = round(i.width * scale), round(i.height * scale)
    color = cv2.resize(view.color, (w, h), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(view.depth, (w, h), interpolation=cv2.INTER_NEAREST)
    noise = np.random.default_rng(k).normal(0.0, 0.001, depth.shape).astype(np.float32)
    depth = np.where(depth > 0, depth + noise, 0.0).astype(np.float32)
    intr = CameraIntrinsics(w, h, i.fx * scale, i.fy * scale, (i.cx + 0.5) * scale - 0.5, (i.cy + 0.5) * scale - 0.5)
    return View(color, depth, intr, view.pose, None, name=f"tiny{k:03d}")


@pytest.fixture(scope="module")
def tiny_views(arc) -> list[View]:
    """200 near-identical views of 64x48 pixels."""
    view = read_sequence(arc).views[0]
    return [_tiny(view, k) for k in range(200)]


def test_two_hundred_tiny_views_do_not_crash_the_global_fallback(tiny_views):
    # crashed in FPFH; now one view kept of 200 stops with the measured cause, not a one-view "registration"
    with pytest.raises(RegistrationError, match="fewer than 2 of the 200 views") as err:
        register_sequence(tiny_views, False, global_fallback=True, gravity=False)
    assert "kept 1 of 200 views" in str(err.value) and "too few valid depth points" in str(err.value), err.value


# ---------------------------------------------------------------- 2. intrinsics refused at load

def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("change, problem", [
    ({"fx": 1e300, "fy": 1e300}, "fx = 1e+300 is absurd"),
    ({"fy": 0.5}, "fy = 0.5 is absurd"),
    ({"fx": 1e6}, "fx = 1e+06 is absurd"),
    ({"cx": 1e7}, "cx = 1e+07 lies far outside"),
    ({"cy": -5000.0}, "cy = -5000 lies far outside"),
])
def test_absurd_intrinsics_in_camera_json_are_refused_at_load(arc, tmp_path, change, problem):
    root = _copy(arc, tmp_path / "seq")
    cam = json.loads((root / "camera.json").read_text())
    cam.update(change)
    (root / "camera.json").write_text(json.dumps(cam))
    with pytest.raises(DataFormatError, match="intrinsics") as err:
        read_sequence(root)
    assert err.value.path == root / "camera.json" and problem in err.value.problem, err.value.problem


def test_absurd_intrinsics_in_the_other_loaders_files_are_refused(tmp_path):
    from supportmap.datasets.native import write_png

    h, w = 48, 64
    red = tmp_path / "redwood"
    for sub in ("color", "depth"):
        (red / sub).mkdir(parents=True)
    write_png(red / "color" / "000000.png", np.full((h, w, 3), 90, np.uint8))
    write_png(red / "depth" / "000000.png", np.full((h, w), 1200, np.uint16))
    (red / "intrinsic.json").write_text(json.dumps({"width": w, "height": h,
                                                    "intrinsic_matrix": [1e9, 0, 0, 0, 1e9, 0, 31.5, 23.5, 1]}))
    with pytest.raises(DataFormatError, match="fx = 1e\\+09 is absurd") as err:
        load_sequence(red, format="redwood")
    assert err.value.path.name == "intrinsic.json"

    seven = tmp_path / "seven" / "data"
    seven.mkdir(parents=True)
    write_png(seven / "frame-000000.color.png", np.zeros((h, w, 3), np.uint8))
    write_png(seven / "frame-000000.depth.png", np.full((h, w), 1500, np.uint16))
    np.savetxt(seven / "frame-000000.pose.txt", np.eye(4))
    np.savetxt(seven / "camera-intrinsics.txt", np.array([[50.0, 0, 1e8], [0, 50, 23.5], [0, 0, 1]]))
    with pytest.raises(DataFormatError, match="cx = 1e\\+08 lies far outside") as err:
        load_sequence(seven.parent, format="7scenes")
    assert err.value.path.name == "camera-intrinsics.txt"


def test_real_captures_pass_the_intrinsics_check(shared_data):
    for name in ("osd", "tum-fr1-xyz-pair"):
        seq = load_sequence(shared_data / name)
        assert len(seq) >= 2 and seq.intrinsics.problem() is None
        assert all(v.intrinsics.problem() is None for v in seq.views)
    assert CameraIntrinsics(640, 480, 585.0, 585.0, 320.0, 240.0).problem() is None   # 7-Scenes' nominal camera
    assert CameraIntrinsics.kinect_v1().problem() is None


# ---------------------------------------------------------------- 3. the measured cause of lost views

def test_losing_most_views_says_so_first_with_the_measured_cause(tiny_views):
    with pytest.raises(RegistrationError) as err:
        register_sequence(tiny_views, False, global_fallback=False, gravity=False)
    first = str(err.value).split(", too few for a map: ", 1)[1]
    assert first.startswith("kept 1 of 200 views"), first
    # measured: the 64x48 views give no point to the registration cloud (a 4-pixel grid away from depth edges)
    assert "200 views had too few valid depth points (median 0 in the registration cloud" in first, first
    assert "64x48 pixels" in first
    assert "too far apart" not in first


def test_views_of_other_rooms_are_named_as_too_little_overlap(arc, shared_data):
    seq = read_sequence(arc)
    others = [load_sequence(shared_data / "tum-fr1-xyz-pair").views[0], load_sequence(shared_data / "osd").views[2],
              load_sequence(shared_data / "sevenscenes-kitchen", max_views=1).views[0]]
    views = [dataclasses.replace(v, labels=None) for v in (seq.views[0], seq.views[1], *others)]
    res = register_sequence(views, False, global_fallback=False, gravity=False)
    assert res.failed_views == [2, 3, 4]
    # measured: median 4 SIFT matches, no RANSAC inlier, over the 5 pairs tried with the three
    first = res.warnings[0]
    assert first.startswith("kept 2 of 5 views: 3 views had too little overlap with the other views"), first
    assert "inlier ratio 0.00" in first and "10 RANSAC inliers needed" in first, first
    _assert_near_truth(res, views, [0, 1])


# ---------------------------------------------------------------- 4. unrelated captures are not mixed

def test_views_of_two_different_scenes_are_not_registered_together(arc, frontal_scene):
    a = read_sequence(arc).views[0]
    b = read_sequence(frontal_scene).views[0]
    views = [dataclasses.replace(a, labels=None, pose=None, name="scene-a"),
             dataclasses.replace(b, labels=None, pose=None, name="scene-b")]
    with pytest.raises(RegistrationError, match="unrelated captures") as err:
        register_sequence(views, False)
    message = str(err.value)
    assert "scene-a" in message and "scene-b" in message
    assert "supportmap run DIR --each" in message


def test_unrelated_osd_captures_are_not_glued_by_geometry_alone(shared_data):
    seq = load_sequence(shared_data / "osd")
    assert [v.name for v in seq.views] == ["test16", "test18", "test55"]
    # before: test18 was placed 21 cm from test16 by FPFH (their tables align; their objects differ)
    with pytest.raises(RegistrationError, match="unrelated captures") as err:
        register_sequence(_without_labels(seq), False)
    assert "no SIFT match confirms the FPFH alignment" in str(err.value)
    assert "supportmap run DIR --each" in str(err.value)


def test_unrelated_captures_are_refused_by_the_colmap_backend_too(shared_data):
    seq = load_sequence(shared_data / "osd")
    with pytest.raises(RegistrationError, match="unrelated captures") as err:
        register_sequence(_without_labels(seq), False, backend="colmap")
    assert "pycolmap" in str(err.value) and "supportmap run DIR --each" in str(err.value)
