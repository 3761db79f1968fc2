"""The removal tests' building blocks shared by the generator's ground truth, the order replay and the physics check."""

from __future__ import annotations

import numpy as np

from supportmap.datasets.synthetic.replay import inside
from supportmap.datasets.synthetic.truth import displaced

UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])


def turned_about_z(degrees: float) -> np.ndarray:
    half = np.radians(degrees) / 2
    return np.array([np.cos(half), 0.0, 0.0, np.sin(half)])


def test_displaced_counts_moves_and_turns_beyond_the_tolerances():
    before = {g: (np.zeros(3), UPRIGHT) for g in (1, 2, 3, 4, 5)}
    after = {1: (np.array([0.005, 0.0, 0.0]), UPRIGHT),      # 5 mm: under 1 cm
             2: (np.array([0.0, 0.03, 0.04]), UPRIGHT),      # 5 cm
             3: (np.zeros(3), turned_about_z(3.0)),          # turned 3 degrees: under 5
             4: (np.zeros(3), turned_about_z(10.0)),         # turned 10 degrees, not moved
             5: (np.array([0.0, 0.0, -0.2]), UPRIGHT)}       # fell, but it was removed
    out = displaced(before, after, {5}, move_tol=0.01, turn_tol=np.radians(5.0))
    assert sorted(out) == [2, 4]
    assert abs(out[2] - 0.05) < 1e-12 and out[4] == 0.0


def test_contents_leave_with_their_container_nested_ones_too():
    contents = {10: [11, 12], 12: [13], 20: [21]}
    assert inside(10, contents) == [11, 12, 13]
    assert inside(12, contents) == [13]
    assert inside(13, contents) == []
    assert inside(99, contents) == []
