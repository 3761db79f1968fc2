"""Redwood, LabelMe, PCD and TUM/7-Scenes edge cases on small files written in exactly those formats."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from supportmap.datasets import DataFormatError, LOADERS, SequenceLoader, detect_format, load_sequence
from supportmap.datasets.registry import known_formats
from supportmap.datasets.loaders.labelme import assign_ids, load_labelme, split_label, write_labelme
from supportmap.datasets.loaders.osd import load_osd, merge_labels
from supportmap.datasets.loaders.pcd import lzf_decompress, lzf_decompress_python, read_pcd, write_pcd
from supportmap.datasets.loaders.redwood import load_redwood, read_log, write_log
from supportmap.datasets.loaders.sevenscenes import load_sevenscenes
from supportmap.datasets.loaders.tum import load_tum, slerp
from supportmap.datasets.native import write_png

H, W = 12, 16


def _pose(angle: float, t: tuple[float, float, float]) -> np.ndarray:
    p = np.eye(4)
    p[:3, :3] = cv2.Rodrigues(np.array([0.0, angle, 0.0]))[0]
    p[:3, 3] = t
    return p


def _rgbd(folder: Path, stem: str, mm: int, cdir: str = "color", ddir: str = "depth") -> None:
    (folder / cdir).mkdir(parents=True, exist_ok=True)
    (folder / ddir).mkdir(parents=True, exist_ok=True)
    write_png(folder / cdir / f"{stem}.png", np.full((H, W, 3), (10, 20, 30), np.uint8))
    write_png(folder / ddir / f"{stem}.png", np.full((H, W), mm, np.uint16))


# ---------------------------------------------------------------- registry

def test_registry_is_explicit_and_follows_protocol():
    assert {"native", "7scenes", "tum", "redwood", "osd", "labelme"} <= set(LOADERS)
    assert known_formats()[:6] == ["native", "7scenes", "tum", "labelme", "redwood", "osd"]
    for fmt, loader in LOADERS.items():
        assert isinstance(loader, SequenceLoader) and loader.name == fmt


def test_unknown_format_names_folder_and_known_formats(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(DataFormatError) as info:
        detect_format(tmp_path)
    assert str(tmp_path) in str(info.value) and "known formats: native, 7scenes, tum, labelme" in str(info.value)
    with pytest.raises(DataFormatError, match="unknown format 'bogus'"):
        load_sequence(tmp_path, format="bogus")


# ---------------------------------------------------------------- Redwood

def test_redwood_round_trip_with_log_and_open3d_intrinsics(tmp_path):
    poses = [_pose(0.1 * i, (0.1 * i, 0.0, 0.5)) for i in range(3)]
    for i in range(3):
        _rgbd(tmp_path, f"{i:06d}", 1000 + 250 * i)
    write_log(tmp_path / "trajectory.log", poses)
    k = {"width": W, "height": H, "intrinsic_matrix": [20.0, 0, 0, 0, 21.0, 0, 7.5, 5.5, 1]}  # column-major
    (tmp_path / "camera.json").write_text(json.dumps(k))
    assert detect_format(tmp_path) == "redwood"
    seq = load_sequence(tmp_path)
    assert (seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.cx, seq.intrinsics.cy) == (20.0, 21.0, 7.5, 5.5)
    assert len(seq) == 3 and seq.has_poses
    assert all(np.allclose(v.pose, p, atol=1e-9) for v, p in zip(seq.views, poses))
    assert [float(v.depth[0, 0]) for v in seq.views] == [1.0, 1.25, 1.5]


def test_redwood_defaults_to_primesense_without_intrinsics(tmp_path):
    _rgbd(tmp_path, "a", 800, cdir="image")
    seq = load_redwood(tmp_path)
    assert (seq.intrinsics.fx, seq.intrinsics.cx, seq.intrinsics.cy) == (525.0, 319.5, 239.5)
    assert seq.views[0].pose is None


def test_redwood_log_pose_count_must_match(tmp_path):
    for i in range(2):
        _rgbd(tmp_path, f"{i}", 900)
    write_log(tmp_path / "t.log", [np.eye(4)] * 3)
    with pytest.raises(DataFormatError, match=r"t\.log: 3 poses for 2 views"):
        load_redwood(tmp_path)


def test_redwood_log_non_orthonormal_rotation(tmp_path):
    bad = np.eye(4)
    bad[:3, :3] *= 1.2
    write_log(tmp_path / "t.log", [np.eye(4), bad])
    with pytest.raises(DataFormatError, match=r"t\.log: pose 1: rotation is not orthonormal"):
        read_log(tmp_path / "t.log")


def test_redwood_truncated_log(tmp_path):
    write_log(tmp_path / "t.log", [np.eye(4)])
    (tmp_path / "t.log").write_text("\n".join((tmp_path / "t.log").read_text().splitlines()[:4]))
    with pytest.raises(DataFormatError, match="5 lines per pose"):
        read_log(tmp_path / "t.log")


# ---------------------------------------------------------------- LabelMe

def _labelme_folder(root: Path) -> None:
    for i, shapes in enumerate([
        [("table", [[0, 6], [15, 6], [15, 11], [0, 11]]), ("cup_7", [[2, 1], [6, 1], [6, 5], [2, 5]])],
        [("box", [[8, 0], [12, 0], [12, 4], [8, 4]]), ("table", [[0, 6], [15, 6], [15, 11], [0, 11]])],
    ]):
        stem = f"{i:04d}"
        write_png(root / f"{stem}.png", np.full((H, W, 3), 100 + i, np.uint8))
        (root / "depth").mkdir(exist_ok=True)
        write_png(root / "depth" / f"{stem}.png", np.full((H, W), 1200, np.uint16))
        write_labelme(root / f"{stem}.json", f"{stem}.png", shapes, H, W)


def test_labelme_masks_and_stable_ids(tmp_path):
    _labelme_folder(tmp_path)
    assert detect_format(tmp_path) == "labelme"
    seq = load_labelme(tmp_path)
    assert seq.meta["label_names"] == {1: "box", 2: "table", 7: "cup"}
    lab0, lab1 = seq.views[0].labels, seq.views[1].labels
    assert lab0.shape == (H, W) and lab0.dtype == np.int32
    assert lab0[3, 4] == 7 and lab0[8, 8] == 2 and lab0[0, 15] == 0
    assert lab1[2, 10] == 1 and lab1[8, 1] == 2  # "table" has the same id in both views
    assert (lab0 == 7).sum() == 25  # cv2.fillPoly includes the boundary: 5x5 pixels
    assert seq.views[0].depth[0, 0] == np.float32(1.2) and seq.intrinsics.cx == (W - 1) / 2


def test_labelme_detected_even_beside_color_and_depth_folders(tmp_path):
    _labelme_folder(tmp_path)
    _rgbd(tmp_path, "0000", 1200)  # color/0000.png and depth/0000.png, as a Redwood folder would have
    assert detect_format(tmp_path) == "labelme"


def test_labelme_id_rules():
    assert split_label("cup_3") == ("cup", 3) and split_label("red box") == ("red box", None)
    assert assign_ids(["zebra", "cup_1", "apple", "zebra"]) == {"cup_1": 1, "apple": 2, "zebra": 3}


def test_labelme_size_mismatch_names_json(tmp_path):
    _labelme_folder(tmp_path)
    doc = json.loads((tmp_path / "0001.json").read_text())
    doc["imageWidth"] = W * 2
    (tmp_path / "0001.json").write_text(json.dumps(doc))
    with pytest.raises(DataFormatError, match=r"0001\.json: imageWidth x imageHeight 32x12 differs"):
        load_labelme(tmp_path)


def test_labelme_missing_depth(tmp_path):
    _labelme_folder(tmp_path)
    (tmp_path / "depth" / "0000.png").unlink()
    with pytest.raises(DataFormatError, match=r"depth image for 0000\.json is missing"):
        load_labelme(tmp_path)


# ---------------------------------------------------------------- PCD / OSD

@pytest.mark.parametrize("kind", ["ascii", "binary", "binary_compressed"])
def test_pcd_write_read_all_encodings(tmp_path, kind):
    rng = np.random.default_rng(0)
    z = rng.uniform(0.5, 1.5, (H, W)).astype(np.float32)
    z[0, :3] = np.nan
    v, u = np.mgrid[0:H, 0:W]
    labels = np.where(u > 8, np.where(v > 6, 31, 42), np.where(v > 6, 5, 1))  # table parts 1, 5; objects 3, 4
    fields = {"label": np.where(np.isnan(z), 0, labels).astype(np.uint32),
              "x": ((u - 7.5) * z / 20.0).astype(np.float32), "y": ((v - 5.5) * z / 20.0).astype(np.float32),
              "z": z, "rgba": np.full(H * W, (255 << 24) | (200 << 16) | (100 << 8) | 50, np.uint32)}
    write_pcd(tmp_path / "c.pcd", fields, W, H, data=kind)
    back, w, h = read_pcd(tmp_path / "c.pcd")
    assert (w, h) == (W, H)
    for f in fields:
        assert np.array_equal(back[f], fields[f].reshape(-1), equal_nan=True), f
    seq = load_osd(tmp_path / "c.pcd")
    view = seq.views[0]
    assert view.color[0, 0].tolist() == [200, 100, 50]
    assert view.depth[0, 0] == 0 and view.depth[5, 5] == z[5, 5]
    assert set(np.unique(view.labels)) == {0, 1, 3, 4}
    assert view.labels[8, 2] == 1 and view.labels[8, 12] == 3 and view.labels[2, 12] == 4
    assert abs(view.intrinsics.fx - 20.0) < 1e-3  # default 525 does not fit: re-fitted from the cloud


def test_lzf_back_references_including_overlap():
    # literal "abc"; copy 5 from 3 back (overlapping: "abcab"); copy 4 from 1 back ("bbbb");
    # a back reference is ctrl = (len - 2) << 5 | (dist - 1) >> 8, then (dist - 1) & 255
    stream = bytes([2]) + b"abc" + bytes([(5 - 2) << 5, 2]) + bytes([(4 - 2) << 5, 0])
    assert lzf_decompress_python(stream, 12) == b"abcabcabbbbb"
    assert lzf_decompress(stream, 12) == b"abcabcabbbbb"
    with pytest.raises(ValueError, match="header promised"):
        lzf_decompress_python(stream, 13)


def test_pcd_truncated_compressed_data(tmp_path):
    f = tmp_path / "c.pcd"
    write_pcd(f, {"x": np.zeros(H * W, np.float32)}, W, H)
    f.write_bytes(f.read_bytes()[:-10])
    with pytest.raises(DataFormatError, match="compressed data is truncated"):
        read_pcd(f)


def test_pcd_absurd_header(tmp_path):
    f = tmp_path / "big.pcd"
    f.write_text("VERSION 0.7\nFIELDS x\nSIZE 4\nTYPE F\nCOUNT 1\nWIDTH 100000\nHEIGHT 100000\n"
                 "POINTS 10000000000\nDATA binary\n")
    with pytest.raises(DataFormatError, match="inconsistent or absurd"):
        read_pcd(f)


def test_osd_label_collision_with_table():
    with pytest.raises(DataFormatError, match="collides with the table id"):
        merge_labels(np.array([[1, 12]]), Path("x.pcd"))


# ---------------------------------------------------------------- TUM / 7-Scenes edge cases

def test_tum_small_folder_fr3_camera_and_interpolation(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg3_test"
    for t_rgb, t_depth in [(10.00, 10.01), (10.50, 10.515), (11.00, 11.3)]:
        _rgbd(root, f"{t_rgb:.6f}", 5000, cdir="rgb")
        write_png(root / "depth" / f"{t_depth:.6f}.png", np.full((H, W), 5000, np.uint16))
    for f in (root / "depth").glob("1*.png"):
        if float(f.stem) in (10.0, 10.5, 11.0):
            f.unlink()
    q = np.array([0.0, np.sin(0.25), 0.0, np.cos(0.25)])  # 0.5 rad about y at t = 11
    (root / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n"
                                          "10.0 0 0 0 0 0 0 1\n" + "11.0 1 2 3 " + " ".join(map(str, q)) + "\n")
    assert load_tum(root).views[1].pose is None  # mocap gap of 1 s around the frame: no ground truth
    seq = load_tum(root, max_gt_gap=2.0)
    assert seq.meta["camera"] == "fr3" and seq.intrinsics.fx == 535.4
    assert len(seq) == 2  # the third colour frame has no depth within 0.02 s
    assert float(seq.views[0].depth[0, 0]) == 1.0  # 5000 / 5000
    mid = seq.views[1].pose
    assert np.allclose(mid[:3, 3], [0.5, 1.0, 1.5])
    assert np.allclose(mid[:3, :3], cv2.Rodrigues(np.array([0.0, 0.25, 0.0]))[0])


def test_slerp_endpoints_and_short_way():
    a = np.array([0.0, 0.0, 0.0, 1.0])
    b = -np.array([0.0, 0.0, np.sin(0.5), np.cos(0.5)])
    q = slerp(np.stack([a, a]), np.stack([b, b]), np.array([0.0, 1.0]))
    assert np.allclose(q[0], a) and np.allclose(np.abs(q[1]), np.abs(b))


def test_tum_groundtruth_bad_quaternion(tmp_path):
    _rgbd(tmp_path, "1.000000", 5000, cdir="rgb")
    (tmp_path / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 2\n")
    with pytest.raises(DataFormatError, match=r"groundtruth\.txt: rotation is not orthonormal"):
        load_tum(tmp_path)


def test_sevenscenes_invalid_depth_and_missing_files(tmp_path):
    d = tmp_path / "data"
    d.mkdir()
    write_png(d / "frame-000000.color.png", np.zeros((H, W, 3), np.uint8))
    depth = np.full((H, W), 1500, np.uint16)
    depth[0, 0] = 65535
    write_png(d / "frame-000000.depth.png", depth)
    np.savetxt(d / "frame-000000.pose.txt", _pose(0.3, (1, 2, 3)))
    seq = load_sevenscenes(tmp_path)
    assert seq.views[0].depth[0, 0] == 0 and seq.views[0].depth[1, 1] == 1.5
    assert seq.intrinsics.fx == 585.0  # no camera-intrinsics.txt: the 7-Scenes nominal value
    np.savetxt(d / "frame-000000.pose.txt", np.diag([2.0, 1, 1, 1]))
    with pytest.raises(DataFormatError, match=r"frame-000000\.pose\.txt: pose: rotation is not orthonormal"):
        load_sevenscenes(tmp_path)
    (d / "frame-000000.depth.png").unlink()
    with pytest.raises(DataFormatError, match=r"frame-000000\.depth\.png: depth image for .* is missing"):
        load_sevenscenes(tmp_path)
