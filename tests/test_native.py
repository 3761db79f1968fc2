"""The native folder format: exact round trip and one specific error per bad input (FORMAT.md)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from supportmap.datasets import (
    CameraIntrinsics,
    DataFormatError,
    ObjectInfo,
    SceneAnnotations,
    Sequence,
    StructureClass,
    SupportRelation,
    SupportType,
    View,
)
from supportmap.datasets.native import (
    format_poses,
    matrix_to_quat,
    metres_to_depth,
    quat_to_matrix,
    read_poses,
    read_sequence,
    write_sequence,
)

H, W = 24, 32


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis) * angle)[0]


def make_sequence(n: int = 3, seed: int = 0) -> Sequence:
    """A small sequence with poses, labels, annotations; depth on the 1 mm grid so PNG storage is exact."""
    rng = np.random.default_rng(seed)
    intr = CameraIntrinsics(W, H, 30.0, 31.0, 15.5, 11.5, 1000.0)
    views = []
    for i in range(n):
        color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        depth = (rng.integers(300, 4000, (H, W)) / 1000.0).astype(np.float32)
        depth[rng.random((H, W)) < 0.1] = 0.0
        labels = rng.integers(0, 4, (H, W)).astype(np.int32)
        pose = np.eye(4)
        pose[:3, :3] = _rot(rng.normal(size=3), rng.uniform(-3, 3))
        pose[:3, 3] = rng.normal(size=3)
        views.append(View(color, depth, intr, pose, labels, f"{i:06d}"))
    ann = SceneAnnotations(
        objects=[ObjectInfo(1, "table", StructureClass.FURNITURE), ObjectInfo(2, "box", StructureClass.PROP),
                 ObjectInfo(3, "cup", StructureClass.PROP)],
        support=[SupportRelation(2, 1, SupportType.BELOW), SupportRelation(3, 2, SupportType.CONTAINMENT)],
        must_remove={2: [3]}, precedence=[(3, 2)])
    return Sequence(views, intr, circular=True, annotations=ann)


@pytest.fixture()
def native_dir(tmp_path) -> Path:
    return write_sequence(make_sequence(), tmp_path / "seq")


def test_round_trip_is_exact(tmp_path):
    seq = make_sequence()
    back = read_sequence(write_sequence(seq, tmp_path / "seq"))
    assert back.intrinsics == seq.intrinsics and back.circular is True
    assert len(back) == len(seq)
    for a, b in zip(seq.views, back.views):
        assert np.array_equal(a.color, b.color)
        assert np.array_equal(a.depth, b.depth) and b.depth.dtype == np.float32
        assert np.array_equal(a.labels, b.labels) and b.labels.dtype == np.int32
        assert np.allclose(a.pose, b.pose, atol=1e-8)
    assert back.annotations.objects == seq.annotations.objects
    assert back.annotations.support == seq.annotations.support
    assert back.annotations.must_remove == {2: [3]} and back.annotations.precedence == [(3, 2)]
    # writing what was read gives the same bytes again
    again = write_sequence(back, tmp_path / "again")
    for sub in ("camera.json", "poses.txt", "scene.json", "depth/000001.png", "labels/000002.png"):
        assert (again / sub).read_bytes() == (tmp_path / "seq" / sub).read_bytes()


def test_quaternion_conversions_are_inverse():
    rng = np.random.default_rng(1)
    for _ in range(50):
        r = _rot(rng.normal(size=3), rng.uniform(-np.pi, np.pi))
        assert np.allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-12)
    r180 = np.diag([1.0, -1.0, -1.0])  # a half turn, the branch where the trace is -1
    assert np.allclose(quat_to_matrix(matrix_to_quat(r180)), r180)


def test_nan_and_overflow_depth_written_as_no_reading():
    d = np.array([[np.nan, 1.0, -1.0, 70.0]], dtype=np.float32)
    assert metres_to_depth(d, 1000.0).tolist() == [[0, 1000, 0, 0]]


def test_write_refuses_existing_folder_unless_overwrite(native_dir):
    with pytest.raises(DataFormatError, match="already exists"):
        write_sequence(make_sequence(), native_dir)
    write_sequence(make_sequence(2), native_dir, overwrite=True)
    assert len(read_sequence(native_dir)) == 2


def test_writer_rejects_views_that_do_not_fit(tmp_path):
    seq = make_sequence()
    seq.views[1].labels = seq.views[1].labels + 70000
    with pytest.raises(DataFormatError, match=r"view 1 \('000001'\): label ids must lie in 0..65535"):
        write_sequence(seq, tmp_path / "s")
    seq = make_sequence()
    seq.views[2].depth = seq.views[2].depth[:, :-1]
    with pytest.raises(DataFormatError, match="view 2 .*depth shape"):
        write_sequence(seq, tmp_path / "s")
    assert not any(tmp_path.iterdir())  # nothing left behind


def test_writer_reports_progress(tmp_path):
    calls = []
    write_sequence(make_sequence(), tmp_path / "s", progress=calls.append)
    assert calls == [1, 1, 1]


def test_partial_poses_survive_round_trip(tmp_path):
    seq = make_sequence()
    seq.views[1].pose = None
    back = read_sequence(write_sequence(seq, tmp_path / "s"))
    assert back.views[1].pose is None and np.allclose(back.views[2].pose, seq.views[2].pose)


# ---------------------------------------------------------------- bad inputs: one specific error each

def _expect(path_part: str, problem: str, root: Path) -> None:
    with pytest.raises(DataFormatError) as info:
        read_sequence(root)
    msg = str(info.value)
    assert path_part in msg and problem in msg, msg


def test_missing_camera_json(native_dir):
    (native_dir / "camera.json").unlink()
    _expect("camera.json", "camera.json is missing", native_dir)


@pytest.mark.parametrize("key", ["width", "height", "fx", "fy", "cx", "cy", "depth_scale"])
def test_camera_json_missing_key(native_dir, key):
    cam = json.loads((native_dir / "camera.json").read_text())
    del cam[key]
    (native_dir / "camera.json").write_text(json.dumps(cam))
    _expect("camera.json", f"missing key {key!r}", native_dir)


def test_camera_json_absurd_size_rejected_before_reading_images(native_dir):
    cam = json.loads((native_dir / "camera.json").read_text())
    cam.update(width=100000, height=100000)
    (native_dir / "camera.json").write_text(json.dumps(cam))
    _expect("camera.json", "100000x100000 is absurd", native_dir)


def test_camera_json_nan_value(native_dir):
    text = (native_dir / "camera.json").read_text().replace('"fx": 30.0', '"fx": NaN')
    (native_dir / "camera.json").write_text(text)
    _expect("camera.json", "'fx' must be a finite number", native_dir)


def test_colour_depth_count_mismatch(native_dir):
    (native_dir / "depth" / "000002.png").unlink()
    _expect("depth/000002.png", "missing (3 colour images but 2 depth images)", native_dir)
    (native_dir / "color" / "000002.png").unlink()
    (native_dir / "color" / "000001.png").unlink()
    _expect("depth/000001.png", "has no colour image (1 colour images but 2 depth images)", native_dir)


def test_depth_size_mismatch(native_dir):
    cv2.imwrite(str(native_dir / "depth" / "000001.png"), np.zeros((H, W + 1), np.uint16))
    _expect("000001.png", f"size {W + 1}x{H} differs from its colour image", native_dir)


def test_colour_size_differs_from_camera(native_dir):
    cv2.imwrite(str(native_dir / "color" / "000000.png"), np.zeros((H + 2, W, 3), np.uint8))
    _expect("color/000000.png", "differs from camera.json", native_dir)


def test_depth_not_16_bit(native_dir):
    cv2.imwrite(str(native_dir / "depth" / "000000.png"), np.zeros((H, W), np.uint8))
    _expect("depth/000000.png", "depth must be single-channel 16-bit, got uint8", native_dir)


def test_colour_not_8_bit(native_dir):
    cv2.imwrite(str(native_dir / "color" / "000001.png"), np.zeros((H, W, 3), np.uint16))
    _expect("color/000001.png", "colour must be 8-bit, got uint16", native_dir)


def test_truncated_png(native_dir):
    f = native_dir / "depth" / "000001.png"
    f.write_bytes(f.read_bytes()[:-40])
    _expect("depth/000001.png", "PNG is truncated", native_dir)


def test_unreadable_png(native_dir):
    (native_dir / "color" / "000002.png").write_bytes(b"this is not an image at all, just some text")
    _expect("color/000002.png", "not a PNG file", native_dir)


def test_corrupt_png_body(native_dir):
    f = native_dir / "color" / "000001.png"
    raw = bytearray(f.read_bytes())
    raw[40:-12] = bytes(len(raw) - 52)  # keep signature, IHDR and IEND; zero the image data
    f.write_bytes(bytes(raw))
    _expect("color/000001.png", "cannot decode image", native_dir)


def test_absurd_png_header_rejected_before_decoding(native_dir):
    f = native_dir / "depth" / "000000.png"
    raw = bytearray(f.read_bytes())
    raw[16:24] = np.array([100000, 100000], dtype=">u4").tobytes()
    f.write_bytes(bytes(raw))
    _expect("depth/000000.png", "100000x100000 is absurd", native_dir)


def test_labels_wrong_size(native_dir):
    cv2.imwrite(str(native_dir / "labels" / "000002.png"), np.zeros((H // 2, W), np.uint16))
    _expect("labels/000002.png", f"size {W}x{H // 2} differs from the view", native_dir)


def test_label_file_missing(native_dir):
    (native_dir / "labels" / "000001.png").unlink()
    _expect("labels/000001.png", "file does not exist", native_dir)


def test_scene_support_refers_to_unknown_id(native_dir):
    scene = json.loads((native_dir / "scene.json").read_text())
    scene["support"].append([3, 42, 1])
    (native_dir / "scene.json").write_text(json.dumps(scene))
    _expect("scene.json", "support[2] refers to id 42, which is not among the objects", native_dir)


@pytest.mark.parametrize("field, value, problem", [
    ("must_remove", {"9": [1]}, "must_remove[9] refers to id 9"),
    ("precedence", [[1, 77]], "precedence[0] refers to id 77"),
    ("support", [[2, 1, "floating"]], "support[0] has an unknown type"),
])
def test_scene_bad_references(native_dir, field, value, problem):
    scene = json.loads((native_dir / "scene.json").read_text())
    scene[field] = value
    (native_dir / "scene.json").write_text(json.dumps(scene))
    _expect("scene.json", problem, native_dir)


def test_scene_not_json(native_dir):
    (native_dir / "scene.json").write_text("{objects: ")
    _expect("scene.json", "not valid JSON", native_dir)


def test_pose_rotation_not_orthonormal(native_dir):
    lines = (native_dir / "poses.txt").read_text().splitlines()
    parts = lines[1].split()
    parts[4:8] = ["0.5", "0.5", "0.5", "0.9"]  # quaternion norm 1.14: a scaled, not a rigid, rotation
    lines[1] = " ".join(parts)
    (native_dir / "poses.txt").write_text("\n".join(lines) + "\n")
    _expect("poses.txt", "line 2: rotation is not orthonormal", native_dir)


def test_pose_index_out_of_range(native_dir):
    p = read_poses(native_dir / "poses.txt")
    p[7] = p.pop(2)
    (native_dir / "poses.txt").write_text(format_poses(p))
    _expect("poses.txt", "pose index out of range for 3 views", native_dir)


def test_pose_duplicate_index(native_dir):
    text = (native_dir / "poses.txt").read_text()
    (native_dir / "poses.txt").write_text(text + text.splitlines()[0] + "\n")
    _expect("poses.txt", "view index 0 appears twice", native_dir)


def test_missing_colour_folder(native_dir):
    shutil.rmtree(native_dir / "color")
    _expect("color", "no colour images", native_dir)


def test_template_for_unknown_object(native_dir):
    (native_dir / "templates" / "9").mkdir(parents=True)
    _expect("templates/9", "not in scene.json", native_dir)
