"""`supportmap synth` and `supportmap replay` through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from supportmap.cli import app
from supportmap.datasets.native import read_sequence
from supportmap.datasets.synthetic import hand_built, scene_seed

runner = CliRunner()


def test_replay_json(tmp_path: Path) -> None:
    scene = hand_built("stack3", tmp_path / "stack3", noise=False)
    res = runner.invoke(app, ["replay", str(scene), "--target", "10", "--order", "12", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["target"] == 10 and out["order"] == [12] and out["damaged"] == [11]
    assert set(out["displacement"]) == {"11"} and out["displacement"]["11"] > 0.05
    res = runner.invoke(app, ["replay", str(scene), "--target", "10", "--order", "12,11"])
    assert res.exit_code == 0 and "no damage" in res.output


def test_synth_writes_scenes(tmp_path: Path) -> None:
    res = runner.invoke(app, ["--quiet", "synth", "--out", str(tmp_path / "ds"), "--scenes", "1", "--views", "2",
                              "--seed", "5", "--workers", "1"])
    assert res.exit_code == 0, res.output
    seq = read_sequence(tmp_path / "ds" / "scene_000")
    assert len(seq) == 2 and seq.annotations is not None
    state = json.loads((tmp_path / "ds" / "scene_000" / "simulation.json").read_text())
    assert state["seed"] == scene_seed(5, 0)
    res = runner.invoke(app, ["--quiet", "synth", "--out", str(tmp_path / "ds2"), "--views", "1", "--workers", "1",
                              "--arrangement", "stack3", "--arrangement", "leaning"])
    assert res.exit_code == 0, res.output
    scene = json.loads((tmp_path / "ds2" / "scene_000" / "scene.json").read_text())
    assert scene["arrangements"] == ["stack3", "leaning"]
    assert sum(o["class"] == "prop" for o in scene["objects"]) == 5
