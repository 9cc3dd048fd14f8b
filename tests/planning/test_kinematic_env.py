"""The kinematic navigation environment on a synthetic patient (3 mm)."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.anatomy.surface import BodySurface
from sono_drake.data.samples import decode_actions
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.extract import GraphExtractor
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.imaging.probe import ConvexProbe
from sono_drake.planning.kinematic_env import KinematicEnv, PatientScene
from sono_drake.trajectories.skin_poses import poses_from_q

TILT_LIMIT = np.deg2rad(30.0)


@pytest.fixture(scope="module")
def scene(surface_cache):
    from sono_drake.anatomy.synthetic import generate_patient

    volume = generate_patient(seed=3, index=0, spacing_mm=3.0).volume
    surface = BodySurface.from_volume(volume, cache_dir=surface_cache)
    extractor = GraphExtractor(DEFAULT_SCHEMA, ConvexProbe())
    return PatientScene(volume, surface, extractor, np.eye(4), TILT_LIMIT)


def _pose(scene, theta, height_fraction, psi=0.0):
    lo, hi = scene.region["height"]
    q = np.array([[theta, lo + height_fraction * (hi - lo), psi, 0.0, 0.0]])
    return poses_from_q(scene.surface, q)[0][0]


def _tilt(scene, X_BP):
    _, normal, _ = scene.surface.closest_points(X_BP[None, :3, 3])
    return np.arccos(np.clip(X_BP[:3, 2] @ -normal[0], -1, 1))


def test_any_action_keeps_the_probe_on_the_skin_within_the_tilt_limit(scene):
    rng = np.random.default_rng(0)
    start = _pose(scene, 0.0, 0.5)
    env = KinematicEnv(scene, scene.sense(start[None]), tau=-1.0, history=4)
    env.reset(start)
    for _ in range(25):
        # Up to 60 mm and 1.5 rad per action: far beyond any planned step.
        action = np.concatenate(
            [rng.uniform(-60, 60, 3), rng.normal(0, 1, 3) * rng.uniform(0, 1.5)]
        )
        env.step(decode_actions(action))
        X = env.X_BP
        _, _, distance = scene.surface.closest_points(X[None, :3, 3])
        assert distance[0] <= 2e-3  # the dataset's contact tolerance
        assert _tilt(scene, X) <= TILT_LIMIT + 1e-6
        theta, height = scene.surface.point_to_param(X[None, :3, 3])
        assert scene.region["theta"][0] - 1e-9 <= theta[0] <= scene.region["theta"][1]
        lo, hi = scene.region["height"]
        assert lo - 1e-3 <= height[0] <= hi + 1e-3
    assert env.actions == 25 and not env.success


def test_success_only_when_the_observed_graph_matches(scene):
    goal_pose = _pose(scene, np.deg2rad(20.0), 0.5, psi=np.pi / 2)
    goals = scene.sense(goal_pose[None])
    start = _pose(scene, np.deg2rad(-40.0), 0.3)
    env = KinematicEnv(scene, goals, tau=1e-6, history=4)
    env.reset(start)
    assert not env.success
    elsewhere = _pose(scene, np.deg2rad(-20.0), 0.4)
    assert not env.step(np.linalg.inv(env.X_BP) @ elsewhere)
    assert env.step(np.linalg.inv(env.X_BP) @ goal_pose)
    assert env.success and env.done and env.actions == 2
    with pytest.raises(ValueError):
        env.step(np.eye(4))


def test_a_matching_first_observation_is_no_success(scene):
    """A noisy observation of the start that matches the goals (here the model
    returns the goal graph itself at the start) does not end the trial with 0
    actions: success needs an executed step."""
    start = _pose(scene, np.deg2rad(-40.0), 0.3)
    goal_pose = _pose(scene, np.deg2rad(20.0), 0.5, psi=np.pi / 2)
    goals = scene.sense(goal_pose[None])
    calls = []

    def observe(graph, rng):
        calls.append(1)
        return goals if len(calls) == 1 else graph

    env = KinematicEnv(scene, goals, tau=1e-6, history=4, observe=observe)
    assert env.reset(start) <= 1e-6  # the start's observation matches...
    assert not env.success and not env.done  # ...but is no success
    assert not env.step(np.eye(4))  # the true graph at the start: no match
    assert env.step(np.linalg.inv(env.X_BP) @ goal_pose)
    assert env.actions == 2


def test_the_exact_goal_distances_are_kept_beside_the_observed_ones(scene):
    """An observation model that blinds the probe (every observed graph empty):
    the observed d_goal never matches, while the exact graphs' d_goal shows the
    goal view was reached."""
    start = _pose(scene, np.deg2rad(-40.0), 0.3)
    goal_pose = _pose(scene, np.deg2rad(20.0), 0.5, psi=np.pi / 2)
    goals = scene.sense(goal_pose[None])

    def blind(graph, rng):
        return GraphBatch.empty(1, graph.schema)

    env = KinematicEnv(scene, goals, tau=1e-6, history=4, observe=blind)
    env.reset(start)
    assert not env.step(np.linalg.inv(env.X_BP) @ goal_pose)  # seen: no match
    assert len(env.exact_goal_distances) == len(env.goal_distances) == 2
    assert env.exact_goal_distances[1] <= 1e-6 < env.goal_distances[1]
    assert env.exact_goal_distances[0] > 1e-6  # the start is no match
    env.reset(start)  # a new trial on the same environment starts a new list
    assert len(env.exact_goal_distances) == len(env.goal_distances) == 1
    exact = KinematicEnv(scene, goals, tau=1e-6, history=4)
    exact.reset(start)
    assert exact.exact_goal_distances is exact.goal_distances


def test_trial_ends_at_the_budget(scene):
    start = _pose(scene, 0.0, 0.5)
    env = KinematicEnv(scene, scene.sense(start[None]), tau=-1.0, history=4, budget=3)
    env.reset(start)
    small = decode_actions(np.array([3.0, 0, 0, 0, 0, 0]))
    assert env.execute_plan(np.stack([small] * 10), horizon=10) == 3
    assert env.done and not env.success


def test_non_finite_actions_raise(scene):
    start = _pose(scene, 0.0, 0.5)
    env = KinematicEnv(scene, scene.sense(start[None]), tau=-1.0, history=4)
    env.reset(start)
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError):
        env.step(bad)


def test_an_aborted_trial_is_over_and_its_record_keeps_the_error(scene):
    from sono_drake.evaluation.navigation import TrialSpec, _record

    start = _pose(scene, 0.0, 0.5)
    env = KinematicEnv(scene, scene.sense(start[None]), tau=-1.0, history=4)
    env.reset(start)
    small = decode_actions(np.array([3.0, 0, 0, 0, 0, 0]))
    env.step(small)
    assert not env.done and env.error is None
    env.abort(ValueError("off the skin\n  at step 2"))
    assert env.done and not env.success and env.actions == 1
    assert env.error == "ValueError: off the skin at step 2"
    with pytest.raises(ValueError, match="over"):
        env.step(small)
    spec = TrialSpec(0, "p", 0, "gallbladder", 0, start, start[None], 10.0)
    record = _record(spec, env, d_split_mm=20.0)
    assert record["error"] == env.error and record["success"] is False
    assert record["actions"] == 1
    env.reset(start)  # a new trial on the same env starts clean
    assert env.error is None and not env.done


def test_problem_history_is_padded_like_the_training_samples(scene):
    start = _pose(scene, 0.0, 0.5)
    X_CB = np.eye(4)
    X_CB[:3, 3] = [0.01, -0.02, 0.03]
    shifted = PatientScene(
        scene.volume, scene.surface, scene.extractor, X_CB, TILT_LIMIT
    )
    env = KinematicEnv(
        shifted, scene.sense(start[None]), tau=-1.0, history=4, noise_key=17
    )
    env.reset(start)
    step = decode_actions(np.array([4.0, 0, 0, 0, 0, 0]))
    env.step(step)
    env.step(step)
    problem = env.problem()
    np.testing.assert_array_equal(problem.history_mask, [False, True, True, True])
    np.testing.assert_array_equal(
        problem.history_presence[0], env.graphs[0].presence[0]
    )
    np.testing.assert_allclose(problem.history_poses[-1], X_CB @ env.X_BP)
    executed = np.linalg.inv(env.poses_B[-2]) @ env.poses_B[-1]
    np.testing.assert_allclose(decode_actions(problem.last_action), executed, atol=1e-9)
    # The evidence: the goal is the start's own graph, so the start view (d_goal
    # 0) is the best observed one, in C.
    assert env.goal_distances[0] == 0.0 < min(env.goal_distances[1:])
    assert problem.evidence_d == 0.0
    np.testing.assert_allclose(problem.evidence_C, (X_CB @ env.poses_B[0])[:3, 3])
    # The late local search's start: the same view's full executed pose, in B.
    X_best, d_best = env.best_view()
    np.testing.assert_array_equal(X_best, env.poses_B[0])
    assert d_best == 0.0
    # The trial's own stream of candidate noise reaches the planner.
    assert problem.noise_key == 17


def test_a_step_whose_observation_raises_leaves_the_trial_as_it_was(scene):
    """The pose, the observation and the count go in together: a step that raises
    while observing (then ended by abort) adds no unobserved pose."""
    start = _pose(scene, 0.0, 0.5)
    env = KinematicEnv(
        scene,
        scene.sense(start[None]),
        tau=-1.0,
        history=4,
        observe=lambda graph, rng: graph,
    )
    env.reset(start)
    small = decode_actions(np.array([3.0, 0, 0, 0, 0, 0]))
    env.step(small)
    before = (len(env.poses_B), len(env.graphs), len(env.exact_goal_distances))

    def broken(graph, rng):
        raise FloatingPointError("perception failed")

    env.observe = broken
    with pytest.raises(FloatingPointError):
        env.step(small)
    after = (len(env.poses_B), len(env.graphs), len(env.exact_goal_distances))
    assert after == before == (2, 2, 2) and env.actions == 1
    assert len(env.goal_distances) == 2
