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


def test_register_takes_the_sift_begun_early_and_recomputes_a_changed_view(shared_data, monkeypatch):
    """``features.start_features`` (begun by `supportmap register` while registration imports) hands its
    results to registration's preparation; a view whose depth array was replaced since is computed again."""
    import dataclasses
    import threading

    import numpy as np

    from supportmap.datasets.loaders.sevenscenes import load_sevenscenes
    from supportmap.registration import features

    views = load_sevenscenes(shared_data / "sevenscenes-kitchen", max_views=2).views
    threads: list[str] = []
    real = features.extract_features

    def counting(view, **kw):
        threads.append(threading.current_thread().name)
        return real(view, **kw)

    monkeypatch.setattr(features, "extract_features", counting)
    features.start_features(views, n_features=500, scale=0.5)
    early = features.view_features(views[0], n_features=500, scale=0.5)
    for _, job in list(features._early.values()):   # view 1's early SIFT done (not cancelled below)
        job.result()
    screened = dataclasses.replace(views[1], depth=views[1].depth.copy())   # as screening replaces a depth
    again = features.view_features(screened, n_features=500, scale=0.5)
    features.drop_early_features()
    assert not features._early
    assert threads[0].startswith("sift") and threads[-1] == threading.current_thread().name
    assert len(threads) == 3   # views 0 and 1 early, view 1 once more for its new depth array
    direct = real(views[0], n_features=500, scale=0.5)
    assert len(early.points) > 50 and np.array_equal(early.descriptors, direct.descriptors)
    assert np.array_equal(again.points, real(views[1], n_features=500, scale=0.5).points)


def test_cli_runs_one_blas_thread_unless_told_otherwise():
    import os
    import subprocess
    import sys

    code = "import supportmap.cli, os; print(os.environ['OPENBLAS_NUM_THREADS'])"
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    assert subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True).stdout.strip() == "1"
    assert subprocess.run([sys.executable, "-c", code], env={**env, "OPENBLAS_NUM_THREADS": "2"},
                          capture_output=True, text=True, check=True).stdout.strip() == "2"


def test_registration_modules_import_alone():
    """Importing one registration module (features) leaves open3d and scipy unloaded (they are a second of
    start-up, which `supportmap register` spends beside the early SIFT)."""
    import subprocess
    import sys

    code = ("import sys, supportmap.registration.features as f; "
            "print(sorted(m for m in ('open3d', 'scipy') if m in sys.modules)); "
            "from supportmap.registration import register_sequence, BACKENDS; print(BACKENDS[0])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["[]", "sift-icp"]
