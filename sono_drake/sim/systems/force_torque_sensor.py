"""ForceTorqueSensorModel: a non-ideal F/T sensor between the ideal probe wrench and
the controller (white noise, bias, first-order low-pass)."""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from sono_drake.sim.scenario import ForceTorqueSensorConfig


def lowpass_gain(period: float, time_constant: float) -> float:
    """Gain a of y <- y + a (x - y) sampled every ``period`` (s): the exact
    discretisation 1 - exp(-period / time_constant) of a first-order low-pass;
    1 (no filter) for time_constant 0."""
    if time_constant <= 0.0:
        return 1.0
    return 1.0 - math.exp(-period / time_constant)


class ForceTorqueSensorModel(LeafSystem):
    """The probe wrench as a real F/T sensor reports it.

    Input ports:
      probe_wrench           [6]  ideal [torque (N m) about P; force (N)] the
                                  environment exerts on the probe, in W
      body_poses             abstract vector of RigidTransform by BodyIndex
      noise                  [6]  standard-normal samples, one per period
                                  (a RandomSource seeded by the scenario)
    Output ports:
      probe_wrench_measured  [6]  the filtered reading, same layout and frame

    Every ``period`` it samples x = w + R_WP (b_P + sigma * n), with the bias b_P
    and the per-axis standard deviations sigma = [torque_noise_std x 3,
    force_noise_std x 3] given in the sensor frame P, and filters
    y <- y + a (x - y), a = lowpass_gain(period, lowpass_time_constant).  The
    output reads the state y (one period of latency, and no algebraic loop); an
    initialization event sets y to the noise-free reading.
    """

    def __init__(
        self,
        config: ForceTorqueSensorConfig,
        period: float,
        probe_body_index,
        R_BodyP: RotationMatrix,
    ):
        super().__init__()
        self._body_index = probe_body_index
        self._R_BodyP = RotationMatrix(R_BodyP)
        self._bias_P = np.concatenate([config.torque_bias, config.force_bias])
        self._sigma = np.array(
            [config.torque_noise_std] * 3 + [config.force_noise_std] * 3
        )
        self._gain = lowpass_gain(period, config.lowpass_time_constant)
        self._wrench_port = self.DeclareVectorInputPort("probe_wrench", 6)
        self._poses_port = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()])
        )
        self._noise_port = self.DeclareVectorInputPort("noise", 6)
        self._state = self.DeclareDiscreteState(6)
        self.DeclareStateOutputPort("probe_wrench_measured", self._state)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update_reading)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize_reading)

    @property
    def gain(self) -> float:
        return self._gain

    def _sample(self, context, noise: np.ndarray) -> np.ndarray:
        X_WBody = self._poses_port.Eval(context)[self._body_index]
        R_WP = (X_WBody.rotation() @ self._R_BodyP).matrix()
        error_P = self._bias_P + self._sigma * noise
        error_W = np.concatenate([R_WP @ error_P[:3], R_WP @ error_P[3:]])
        return self._wrench_port.Eval(context) + error_W

    def _initialize_reading(self, context, discrete_state) -> None:
        discrete_state.set_value(self._state, self._sample(context, np.zeros(6)))

    def _update_reading(self, context, discrete_state) -> None:
        x = self._sample(context, self._noise_port.Eval(context))
        y = context.get_discrete_state(self._state).get_value()
        discrete_state.set_value(self._state, y + self._gain * (x - y))
