"""Incremental runs: a sequence that gained a view keeps its cached poses and registers only the new view."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from supportmap.commands.pipeline_cmd import cache_dir_for, run_and_write
from supportmap.config import load_config
from supportmap.datasets.native import read_sequence
from supportmap.registration.metrics import rotation_angle_deg
from supportmap.results import read_results

N = 6   # the conftest's circular scene: the first N - 1 views first, then the last one


def _config(**pipeline):
    return load_config(segmentation={"regions": "labels"}, pipeline=pipeline,
                       output={"report": False, "overlays": False, "map": False})


def _copy_view(src: Path, dst: Path, k: int) -> None:
    for sub in ("color", "depth", "labels"):
        (dst / sub).mkdir(parents=True, exist_ok=True)
        shutil.copy(src / sub / f"{k:06d}.png", dst / sub / f"{k:06d}.png")


@pytest.fixture(scope="module")
def grown(circular_scene, tmp_path_factory):
    """A folder of the first N - 1 views with its result and cache (one run, shared by the module)."""
    root = tmp_path_factory.mktemp("incremental")
    seq = root / "seq"
    seq.mkdir()
    for name in ("camera.json", "scene.json"):
        shutil.copy(circular_scene / name, seq / name)
    for k in range(N - 1):
        _copy_view(circular_scene, seq, k)
    run_and_write(seq, root / "out", _config())
    return root


@pytest.fixture
def work(grown, tmp_path):
    """A private copy of ``grown`` (folder, result and cache) for one test."""
    from supportmap import incremental

    incremental._PREPARED.clear()   # no registration data kept from an earlier test
    for name in ("seq", "out", ".out.cache"):
        shutil.copytree(grown / name, tmp_path / name)
    return tmp_path


def _calls(monkeypatch) -> list:
    """The pairs registered (i, j names) from now on; a full registration fails the test."""
    import supportmap.registration.prepare as prepare
    import supportmap.registration.sequence as sequence

    pairs = []
    original = prepare.register_view_pair

    def counted(views, prepared, i, j, keywords):
        pairs.append((views[i].name, views[j].name))
        return original(views, prepared, i, j, keywords)

    def full(*args, **kwargs):
        raise AssertionError("the whole sequence was registered again")

    monkeypatch.setattr(prepare, "register_view_pair", counted)
    monkeypatch.setattr(sequence, "register_sequence", full)
    return pairs


def _pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    e = np.linalg.inv(a) @ b
    return float(np.linalg.norm(e[:3, 3])), float(rotation_angle_deg(e[:3, :3]))


def test_resume_registers_only_the_new_view(work, circular_scene, monkeypatch):
    before = read_results(work / "out")
    assert len(before.view_ids) == N - 1
    _copy_view(circular_scene, work / "seq", N - 1)
    pairs = _calls(monkeypatch)
    run_and_write(work / "seq", work / "out", _config(), resume=True)
    after = read_results(work / "out")
    assert after.view_ids == list(range(N))
    # the old poses are the cached ones, unchanged
    for a, b in zip(before.poses, after.poses[:N - 1]):
        np.testing.assert_array_equal(a, b)
    # registration ran for the new view only: every pair tried holds it
    new = f"{N - 1:06d}"
    assert pairs and all(new in p for p in pairs)
    # the new view's pose against view 0 as the truth has it: within 1 cm and 1 degree
    truth = read_sequence(circular_scene)
    true_rel = np.linalg.inv(truth.views[0].pose) @ truth.views[N - 1].pose
    got_rel = np.linalg.inv(after.poses[0]) @ after.poses[N - 1]
    metres, degrees = _pose_error(true_rel, got_rel)
    assert metres < 0.01 and degrees < 1.0
    # old views' per-view outputs are cache hits, the new one is computed
    assert after.cache["hits"] >= N - 1


def test_resume_reads_the_region_tables_pair_matches_from_the_cache(work, circular_scene, tmp_path):
    """A new process (nothing in memory) resuming a grown sequence takes the old views' pair matches and co-visible
    votes from the run's cache (the tr-memo entry) and gives the table computed without them."""
    from supportmap.multiview.region_table import MEMO

    _copy_view(circular_scene, work / "seq", N - 1)
    spare = tmp_path / "spare"
    shutil.copytree(work, spare, ignore=shutil.ignore_patterns("spare"))
    MEMO.clear()
    assert (cache_dir_for(work / "out") / "tr-memo.json").is_file()
    run_and_write(work / "seq", work / "out", _config(), resume=True)
    # the N - 2 pairs of neighbours among the old views and the old views' votes for each other were read back
    assert MEMO.hits >= (N - 2) + (N - 1) * (N - 2)
    for p in cache_dir_for(spare / "out").glob("tr-memo.*"):
        p.unlink()
    MEMO.clear()
    from supportmap import incremental

    incremental._PREPARED.clear()
    run_and_write(spare / "seq", spare / "out", _config(), resume=True)
    assert MEMO.hits == 0
    a, b = read_results(work / "out"), read_results(spare / "out")
    assert a.view_ids == b.view_ids == list(range(N))
    np.testing.assert_array_equal(a.table, b.table)
    assert a.support["global"] == b.support["global"] and a.orders == b.orders


def test_full_registration_every_n_views(work, circular_scene):
    from supportmap.incremental import resume_registration
    from supportmap.pipeline import registration_stage, screen_views
    from supportmap.stages import Cache

    _copy_view(circular_scene, work / "seq", N - 1)
    seq = read_sequence(work / "seq")
    _, views, _ = screen_views(seq.views, list(range(len(seq))))
    stage = registration_stage(_config())
    cache = Cache(cache_dir_for(work / "out"))
    # one view added, a full registration due every view: the whole sequence is registered again
    assert resume_registration(cache, stage, views, seq.circular, 1) is None
    reg = resume_registration(cache, stage, views, seq.circular, 5)
    assert reg is not None and reg.since_full == 1
    assert reg.report["incremental"]["added"] == [f"{N - 1:06d}"]
    # stored under the whole selection's key: asked again, the stage's own entry answers
    assert resume_registration(cache, stage, views, seq.circular, 5) is None


def test_watch_once_processes_the_new_view(work, circular_scene, monkeypatch):
    from typer.testing import CliRunner

    from supportmap.cli import app

    _copy_view(circular_scene, work / "seq", N - 1)
    pairs = _calls(monkeypatch)
    result = CliRunner().invoke(app, ["watch", str(work / "seq"), "--out", str(work / "out"), "--once",
                                      "--interval", "0.05", "--regions", "labels"])
    assert result.exit_code == 0, result.output
    # one run over the views there, on the cached poses: only the new view was registered
    assert f"({N} views): " in result.output and f"{N}/{N} views kept" in result.output
    assert pairs and all(f"{N - 1:06d}" in p for p in pairs)
    assert read_results(work / "out").view_ids == list(range(N))


def test_watch_waits_for_files_to_settle(tmp_path):
    from supportmap.commands.watch import stable_views

    assert stable_views({"a": (5, 6)}, {"a": (5, 6), "b": (5, 6)}) == ["a"]      # b is new: wait a poll
    assert stable_views({"a": (5, 3)}, {"a": (5, 6)}) == []                      # depth still growing
    assert stable_views({"a": (0, 6)}, {"a": (0, 6)}) == []                      # an empty file


def test_unregistrable_new_view_is_named(work, circular_scene, monkeypatch):
    from supportmap.datasets.native import read_depth_u16, write_png

    _copy_view(circular_scene, work / "seq", N - 1)
    name = f"{N - 1:06d}"
    depth = work / "seq" / "depth" / f"{name}.png"
    write_png(depth, np.zeros_like(read_depth_u16(depth)))   # no depth readings: nothing to register by
    _calls(monkeypatch)
    run_and_write(work / "seq", work / "out", _config(), resume=True)
    res = read_results(work / "out")
    assert res.view_ids == list(range(N - 1))
    assert any(f"view {name} could not be registered" in w for w in res.warnings), res.warnings


def test_grown_sequence_read_again_decodes_only_the_new_view(work, circular_scene, monkeypatch):
    """read_sequence's in-process memo: the views read before are not decoded again, a rewritten file is,
    and a changed array of one read does not reach the next read."""
    from supportmap.datasets import native

    monkeypatch.setattr(native, "_READ", {})
    decoded = []
    original = native._decode_view_images
    monkeypatch.setattr(native, "_decode_view_images", lambda cf, *a: decoded.append(cf.stem) or original(cf, *a))
    seq = work / "seq"
    first = read_sequence(seq)
    assert len(decoded) == N - 1
    first.views[0].color[:] = 0
    _copy_view(circular_scene, seq, N - 1)
    decoded.clear()
    again = read_sequence(seq)
    assert decoded == [f"{N - 1:06d}"]
    assert again.views[0].color.any()
    shutil.copy(circular_scene / "depth" / f"{N - 1:06d}.png", seq / "depth" / f"{0:06d}.png")   # view 0 rewritten
    decoded.clear()
    third = read_sequence(seq)
    assert decoded == [f"{0:06d}"]
    np.testing.assert_array_equal(third.views[0].depth, again.views[N - 1].depth)
