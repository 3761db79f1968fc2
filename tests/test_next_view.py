"""Next-best view: the voxel grid from depth, the ranking on a generated scene, and `supportmap next-view`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from supportmap.datasets.native import matrix_to_quat
from supportmap.datasets.types import CameraIntrinsics, View
from supportmap.multiview.next_view import (FREE, OCCUPIED, UNKNOWN, empty_grid, integrate_depth, look_at,
                                            visible_unknown)


from conftest import run_cli  # noqa: E402 - the shared in-process CLI runner


def write_poses(path, poses) -> None:
    lines = [f"{i} " + " ".join(f"{v:.9f}" for v in (*p[:3, 3], *matrix_to_quat(p[:3, :3]))) for i, p in enumerate(poses)]
    path.write_text("\n".join(lines) + "\n")


def test_voxel_grid_from_a_hand_made_depth_view():
    # a camera at the origin looking along +z at a wall 1.01 m away; the left half of the image has no reading
    k = CameraIntrinsics(40, 30, 40.0, 40.0, 19.5, 14.5)
    depth = np.full((30, 40), 1.01, np.float32)
    depth[:, :20] = 0.0
    view = View(color=np.zeros((30, 40, 3), np.uint8), depth=depth, intrinsics=k, pose=np.eye(4))
    grid = integrate_depth(empty_grid([-0.4, -0.3, 0.0], [0.4, 0.3, 1.6], 0.02), [view], stride=1)
    at = lambda x, y, z: grid.state.ravel()[grid.cells(np.array([[x, y, z]]))[0][0]]  # noqa: E731
    assert at(0.1, 0.0, 0.5) == FREE           # crossed by rays before their reading
    assert at(0.1, 0.0, 1.01) == OCCUPIED      # the reading
    assert at(0.1, 0.0, 1.3) == UNKNOWN        # behind the wall
    assert at(-0.1, 0.0, 0.5) == UNKNOWN       # where the camera had no reading
    assert at(0.1, 0.0, 0.05) == UNKNOWN       # outside the field of view, near the camera
    counts = grid.counts()
    assert counts["free"] > counts["occupied"] > 0
    # a camera behind the wall sees the unknown space there; the camera's own pose sees nothing new
    behind = look_at([0.1, 0.0, 1.5], [0.1, 0.0, 1.0])
    assert len(visible_unknown(grid, behind, k)) > 0


@pytest.fixture(scope="module")
def arc_result(tmp_path_factory):
    """A frontal arc of 2 views of a generated scene, run with ground-truth regions and given poses."""
    from supportmap.config import load_config
    from supportmap.datasets.native import read_sequence
    from supportmap.datasets.synthetic import generate_sequence
    from supportmap.pipeline import run_pipeline

    root = tmp_path_factory.mktemp("next_view")
    scene = generate_sequence(root / "scene", seed=11, n_views=2, frontal=True, templates=0)
    seq = read_sequence(scene)
    cfg = load_config(None, segmentation={"regions": "labels"}, pipeline={"use_given_poses": True},
                      output={"overlays": False, "report": False})
    res = run_pipeline(seq, cfg)
    res.save(root / "result")
    props = [r for r in res.support["regions"] if r["class"] == "prop" and "centroid" in r]
    centre = np.mean([r["centroid"] for r in props], axis=0)
    eye = seq.views[0].pose[:3, 3]
    far = eye.copy()
    far[:2] = 2 * centre[:2] - eye[:2]          # the first view's pose mirrored through the pile: the far side
    # candidate 0: a copy of view 1's pose; candidate 1: the far side
    write_poses(root / "candidates.txt", [seq.views[1].pose, look_at(far, centre)])
    return {"scene": scene, "result": root / "result", "candidates": root / "candidates.txt",
            "target": int(props[0]["id"])}


def test_far_side_outranks_a_copy_of_an_existing_view(arc_result, monkeypatch, capsys):
    code, out, err = run_cli(monkeypatch, capsys, "next-view", str(arc_result["result"]), "--candidates",
                             str(arc_result["candidates"]), "--seq", str(arc_result["scene"]), "--json")
    assert code == 0, err
    ranking = json.loads(out)["ranking"]
    assert [r["candidate"] for r in ranking] == [1, 0]
    assert ranking[0]["score"] > 2 * ranking[1]["score"]
    assert all(isinstance(r["why"], str) and r["why"] for r in ranking)


def test_cli_json_ranking_sorted_with_proposed_poses(arc_result, monkeypatch, capsys):
    code, out, err = run_cli(monkeypatch, capsys, "next-view", str(arc_result["result"]), "--target",
                             str(arc_result["target"]), "--json")
    assert code == 0, err
    data = json.loads(out)                      # stdout holds the JSON and nothing else
    scores = [r["score"] for r in data["ranking"]]
    assert len(scores) == 24 and scores == sorted(scores, reverse=True)
    assert sorted(r["candidate"] for r in data["ranking"]) == list(range(24))
    assert "map.ply" in data["note"]            # no --seq: said so


def test_bad_target_and_bad_candidates_exit_2(arc_result, monkeypatch, capsys, tmp_path):
    code, _, err = run_cli(monkeypatch, capsys, "next-view", str(arc_result["result"]), "--target", "999", "--json")
    assert code == 2 and "target 999" in err
    bad = tmp_path / "bad.txt"
    bad.write_text("0 1 2 3\n")
    code, _, err = run_cli(monkeypatch, capsys, "next-view", str(arc_result["result"]), "--candidates", str(bad))
    assert code == 2 and "bad.txt" in err
    code, _, err = run_cli(monkeypatch, capsys, "next-view", str(arc_result["result"]), "--candidates",
                           str(tmp_path / "missing.txt"))
    assert code == 2 and "does not exist" in err
