"""Target detection (thesis 2.4, Procedure 1) on hand-built textured views and generated scenes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from supportmap.datasets.types import CameraIntrinsics, View
from supportmap.inference.detection import detect_target, merge_inlier_segments

GENERATED: dict = {}  # the defaults of detect_target, measured on generated scenes
FAST = {"upscale": 1.0, "contrast": 0.04, "ratio": 0.75}  # strongly textured hand-built views need no more


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A blob texture SIFT can hold on to: noise blurred at two scales, in colour."""
    img = np.zeros((h, w, 3), np.float32)
    for sigma in (2.0, 6.0):
        n = rng.normal(size=(h, w, 3)).astype(np.float32)
        img += cv2.GaussianBlur(n, (0, 0), sigma) * sigma
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def textured_view():
    """A 480 x 640 view: a plain table (1) with three textured boxes (2, 3, 4); box 3 split in two segments."""
    rng = np.random.default_rng(5)
    color = np.full((480, 640, 3), 170, np.uint8)
    labels = np.ones((480, 640), np.int32)
    truth = np.ones((480, 640), np.int32)
    boxes = {2: (60, 40, 150, 170), 3: (200, 250, 180, 200), 4: (300, 60, 140, 150)}
    textures = {}
    for oid, (v0, u0, h, w) in boxes.items():
        textures[oid] = _texture(rng, h, w)
        color[v0:v0 + h, u0:u0 + w] = textures[oid]
        labels[v0:v0 + h, u0:u0 + w] = oid
        truth[v0:v0 + h, u0:u0 + w] = oid
    v0, u0, h, w = boxes[3]
    labels[v0:v0 + h, u0 + w // 2:u0 + w] = 5  # box 3 is over-segmented into 3 and 5
    view = View(color, np.full((480, 640), 1.0, np.float32), CameraIntrinsics.kinect_v1(), labels=truth)
    absent = _texture(rng, 180, 200)
    return view, labels, truth, textures, absent


def _template(tex: np.ndarray, angle: float, scale: float) -> np.ndarray:
    h, w = tex.shape[:2]
    m = cv2.getRotationMatrix2D((w / 2, h / 2), angle, scale)
    return cv2.warpAffine(tex, m, (int(w * 1.4), int(h * 1.4)))


def test_detects_textured_object_and_merges_its_segments(textured_view):
    view, labels, truth, textures, _ = textured_view
    det = detect_target(view, labels, [_template(textures[3], 15.0, 1.2)], **FAST)
    assert det.found
    assert det.regions == [3, 5]  # both segments of the box are merged
    true = truth == 3
    precision = (det.mask & true).sum() / det.mask.sum()
    recall = (det.mask & true).sum() / true.sum()
    assert precision > 0.95 and recall > 0.95
    assert det.score >= 10 and det.inliers.shape[1] == 2


def test_best_template_wins(textured_view):
    view, labels, truth, textures, absent = textured_view
    det = detect_target(view, labels, [absent, _template(textures[2], -10.0, 0.9)], **FAST)
    assert det.found and det.template_index == 1 and det.regions == [2]


def test_absent_object_is_not_found(textured_view):
    view, labels, _, _, absent = textured_view
    det = detect_target(view, labels, [absent, _template(absent, 30.0, 1.1)], **FAST)
    assert not det.found and det.mask is None and det.regions == []


def test_procedure1_thresholds():
    labels = np.zeros((200, 400), np.int32)
    labels[20:80, 20:80] = 1  # main segment
    labels[20:80, 80:120] = 2  # touching it: same blob
    labels[150:190, 350:390] = 3  # a far blob (> 100 px away)
    labels[100:110, 20:30] = 4  # near, but contributes under 10 %
    rng = np.random.default_rng(0)

    def pts(n, v0, v1, u0, u1):
        return np.stack([rng.uniform(u0, u1, n), rng.uniform(v0, v1, n)], 1)

    inl = np.concatenate([pts(30, 21, 78, 21, 78), pts(10, 21, 78, 81, 118), pts(8, 151, 188, 351, 388),
                          pts(2, 101, 108, 21, 28)])
    det = merge_inlier_segments(labels, inl, th_contri=0.1, th_inliers=10, th_distance=100)
    assert det.found and det.regions == [1, 2]
    assert det.score == 40  # inliers of the dropped segments are removed ("update n")
    assert not merge_inlier_segments(labels, inl[:9], th_inliers=10).found


# ---------------------------------------------------------------- a generated scene

def test_generated_scene_detection(frontal_scene, tmp_path):
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.synthetic import hand_built
    from supportmap.inference.detection import load_templates
    from supportmap.inference.segmentation import regions_from_labels

    seq = read_sequence(frontal_scene)
    v = seq.views[0]
    labels, mapping = regions_from_labels(v.labels)
    found = []
    for oid in sorted(seq.templates):
        true = v.labels == oid
        if true.sum() < 1500:
            continue
        det = detect_target(v, labels, load_templates(seq, oid), **GENERATED)
        if det.found:
            inter = (det.mask & true).sum()
            found.append((oid, inter / det.mask.sum(), inter / true.sum()))
    assert found, "no prop of the generated scene was detected"
    assert all(p > 0.8 for _, p, _ in found), found  # what is found is the right object
    assert np.mean([r for _, _, r in found]) > 0.7, found
    # the props of another scene are absent from this view
    other = read_sequence(hand_built("isolated", tmp_path / "isolated", n_views=1))
    for oid in other.templates:
        assert not detect_target(v, labels, load_templates(other, oid), **GENERATED).found
