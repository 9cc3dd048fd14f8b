"""Table II metrics on scripted trial records (evaluation.navigation)."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.evaluation.navigation import (
    TrialSpec,
    _record,
    failure_ends,
    summarize,
    target_priors,
)
from sono_drake.planning.planner import PlanFollower


def _trial(d0, success, actions, error):
    return {
        "d0_mm": d0,
        "success": success,
        "actions": actions,
        "final_error_mm": error,
    }


def test_groups_rates_and_statistics_over_successes():
    records = [
        _trial(10.0, True, 10, 1.0),
        _trial(20.0, False, 150, 80.0),  # failures never enter the statistics
        _trial(30.0, True, 20, 3.0),
        _trial(40.0, True, 40, 5.0),
    ]
    result = summarize(records, d_split_mm=20.0)  # d0 == d_split is near
    near, far, overall = result["near"], result["far"], result["overall"]
    assert (near["successes"], near["trials"], near["success_rate"]) == (1, 2, 50.0)
    # One success: no sd (the sample sd needs two).
    assert near["actions_mean"] == 10.0 and near["actions_sd"] is None
    assert (far["successes"], far["trials"], far["success_rate"]) == (2, 2, 100.0)
    # Sample sds, as the paper's: sqrt((10^2 + 10^2) / (2 - 1)), sqrt(2).
    assert far["actions_mean"] == 30.0
    assert far["actions_sd"] == pytest.approx(np.sqrt(200.0), abs=1e-3)
    assert far["final_error_mm_mean"] == 4.0
    assert far["final_error_mm_sd"] == pytest.approx(np.sqrt(2.0), abs=1e-3)
    assert (overall["successes"], overall["trials"]) == (3, 4)
    assert overall["success_rate"] == 75.0
    assert overall["actions_mean"] == pytest.approx(70 / 3, abs=1e-3)
    sd = np.sqrt(((np.array([10, 20, 40]) - 70 / 3) ** 2).sum() / 2)  # n - 1 = 2
    assert overall["actions_sd"] == pytest.approx(sd, abs=1e-3)
    assert overall["actions_sd"] == pytest.approx(15.275, abs=1e-3)


def test_path_length_statistics_and_spl():
    records = [
        dict(_trial(10.0, True, 5, 1.0), path_mm=20.0),  # a detour: counts 0.5
        dict(_trial(30.0, True, 6, 1.0), path_mm=15.0),  # shorter than d0: 1
        dict(_trial(35.0, False, 150, 9.0), path_mm=400.0),  # a failure: 0
        dict(_trial(40.0, True, 9, 1.0), path_mm=40.0),  # exactly d0: 1
    ]
    overall = summarize(records, d_split_mm=20.0)["overall"]
    assert overall["spl"] == pytest.approx(100 * (0.5 + 1 + 0 + 1) / 4)
    assert overall["path_mm_mean"] == pytest.approx(25.0)  # successes only
    assert overall["path_mm_sd"] == pytest.approx(
        np.std([20.0, 15.0, 40.0], ddof=1), 1e-3
    )
    assert overall["d0_mm_mean"] == pytest.approx(80 / 3, abs=1e-3)
    far = summarize(records, d_split_mm=20.0)["far"]
    assert far["spl"] == pytest.approx(100 * 2 / 3, abs=0.01)
    # Records written before paths were recorded: no path statistics, no SPL.
    old = summarize([_trial(10.0, True, 5, 1.0)], d_split_mm=20.0)["overall"]
    assert old["spl"] is None and old["path_mm_mean"] is None
    assert old["d0_mm_mean"] == 10.0


def test_reference_paths_end_at_the_first_waypoint_within_tau(monkeypatch):
    from types import SimpleNamespace

    from sono_drake.evaluation import navigation

    # Euclidean d0 instead of the skin path (tested with the skin elsewhere).
    monkeypatch.setattr(
        navigation,
        "start_distances",
        lambda surface, starts, views: np.linalg.norm(
            views[None, :, :3, 3] - starts[:, None, :3, 3], axis=2
        ).min(axis=1),
    )
    # One patient (C = B shifted 1 m along z), two trajectories of goal set 0
    # (gallbladder) and one of goal set 1 (pancreas) that never comes within tau.
    x = np.array([0.0, 0.01, 0.02, 0.03, 0.04, 0.0, 0.01, 0.02, 0.0, 0.01])
    poses = np.repeat(np.eye(4)[None], len(x), 0)
    poses[:, 0, 3], poses[:, 2, 3] = x, 1.0
    goal_poses = np.repeat(np.eye(4)[None, None], 2, 0).repeat(2, 1)
    goal_poses[0, 0, :3, 3] = [0.045, 0.0, 1.0]  # the nearest gallbladder view
    goal_poses[0, 1, :3, 3] = [0.5, 0.0, 1.0]
    goal_poses[1, 0, :3, 3] = [-0.5, 0.0, 1.0]
    X_CB = np.eye(4)
    X_CB[2, 3] = 1.0
    split = SimpleNamespace(
        trajectories=np.array(
            [[0, 5, 0, 0, 0, 0, 0], [5, 3, 0, 0, 1, 1, 0], [8, 2, 0, 1, 0, 2, 1]]
        ),
        goal_distance=np.array([0.9, 0.5, 0.2, 0.1, 0.0, 0.7, 0.6, 0.25, 0.9, 0.8]),
        poses=poses,
        goal_poses=goal_poses,
        goal_mask=np.array([[True, True], [True, False]]),
        patient_X_CB=X_CB[None],
    )
    names = ["gallbladder", "pancreas"]
    scenes = {"p0": SimpleNamespace(surface=None)}
    reference = navigation.summarize_reference(
        navigation.reference_rows(split, names, names, scenes, ["p0"], tau=0.3)
    )
    gall = reference["gallbladder"]
    # First matches: waypoint 2 (x = 20 mm) and waypoint 2 of the second (20 mm).
    assert (gall["paths"], gall["reached"]) == (2, 2)
    assert gall["actions_mean"] == 2.0 and gall["actions_sd"] == 0.0
    assert gall["final_error_mm_mean"] == pytest.approx(25.0)
    # Two views on the x axis beyond the match: their segment's nearest point is
    # the nearer view.
    assert gall["final_region_error_mm_mean"] == pytest.approx(25.0)
    assert gall["path_mm_mean"] == pytest.approx(20.0)
    assert gall["d0_mm_mean"] == pytest.approx(45.0)
    pancreas = reference["pancreas"]
    assert (pancreas["paths"], pancreas["reached"]) == (1, 0)
    assert pancreas["actions_mean"] is None
    # A patient without a scene (not navigated) adds nothing.
    assert navigation.reference_rows(split, names, names, {}, ["p0"], 0.3) == {}


def test_region_error_statistics_are_over_successes():
    records = [
        dict(_trial(10.0, True, 5, 4.0), final_region_error_mm=1.0),
        dict(_trial(30.0, False, 150, 9.0), final_region_error_mm=9.0),
        dict(_trial(40.0, True, 9, 6.0), final_region_error_mm=3.0),
    ]
    overall = summarize(records, d_split_mm=20.0)["overall"]
    assert overall["final_region_error_mm_mean"] == pytest.approx(2.0)
    assert overall["final_region_error_mm_sd"] == pytest.approx(np.sqrt(2.0), 1e-3)
    # Records from before the column: none.
    plain = summarize([_trial(10.0, True, 5, 4.0)], d_split_mm=20.0)["overall"]
    assert plain["final_region_error_mm_mean"] is None


def test_distance_to_the_views_hull():
    from sono_drake.evaluation.navigation import distance_to_hull

    triangle = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert distance_to_hull([0.2, 0.2, 0.5], triangle) == pytest.approx(0.5)
    assert distance_to_hull([2.0, 0, 0], triangle) == pytest.approx(1.0)  # vertex
    assert distance_to_hull([1.0, 1, 0], triangle) == pytest.approx(np.sqrt(0.5))
    assert distance_to_hull([0.5, 1, 0], triangle[:2]) == pytest.approx(1.0)
    assert distance_to_hull([0.0, 0, 3], triangle[:1]) == pytest.approx(3.0)
    collinear = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    assert distance_to_hull([1.5, 2, 0], collinear) == pytest.approx(2.0)
    # Against the nearest of many points of random triangles: never above it,
    # within the sampling's resolution of it.
    rng = np.random.default_rng(0)
    for _ in range(20):
        vertices, point = rng.normal(size=(3, 3)), rng.normal(size=3) * 2
        s = rng.uniform(size=(100_000, 2))
        s[s.sum(1) > 1] = 1 - s[s.sum(1) > 1]
        samples = vertices[0] + s @ (vertices[1:] - vertices[0])
        sampled = np.linalg.norm(samples - point, axis=1).min()
        exact = distance_to_hull(point, vertices)
        assert exact <= sampled + 1e-12 and sampled - exact < 0.02
    # Four views in a plane: the square they span (0 inside, 1 beyond an edge).
    square = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    assert distance_to_hull([0.9, 0.9, 0.0], square) == pytest.approx(0.0)
    assert distance_to_hull([0.5, 2.0, 0.0], square) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        distance_to_hull([0.0, 0, 0], np.zeros((0, 3)))


def test_a_group_without_successes_has_no_statistics():
    result = summarize([_trial(50.0, False, 150, 9.0)], d_split_mm=20.0)
    assert result["near"]["trials"] == 0 and result["near"]["success_rate"] is None
    assert result["far"]["success_rate"] == 0.0
    assert result["far"]["actions_mean"] is None


def test_final_error_is_the_distance_to_the_nearest_view_position():
    views = np.repeat(np.eye(4)[None], 3, 0)
    views[:, :3, 3] = [[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.03, 0.0]]
    spec = TrialSpec(0, "p", 0, "gallbladder", 0, np.eye(4), views, d0_mm=12.0)

    class Finished:
        X_BP = np.eye(4)
        success = True
        actions = 7
        goal_distances = [0.3, 0.2, 0.2, 0.01]
        exact_goal_distances = goal_distances  # exact observations
        poses_B = np.repeat(np.eye(4)[None], 4, 0)
        prior_C = None

    Finished.X_BP = np.eye(4)
    Finished.X_BP[:3, 3] = [0.0, 0.02, 0.0]  # 10 mm from the third view
    Finished.poses_B[:, :3, 3] = [[0.2, 0, 0], [0.07, 0, 0], [0.09, 0, 0], [0, 0.02, 0]]
    record = _record(spec, Finished(), d_split_mm=10.0)
    assert record["final_error_mm"] == pytest.approx(10.0)
    # On the edge between the first and third views: on the views' triangle.
    assert record["final_region_error_mm"] == pytest.approx(0.0)
    # The executed path: 130 + 20 + sqrt(90^2 + 20^2) mm.
    assert record["path_mm"] == pytest.approx(150 + np.hypot(90, 20), abs=1e-3)
    assert record["best_goal_distance"] == pytest.approx(0.01)
    assert record["best_view_error_mm"] == pytest.approx(10.0)
    # The path's nearest approach to a view; with exact observations the exact
    # d_goal are the observed ones.
    assert record["nearest_view_mm"] == pytest.approx(10.0)
    assert record["best_exact_goal_distance"] == pytest.approx(0.01)
    passed = Finished()
    passed.poses_B = Finished.poses_B.copy()
    passed.poses_B[1, :3, 3] = [0.052, 0.0, 0.0]  # 2 mm from the second view
    passed.exact_goal_distances = [0.3, 0.005, 0.2, 0.01]
    record = _record(spec, passed, d_split_mm=10.0)
    assert record["nearest_view_mm"] == pytest.approx(2.0)
    assert record["best_exact_goal_distance"] == pytest.approx(0.005)
    assert record["best_goal_distance"] == pytest.approx(0.01)  # still observed
    assert record["prior_source"] == "none" and "prior_error_mm" not in record
    # A prior in C, C shifted 10 mm along x from B: 20 mm from the second view.
    with_prior = Finished()
    with_prior.prior_C = np.array([0.08, 0.0, 0.0])
    X_CB = np.eye(4)
    X_CB[0, 3] = 0.01
    with_prior.scene = type("Scene", (), {"X_CB": X_CB})()
    with_prior.prior_source = "atlas"
    record = _record(spec, with_prior, d_split_mm=10.0)
    assert record["prior_source"] == "atlas"
    assert record["prior_error_mm"] == pytest.approx(20.0)
    # Equal lowest d_goal: the latest counts (40 mm from the second view, not 20).
    Finished.goal_distances = [0.3, 0.2, 0.2, 0.25]
    record = _record(spec, Finished(), d_split_mm=10.0)
    assert record["best_goal_distance"] == pytest.approx(0.2)
    assert record["best_view_error_mm"] == pytest.approx(40.0)
    assert record["group"] == "far" and record["actions"] == 7
    assert "plans" not in record  # a baseline's trial: no planner
    ends = {"skin_band": 30, "goal": 10}
    follower = PlanFollower(10, plans=5, goal_plans=4, kept=3, branch_ends=ends)
    record = _record(spec, Finished(), d_split_mm=10.0, follower=follower)
    counts = record["plans"], record["goal_plans"], record["plans_set_aside"]
    assert counts == (5, 4, 3)
    assert record["branch_ends"] == {"goal": 10, "skin_band": 30}


class _CountingEnv:
    """Succeeds after ``needed`` executed actions; records executed chunk sizes."""

    def __init__(self, needed):
        from tests.planning.scripted import start_problem

        self.needed, self.actions, self.chunks = needed, 0, []
        self._problem = start_problem()
        self.error = None

    @property
    def done(self):
        return self.actions >= self.needed or self.error is not None

    def abort(self, error):
        self.error = f"{type(error).__name__}: {error}"

    def problem(self):
        return self._problem

    def execute_plan(self, actions, horizon):
        n = min(len(actions), horizon, self.needed - self.actions)
        self.actions += n
        self.chunks.append(n)
        return n


def test_closed_loop_plans_active_trials_together_and_executes_h_steps():
    from sono_drake.evaluation.navigation import run_planner_trials
    from sono_drake.planning.planner import PlannerConfig
    from tests.planning.scripted import ScriptedImaginer

    envs = [_CountingEnv(2), _CountingEnv(7)]
    specs = [
        TrialSpec(i, "p", 0, "gallbladder", 0, np.eye(4), None, 0.0) for i in (0, 1)
    ]
    imaginer = ScriptedImaginer(goal=lambda p: p[0] >= 0.03)  # 7 steps along +x
    config = PlannerConfig(
        sigma_translation_mm=0.0,
        sigma_rotation_deg=0.0,
        max_states=12,
        local_tau_scale=0.0,  # these envs observe no d_goal
    )
    _, followers = run_planner_trials(specs, envs, imaginer, 0.05, 5, config, seed=0)
    assert envs[0].chunks == [2] and envs[1].chunks == [5, 2]
    # First iteration: both trials' 16 branches in one call; then only trial 1's.
    assert imaginer.batch_sizes[0] == 16
    assert imaginer.batch_sizes[-1] <= 8
    # One plan for trial 0, two for trial 1, whose second plan (2 actions to the
    # goal) is no shorter than what the followed one has left (2): set aside.
    assert [f.plans for f in followers] == [1, 2]
    assert [f.goal_plans for f in followers] == [1, 2]  # every plan reaches it
    assert [f.kept for f in followers] == [0, 1]


class _RaisingEnv(_CountingEnv):
    """A _CountingEnv whose second executed chunk raises."""

    def execute_plan(self, actions, horizon):
        if self.chunks:
            raise ValueError("an action must be a finite 4x4 transform")
        return super().execute_plan(actions, horizon)


def test_a_trial_that_raises_ends_there_and_the_others_go_on():
    """Errors while executing, while building the problem and inside the batched
    planning call each end their own trial only; the others' plans are the same
    as without them (the failing batch is planned again trial by trial)."""
    from sono_drake.evaluation.navigation import run_planner_trials
    from sono_drake.planning.planner import PlannerConfig
    from tests.planning.scripted import ScriptedImaginer

    poison = _CountingEnv(5)  # the imaginer refuses its problem

    class Broken(_CountingEnv):
        def problem(self):
            raise RuntimeError("no history")

    class Refusing(ScriptedImaginer):
        def start(self, problems, branch_trial):
            if any(p is poison._problem for p in problems):
                raise FloatingPointError("non-finite state tokens")
            return super().start(problems, branch_trial)

    def run(envs):
        specs = [
            TrialSpec(i, "p", 0, "gallbladder", 0, np.eye(4), None, 0.0)
            for i in range(len(envs))
        ]
        config = PlannerConfig(
            sigma_translation_mm=0.0,
            sigma_rotation_deg=0.0,
            max_states=12,
            local_tau_scale=0.0,
        )
        imaginer = Refusing(goal=lambda p: p[0] >= 0.03)
        return run_planner_trials(specs, envs, imaginer, 0.05, 5, config, seed=0)

    alone = [_CountingEnv(2), _CountingEnv(7)]
    run(alone)
    raising = _RaisingEnv(9)
    envs = [_CountingEnv(2), poison, _CountingEnv(7), Broken(4), raising]
    _, followers = run(envs)
    assert [e.chunks for e in (envs[0], envs[2])] == [e.chunks for e in alone]
    assert envs[0].error is None and envs[2].error is None
    assert poison.error == "FloatingPointError: non-finite state tokens"
    assert poison.actions == 0 and envs[3].error == "RuntimeError: no history"
    assert raising.chunks == [5] and raising.error.startswith("ValueError: an action")
    assert [f.plans for f in followers] == [1, 0, 2, 0, 2]


def test_an_error_is_a_failure_in_the_record_and_counted_per_group():
    from sono_drake.evaluation.navigation import run_policy_trials
    from sono_drake.planning.planner import PlannerConfig

    class Walk:
        def __init__(self):
            self.error, self.steps = None, 0

        @property
        def done(self):
            return self.error is not None or self.steps >= 3

        def abort(self, error):
            self.error = str(error)

    def step(env, rng, config):
        if env is walks[1] and env.steps == 1:
            raise ValueError("off the skin")
        env.steps += 1

    walks = [Walk(), Walk()]
    specs = [
        TrialSpec(i, "p", 0, "gallbladder", 0, np.eye(4), None, 0.0) for i in (0, 1)
    ]
    run_policy_trials(specs, walks, step, PlannerConfig(), seed=0)
    assert [w.steps for w in walks] == [3, 1] and walks[1].error == "off the skin"
    records = [
        dict(_trial(10.0, True, 4, 1.0)),
        dict(_trial(10.0, False, 7, 30.0), error="ValueError: off the skin"),
        dict(_trial(40.0, False, 150, 50.0)),
    ]
    result = summarize(records, d_split_mm=20.0)
    assert (result["near"]["errors"], result["far"]["errors"]) == (1, 0)
    assert result["overall"]["errors"] == 1
    assert result["near"]["success_rate"] == 50.0  # the error is a failure


def test_target_priors_average_the_training_views_of_each_target():
    from types import SimpleNamespace

    # Two patients x two targets (goal set g: patient g // 2, target g % 2), up to
    # three views each; masked views do not count.
    poses = np.repeat(np.eye(4)[None, None], 4, 0).repeat(3, 1)
    poses[..., :3, 3] = np.arange(4 * 3 * 3, dtype=float).reshape(4, 3, 3)
    mask = np.array([[1, 1, 0], [1, 1, 1], [1, 0, 0], [1, 1, 1]], bool)
    train = SimpleNamespace(goal_poses=poses, goal_mask=mask)
    priors = target_priors(train, {"targets": ["gallbladder", "pancreas"]})
    positions = poses[..., :3, 3]
    np.testing.assert_allclose(
        priors["gallbladder"],
        np.mean([positions[0, 0], positions[0, 1], positions[2, 0]], axis=0),
    )
    np.testing.assert_allclose(
        priors["pancreas"], np.concatenate([positions[1], positions[3]]).mean(0)
    )
    # Leaving patient 1 out (goal sets 2 and 3): patient 0's views alone.
    alone = target_priors(train, {"targets": ["gallbladder", "pancreas"]}, 1)
    np.testing.assert_allclose(alone["gallbladder"], positions[0, :2].mean(0))
    np.testing.assert_allclose(alone["pancreas"], positions[1].mean(0))


def test_array_priors_are_the_mean_array_direction_of_each_targets_views():
    from types import SimpleNamespace

    from sono_drake.planning.patient_setup import target_array_priors

    def turned(angle_deg):
        """A view whose array x_P lies in C's x-y plane at angle_deg from +x."""
        X = np.eye(4)
        a = np.deg2rad(angle_deg)
        X[:3, 0] = [np.cos(a), np.sin(a), 0.0]
        X[:3, 1] = [-np.sin(a), np.cos(a), 0.0]
        return X

    # Two patients x two targets (goal set g: patient g // 2, target g % 2).
    # Gallbladder: arrays at 30 +- 20 deg (and a masked view pointing away);
    # pancreas: two opposite pairs, no direction at all.
    angles = [[10, 50, 200], [0, 180, 90], [30, 30, 30], [90, 270, 0]]
    poses = np.array([[turned(a) for a in row] for row in angles])
    mask = np.array([[1, 1, 0], [1, 1, 0], [1, 0, 0], [1, 1, 0]], bool)
    train = SimpleNamespace(goal_poses=poses, goal_mask=mask)
    manifest = {"targets": ["gallbladder", "pancreas"]}
    priors = target_array_priors(train, manifest)
    # The mean of unit vectors at 10, 50 and 30 deg points at 30 deg.
    a = np.deg2rad(30.0)
    np.testing.assert_allclose(priors["gallbladder"], [np.cos(a), np.sin(a), 0.0])
    # Opposite arrays cancel: no prior rather than an arbitrary one.
    assert "pancreas" not in priors
    # Leaving patient 0 out: patient 1's lone 30-degree view; pancreas keeps its
    # cancelling pair (90 and 270 deg).
    alone = target_array_priors(train, manifest, leave_out=0)
    np.testing.assert_allclose(alone["gallbladder"], [np.cos(a), np.sin(a), 0.0])
    assert "pancreas" not in alone


@pytest.mark.parametrize("spread_deg, kept", [(110.0, True), (130.0, False)])
def test_an_array_prior_needs_views_that_agree_on_a_direction(spread_deg, kept):
    from types import SimpleNamespace

    from sono_drake.planning.patient_setup import (
        MIN_ARRAY_RESULTANT,
        target_array_priors,
    )

    # One target, two views spread_deg apart: their mean unit vector is
    # cos(spread / 2) long (0.57 at 110 deg, 0.42 at 130), about their bisector.
    poses = np.repeat(np.eye(4)[None, None], 1, 0).repeat(2, 1)
    a = np.deg2rad(spread_deg)
    poses[0, 1, :3, 0] = [np.cos(a), np.sin(a), 0.0]
    train = SimpleNamespace(goal_poses=poses, goal_mask=np.ones((1, 2), bool))
    priors = target_array_priors(train, {"targets": ["gallbladder"]})
    assert (np.cos(a / 2) >= MIN_ARRAY_RESULTANT) == kept
    assert ("gallbladder" in priors) == kept
    if kept:
        np.testing.assert_allclose(
            priors["gallbladder"], [np.cos(a / 2), np.sin(a / 2), 0]
        )


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"pictures_per_target": 0}, "pictures_per_target"),
        ({"execute": (0,)}, "execute"),
        (
            {"patients": "train", "goals": "other"},
            "goals other .*needs NavigationConfig.patients test",
        ),
        (
            {"patients": "train", "goals": "others"},
            "goals others .*needs NavigationConfig.patients test",
        ),
        ({"goals": "mine"}, "own, other or others"),
        ({"observation_noise": (1.5,)}, "observation_noise"),
        ({"prior_shift_mm": -1.0}, "prior_shift_mm"),
    ],
)
def test_navigation_config_refuses_what_the_protocol_cannot_run(fields, message):
    from sono_drake.evaluation.navigation import NavigationConfig

    with pytest.raises(ValueError, match=message):
        NavigationConfig(**fields)


def test_a_shifted_prior_moves_its_distance_in_the_coronal_plane():
    from sono_drake.evaluation.navigation import shifted_prior

    prior = np.array([0.05, 0.1, -0.02])
    moved = [shifted_prior(prior, 110.0, 0, index) for index in range(20)]
    for m in moved:
        assert np.linalg.norm(m - prior) == pytest.approx(0.11)
        assert m[1] == pytest.approx(prior[1])  # anterior height kept
    # Seeded per trial: the same (seed, trial) the same direction, others differ.
    np.testing.assert_array_equal(moved[3], shifted_prior(prior, 110.0, 0, 3))
    assert len({tuple(np.round(m, 6)) for m in moved}) == 20
    assert not np.allclose(shifted_prior(prior, 110.0, 1, 3), moved[3])
    assert shifted_prior(prior, 0.0, 0, 3) is prior
    assert shifted_prior(None, 110.0, 0, 3) is None


def test_a_group_splits_over_spare_workers_and_merges_back_in_trial_order():
    from types import SimpleNamespace

    from sono_drake.evaluation.navigation import (
        GroupTask,
        NavigationConfig,
        merge_parts,
        split_groups,
    )

    specs = [SimpleNamespace(index=i) for i in range(5)]
    task = GroupTask(
        "oracle",
        1,
        0.0,
        "d",
        None,
        None,
        1,
        NavigationConfig(),
        specs,
        100.0,
        frozenset({0, 3}),
    )
    assert split_groups([task], 1) == [task]
    assert split_groups([task, task], 2) == [task, task]
    parts = split_groups([task], 2)
    assert [[s.index for s in p.specs] for p in parts] == [[0, 2, 4], [1, 3]]
    assert [p.part for p in parts] == [0, 1]
    # More workers than trials: one trial each.
    assert len(split_groups([replace_specs(task, specs[:2])], 8)) == 2
    outputs = [
        {
            "records": [{"index": s.index} for s in p.specs],
            "paths": {s.index: s.index for s in p.specs if s.index in p.pictured},
            "branches": {},
        }
        for p in parts
    ]
    ((first, whole),) = merge_parts(parts, outputs)
    assert first is parts[0]
    assert [r["index"] for r in whole["records"]] == [0, 1, 2, 3, 4]
    assert whole["paths"] == {0: 0, 3: 3}


def replace_specs(task, specs):
    from dataclasses import replace

    return replace(task, specs=specs)


class _BowlEnv(_CountingEnv):
    """Observed d_goal = 10 per m from a target position; success at <= 0.02."""

    def __init__(self, start_x, target=(0.02, 0.0, 0.0)):
        super().__init__(needed=150)
        self.target = np.asarray(target)
        self.poses = [np.eye(4)]
        self.poses[0][0, 3] = start_x
        self.goal_distances = [self._d(self.poses[0])]

    def _d(self, X):
        return 10.0 * float(np.linalg.norm(X[:3, 3] - self.target))

    @property
    def X_BP(self):
        return self.poses[-1]

    @property
    def done(self):
        return self.goal_distances[-1] <= 0.02 or self.actions >= self.needed

    def step(self, A):
        self.poses.append(self.poses[-1] @ A)
        self.goal_distances.append(self._d(self.poses[-1]))
        self.actions += 1

    def best_view(self):
        from sono_drake.planning.planner import best_observed_index

        best = best_observed_index(self.goal_distances)
        return self.poses[best], self.goal_distances[best]


def test_trials_near_a_match_search_locally_and_the_others_plan():
    from sono_drake.evaluation.navigation import run_planner_trials
    from sono_drake.planning.planner import PlannerConfig
    from tests.planning.scripted import ScriptedImaginer

    # tau 0.02, local_tau_scale 10: a search starts at d_goal <= 0.2, so at
    # 10 mm from the target (trial 0) but not at 120 mm (trial 1).
    envs = [_BowlEnv(0.03), _BowlEnv(0.14)]
    views = np.eye(4)[None]
    specs = [
        TrialSpec(i, "p", 0, "gallbladder", 0, np.eye(4), views, 0.0) for i in (0, 1)
    ]
    imaginer = ScriptedImaginer(goal=lambda p: False)
    config = PlannerConfig(
        sigma_translation_mm=0.0,
        sigma_rotation_deg=0.0,
        max_states=6,
        local_tau_scale=10.0,
        local_step_mm=5.0,
    )
    _, followers = run_planner_trials(specs, envs, imaginer, 0.02, 1, config, seed=0)
    # Trial 0 never planned: its search walked 5-mm polls down the bowl to the
    # match (d_goal 0 at 20 mm) before the budget of local actions ran out.
    assert followers[0].plans == 0 and envs[0].goal_distances[-1] <= 0.02
    assert followers[0].search.searches == 1
    assert followers[0].search.spent == envs[0].actions <= 40
    # Trial 1 planned from the start; its first iteration planned 8 branches only.
    assert followers[1].plans >= 1 and imaginer.batch_sizes[0] == 8
    record = _record(specs[0], _finished(envs[0]), 10.0, follower=followers[0])
    assert record["local_searches"] == 1
    assert record["local_actions"] == envs[0].actions


def _finished(env):
    """A record's view of a _BowlEnv trial."""
    return type(
        "Finished",
        (),
        {
            "X_BP": env.X_BP,
            "success": env.goal_distances[-1] <= 0.02,
            "actions": env.actions,
            "exact_goal_distances": env.goal_distances,
            "goal_distances": env.goal_distances,
            "poses_B": np.stack(env.poses),
            "prior_C": None,
        },
    )()


class _Walk:
    """A stand-in trial: one step, which records the stream's first draw."""

    def __init__(self):
        self.done, self.draw = False, None


def _one_draw(env, rng, config):
    env.draw = rng.random()
    env.done = True


def test_a_random_walk_draws_the_same_wherever_its_trial_runs():
    from types import SimpleNamespace

    from sono_drake.evaluation.navigation import run_policy_trials
    from sono_drake.planning.planner import PlannerConfig

    specs = [SimpleNamespace(index=i) for i in range(6)]
    whole = [_Walk() for _ in specs]
    run_policy_trials(specs, whole, _one_draw, PlannerConfig(), seed=3)
    # The group split over two workers (``split_groups``: trials k, k + 2, ...).
    for k in range(2):
        part = [_Walk() for _ in specs[k::2]]
        run_policy_trials(specs[k::2], part, _one_draw, PlannerConfig(), seed=3)
        assert [e.draw for e in part] == [e.draw for e in whole[k::2]]
    assert len({e.draw for e in whole}) == len(whole)  # one stream per trial


def test_a_new_context_never_gets_a_freed_splits_goal_graphs():
    from types import SimpleNamespace

    from sono_drake.evaluation import navigation as nav
    from sono_drake.graph.schema import DEFAULT_SCHEMA

    schema = DEFAULT_SCHEMA
    N, P, R = schema.num_nodes, schema.num_pairs, schema.num_relations

    def split(presence):
        return SimpleNamespace(
            goal_mask=np.ones((1, 3), bool),
            goal_presence=np.full((1, 3, N), presence, np.float32),
            goal_attributes=np.zeros((1, 3, N, schema.num_attributes), np.float32),
            goal_pair_features=np.zeros(
                (1, 3, P, schema.num_pair_features), np.float32
            ),
            goal_relations=np.zeros((1, 3, R), np.float32),
        )

    old, new = split(0.0), split(1.0)
    # What a freed split leaves behind when a new one reuses its id.
    nav._GOAL_BATCHES[(id(new), 0)] = nav._goal_batch(old, 0, schema)
    nav._install_context(("another dataset", {}))
    try:
        assert nav._goal_batch(new, 0, schema).presence.min() == 1.0
    finally:
        nav._CONTEXT.clear()
        nav._GOAL_BATCHES.clear()


def test_failure_ends_count_the_failed_trials_near_a_view_and_past_a_match():
    def trial(success, nearest_mm, best_exact):
        return {
            "success": success,
            "nearest_view_mm": nearest_mm,
            "best_exact_goal_distance": best_exact,
        }

    records = [
        trial(True, 2.0, 0.1),  # successes are not counted
        trial(False, 4.0, 0.2),  # near, and passed a match (0.2 <= tau)
        trial(False, 10.0, 0.5),  # near (on the bound), no match
        trial(False, 30.0, 0.25),  # far, passed a match
        trial(False, 50.0, 0.9),
    ]
    ends = failure_ends(records, tau=0.25)
    assert ends == {"failed": 4, "near_view": 2, "passed_match": 2}
    assert failure_ends(records, tau=0.25, near_mm=40.0)["near_view"] == 3
    old = [{"success": False}, {"success": True}]  # records from before the fields
    assert failure_ends(old, tau=0.25) == {
        "failed": 1,
        "near_view": None,
        "passed_match": None,
    }


def test_goals_others_uses_every_training_patients_goals_equally_often():
    """4 test patients x 30 trials over 20 training patients: each training
    patient's goal set 6 times, and every test patient meets every one; own and
    other give one goal set (other: test patient i -> training patient i)."""
    from collections import Counter

    from sono_drake.evaluation.navigation import NavigationConfig, goal_sets

    manifest = {
        "targets": ["gallbladder", "pancreas"],
        "splits": {
            "test": {"patients": [f"t{i}" for i in range(4)]},
            "train": {"patients": [f"r{i}" for i in range(20)]},
        },
    }
    others = NavigationConfig(goals="others")
    used = Counter()
    for p in range(4):
        sets = goal_sets(manifest, others, p, 1)
        assert all(split == "train" and index % 2 == 1 for split, index in sets)
        trials = [sets[k % len(sets)][1] // 2 for k in range(30)]
        assert set(trials) == set(range(20))
        used.update(trials)
    assert set(used.values()) == {6}
    assert goal_sets(manifest, NavigationConfig(goals="other"), 3, 0) == [("train", 6)]
    assert goal_sets(manifest, NavigationConfig(), 3, 1) == [("test", 7)]
