"""The start-pose IK (sim.probe_ik): it reaches a reachable pose within the
joint limits less 0.15 rad, and refuses one out of reach."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.errors import SetupError
from sono_drake.sim.probe_ik import solve_probe_ik
from sono_drake.sim.station import PROBE_FRAME, make_controller_plant, robot_limits


@pytest.fixture(scope="module")
def arm():
    plant = make_controller_plant()
    limits = robot_limits(plant, plant.GetModelInstanceByName("iiwa"))
    return plant, plant.GetFrameByName(PROBE_FRAME), limits


def _pose(plant, frame, q):
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    return plant.CalcRelativeTransform(context, plant.world_frame(), frame)


def _assert_reached(plant, frame, q, target, limits):
    """Within 1 mm and 0.01 rad of the target, the joints 0.15 rad inside their
    limits (what solve_probe_ik promises)."""
    reached = _pose(plant, frame, q)
    assert np.linalg.norm(reached.translation() - target.translation()) < 1e-3
    turn = target.rotation().inverse().multiply(reached.rotation())
    assert turn.ToAngleAxis().angle() < 0.01
    assert np.all(q >= limits.position_lower + 0.15 - 1e-12)
    assert np.all(q <= limits.position_upper - 0.15 + 1e-12)


def test_a_reachable_pose_is_reached_within_the_limits(arm):
    plant, frame, limits = arm
    q_true = np.array([0.3, 0.6, -0.2, -1.4, 0.4, 1.0, 0.5])
    target = _pose(plant, frame, q_true)
    q = solve_probe_ik(plant, frame, target, q_true + 0.1, limits)
    _assert_reached(plant, frame, q, target, limits)


def test_a_seed_outside_the_limits_is_never_returned(arm):
    """The seed lies in the controller's soft zone (its last joint past the limit
    less 0.15 rad) beside a pose reachable by construction (the same joints with
    the last one 0.20 rad inside its limit): the IK starts from the seed clipped
    to the limits and reaches the pose with the joints it may use."""
    plant, frame, limits = arm
    q_true = np.array([0.0, 0.5, 0.0, -1.5, 0.0, 1.1, 0.0])
    q_true[6] = limits.position_upper[6] - 0.20
    target = _pose(plant, frame, q_true)
    q_seed = q_true.copy()
    q_seed[6] = limits.position_upper[6] - 0.05
    q = solve_probe_ik(plant, frame, target, q_seed, limits)
    _assert_reached(plant, frame, q, target, limits)


def test_a_pose_out_of_reach_is_refused(arm):
    plant, frame, limits = arm
    far = _pose(plant, frame, np.zeros(7))
    from pydrake.math import RigidTransform

    beyond = RigidTransform(far.rotation(), far.translation() + [1.5, 0.0, 0.0])
    with pytest.raises(SetupError, match="out of the arm's reach"):
        solve_probe_ik(plant, frame, beyond, np.zeros(7), limits)
