"""Structure classes on a generated scene, and deterministic training of the shipped models."""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.datasets.errors import DataFormatError, NotBuiltError
from supportmap.datasets.native import read_sequence
from supportmap.datasets.types import StructureClass
from supportmap.inference.regions import compute_regions
from supportmap.inference.structure import (
    CLASSES,
    STRUCTURE_FEATURES,
    classify_structure,
    load_model,
    region_features,
    structure_probabilities,
    train_structure,
)


def test_shipped_model_classifies_generated_scene(frontal_scene):
    seq = read_sequence(frontal_scene)
    view = seq.views[0]
    regions = compute_regions(view, view.labels)
    truth = {o.id: o.cls for o in seq.annotations.objects}
    got = classify_structure(regions)
    scored = [i for i in regions if i in truth]
    assert len(scored) >= 5
    right = sum(got[i] == truth[i] for i in scored)
    assert right / len(scored) >= 0.9
    for i in scored:  # the room itself is never mistaken
        if truth[i] in (StructureClass.FLOOR, StructureClass.STRUCTURE):
            assert got[i] == truth[i]
    ids, p = structure_probabilities(regions)
    assert p.shape == (len(ids), len(CLASSES)) and np.allclose(p.sum(axis=1), 1.0)


def test_train_structure_is_deterministic_and_separates_toy_classes():
    rng = np.random.default_rng(5)
    names = [c.value for c in CLASSES]
    centres = rng.normal(0, 3, size=(4, len(STRUCTURE_FEATURES)))
    y = np.repeat(names, 30)
    x = np.repeat(centres, 30, axis=0) + rng.normal(0, 0.3, size=(120, len(STRUCTURE_FEATURES)))
    m1, m2 = train_structure(x, y, seed=1), train_structure(x, y, seed=1)
    for k in m1:
        assert np.array_equal(m1[k], m2[k])
    z = ((x - m1["mean"]) / m1["scale"]) @ m1["coef"].T + m1["intercept"]
    assert (m1["classes"][z.argmax(axis=1)] == y).mean() == 1.0


def test_training_is_deterministic_on_tiny_set(tmp_path):
    from supportmap.inference.training import train_models
    from supportmap.datasets.synthetic import hand_built

    data = tmp_path / "data"
    for name in ("stack3", "basket_two_bottles"):
        hand_built(name, data / name, n_views=1)
    a = train_models(data, tmp_path / "a", seed=3, segmentation=False)
    b = train_models(data, tmp_path / "b", seed=3, segmentation=False)
    for name in ("structure", "support_mlp"):
        with np.load(a[name], allow_pickle=False) as za, np.load(b[name], allow_pickle=False) as zb:
            assert za.files == zb.files
            for k in za.files:
                assert np.array_equal(za[k], zb[k]), (name, k)
    # the models trained here are usable by the classifier without pickle
    seq = read_sequence(data / "stack3")
    regions = compute_regions(seq.views[0], seq.views[0].labels)
    got = classify_structure(regions, load_model("structure", a["structure"]))
    assert got[4] == StructureClass.FURNITURE and got[12] == StructureClass.PROP


def test_missing_model_and_missing_data_raise(tmp_path):
    from supportmap.inference.training import find_scenes

    with pytest.raises(NotBuiltError, match="supportmap train"):
        load_model("structure", tmp_path / "nothing.npz")
    with pytest.raises(DataFormatError, match="no scene folders"):
        find_scenes(tmp_path)


def test_region_features_columns(frontal_scene):
    seq = read_sequence(frontal_scene)
    regions = compute_regions(seq.views[0], seq.views[0].labels)
    ids, x = region_features(regions)
    assert ids == sorted(regions) and x.shape == (len(ids), len(STRUCTURE_FEATURES))
    assert np.all(np.isfinite(x))


def test_segmented_samples_label_segmenter_regions(frontal_scene):
    from supportmap.inference.training import segmented_samples
    from supportmap.evaluation import metrics as M
    from supportmap.inference.segmentation import segment_view

    seq = read_sequence(frontal_scene)
    view = seq.views[0]
    cls = {o.id: o.cls for o in seq.annotations.objects}
    out = segmented_samples(view, cls, seq.annotations.support)
    assert len(out["sx"]) == len(out["sy"]) >= 5 and len(out["px"]) == len(out["py"]) == len(out["pd"])
    assert {"floor", "furniture", "prop"} <= set(out["sy"])
    y = np.asarray(out["py"])
    assert (y == 1).sum() >= 3 and (y == 0).sum() > (y > 0).sum()  # supported props found, most pairs unrelated
    # the shipped classifier (trained on segmented regions too) names the segmenter's regions
    seg = segment_view(view)
    regions = compute_regions(view, seg)
    got = classify_structure(regions)
    owner = M.majority_labels(seg, view.labels, count_missing=False)
    truth = {r: cls[o].value for r, o in owner.items() if o in cls and r in regions}
    acc = M.structure_class_accuracy(got, truth)
    assert acc["n"] >= 5 and acc["accuracy"] >= 0.8
