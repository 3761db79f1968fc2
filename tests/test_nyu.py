"""NYU Depth v2 loader on tiny files written in the labelled-set and support-label formats."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import scipy.io

from supportmap.datasets.errors import DataFormatError
from supportmap.datasets.loaders import nyu

H, W = 4, 6
# image 0: floor (class 11) on the bottom row, a table (class 7, instance 1) and two cups
# (class 3, instances 1 and 2); cup 2 has 2 pixels only and is dropped (< 10 px would be
# too big for a tiny image, so the test uses min_pixels=3).
LABELS0 = np.array([[3, 3, 3, 3, 3, 0],
                    [7, 7, 7, 3, 3, 0],
                    [7, 7, 7, 7, 7, 7],
                    [11, 11, 11, 11, 11, 11]])
INST0 = np.array([[1, 1, 1, 2, 2, 0],
                  [1, 1, 1, 2, 2, 0],
                  [1, 1, 1, 1, 1, 1],
                  [1, 1, 1, 1, 1, 1]])


def _write_labeled(path, labels, instances, names=("wall", "cup", "floor")):
    """A v7.3-style file: arrays stored transposed, (N, 3, W, H) images, names as a cell of refs."""
    n, h, w = np.shape(labels)
    rng = np.random.default_rng(0)
    color = rng.integers(0, 255, size=(n, h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 3.0, size=(n, h, w)).astype(np.float32)
    with h5py.File(path, "w") as f:
        f["images"] = np.transpose(color, (0, 3, 2, 1))
        f["depths"] = np.transpose(depth, (0, 2, 1))
        f["labels"] = np.transpose(np.asarray(labels, np.uint16), (0, 2, 1))
        f["instances"] = np.transpose(np.asarray(instances, np.uint8), (0, 2, 1))
        refs = f.create_group("#refs#")
        ref_ds = f.create_dataset("names", (1, 11), dtype=h5py.ref_dtype)
        for k in range(11):
            word = {0: "wall", 2: "cup", 10: "floor"}.get(k, f"class{k + 1}")
            d = refs.create_dataset(f"n{k}", data=np.array([[ord(c)] for c in word], dtype=np.uint16))
            ref_ds[0, k] = d.ref
    return color, depth


def test_regions_from_labels_like_matlab():
    r = nyu.regions_from_labels(LABELS0, INST0, min_pixels=1)
    # sorted (label, instance) pairs: (3,1)=1, (3,2)=2, (7,1)=3, (11,1)=4; (0,0) is none
    assert r[0].tolist() == [1, 1, 1, 2, 2, 0]
    assert r[2].tolist() == [3, 3, 3, 3, 3, 3] and r[3].tolist() == [4] * 6
    small = nyu.regions_from_labels(LABELS0, INST0, min_pixels=5)
    # cup 1 (3 px) and cup 2 (4 px) are dropped, the rest renumbered 1..2
    assert small[0].tolist() == [0] * 6 and small[1].tolist() == [1, 1, 1, 0, 0, 0]
    assert small.max() == 2 and small[3, 0] == 2


def test_regions_keep_label_zero_with_instance():
    lab = np.zeros((2, 6), int)
    ins = np.zeros((2, 6), int)
    ins[0] = 5  # (0, 5) is not (0, 0): get_instance_masks keeps it
    r = nyu.regions_from_labels(lab, ins, min_pixels=1)
    assert r[0].tolist() == [1] * 6 and r[1].tolist() == [0] * 6


def test_load_frames_and_support(tmp_path):
    labels = np.stack([LABELS0, LABELS0])
    instances = np.stack([INST0, np.ones_like(INST0)])
    color, depth = _write_labeled(tmp_path / nyu.LABELED_FILE, labels, instances)
    cells = np.empty((2, 1), dtype=object)
    cells[0, 0] = np.array([[1.0, 3.0, 1.0], [2.0, 3.0, 1.0], [3.0, 0.0, 1.0]])
    cells[1, 0] = np.zeros((0, 0))
    scipy.io.savemat(tmp_path / nyu.SUPPORT_FILE, {"supportLabels": cells})

    assert nyu.detect(tmp_path) and nyu.detect(tmp_path / nyu.LABELED_FILE)
    frames = list(nyu.iter_frames(tmp_path, min_pixels=1))
    assert len(frames) == 2
    f0 = frames[0]
    np.testing.assert_array_equal(f0.color, color[0])
    np.testing.assert_allclose(f0.depth, depth[0])
    np.testing.assert_array_equal(f0.labels, LABELS0)
    assert f0.regions[0].tolist() == [1, 1, 1, 2, 2, 0]
    assert f0.support.tolist() == [[1, 3, 1], [2, 3, 1], [3, 0, 1]]
    assert frames[1].support.shape == (0, 3)
    assert nyu.read_floor_class_id(tmp_path) == 11

    seq = nyu.load_nyu(tmp_path, indices=[0], min_pixels=1)
    assert len(seq) == 1
    np.testing.assert_array_equal(seq.views[0].labels, f0.regions)
    # the default 10-pixel minimum drops every region of this tiny image (the largest has 9)
    assert nyu.load_nyu(tmp_path, indices=[0]).views[0].labels.max() == 0
    assert seq.annotations.extra["per_view_support"][0] == [[1, 3, 1], [2, 3, 1], [3, 0, 1]]
    assert seq.intrinsics.fx == pytest.approx(518.8579, abs=1e-3)


def test_registered_in_loaders(tmp_path):
    from supportmap.datasets.registry import LOADERS, detect_format

    _write_labeled(tmp_path / nyu.LABELED_FILE, np.stack([LABELS0]), np.stack([INST0]))
    assert "nyu" in LOADERS and detect_format(tmp_path) == "nyu"


def test_bad_files_raise(tmp_path):
    bad = tmp_path / nyu.LABELED_FILE
    bad.write_bytes(b"not hdf5")
    with pytest.raises(DataFormatError, match="HDF5"):
        list(nyu.iter_frames(bad))
    with h5py.File(tmp_path / "x_nyu.mat", "w") as f:
        f["images"] = np.zeros((1, 3, W, H), np.uint8)
    with pytest.raises(DataFormatError, match="depths"):
        list(nyu.iter_frames(tmp_path / "x_nyu.mat"))
    scipy.io.savemat(tmp_path / "s.mat", {"other": np.zeros(3)})
    with pytest.raises(DataFormatError, match="supportLabels"):
        nyu.read_support_labels(tmp_path / "s.mat")
    cells = np.empty((1, 1), dtype=object)
    cells[0, 0] = np.zeros((2, 2))
    scipy.io.savemat(tmp_path / "s2.mat", {"supportLabels": cells})
    with pytest.raises(DataFormatError, match="R x 3"):
        nyu.read_support_labels(tmp_path / "s2.mat")


def test_evaluate_nyu_counts_like_silberman(tmp_path, monkeypatch):
    import supportmap.pipeline
    from supportmap.evaluation.nyu_eval import evaluate_nyu
    from supportmap.results import Results

    big = np.ones((4, 4), int)
    _write_labeled(tmp_path / nyu.LABELED_FILE, np.stack([np.kron(LABELS0, big)]), np.stack([np.kron(INST0, big)]))
    cells = np.empty((1, 1), dtype=object)
    cells[0, 0] = np.array([[1.0, 3.0, 1.0], [2.0, 3.0, 1.0], [3.0, 0.0, 1.0]])  # cups on the table, table on floor
    scipy.io.savemat(tmp_path / nyu.SUPPORT_FILE, {"supportLabels": cells})

    def fake(seq, config, targets=None, views=None, **kw):
        reg = seq.views[0].labels  # regions 1, 2 cups, 3 table, 4 floor
        classes = {1: "prop", 2: "prop", 3: "furniture", 4: "floor"}
        rel = [(1, 3, "below"), (2, 3, "side"), (3, 4, "below")]  # cup 2's type is wrong
        return Results(["0"], [np.eye(4)], [reg], [1, 2, 3, 4], np.ones((1, 4), np.int64),
                       {"regions": [{"id": k, "class": c} for k, c in classes.items()],
                        "global": [{"supported": a, "supporter": b, "type": t} for a, b, t in rel]}, [])

    monkeypatch.setattr(supportmap.pipeline, "run_pipeline", fake)
    out = evaluate_nyu(tmp_path)
    sup = out["summary"]["single"]["support"]
    # table on the floor becomes [3, 0, 1]; the floor region adds [4, 0, 0] on both sides
    assert (sup["num_match"], sup["correct_agnostic"], sup["correct_aware"]) == (4, 4, 3)
    assert sup["aware"] == pytest.approx(0.75)
