"""scripts/cross_patient_goals.py: goal-set matches and per-patient trial rows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.scripts import load_script, refused_line


@pytest.fixture(scope="module")
def script():
    return load_script("cross_patient_goals")


def test_waypoints_are_those_of_the_patients_trajectories(script):
    # (offset, length, patient, organ, view, start, goal): patient 1 owns the
    # trajectories at 2..4 and 7..8, patient 0 the one at 0..1.
    trajectories = np.array(
        [[0, 2, 0, 0, 0, 0, 0], [2, 3, 1, 0, 0, 0, 2], [7, 2, 1, 1, 0, 0, 3]]
    )
    assert script.patient_waypoints(trajectories, 1).tolist() == [2, 3, 4, 7, 8]
    assert script.patient_waypoints(trajectories, 0).tolist() == [0, 1]
    assert len(script.patient_waypoints(trajectories, 5)) == 0


def test_match_summary_counts_distances_at_or_below_tau(script):
    summary = script.match_summary(np.array([0.5, 0.3, 0.29, 0.1]), 0.3)
    assert summary["count"] == 3 and summary["share"] == pytest.approx(75.0)
    assert summary["min"] == pytest.approx(0.1)
    empty = script.match_summary(np.zeros(0), 0.3)
    assert empty["count"] == 0 and math.isnan(empty["min"])


def test_trial_table_medians_per_target_and_patient(script):
    def record(patient, success, error, best, target="pancreas"):
        return {
            "target": target,
            "patient": patient,
            "success": success,
            "final_error_mm": error,
            "best_goal_distance": best,
        }

    trials = [
        record("p1", True, 10.0, 0.1),
        record("p1", True, 30.0, 0.2),
        record("p1", True, 20.0, 0.2),
        record("p1", False, 80.0, 0.6),
        record("p1", False, 90.0, 0.4),
        record("p2", False, 50.0, 0.7),
        record("p1", True, 5.0, 0.0, target="gallbladder"),
    ]
    table = script.trial_table(trials)
    row = table[("pancreas", "p1")]
    assert (row["successes"], row["trials"]) == (3, 5)
    # Medians of the successes' errors (10, 20, 30) and the failures' best d.
    assert row["final_error_mm"] == pytest.approx(20.0)
    assert row["failed_best_d"] == pytest.approx(0.5)
    only_failures = table[("pancreas", "p2")]
    assert only_failures["successes"] == 0 and math.isnan(
        only_failures["final_error_mm"]
    )
    assert math.isnan(table[("gallbladder", "p1")]["failed_best_d"])


def test_goal_patient_table_counts_per_target_and_goal_patient(script):
    trials = [
        {"target": "pancreas", "patient": "t", "goal_patient": "a", "success": True},
        {"target": "pancreas", "patient": "t", "goal_patient": "a", "success": False},
        {"target": "pancreas", "patient": "t", "goal_patient": "b", "success": True},
        {"target": "gallbladder", "patient": "t", "success": True},  # own goals
    ]
    assert script.goal_patient_table(trials) == {
        ("gallbladder", "t"): (1, 1),
        ("pancreas", "a"): (1, 2),
        ("pancreas", "b"): (1, 1),
    }


def test_a_folder_without_a_dataset_is_refused(script, tmp_path, capsys):
    line = refused_line(capsys, script.main, [str(tmp_path)])
    assert "not a built dataset" in line and "no manifest.json" in line


def test_a_patients_own_goal_graphs_are_matched_by_its_trajectories(
    script, small_dataset, capsys
):
    """Every trajectory of a patient ends at one of its target views, whose graph
    IS a goal graph of its own set: the own set's lowest d_goal is exactly 0.
    The paired set is a training patient's, named by the evaluation's rule."""
    import json

    root, _, _ = small_dataset
    manifest = json.loads((root / "manifest.json").read_text())
    assert script.main([str(root)]) == 0
    out = capsys.readouterr().out
    (test_patient,) = manifest["splits"]["test"]["patients"]
    first_training = manifest["splits"]["train"]["patients"][0]
    for target in manifest["targets"]:
        assert f"{test_patient} {target}" in out
    own = [line for line in out.splitlines() if "waypoints matching" in line][::2]
    assert len(own) == len(manifest["targets"])
    assert all(line.endswith("lowest d_goal 0.000") for line in own)
    assert out.count(f"other ({first_training})") == len(manifest["targets"])
