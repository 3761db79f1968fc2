"""The stage interface and the runner (supportmap/stages.py), the settings factories, and the steps moved to
their floors (multiview/global_regions.py, datasets/labels.py)."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import yaml

from supportmap.config import load_config
from supportmap.datasets.errors import ConfigError
from supportmap.datasets.labels import display_names, local_labels
from supportmap.datasets.types import ObjectInfo, SceneAnnotations, StructureClass
from supportmap.multiview.global_regions import global_classes, majority
from supportmap.stages import (Runner, Saved, Stage, detection_keywords, fusion_settings, map_settings,
                               mapping_settings, registration_settings, verify_keywords, view_settings)
from tests.conftest import run_cli

CALLS: list[int] = []


def _square(x: int, settings: dict) -> int:
    CALLS.append(x)
    return x * x + settings["add"]


def _stage(add: int = 0) -> Stage[int]:
    saved = Saved(key=lambda x, s: f"sq-{x}-{s['add']}", save=lambda out: ({"v": np.array([out])}, {}),
                  load=lambda arrays, info: int(arrays["v"][0]), arrays=("v",))
    return Stage("square", _square, {"add": add}, saved)


# ---------------------------------------------------------------- runner

@pytest.mark.parametrize("mode", ["serial", "threads"])
def test_runner_each_in_order_cached_and_ticked(tmp_path, mode):
    ticks: list[str] = []
    CALLS.clear()
    runner = Runner(tmp_path / "c", progress=ticks.append, workers=2, mode=mode)
    items = [(x,) for x in (3, 1, 4, 1, 5)]
    assert runner.each(_stage(1), items, [f"i{k}" for k in range(5)]) == [10, 2, 17, 2, 26]
    assert ticks == ["i0", "i1", "i2", "i3", "i4"] and runner.cache.misses == 5
    CALLS.clear()
    again = Runner(tmp_path / "c", workers=2, mode=mode)
    assert again.each(_stage(1), items, [""] * 5) == [10, 2, 17, 2, 26]
    assert CALLS == [] and again.cache.hits == 5                 # every item from the cache
    assert Runner(tmp_path / "c", resume=False).each(_stage(1), items[:1], [""]) == [10]
    assert CALLS == [3]                                          # without resume the cache is not read


def test_runner_call_times_and_caches_by_settings(tmp_path):
    runner = Runner(tmp_path)
    CALLS.clear()
    assert runner(_stage(0), 4) == 16 and runner(_stage(0), 4) == 16 and runner(_stage(2), 4) == 18
    assert CALLS == [4, 4] and runner.cache.hits == 1            # other settings, other key
    assert set(runner.timer.seconds) == {"square"}


def test_until_names_a_stage():
    with pytest.raises(ConfigError, match="--until: expected one of registration, mapping, fusion, order"):
        Runner(until="segmentation")
    r = Runner(until="mapping")
    assert not r.stops_after("registration") and r.stops_after("mapping") and r.stops_after("fusion")
    assert not Runner(until="order").stops_after("fusion") and not Runner().stops_after("registration")


# ---------------------------------------------------------------- settings factories

def _named(fn) -> set[str]:
    return {n for n, p in inspect.signature(fn).parameters.items() if p.kind is not inspect.Parameter.VAR_KEYWORD}


def test_factories_name_only_real_keywords():
    from supportmap.inference.detection import detect_target
    from supportmap.inference.segmentation import segment_view
    from supportmap.multiview.fusion import fuse_support
    from supportmap.multiview.physics import check_support
    from supportmap.multiview.region_table import build_region_table
    from supportmap.registration.sequence import register_sequence
    from supportmap.registration.tsdf import build_map

    cfg = load_config()
    # build_region_table takes **params: a renamed keyword would vanish there silently, so it is checked here
    from supportmap.multiview.mapping import map_two_views

    assert set(mapping_settings(cfg).keywords) <= _named(build_region_table) | _named(map_two_views)
    assert set(registration_settings(cfg).keywords) <= _named(register_sequence)
    assert set(view_settings(cfg).segment) <= _named(segment_view)
    assert set(fusion_settings(cfg)) <= _named(fuse_support)
    assert set(detection_keywords(cfg)) <= _named(detect_target)
    assert set(map_settings(cfg)) <= _named(build_map)
    assert set(verify_keywords(cfg)) <= _named(check_support)


def test_workers_and_the_one_seed_reach_every_stage():
    cfg = load_config(pipeline={"workers": 1}, seed=7)
    assert registration_settings(cfg).keywords["workers"] == 1 and mapping_settings(cfg).keywords["workers"] == 1
    assert registration_settings(cfg).keywords["seed"] == 7 and mapping_settings(cfg).keywords["seed"] == 7
    assert view_settings(cfg).segment["seed"] == 7 and view_settings(cfg).seed == 7
    assert detection_keywords(cfg)["seed"] == 7


def test_a_section_seed_names_the_one_seed(tmp_path):
    f = tmp_path / "old.yaml"
    f.write_text("segmentation:\n  seed: 3\ndetection:\n  seed: 3\n")
    with pytest.raises(ConfigError, match=r"old\.yaml: invalid config: segmentation\.seed, detection\.seed: .*"
                                          r"top-level 'seed:'"):
        load_config(f)


def test_a_rule_threshold_from_yaml_reaches_the_view_stage_and_its_cache_key(tmp_path):
    from supportmap.pipeline import view_key
    from supportmap.datasets.types import CameraIntrinsics, View

    f = tmp_path / "rules.yaml"
    f.write_text("inference:\n  method: rules\n  rules:\n    gap_tol: 0.05\n")
    cfg = load_config(f)
    assert view_settings(cfg).rule_thresholds["gap_tol"] == 0.05
    assert view_settings(cfg).rule_thresholds["overlap_min"] == 0.1
    view = View(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32), CameraIntrinsics(4, 4, 4, 4, 2, 2))
    assert view_key(view, 0, view_settings(cfg)) != view_key(view, 0, view_settings(load_config()))


def test_a_rule_threshold_from_yaml_is_in_the_results_config(circular_scene, tmp_path, monkeypatch, capsys):
    f = tmp_path / "rules.yaml"
    f.write_text("inference:\n  method: rules\n  rules:\n    gap_tol: 0.05\npipeline:\n  use_given_poses: true\n"
                 "output:\n  map: false\n  overlays: false\n  report: false\n")
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "run", str(circular_scene), "-o", str(out), "--config", str(f),
                           "--regions", "labels", "--views", "0,1", "--until", "mapping")
    assert code == 0, err
    written = yaml.safe_load((out / "config.yaml").read_text())
    assert written["inference"]["rules"]["gap_tol"] == 0.05 and written["seed"] == 0
    assert "seed" not in written["registration"] and "seed" not in written["segmentation"]
    assert (out / "region_table.csv").is_file()


# ---------------------------------------------------------------- register and run --until registration

def test_register_and_run_until_registration_write_the_same_folder(circular_scene, tmp_path, monkeypatch, capsys):
    from supportmap.datasets.native import read_poses, read_sequence

    f = tmp_path / "given.yaml"
    f.write_text("pipeline:\n  use_given_poses: true\noutput:\n  map: false\n")
    a, b = tmp_path / "reg", tmp_path / "run"
    code, _, err = run_cli(monkeypatch, capsys, "register", str(circular_scene), "-o", str(a), "--config", str(f))
    assert code == 0, err
    code, _, err = run_cli(monkeypatch, capsys, "run", str(circular_scene), "-o", str(b), "--config", str(f),
                           "--until", "registration")
    assert code == 0, err
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir()) and "registration.json" in names
    assert (a / "poses.txt").read_text() == (b / "poses.txt").read_text()
    given = read_sequence(circular_scene)
    poses = read_poses(a / "poses.txt")
    assert sorted(poses) == list(range(len(given)))
    np.testing.assert_allclose(poses[2], given.views[2].pose, atol=1e-6)   # use_given_poses reaches register


# ---------------------------------------------------------------- the steps on their floors

def test_class_vote_is_the_majority_with_ties_by_name():
    assert majority(["prop", "furniture", "prop"]) == "prop"
    assert majority(["prop", "furniture"]) == "furniture"       # a tie: the first name
    table = np.array([[1, 2, 0], [3, 0, 0], [1, 1, 0]])          # 3 views x 3 global regions (local ids)
    classes = [{1: "furniture", 2: "prop"}, {3: "furniture"}, {1: "prop"}]
    assert global_classes(table, [10, 11, 12], classes) == {10: "furniture", 11: "prop", 12: "prop"}


def test_display_names_follow_the_ground_truth_through_the_shuffle():
    truth = [np.array([[0, 7, 7], [42, 42, 0]]), np.array([[42, 0, 7], [0, 0, 7]])]
    local = [local_labels(t, seed=0, view=v) for v, t in enumerate(truth)]
    # one global region per object, as a correct T_R would hold them
    table = np.array([[local[0][0, 1], local[0][1, 0]], [local[1][0, 2], local[1][0, 0]]])
    ann = SceneAnnotations(objects=[ObjectInfo(7, "mug", StructureClass.PROP), ObjectInfo(42, "box", StructureClass.PROP)])
    assert display_names(ann, table, [1, 2], truth, local) == {1: "mug", 2: "box"}
    assert display_names(None, table, [1, 2], truth, local) == {}


def test_per_view_stage_the_same_serial_and_in_processes(circular_scene):
    from supportmap.datasets.native import read_sequence
    from supportmap.pipeline import view_stage

    seq = read_sequence(circular_scene)
    cfg = load_config(segmentation={"regions": "labels"}, inference={"method": "rules"})
    items = [(seq.views[i], i) for i in (0, 1)]
    got = {mode: Runner(workers=2, mode=mode).each(view_stage(cfg), items, ["0", "1"])
           for mode in ("serial", "processes")}
    for (lab_a, cls_a, rel_a), (lab_b, cls_b, rel_b) in zip(got["serial"], got["processes"]):
        np.testing.assert_array_equal(lab_a, lab_b)
        assert cls_a == cls_b and rel_a == rel_b and len(cls_a) > 3
