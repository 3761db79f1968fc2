"""Segmentation: ground-truth regions, the merge model arrays, real OSD clouds and generated scenes."""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.datasets.errors import DataFormatError, NotBuiltError
from supportmap.inference.merge import fit_merge_classifier, gbt_probability, load_merge_model, save_merge_model
from supportmap.inference.segmentation import best_overlap, regions_from_labels, segment_view


def test_regions_from_labels_drops_tiny_and_maps_back():
    lab = np.zeros((40, 50), np.int32)
    lab[0:20, 0:20] = 7  # 400 px
    lab[25:40, 30:50] = 3  # 300 px
    lab[0:5, 40:45] = 9  # 25 px: dropped
    out, mapping = regions_from_labels(lab, min_pixels=200)
    assert out.dtype == np.int32
    assert mapping == {1: 7, 2: 3}  # raster order of first pixel
    assert np.all(out[lab == 9] == 0)
    assert np.all(out[lab == 7] == 1) and np.all(out[lab == 3] == 2)
    with pytest.raises(DataFormatError):
        regions_from_labels(np.zeros((2, 2, 2)))


def test_best_overlap_known_values():
    truth = np.zeros((10, 10), np.int32)
    truth[:, :5] = 1
    truth[:, 5:] = 2
    pred = np.ones((10, 10), np.int32)  # one region covering both: IoU 0.5 each
    u, w, per = best_overlap(pred, truth)
    assert u == pytest.approx(0.5) and w == pytest.approx(0.5)
    assert best_overlap(truth, truth)[:2] == (1.0, 1.0)


def test_exported_boosted_trees_match_sklearn():
    from sklearn.ensemble import GradientBoostingClassifier

    rng = np.random.default_rng(0)
    from supportmap.inference.merge import FEATURES

    X = rng.normal(size=(300, len(FEATURES)))
    y = (X[:, 0] + 0.5 * X[:, 3] > 0).astype(int)
    model = fit_merge_classifier(X, y, seed=0, n_estimators=20)
    ref = GradientBoostingClassifier(n_estimators=20, max_depth=3, learning_rate=0.1, subsample=0.8,
                                     min_samples_leaf=10, random_state=0).fit(X, y)
    np.testing.assert_allclose(gbt_probability(model, X), ref.predict_proba(X)[:, 1], atol=1e-9)


def test_merge_model_round_trip_and_errors(tmp_path):
    from supportmap.inference.merge import FEATURES

    rng = np.random.default_rng(1)
    X = rng.normal(size=(100, len(FEATURES)))
    model = fit_merge_classifier(X, (X[:, 1] > 0).astype(int), seed=0, n_estimators=5)
    p = save_merge_model(model, tmp_path / "m.npz")
    back = load_merge_model(p)
    np.testing.assert_array_equal(gbt_probability(back, X), gbt_probability(model, X))
    with pytest.raises(NotBuiltError):
        load_merge_model(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DataFormatError):
        load_merge_model(tmp_path / "bad.npz")


# ---------------------------------------------------------------- real OSD clouds

@pytest.fixture(scope="module")
def osd_views(shared_data):
    from supportmap.datasets.loaders.osd import read_osd_view

    return {t: read_osd_view(shared_data / "osd" / f"{t}.pcd") for t in ("test16", "test55")}


def test_osd_stack_table_is_one_region(osd_views):
    v = osd_views["test16"]
    lab = segment_view(v)
    assert lab.shape == v.shape and lab.dtype == np.int32
    assert np.all(lab[~v.valid] == 0) and np.all(lab[v.valid] > 0)
    table = v.labels == 1
    ids, counts = np.unique(lab[table], return_counts=True)
    main = ids[np.argmax(counts)]
    assert counts.max() / table.sum() > 0.95  # the table is one region
    assert (lab == main).sum() / table.sum() < 1.05  # and nothing else is in it
    u, w, per = best_overlap(lab, v.labels, min_pixels=200)
    assert u > 0.9 and w > 0.9  # three stacked boxes split from each other and from the table
    assert min(per.values()) > 0.85


def test_osd_clutter_overlap(osd_views):
    v = osd_views["test55"]
    u, w, _ = best_overlap(segment_view(v), v.labels, min_pixels=200)
    assert w > 0.8 and u > 0.7  # measured 0.85 / 0.79 (thesis on its own data: 0.754 / 0.604)


def test_segmentation_is_deterministic(osd_views):
    v = osd_views["test16"]
    np.testing.assert_array_equal(segment_view(v, seed=3), segment_view(v, seed=3))


# ---------------------------------------------------------------- generated scenes

@pytest.fixture(scope="module")
def stack3(tmp_path_factory):
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.synthetic import hand_built

    return read_sequence(hand_built("stack3", tmp_path_factory.mktemp("seg") / "stack3", n_views=1))


def test_generated_stack_is_split(stack3):
    v = stack3.views[0]
    lab = segment_view(v)
    _, _, per = best_overlap(lab, v.labels, min_pixels=200, valid=v.valid)
    boxes = [10, 11, 12]  # bottom, middle, top (handbuilt.py)
    assert all(per[b] > 0.7 for b in boxes), per
    best = {}
    for b in boxes:
        ids, counts = np.unique(lab[v.labels == b], return_counts=True)
        best[b] = int(ids[np.argmax(counts)])
    assert len(set(best.values())) == 3  # three boxes, three regions
    table = v.labels == 4
    ids, counts = np.unique(lab[table], return_counts=True)
    assert counts.max() / table.sum() > 0.9 and ids[np.argmax(counts)] not in best.values()


def test_generated_scene_overlap(frontal_scene):
    from supportmap.datasets.native import read_sequence

    v = read_sequence(frontal_scene).views[0]
    u, w, _ = best_overlap(segment_view(v), v.labels, min_pixels=200, valid=v.valid)
    merged_off = best_overlap(segment_view(v, model={}), v.labels, min_pixels=200, valid=v.valid)
    assert w > 0.9 and u > 0.8  # measured 0.957 / 0.906
    assert w > merged_off[1]  # the learned merge step helps


def test_train_merge_model_is_deterministic(stack3):
    from supportmap.inference.segmentation import train_merge_model

    a = train_merge_model([stack3], seed=0)
    b = train_merge_model([stack3], seed=0)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert a["feature"].shape[0] == 120
