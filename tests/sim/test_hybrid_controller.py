"""HybridForcePositionController (LeafSystem): ports, and torques equal to
J^T F + gravity compensation with J and gravity from an independently built plant."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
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


def _hold_at(q0: np.ndarray, config: HybridForcePositionConfig, seconds: float):
    """Arm + probe in free space under the controller, HOLDing the probe pose of q0
    (the mode that keeps the whole pose, no contact needed): (q, X_WP) after
    ``seconds``, and X_WP at q0."""
    from pydrake.systems.framework import DiagramBuilder

    from sono_drake.sim.station import add_robot_and_probe

    builder = DiagramBuilder()
    plant = builder.AddSystem(MultibodyPlant(0.002))
    add_robot_and_probe(plant)
    plant.Finalize()
    controller_plant = make_controller_plant()
    controller = builder.AddSystem(
        HybridForcePositionController(
            controller_plant,
            controller_plant.GetFrameByName("probe_face"),
            config,
            robot_limits(
                controller_plant, controller_plant.GetModelInstanceByName("iiwa")
            ),
        )
    )
    builder.Connect(
        plant.get_state_output_port(), controller.GetInputPort("iiwa_state_measured")
    )
    builder.Connect(
        controller.GetOutputPort("iiwa_torque_commanded"),
        plant.get_actuation_input_port(),
    )
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.SetPositions(plant_context, q0)
    frame = plant.GetFrameByName("probe_face")
    X0 = plant.CalcRelativeTransform(plant_context, plant.world_frame(), frame)
    controller_context = controller.GetMyMutableContextFromRoot(context)
    controller.GetInputPort("probe_pose_desired").FixValue(controller_context, X0)
    controller.GetInputPort("probe_wrench_measured").FixValue(
        controller_context, np.zeros(6)
    )
    simulator = Simulator(diagram, context)
    simulator.Initialize()
    x = controller_context.get_mutable_discrete_state(0).get_mutable_value()
    x[StateLayout.mode] = Mode.HOLD
    x[StateLayout.anchor] = X0.translation()
    simulator.AdvanceTo(seconds)
    q = plant.GetPositions(plant_context)
    return q, plant.CalcRelativeTransform(plant_context, plant.world_frame(), frame), X0


def test_limit_avoidance_turns_a_joint_from_its_limit_while_the_probe_holds_its_pose():
    # Joint 5 12 deg inside its upper limit: inside the avoidance distance (about
    # 29 deg), outside the guard's soft zone (about 6 deg).  Posture = q0, so the
    # posture spring holds the arm where it is and, without avoidance, it stays.
    q0 = Q.copy()
    upper = np.radians(170.0)
    q0[4] = upper - np.radians(12.0)
    # The posture target fixed at q0 (not following the arm, the default): the
    # posture spring resists the push.
    fixed = {"posture": q0.tolist(), "limit_avoidance_posture_follow": False}
    config = HybridForcePositionConfig(**fixed)
    # Hand-derived equilibrium: the arm may move only along its self-motion n
    # (the null space of J at q0), q = q0 + s n, and settles where the posture
    # and avoidance torques have no component along n:
    #   n . (K_q (q0 - q) + a(q)) = 0,  a_5 = -min(k_5 (q_5 - (upper - d)), cap),
    # linear in s on either side of the cap.
    reference = reference_arm_plant()
    ref_context = reference.CreateDefaultContext()
    reference.SetPositions(ref_context, q0)
    frame_P = reference.GetFrameByName("probe_face")
    world = reference.world_frame()
    J = reference.CalcJacobianSpatialVelocity(
        ref_context, JacobianWrtVariable.kV, frame_P, np.zeros(3), world, world
    )
    n = np.linalg.svd(J)[2][-1]
    nKn = n @ (np.asarray(config.posture_stiffness) * n)
    k5, cap = config.limit_avoidance_stiffness[4], config.limit_avoidance_max_torque
    depth = config.limit_avoidance_distance - (upper - q0[4])
    s = -n[4] * cap / nKn  # with the push at its cap ...
    if k5 * (depth + s * n[4]) < cap:  # ... unless it is not, there
        s = -k5 * n[4] * depth / (nKn + k5 * n[4] ** 2)
    expected = -s * n[4]  # room gained by joint 5 (rad)
    assert expected > np.radians(1.0)  # a test that can tell on from off
    moved = {}
    for name, distance in (("on", config.limit_avoidance_distance), ("off", 0.0)):
        q, X, X0 = _hold_at(
            q0,
            HybridForcePositionConfig(**fixed, limit_avoidance_distance=distance),
            3.0,
        )
        moved[name] = q0[4] - q[4]
        # The probe holds its pose either way: the avoidance moves only the
        # arm's self-motion.
        assert np.linalg.norm(X.translation() - X0.translation()) < 2e-3
        R = X0.rotation().inverse() @ X.rotation()
        assert np.degrees(R.ToAngleAxis().angle()) < 1.0
    assert moved["on"] == pytest.approx(expected, rel=0.25)
    assert abs(moved["off"]) < np.radians(0.3)


def test_with_the_posture_following_the_joint_leaves_the_avoidance_distance():
    # The default: while a joint lies within the distance the posture target
    # follows the arm, so only the push acts along the self-motion, and it
    # vanishes at the distance's edge: joint 5 ends there (the push is a spring
    # that reaches zero at the edge), the probe held.
    q0 = Q.copy()
    upper = np.radians(170.0)
    q0[4] = upper - np.radians(12.0)
    config = HybridForcePositionConfig(posture=q0.tolist())
    assert config.limit_avoidance_posture_follow
    q, X, X0 = _hold_at(q0, config, 12.0)
    room = np.degrees(upper - q[4])
    edge = np.degrees(config.limit_avoidance_distance)
    assert edge - 1.0 < room < edge + 0.5
    assert np.linalg.norm(X.translation() - X0.translation()) < 2e-3
    R = X0.rotation().inverse() @ X.rotation()
    assert np.degrees(R.ToAngleAxis().angle()) < 1.0
