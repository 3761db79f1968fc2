"""Shared fixtures: paths to the real frames in ../shared/data and generated synthetic scenes."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The read-only folder of real captures (../shared/data)."""
    assert SHARED_DATA.is_dir(), f"real test data not found at {SHARED_DATA}"
    return SHARED_DATA


@pytest.fixture(scope="session")
def circular_scene(tmp_path_factory) -> Path:
    """One generated circular scene (6 views, fixed seed) in the native format, shared by the session."""
    from supportmap.datasets.synthetic import generate_sequence

    out = tmp_path_factory.mktemp("synthetic") / "circular"
    return generate_sequence(out, seed=7, n_views=6)


@pytest.fixture(scope="session")
def frontal_scene(tmp_path_factory) -> Path:
    """One generated frontal single-view scene (fixed seed) in the native format."""
    from supportmap.datasets.synthetic import generate_sequence

    out = tmp_path_factory.mktemp("synthetic") / "frontal"
    return generate_sequence(out, seed=3, n_views=1, frontal=True)


def run_cli(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """Run ``supportmap ARGS`` through main() in-process; (exit code, stdout, stderr)."""
    from supportmap.cli import main

    monkeypatch.setattr(sys, "argv", ["supportmap", "--quiet", *args])
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out = capsys.readouterr()
    return code, out.out, out.err


def rigid(rotvec, t) -> np.ndarray:
    """4x4 rigid transform from a rotation vector (radians) and a translation."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def transform_error(est: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(rotation degrees, translation metres) of ``est`` relative to ``truth``."""
    from supportmap.registration.metrics import rotation_angle_deg

    e = np.linalg.inv(truth) @ est
    return float(rotation_angle_deg(e[:3, :3])), float(np.linalg.norm(e[:3, 3]))
