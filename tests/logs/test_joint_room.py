"""scripts/joint_room.py: time in the soft joint-limit zone, read from a real log."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sono_drake.logs.mcap_io import McapLog
from tests.scripts import load_script

LOWER = -np.radians([170.0, 120, 170, 120, 170, 120, 175])
UPPER = -LOWER


@pytest.fixture(scope="module")
def script():
    return load_script("joint_room")


def test_zone_share_joints_and_least_room_against_hand_counts(script):
    q = np.zeros((4, 7))
    q[1, 4] = UPPER[4] - 0.05  # joint 5 inside a 0.1 rad zone
    q[2, 6] = LOWER[6] + 0.02  # joint 7 inside it
    q[3, 1] = UPPER[1] - 0.2  # joint 2 near, but outside
    room = script.joint_room(q, LOWER, UPPER, 0.1)
    assert room["samples"] == 4
    assert room["zone_share"] == pytest.approx(0.5)  # samples 1 and 2 of 4
    assert room["joints_in_zone"] == [5, 7]
    expected = np.degrees(UPPER.copy())
    expected[4], expected[6], expected[1] = np.degrees([0.05, 0.02, 0.2])
    np.testing.assert_allclose(room["min_room_deg"], expected, atol=0.051)


def test_the_script_reads_trial_folders_and_reports_each(tmp_path, script, capsys):
    names = (
        "JOINT_1",
        "JOINT_2",
        "JOINT_3",
        "JOINT_4",
        "JOINT_5",
        "JOINT_6",
        "JOINT_7",
    )
    lower, upper = script.iiwa_limits()
    for name, q5 in (("trial_000", 0.0), ("trial_001", upper[4] - 0.05)):
        folder = tmp_path / "trials" / name
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps({"outcome": "goal_reached"}))
        with McapLog(folder / "log.mcap") as log:
            for k in range(10):
                q = np.zeros(7)
                if k >= 6:  # the last 4 of 10 samples
                    q[4] = q5
                log.joint_states(0.1 * k, names, q, np.zeros(7))
    assert script.main([str(tmp_path / "trials")]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line for line in lines if line.startswith("| trial_")]
    assert rows[0].split("|")[3].strip() == "0.0" and "none" in rows[0]
    assert (
        rows[1].split("|")[3].strip() == "40.0" and rows[1].split("|")[4].strip() == "5"
    )
    assert lines[-1].startswith("2 logs: 1 with time in a soft zone")


def test_a_missing_folder_is_a_clear_error(tmp_path, script, capsys):
    assert script.main([str(tmp_path / "nothing")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert script.main([str(tmp_path / "empty")]) == 2
    assert "no log.mcap" in capsys.readouterr().err


def test_the_roomiest_posture_for_a_probe_pose_has_more_room_than_a_cramped_one(
    script,
):
    lower, upper = script.iiwa_limits()
    q = np.array([0.1, 0.6, -0.1, -1.4, 0.2, 1.0, 0.3])
    q[4] = upper[4] - np.radians(4.0)  # joint 5 4 deg from its limit
    best = script.best_room(q, lower, upper)
    assert best is not None and best > 10.0
