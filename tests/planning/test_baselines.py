"""The model-free baselines (planning.baselines) on a scripted flat skin: what
greedy descent and the random walk execute, and how their actions are counted."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from sono_drake.planning.baselines import greedy_step, random_walk_step
from sono_drake.planning.planner import PlannerConfig
from tests.planning.scripted import FlatSkin

CONFIG = PlannerConfig()
STEP_M = 1e-3 * CONFIG.nominal_step_mm


class PlaneEnv:
    """A trial on a flat skin: d_goal is the distance (m) to ``target``; success
    at d_goal <= tau; every executed action is counted."""

    def __init__(self, target, budget=150, tau=-1.0):
        self.target, self.budget, self.tau = np.asarray(target, float), budget, tau
        self.scene = SimpleNamespace(X_CB=np.eye(4), skin_model=FlatSkin)
        self.poses_B = [np.eye(4)]
        self.goal_distances = [self._d(self.poses_B[0])]
        self.actions, self.success = 0, False

    def _d(self, X):
        return float(np.linalg.norm(X[:3, 3] - self.target))

    @property
    def X_BP(self):
        return self.poses_B[-1]

    @property
    def done(self):
        return self.success or self.actions >= self.budget

    def step(self, A):
        assert not self.done, "an action after the trial ended"
        self.poses_B.append(self.X_BP @ A)
        self.goal_distances.append(self._d(self.X_BP))
        self.actions += 1
        self.success = self.goal_distances[-1] <= self.tau
        return self.success


def test_greedy_counts_each_rejected_probe_and_its_undo_as_actions():
    """Only the +x neighbour is nearer a target 100 mm along +x: a greedy
    iteration executes two actions (probe, undo) per neighbour tried before it and
    one for it, returns to the start after each rejected probe, and ends one step
    along +x."""
    seen = set()
    for seed in range(12):
        env = PlaneEnv([0.1, 0.0, 0.0])
        assert greedy_step(env, np.random.default_rng(seed), CONFIG) is False
        tried = (env.actions - 1) // 2
        assert env.actions in (1, 3, 5, 7) and env.actions == 2 * tried + 1
        seen.add(env.actions)
        positions = np.array([X[:3, 3] for X in env.poses_B])
        # Every second pose after a rejected probe is the start again.
        np.testing.assert_allclose(positions[2 : 2 * tried + 1 : 2], 0.0, atol=1e-12)
        np.testing.assert_allclose(positions[-1], [STEP_M, 0, 0], atol=1e-12)
    assert len(seen) > 1  # the probe order is drawn per iteration


def test_greedy_stops_at_the_budget_even_between_a_probe_and_its_undo():
    for budget in (1, 2, 3):
        env = PlaneEnv([-0.1, 0.0, 0.0], budget=budget)  # only -x improves
        rng = np.random.default_rng(0)
        while not env.done:
            greedy_step(env, rng, CONFIG)
        assert env.actions == budget


def test_greedy_escapes_a_minimum_with_one_random_move():
    """At the target itself no neighbour is nearer: four probes, four undos, then
    one random-walk move of the nominal step: 9 actions."""
    env = PlaneEnv([0.0, 0.0, 0.0])
    greedy_step(env, np.random.default_rng(1), CONFIG)
    assert env.actions == 9
    np.testing.assert_allclose(np.linalg.norm(env.X_BP[:3, 3]), STEP_M, rtol=1e-9)


def test_greedy_succeeds_on_the_probe_that_matches():
    env = PlaneEnv([STEP_M, 0.0, 0.0], tau=1e-6)  # one step along +x matches
    assert greedy_step(env, np.random.default_rng(0), CONFIG) is True
    assert env.success and env.goal_distances[-1] <= 1e-6


def test_random_walk_moves_one_nominal_step_in_the_tangent_plane():
    env = PlaneEnv([1.0, 0.0, 0.0])
    rng = np.random.default_rng(5)
    directions = []
    for _ in range(40):
        before = env.X_BP.copy()
        random_walk_step(env, rng, CONFIG)
        move = np.linalg.inv(before) @ env.X_BP
        assert abs(np.linalg.norm(move[:3, 3]) - STEP_M) < 1e-9
        assert abs(move[2, 3]) < 1e-12  # in the skin's tangent plane (x-y)
        directions.append(np.arctan2(move[1, 3], move[0, 3]))
    assert env.actions == 40
    # Directions spread over the circle (a uniform draw of 360), not one way.
    assert np.ptp(directions) > np.pi
