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


def test_a_reachable_pose_is_reached_within_the_limits(arm):
    plant, frame, limits = arm
    q_true = np.array([0.3, 0.6, -0.2, -1.4, 0.4, 1.0, 0.5])
    target = _pose(plant, frame, q_true)
    q = solve_probe_ik(plant, frame, target, q_true + 0.1, limits)
    reached = _pose(plant, frame, q)
    assert np.linalg.norm(reached.translation() - target.translation()) < 1e-3
    assert np.all(q >= limits.position_lower + 0.15 - 1e-12)
    assert np.all(q <= limits.position_upper - 0.15 + 1e-12)


def test_a_seed_outside_the_limits_is_never_returned(arm):
    """The seed already places the probe, but its last joint lies inside the
    controller's soft zone (past the limit less 0.15 rad): the IK starts from the
    seed clipped to the limits, and either reaches the pose with the joints it may
    use or refuses it; it never hands back the seed itself."""
    plant, frame, limits = arm
    q_seed = np.array([0.0, 0.5, 0.0, -1.5, 0.0, 1.1, 0.0])
    q_seed[6] = limits.position_upper[6] - 0.05
    target = _pose(plant, frame, q_seed)
    try:
        q = solve_probe_ik(plant, frame, target, q_seed, limits)
    except SetupError as error:
        assert "out of the arm's reach" in str(error)
        return
    assert np.all(q <= limits.position_upper - 0.15 + 1e-12)
    assert np.all(q >= limits.position_lower + 0.15 - 1e-12)
    reached = _pose(plant, frame, q)
    assert np.linalg.norm(reached.translation() - target.translation()) < 1e-3


def test_a_pose_out_of_reach_is_refused(arm):
    plant, frame, limits = arm
    far = _pose(plant, frame, np.zeros(7))
    from pydrake.math import RigidTransform

    beyond = RigidTransform(far.rotation(), far.translation() + [1.5, 0.0, 0.0])
    with pytest.raises(SetupError, match="out of the arm's reach"):
        solve_probe_ik(plant, frame, beyond, np.zeros(7), limits)
