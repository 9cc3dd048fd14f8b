"""scripts/evidence_threshold.py: d_goal against the distance to a target view."""

from __future__ import annotations

import numpy as np
import pytest

from tests.scripts import load_script


@pytest.fixture(scope="module")
def script():
    return load_script("evidence_threshold")


def test_distances_are_to_the_trajectorys_own_goal_set(script):
    # Two trajectories of 3 waypoints along x at 10 mm spacing; goal set 0 has one
    # view at x = 0, goal set 1 views at x = 100 mm and x = 25 mm (one masked out).
    positions = np.zeros((6, 3))
    positions[:, 0] = [0.0, 0.01, 0.02, 0.0, 0.01, 0.02]
    trajectories = np.array(
        [[0, 3, 0, 0, 0, 0, 0], [3, 3, 0, 0, 0, 0, 1]], dtype=np.int64
    )
    goal_positions = np.zeros((2, 2, 3))
    goal_positions[1, :, 0] = [0.1, 0.025]
    goal_mask = np.array([[True, False], [True, False]])
    d_goal = np.array([0.1, 0.5, 0.9, 0.1, 0.5, 0.9])
    rows = script.view_distance_table(
        trajectories, d_goal, positions, goal_positions, goal_mask, 1.0, [0.2, 0.6]
    )
    # k = 0.2: waypoints 0 (0 mm from its view) and 3 (100 mm from x = 100 mm).
    assert rows[0]["count"] == 2 and rows[0]["share"] == pytest.approx(2 / 6)
    assert rows[0]["mm"][50] == pytest.approx(50.0)
    assert rows[0]["mm"][100] == pytest.approx(100.0)
    # k = 0.6 adds waypoints 1 (10 mm) and 4 (90 mm).
    assert rows[1]["count"] == 4
    assert sorted([rows[1]["mm"][100], rows[1]["mm"][50]]) == pytest.approx(
        [50.0, 100.0]
    )


def test_a_folder_without_a_dataset_is_refused(script, tmp_path, capsys):
    assert script.main([str(tmp_path)]) == 2
    assert "not a built dataset" in capsys.readouterr().out
