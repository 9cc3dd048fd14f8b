"""HybridForcePositionController (LeafSystem): ports, and torques equal to
J^T F + gravity compensation with J and gravity from an independently built plant."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.analysis import Simulator

from sono_drake.control.hybrid_force_position import (
    STATUS_FIELDS,
    HybridForcePositionConfig,
    Mode,
    StateLayout,
)
from sono_drake.sim.station import make_controller_plant, robot_limits
from sono_drake.sim.systems.hybrid_controller import HybridForcePositionController

from .conftest import reference_arm_plant

Q = np.array([0.1, 0.6, -0.1, -1.4, 0.2, 1.0, 0.3])


@pytest.fixture(scope="module")
def controller():
    config = HybridForcePositionConfig(posture=Q.tolist())
    plant = make_controller_plant()
    return HybridForcePositionController(
        plant,
        plant.GetFrameByName("probe_face"),
        config,
        robot_limits(plant, plant.GetModelInstanceByName("iiwa")),
    )


def test_ports_have_the_documented_names_and_sizes(controller):
    inputs = {
        controller.get_input_port(i).get_name(): controller.get_input_port(i)
        for i in range(controller.num_input_ports())
    }
    assert set(inputs) == {
        "iiwa_state_measured",
        "probe_pose_desired",
        "probe_wrench_measured",
        "probe_force_desired",
        "arm_contact",
    }
    assert inputs["arm_contact"].size() == 1
    assert inputs["iiwa_state_measured"].size() == 14
    assert inputs["probe_wrench_measured"].size() == 6
    assert inputs["probe_force_desired"].size() == 1
    assert isinstance(
        inputs["probe_pose_desired"].Allocate().get_value(), RigidTransform
    )
    outputs = {
        controller.get_output_port(i).get_name(): controller.get_output_port(i).size()
        for i in range(controller.num_output_ports())
    }
    assert outputs == {
        "iiwa_torque_commanded": 7,
        "controller_status": len(STATUS_FIELDS),
    }


def test_torques_equal_JT_F_minus_gravity_for_a_fixed_state(controller):
    cfg = HybridForcePositionConfig()
    reference = reference_arm_plant()
    ref_context = reference.CreateDefaultContext()
    reference.SetPositions(ref_context, Q)
    frame_P = reference.GetFrameByName("probe_face")
    world = reference.world_frame()
    X_WP = reference.CalcRelativeTransform(ref_context, world, frame_P)
    J = reference.CalcJacobianSpatialVelocity(
        ref_context, JacobianWrtVariable.kV, frame_P, np.zeros(3), world, world
    )
    tau_g = reference.CalcGravityGeneralizedForces(ref_context)
    R = X_WP.rotation().matrix()
    n = R[:, 2]

    # Contact at a 6 N reference measuring 5 N; the reference 3 mm along y_P and
    # rotated 0.02 rad about x_P; the arm at rest at its posture.
    offset = 0.003 * R[:, 1]
    R_ref = R @ RotationMatrix.MakeXRotation(0.02).matrix()
    context = controller.CreateDefaultContext()
    x = np.zeros(StateLayout.size)
    x[StateLayout.initialized] = 1.0
    x[StateLayout.mode] = Mode.CONTACT
    x[StateLayout.p_ref] = X_WP.translation() + offset
    x[StateLayout.R_ref] = R_ref.reshape(-1)
    x[StateLayout.f_ref] = 6.0
    x[StateLayout.q_posture] = Q
    context.SetDiscreteState(x)
    controller.GetInputPort("iiwa_state_measured").FixValue(
        context, np.concatenate([Q, np.zeros(7)])
    )
    controller.GetInputPort("probe_pose_desired").FixValue(
        context, RigidTransform(RotationMatrix(R_ref), X_WP.translation() + offset)
    )
    controller.GetInputPort("probe_wrench_measured").FixValue(
        context, np.concatenate([np.zeros(3), -5.0 * n])
    )
    controller.GetInputPort("probe_force_desired").FixValue(context, [6.0])

    update = controller.EvalUniquePeriodicDiscreteUpdate(context)
    context.SetDiscreteState(update.get_vector().get_value())
    torque = controller.GetOutputPort("iiwa_torque_commanded").Eval(context)

    force_error = 1.0
    f_n = (
        6.0
        + cfg.force_kp * force_error
        + cfg.force_ki * force_error * cfg.control_period
    )
    F = np.concatenate(
        [
            cfg.rotational_stiffness * 0.02 * R[:, 0],
            cfg.tangential_stiffness * offset + f_n * n,
        ]
    )
    np.testing.assert_allclose(torque, J.T @ F - tau_g, rtol=1e-7, atol=1e-7)


def test_initialization_holds_the_arm_against_gravity(controller):
    reference = reference_arm_plant()
    ref_context = reference.CreateDefaultContext()
    reference.SetPositions(ref_context, Q)
    tau_g = reference.CalcGravityGeneralizedForces(ref_context)
    context = controller.CreateDefaultContext()
    controller.GetInputPort("iiwa_state_measured").FixValue(
        context, np.concatenate([Q, np.zeros(7)])
    )
    # The initialization event runs in Simulator.Initialize, before any step.
    simulator = Simulator(controller, context)
    simulator.Initialize()
    torque = controller.GetOutputPort("iiwa_torque_commanded").Eval(
        simulator.get_context()
    )
    np.testing.assert_allclose(torque, -tau_g, atol=1e-9)
