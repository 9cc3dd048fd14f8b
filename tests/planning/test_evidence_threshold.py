"""scripts/evidence_threshold.py: d_goal against the distance to a target view."""

from __future__ import annotations

import numpy as np
import pytest

from tests.scripts import load_script, refused_line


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
    line = refused_line(capsys, script.main, [str(tmp_path)])
    assert "not a built dataset" in line and "no manifest.json" in line


def test_a_goal_set_without_a_view_leaves_its_trajectory_out(script):
    # Goal set 1's mask is all false: its trajectory (waypoints 2..3) has no view to
    # measure against and is not counted; the other is 0 and 10 mm from its view.
    trajectories = np.array([[0, 2, 0, 0, 0, 0, 0], [2, 2, 0, 0, 0, 0, 1]])
    positions = np.zeros((4, 3))
    positions[:, 0] = [0.0, 0.01, 0.0, 0.01]
    goal_mask = np.array([[True], [False]])
    rows = script.view_distance_table(
        trajectories, np.zeros(4), positions, np.zeros((2, 1, 3)), goal_mask, 1.0, [1]
    )
    assert rows[0]["count"] == 2 and rows[0]["share"] == 1.0
    assert rows[0]["mm"][100] == pytest.approx(10.0)


def _dataset(root, skip=()):
    import json

    from sono_drake.data.store import FORMAT

    train = root / "train"
    train.mkdir(parents=True)
    manifest = {"format": FORMAT, "tau": {"tau": 0.5}}
    (root / "manifest.json").write_text(json.dumps(manifest))
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, 0, 3] = 0.02  # 20 mm from the view at the origin
    arrays = {
        "trajectories": np.array([[0, 2, 0, 0, 0, 0, 0]]),
        "goal_distance": np.array([0.2, 0.4]),
        "poses": poses,
        "goal_poses": np.eye(4)[None, None],
        "goal_mask": np.array([[True]]),
    }
    for name, array in arrays.items():
        if name not in skip:
            np.save(train / f"{name}.npy", array)


def test_the_table_of_a_dataset_and_a_missing_array_is_one_line(
    script, tmp_path, capsys
):
    _dataset(tmp_path / "good")
    assert script.main([str(tmp_path / "good"), "--scales", "0.5", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    # k = 0.5: d_goal 0.2 <= 0.25, one of two at 0 mm; k = 1: both, max 20 mm.
    assert lines[-2].split() == ["0.50", "50.0", "%", *["0.0"] * 5]
    assert lines[-1].split() == ["1.00", "100.0", "%", "10.0", "18.0", "19.0"] + [
        "19.8",
        "20.0",
    ]
    _dataset(tmp_path / "bad", skip=("goal_mask",))
    with pytest.raises(SystemExit) as exit_:
        script.main([str(tmp_path / "bad")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("missing goal_mask.npy; rebuild the dataset")
