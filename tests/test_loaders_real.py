"""Each loader on the real captures in ../shared/data: resolution, depth in metres, poses, labels."""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.datasets import detect_format, load_sequence
from supportmap.datasets.loaders.osd import load_osd
from supportmap.datasets.loaders.pcd import lzf_decompress_python, read_pcd
from supportmap.datasets.loaders.sevenscenes import load_sevenscenes
from supportmap.datasets.loaders.tum import associate, interpolate_poses, load_tum, read_groundtruth


@pytest.fixture(scope="module")
def kitchen(shared_data):
    return load_sevenscenes(shared_data / "sevenscenes-kitchen")


@pytest.fixture(scope="module")
def tum_pair(shared_data):
    return load_tum(shared_data / "tum-fr1-xyz-pair")


@pytest.fixture(scope="module")
def osd_seq(shared_data):
    return load_osd(shared_data / "osd")


def _rotation_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def test_sevenscenes_frames_intrinsics_and_depth(kitchen):
    assert len(kitchen) == 40 and kitchen.has_poses
    k = kitchen.intrinsics
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy, k.depth_scale) == (640, 480, 585, 585, 320, 240, 1000)
    v = kitchen.views[0]
    assert v.name == "frame-000000" and v.color.shape == (480, 640, 3) and v.color.dtype == np.uint8
    assert v.depth.dtype == np.float32
    d = v.depth[v.valid]
    assert 0.3 < d.min() and d.max() < 5.0  # Kinect v1 range, metres (raw mm / 1000)
    assert 0.8 < v.valid.mean() < 0.95


def test_sevenscenes_poses_match_pose_files(kitchen, shared_data):
    raw = np.loadtxt(shared_data / "sevenscenes-kitchen" / "data" / "frame-000000.pose.txt")
    assert np.allclose(kitchen.views[0].pose, raw, atol=1e-3)
    for v in kitchen.views:
        r = v.pose[:3, :3]
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)
    steps = [np.linalg.norm(a.pose[:3, 3] - b.pose[:3, 3]) for a, b in zip(kitchen.views, kitchen.views[1:])]
    assert 0.1 < np.median(steps) < 0.3 and max(steps) < 0.4  # README: median 0.18 m, at most 0.33 m
    g = kitchen.meta["gravity_direction"]
    assert g.shape == (3,) and abs(np.linalg.norm(g) - 1) < 1e-3


def test_sevenscenes_data_folder_and_stride(shared_data):
    seq = load_sevenscenes(shared_data / "sevenscenes-kitchen" / "data", stride=10, max_views=3)
    assert [v.name for v in seq.views] == ["frame-000000", "frame-000250", "frame-000500"]


def test_tum_association_intrinsics_and_depth(tum_pair):
    assert len(tum_pair) == 2 and tum_pair.has_poses and tum_pair.meta["camera"] == "fr1"
    k = tum_pair.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.depth_scale) == (517.3, 516.5, 318.6, 255.3, 5000.0)
    assert [v.name for v in tum_pair.views] == ["1305031102.175304", "1305031102.275326"]
    assert np.allclose(tum_pair.meta["depth_timestamps"], [1305031102.160407, 1305031102.262886])
    v = tum_pair.views[0]
    d = v.depth[v.valid]
    assert v.depth.shape == (480, 640) and 0.5 < d.min() and d.max() < 5.0


def test_tum_relative_pose_matches_interpolated_groundtruth(tum_pair):
    # data/tum-fr1-xyz-pair/SOURCE.txt: T_1_2 at the rgb timestamps, |t| = 0.0367 m, 2.169 degrees
    expected = np.array([[0.999882, -0.000291, -0.015327, -0.003364],
                         [0.000821, 0.999401, 0.034592, 0.00653],
                         [0.015308, -0.0346, 0.999284, 0.035996],
                         [0, 0, 0, 1]])
    rel = np.linalg.inv(tum_pair.views[0].pose) @ tum_pair.views[1].pose
    assert np.allclose(rel, expected, atol=2e-5)
    assert abs(_rotation_deg(rel[:3, :3]) - 2.169) < 0.01


def test_tum_interpolation_hits_samples_and_midpoints(shared_data):
    t, gt = read_groundtruth(shared_data / "tum-fr1-xyz-pair" / "freiburg1_xyz-groundtruth.txt")
    assert len(t) == 3000
    poses = interpolate_poses(t, gt, np.array([t[10], 0.5 * (t[10] + t[11]), t[0] - 1.0]))
    assert np.allclose(poses[0][:3, 3], gt[10, :3])
    assert np.allclose(poses[1][:3, 3], 0.5 * (gt[10, :3] + gt[11, :3]))
    assert poses[2] is None  # before the track starts


def test_associate_is_greedy_nearest_within_max_difference():
    pairs = associate(np.array([0.0, 0.03, 0.10]), np.array([0.011, 0.025, 0.5]), 0.02)
    assert pairs == [(0, 0), (1, 1)]


def test_osd_views_labels_and_table(osd_seq):
    assert [v.name for v in osd_seq.views] == ["test16", "test18", "test55"] and not osd_seq.has_poses
    assert osd_seq.has_labels
    k = osd_seq.intrinsics
    assert (k.width, k.height, k.fx, k.cx, k.cy) == (640, 480, 525.0, 319.5, 239.5)
    ids = [sorted(np.unique(v.labels)) for v in osd_seq.views]
    assert ids[0] == [0, 1, 2, 3, 4]  # table + three stacked boxes
    assert ids[1] == [0, 1, 2, 3]  # table + two boxes
    assert len(ids[2]) == 16  # none, table, 14 objects
    for v in osd_seq.views:
        d = v.depth[v.valid]
        assert 0.4 < d.min() and d.max() < 2.0
        assert np.all(v.labels[~v.valid] == 0)  # NaN points carry label 0
        table = v.labels == 1
        assert table.mean() > 0.2  # the supporting table dominates the view


def test_osd_depth_is_z_and_colour_is_rgb(shared_data, osd_seq):
    fields, w, h = read_pcd(shared_data / "osd" / "test16.pcd")
    z = fields["z"].reshape(h, w)
    v = osd_seq.views[0]
    assert np.array_equal(np.nan_to_num(z, nan=0.0), v.depth)
    rgba = fields["rgba"].reshape(h, w)
    assert v.color[100, 200].tolist() == [(rgba[100, 200] >> 16) & 255, (rgba[100, 200] >> 8) & 255, rgba[100, 200] & 255]


def test_lzf_python_decoder_matches_fast_path(shared_data):
    raw = (shared_data / "osd" / "test18.pcd").read_bytes()
    start = raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    csize, usize = np.frombuffer(raw[start:start + 8], dtype="<u4")
    body = raw[start + 8:start + 8 + int(csize)]
    plain = lzf_decompress_python(body, int(usize))
    fields, w, h = read_pcd(shared_data / "osd" / "test18.pcd")
    assert plain == b"".join(fields[f].tobytes() for f in ("label", "x", "y", "z", "rgba"))


@pytest.mark.parametrize("sub, fmt", [("sevenscenes-kitchen", "7scenes"), ("tum-fr1-xyz-pair", "tum"),
                                      ("osd", "osd"), ("osd/test16.pcd", "osd")])
def test_detect_format_on_real_data(shared_data, sub, fmt):
    assert detect_format(shared_data / sub) == fmt


def test_load_sequence_dispatches(shared_data):
    seq = load_sequence(shared_data / "tum-fr1-xyz-pair")
    assert len(seq) == 2 and seq.intrinsics.depth_scale == 5000.0
