"""scripts/kinematic_twin.py: the twist trace it reads from a trial's MCAP log."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sono_drake.imaging.poses import rotation_matrix_from_vector
from sono_drake.logs.mcap_io import McapLog
from tests.scripts import load_script


@pytest.fixture(scope="module")
def twin():
    return load_script("kinematic_twin")


@pytest.fixture(autouse=True)
def _torch_threads_kept():
    """main() sets torch's thread count for its trials: the tests after these
    keep theirs."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _tilted_base() -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = rotation_matrix_from_vector(np.array([0.4, -0.2, 0.1]))
    X[:3, 3] = [0.5, 0.1, 0.3]
    return X


def test_the_twist_trace_is_the_turn_about_the_probe_axis_after_the_start(
    twin, tmp_path
):
    base = _tilted_base()
    times = np.arange(0.0, 10.0, 0.05)
    # Still until 2 s, then +30 deg by 4 s, held to 6 s, then down to -10 deg by
    # 8.5 s, held; the probe also slides (translation does not count).  No sample
    # falls exactly 1 deg from an end.
    twist = np.interp(times, [0, 2, 4, 6, 8.5, 10], [0, 0, 30, 30, -10, -10])
    path = tmp_path / "log.mcap"
    with McapLog(path) as log:
        for t, angle in zip(times, twist, strict=True):
            X = base.copy()
            X[:3, :3] = base[:3, :3] @ rotation_matrix_from_vector(
                np.array([0.0, 0.0, np.deg2rad(angle)])
            )
            X[:3, 3] += [0.01 * t, 0.0, 0.0]
            log.pose("/probe/pose_desired", float(t), "world", X)
    low, high, share = twin.twist_trace(path)
    assert low == pytest.approx(-10.0, abs=1e-6)
    assert high == pytest.approx(30.0, abs=1e-6)
    after = twist[times > 2.0]
    expected = np.mean((np.abs(after - 30) < 1) | (np.abs(after + 10) < 1))
    assert share == pytest.approx(expected)
    assert 0.4 < share < 0.5  # held at an end for 3.5 of the 8 s


def test_no_log_no_trace_and_no_trials_is_an_error(twin, tmp_path, capsys):
    assert twin.twist_trace(tmp_path / "missing.mcap") is None
    assert twin.main([str(tmp_path)]) == 2
    assert "no trial folders" in capsys.readouterr().err


def test_not_run_and_broken_trial_folders_are_one_line_each(twin, tmp_path, capsys):
    # A trial the trials command could not pose (sono_drake/sim/trials.py writes
    # only {"not_run": true, "reason": ...}) and one whose scenario.yaml is gone:
    # neither reaches the planner, each is one line, the run says it failed.
    not_run = tmp_path / "trial_000_liver"
    not_run.mkdir()
    (not_run / "summary.json").write_text(
        json.dumps({"not_run": True, "reason": "start out of reach", "trial": {}})
    )
    broken = tmp_path / "trial_001_liver"
    broken.mkdir()
    (broken / "summary.json").write_text(
        json.dumps({"outcome": "goal_reached", "actions": 3, "X_BP_start": []})
    )
    assert twin.main([str(tmp_path)]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines[1:3]] == [not_run.name, broken.name]
    assert lines[1].split(maxsplit=1)[1] == "not run: start out of reach"
    assert "FAILED: FileNotFoundError:" in lines[2] and "scenario.yaml" in lines[2]
    assert lines[-1] == "successes: Drake 0/0, kinematic twin 0/0"


def test_the_twin_observes_with_the_trial_s_noise_level(twin, tmp_path, monkeypatch):
    """The twin observed exact graphs whatever the trial's observation_noise,
    so what perception noise cost was put down to the robot."""
    from types import SimpleNamespace

    import sono_drake.evaluation.navigation as evaluation
    import sono_drake.planning.kinematic_env as kinematic_env
    import sono_drake.sim.navigation as navigation
    from sono_drake.sim.scenario import DIAGRAMS_DIR, dump_scenario, load_scenario

    made = []

    class Env:
        tau, success, actions = 0.3, False, 0

        def __init__(self, *args, **kwargs):
            made.append(kwargs)

        def reset(self, X):
            pass

    patient = SimpleNamespace(scene=None, goals=None, tau=0.3, history=10, prior_C=None)
    setup = SimpleNamespace(
        patient=patient, checkpoint_dir="c", planner_config="p", imaginer=None
    )
    monkeypatch.setattr(navigation, "prepare_navigation", lambda *a, **k: setup)
    monkeypatch.setattr(kinematic_env, "KinematicEnv", Env)
    monkeypatch.setattr(evaluation, "run_planner_trials", lambda *a, **k: None)
    for name, noise, seed in (
        ("trial_000_gallbladder", 0.2, 7),
        ("trial_001_pancreas", 0.0, 8),
    ):
        folder = tmp_path / name
        folder.mkdir()
        text = f"{{random_seed: {seed}, navigation: {{observation_noise: {noise}}}}}"
        scenario = load_scenario(DIAGRAMS_DIR / "navigation.yaml", "default", text)
        (folder / "scenario.yaml").write_text(dump_scenario(scenario, name))
        summary = {"outcome": "no_goal", "actions": 1, "X_BP_start": np.eye(4).tolist()}
        (folder / "summary.json").write_text(json.dumps(summary))
    assert twin.main([str(tmp_path)]) == 0
    noisy, exact = made
    assert exact["observe"] is None
    assert noisy["observe"] is not None
    # Its draws come from the trial's own seed.
    assert np.array_equal(noisy["rng"].random(3), np.random.default_rng(7).random(3))
