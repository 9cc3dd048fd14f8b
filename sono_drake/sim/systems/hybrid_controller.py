"""HybridForcePositionController: the Drake wrapper of the hybrid force/position law."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, JacobianWrtVariable
from pydrake.systems.framework import BasicVector, Context, LeafSystem

from sono_drake.control.hybrid_force_position import (
    NUM_JOINTS,
    STATUS_FIELDS,
    HybridForcePositionConfig,
    HybridForcePositionLaw,
    RobotLimits,
    StateLayout,
)


class HybridForcePositionController(LeafSystem):
    """Joint torques that press the probe with a set normal force while tracking a pose.

    Input ports:
      iiwa_state_measured    [14]  q (rad), v (rad/s) of the 7 iiwa joints
      probe_pose_desired     abstract RigidTransform X_WP: desired probe frame P in W
                                   (origin on the skin, z_P into the body)
      probe_wrench_measured  [6]   [torque; force] the environment exerts on the
                                   probe about P, in W (ProbeWrenchSensor)
      probe_force_desired    [1]   desired normal force (N); optional, default
                                   config.force_target when unconnected
      arm_contact            [1]   > 0 while an arm link or the probe holder
                                   touches the phantom (ContactMonitor):
                                   ARM_CONTACT, retract; optional
    Output ports:
      iiwa_torque_commanded  [7]   joint torques (N m), gravity compensation included
      controller_status      [11]  STATUS_FIELDS of control/hybrid_force_position.py
                                   (mode, normal_force_measured, ... counts)

    The law (control/hybrid_force_position.py) runs as a periodic discrete update
    every config.control_period; its whole state, including the torque and status it
    computed, is the discrete state, and both outputs read only that state (one
    period of latency, like a real torque interface, and no algebraic loop through
    the plant's contact results).  An initialization event sets the state from the
    measured configuration (reference = current probe pose, torque = gravity
    compensation), so the first step already holds the arm.

    Kinematics come from ``controller_plant``, a plant of the arm + probe alone
    (sim.station.make_controller_plant), whose positions are the iiwa's; pass
    ``plant_context`` to give that model other parameters than the defaults (a
    mismatched payload mass).
    """

    def __init__(
        self,
        controller_plant: MultibodyPlant,
        probe_frame: Frame,
        config: HybridForcePositionConfig,
        limits: RobotLimits,
        plant_context: Context | None = None,
    ):
        super().__init__()
        if controller_plant.num_positions() != NUM_JOINTS:
            raise ValueError(
                f"controller_plant must have {NUM_JOINTS} positions (the iiwa only), "
                f"got {controller_plant.num_positions()}"
            )
        self._plant = controller_plant
        # Scratch context for kinematics (a cache of the law's inputs, not state).
        self._plant_context = (
            plant_context
            if plant_context is not None
            else controller_plant.CreateDefaultContext()
        )
        self._frame_P = probe_frame
        self._frame_W = controller_plant.world_frame()
        self._law = HybridForcePositionLaw(config, limits)
        self._config = config
        self._origin = np.zeros(3)

        self._state_port = self.DeclareVectorInputPort(
            "iiwa_state_measured", 2 * NUM_JOINTS
        )
        self._pose_port = self.DeclareAbstractInputPort(
            "probe_pose_desired", AbstractValue.Make(RigidTransform())
        )
        self._wrench_port = self.DeclareVectorInputPort("probe_wrench_measured", 6)
        self._force_port = self.DeclareVectorInputPort("probe_force_desired", 1)
        self._arm_contact_port = self.DeclareVectorInputPort("arm_contact", 1)

        self._state_index = self.DeclareDiscreteState(StateLayout.size)
        ticket = {self.discrete_state_ticket(self._state_index)}
        self.DeclareVectorOutputPort(
            "iiwa_torque_commanded",
            BasicVector(NUM_JOINTS),
            self._calc_iiwa_torque_commanded,
            prerequisites_of_calc=ticket,
        )
        self.DeclareVectorOutputPort(
            "controller_status",
            BasicVector(len(STATUS_FIELDS)),
            self._calc_controller_status,
            prerequisites_of_calc=ticket,
        )
        self.DeclarePeriodicDiscreteUpdateEvent(
            config.control_period, 0.0, self._update_law_state
        )
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize_law_state)

    @property
    def law(self) -> HybridForcePositionLaw:
        return self._law

    # ---- kinematics of the measured configuration ---------------------------------
    def _kinematics(self, q: np.ndarray):
        plant, ctx = self._plant, self._plant_context
        plant.SetPositions(ctx, q)
        X_WP = plant.CalcRelativeTransform(ctx, self._frame_W, self._frame_P)
        J_WP = plant.CalcJacobianSpatialVelocity(
            ctx,
            JacobianWrtVariable.kV,
            self._frame_P,
            self._origin,
            self._frame_W,
            self._frame_W,
        )
        tau_g = plant.CalcGravityGeneralizedForces(ctx)
        return X_WP, J_WP, tau_g

    # ---- events -----------------------------------------------------------------
    def _initialize_law_state(self, context, discrete_state) -> None:
        q = self._state_port.Eval(context)[:NUM_JOINTS]
        X_WP, _, tau_g = self._kinematics(q)
        x = self._law.initial_state(
            q, X_WP.translation(), X_WP.rotation().matrix(), tau_g
        )
        discrete_state.set_value(self._state_index, x)

    def _update_law_state(self, context, discrete_state) -> None:
        state = self._state_port.Eval(context)
        q, v = state[:NUM_JOINTS], state[NUM_JOINTS:]
        X_WP, J_WP, tau_g = self._kinematics(q)
        X_WP_desired: RigidTransform = self._pose_port.Eval(context)
        if self._force_port.HasValue(context):
            force_desired = float(self._force_port.Eval(context)[0])
        else:
            force_desired = self._config.force_target
        arm_contact = self._arm_contact_port.HasValue(context) and (
            self._arm_contact_port.Eval(context)[0] > 0.0
        )
        x = context.get_discrete_state(self._state_index).get_value()
        x_next = self._law.step(
            x,
            q,
            v,
            X_WP.translation(),
            X_WP.rotation().matrix(),
            J_WP,
            tau_g,
            self._wrench_port.Eval(context),
            X_WP_desired.translation(),
            X_WP_desired.rotation().matrix(),
            force_desired,
            arm_contact,
        )
        discrete_state.set_value(self._state_index, x_next)

    # ---- outputs ------------------------------------------------------------------
    def _calc_iiwa_torque_commanded(self, context, output) -> None:
        x = context.get_discrete_state(self._state_index).get_value()
        output.SetFromVector(x[StateLayout.torque])

    def _calc_controller_status(self, context, output) -> None:
        x = context.get_discrete_state(self._state_index).get_value()
        output.SetFromVector(x[StateLayout.status])
