"""The result folder: round trip, atomic replacement, interruption."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

from supportmap.datasets.atomic import atomic_folder, interrupt_guard
from supportmap.results import Results, read_results, write_results


def small_results() -> Results:
    """Two 8x10 views with three global regions, one relation and one order."""
    reg0 = np.zeros((8, 10), np.int32)
    reg0[:4, :5] = 1
    reg0[4:, :] = 3
    reg1 = np.zeros((8, 10), np.int32)
    reg1[:, 5:] = 2
    reg1[:4, :5] = 1
    pose1 = np.eye(4)
    pose1[:3, 3] = [0.5, -0.25, 1.0]
    c, s = np.cos(0.3), np.sin(0.3)
    pose1[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    support = {
        "regions": [{"id": 1, "class": "prop", "views": [0, 1]}, {"id": 2, "class": "prop", "views": [1]},
                    {"id": 3, "class": "furniture", "views": [0]}],
        "global": [{"supported": 1, "supporter": 3, "type": "below", "frequency": 2}],
        "views": [{"view": 0, "relations": [{"supported": 1, "supporter": 3, "type": "below"}]},
                  {"view": 1, "relations": []}],
        "resolution": [{"rule": "type", "kept": [1, 3, "below"], "dropped": [1, 3, "side"]}],
    }
    orders = [{"target": 3, "order": [1], "per_view": [
        {"view": 0, "steps": [{"region": 1, "visible": True}]},
        {"view": 1, "steps": [{"region": 1, "visible": True}]}]}]
    return Results(
        view_names=["000000", "000001"], poses=[np.eye(4), pose1], regions=[reg0, reg1], region_ids=[1, 2, 3],
        table=np.array([[2, 0, 1], [1, 2, 0]]), support=support, orders=orders,
        map_points=np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32),
        map_colors=np.random.default_rng(1).integers(0, 255, (50, 3)).astype(np.uint8),
        overlays=[np.full((8, 10, 3), 200, np.uint8), np.zeros((8, 10, 3), np.uint8)],
        report_html="<html><body>ok</body></html>", config={"seed": 0}, timings={"registration": 0.5},
        cache={"hits": 1, "misses": 1}, warnings=["view 3 overlaps nothing"], names={1: "red box"})


def test_round_trip(tmp_path):
    res = small_results()
    out = write_results(tmp_path / "out", res)
    for name in ("poses.txt", "map.ply", "map_points.ply", "regions/000000.png", "regions/000001.png",
                 "region_table.csv", "support.json", "order.json", "report.html", "overlays/000000.png", "config.yaml"):
        assert (out / name).is_file(), name
    back = read_results(out)
    assert back.n_views == 2
    for a, b in zip(res.regions, back.regions):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(back.poses[1], res.poses[1], atol=1e-7)
    assert back.region_ids == [1, 2, 3]
    np.testing.assert_array_equal(back.table, res.table)
    assert back.support == res.support
    assert back.orders == res.orders
    np.testing.assert_allclose(back.map_points, res.map_points)
    np.testing.assert_array_equal(back.map_colors, res.map_colors)
    np.testing.assert_array_equal(back.overlays[0], res.overlays[0])
    assert back.names == {1: "red box"} and back.cache == {"hits": 1, "misses": 1}
    assert back.warnings == res.warnings and back.timings == {"registration": 0.5}
    assert (out / "region_table.csv").read_text().splitlines()[:2] == ["view,1,2,3", "0,2,0,1"]
    order = json.loads((out / "order.json").read_text())
    assert order["orders"][0]["per_view"][0]["steps"] == [{"region": 1, "visible": True}]
    assert back.map is None                                      # points only: map.ply is the cloud too
    (out / "map_points.ply").unlink()                            # as an earlier release wrote it
    np.testing.assert_allclose(read_results(out).map_points, res.map_points)


def test_ply_is_readable_by_open3d(tmp_path):
    import open3d as o3d

    res = small_results()
    out = write_results(tmp_path / "out", res)
    pcd = o3d.io.read_point_cloud(str(out / "map.ply"))
    np.testing.assert_allclose(np.asarray(pcd.points), res.map_points, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pcd.colors) * 255, res.map_colors, atol=0.5)


def test_failed_write_keeps_earlier_out(tmp_path):
    out = write_results(tmp_path / "out", small_results())
    before = (out / "support.json").read_text()
    broken = small_results()
    broken.regions[1] = np.full((8, 10), 70000, np.int32)   # cannot be written as 16-bit ids
    broken.support = {"regions": [], "global": [], "views": []}
    with pytest.raises(Exception, match="16 bits"):
        write_results(out, broken)
    assert (out / "support.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]   # no temporary folder left


def test_interrupt_mid_write_keeps_earlier_out(tmp_path):
    out = write_results(tmp_path / "out", small_results())
    with pytest.raises(KeyboardInterrupt):
        with atomic_folder(out) as tmp:
            (tmp / "support.json").write_text("{}")
            os.kill(os.getpid(), signal.SIGTERM)   # turned into KeyboardInterrupt by the guard
    assert read_results(out).support == small_results().support
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_replace_and_new_folder(tmp_path):
    write_results(tmp_path / "a" / "out", small_results())
    res = small_results()
    res.orders = []
    write_results(tmp_path / "a" / "out", res)
    assert read_results(tmp_path / "a" / "out").orders == []
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["out"]


def test_guard_restores_sigterm():
    before = signal.getsignal(signal.SIGTERM)
    with interrupt_guard():
        assert signal.getsignal(signal.SIGTERM) is not before
    assert signal.getsignal(signal.SIGTERM) is before


def test_incomplete_folder_is_reported(tmp_path):
    from supportmap.datasets.errors import DataFormatError

    out = write_results(tmp_path / "out", small_results())
    (out / "order.json").unlink()
    with pytest.raises(DataFormatError, match="order.json"):
        read_results(out)


def test_view_indices_survive(tmp_path):
    res = small_results()
    res.view_ids = [0, 3]
    res.orders[0]["per_view"][1]["view"] = 3
    out = write_results(tmp_path / "out", res)
    assert sorted(p.name for p in (out / "regions").iterdir()) == ["000000.png", "000003.png"]
    assert [l.split()[0] for l in (out / "poses.txt").read_text().splitlines()] == ["0", "3"]
    back = read_results(out)
    assert back.view_ids == [0, 3]
    np.testing.assert_allclose(back.poses[1], res.poses[1], atol=1e-7)
    assert (out / "region_table.csv").read_text().splitlines()[2] == "3,1,2,0"


def test_interrupt_between_renames_restores_earlier_out(tmp_path, monkeypatch):
    from pathlib import Path

    out = write_results(tmp_path / "out", small_results())
    real_rename = Path.rename

    def rename(self, target):
        if ".tmp-" in self.name:          # the new folder moving into place: interrupted right here
            raise KeyboardInterrupt
        return real_rename(self, target)

    monkeypatch.setattr(Path, "rename", rename)
    res = small_results()
    res.orders = []
    with pytest.raises(KeyboardInterrupt):
        write_results(out, res)
    monkeypatch.undo()
    assert read_results(out).orders == small_results().orders
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_fast_png_settings_are_lossless(tmp_path):
    rng = np.random.default_rng(5)
    res = small_results()
    res.regions = [rng.integers(0, 65536, (48, 64)).astype(np.int32), np.kron(rng.integers(0, 9, (6, 8)),
                                                                             np.ones((8, 8), np.int32))]
    res.overlays = [rng.integers(0, 256, (48, 90, 3), dtype=np.uint8), np.full((48, 90, 3), (250, 3, 77), np.uint8)]
    back = read_results(write_results(tmp_path / "out", res))
    assert all((a == b).all() for a, b in zip(back.regions, res.regions))
    assert all((a == b).all() for a, b in zip(back.overlays, res.overlays))
    assert back.overlays[1][0, 0].tolist() == [250, 3, 77]        # RGB order kept
