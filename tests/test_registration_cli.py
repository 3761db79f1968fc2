"""`supportmap register SEQ --out OUT` writes poses.txt, map.ply and registration.json."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from supportmap.cli import app
from supportmap.datasets.native import read_poses, write_sequence
from supportmap.registration.metrics import ate_rmse


def test_register_command_writes_poses_map_and_report(shared_data, tmp_path):
    from supportmap.datasets.loaders.sevenscenes import load_sevenscenes

    seq = load_sevenscenes(shared_data / "sevenscenes-kitchen", max_views=3)
    native = write_sequence(seq, tmp_path / "kitchen3")
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["register", str(native), "--out", str(out)])
    assert result.exit_code == 0, result.output
    poses = read_poses(out / "poses.txt")
    assert sorted(poses) == [0, 1, 2]
    assert ate_rmse([poses[k] for k in range(3)], [v.pose for v in seq.views]) < 0.03
    report = json.loads((out / "registration.json").read_text())
    assert report["failed_views"] == [] and len(report["pairs"]) >= 2
    assert {"inliers", "fitness", "rmse", "failed"} <= set(report["pairs"][0])
    assert (out / "map.ply").stat().st_size > 10000
    assert not any(p.name.startswith(".out.tmp") for p in tmp_path.iterdir())


def test_register_command_rejects_unknown_backend(shared_data, tmp_path):
    result = CliRunner().invoke(app, ["register", str(tmp_path), "--out", str(tmp_path / "o"), "--backend", "x"])
    assert result.exit_code != 0
    assert not (tmp_path / "o").exists()
