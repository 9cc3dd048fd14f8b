"""The F/T sensor model: its noise, bias and low-pass statistics against their
parameters, and Drake-seeded determinism (same seed -> identical readings)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydrake.common import RandomDistribution, RandomGenerator
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import (
    ConstantValueSource,
    ConstantVectorSource,
    LogVectorOutput,
    RandomSource,
)

from sono_drake.sim.scenario import ForceTorqueSensorConfig
from sono_drake.sim.systems.force_torque_sensor import (
    ForceTorqueSensorModel,
    lowpass_gain,
)

PERIOD = 0.002
SAMPLES = 20000
# The probe frame P in W: z_P pointing down, x_P = +x_W (R_WP = Rx(pi)).
R_WP = RotationMatrix.MakeXRotation(math.pi)
TRUE_WRENCH = np.array([0.01, -0.02, 0.03, 0.5, -1.0, 6.0])


def _readings(config: ForceTorqueSensorConfig, seed: int) -> np.ndarray:
    """(SAMPLES, 6) readings of a constant wrench, one per sensor period."""
    builder = DiagramBuilder()
    sensor = builder.AddSystem(ForceTorqueSensorModel(config, PERIOD, 0, R_WP))
    wrench = builder.AddSystem(ConstantVectorSource(TRUE_WRENCH))
    poses = builder.AddSystem(
        ConstantValueSource(AbstractValue.Make([RigidTransform()]))
    )
    noise = builder.AddSystem(RandomSource(RandomDistribution.kGaussian, 6, PERIOD))
    builder.Connect(wrench.get_output_port(), sensor.GetInputPort("probe_wrench"))
    builder.Connect(poses.get_output_port(), sensor.GetInputPort("body_poses"))
    builder.Connect(noise.get_output_port(0), sensor.GetInputPort("noise"))
    logger = LogVectorOutput(
        sensor.GetOutputPort("probe_wrench_measured"), builder, PERIOD
    )
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.SetRandomContext(context, RandomGenerator(seed))
    simulator.Initialize()
    simulator.AdvanceTo(SAMPLES * PERIOD)
    # Sample 0 is the initial (noise-free) reading; then one per update.
    data = logger.FindLog(context).data().T
    assert len(data) >= SAMPLES + 1
    return data[1 : SAMPLES + 1]


def test_white_noise_and_bias_match_their_parameters():
    config = ForceTorqueSensorConfig(
        force_noise_std=0.3,
        torque_noise_std=0.01,
        force_bias=[0.1, 0.2, 0.4],
        torque_bias=[0.0, 0.0, 0.005],
    )
    readings = _readings(config, seed=1)
    error = readings - TRUE_WRENCH
    # The bias is given in P; in W it is R_WP b_P (y and z flip sign).
    R = R_WP.matrix()
    bias_W = np.concatenate(
        [R @ np.array(config.torque_bias), R @ np.array(config.force_bias)]
    )
    sigma = np.array([0.01] * 3 + [0.3] * 3)
    # Mean within 5 standard errors, std within 5 % (SAMPLES = 20000: the
    # standard error of a std estimate is std / sqrt(2 N) = 0.5 %).
    np.testing.assert_array_less(
        np.abs(error.mean(axis=0) - bias_W), 5 * sigma / math.sqrt(SAMPLES)
    )
    np.testing.assert_allclose(error.std(axis=0), sigma, rtol=0.05)
    # White: successive samples uncorrelated.
    centred = error - error.mean(axis=0)
    lag1 = (centred[1:] * centred[:-1]).mean(axis=0) / centred.var(axis=0)
    np.testing.assert_array_less(np.abs(lag1), 5 / math.sqrt(SAMPLES))


def test_low_pass_shapes_the_noise_like_a_first_order_filter():
    tau = 0.01  # 5 periods
    config = ForceTorqueSensorConfig(force_noise_std=0.5, lowpass_time_constant=tau)
    a = 1.0 - math.exp(-PERIOD / tau)
    assert lowpass_gain(PERIOD, tau) == pytest.approx(a)
    error = (_readings(config, seed=2) - TRUE_WRENCH)[:, 3:]
    # y_k = (1 - a) y_{k-1} + a x_k with white x of variance s^2: stationary
    # variance s^2 a / (2 - a), lag-1 autocorrelation 1 - a.
    expected_std = 0.5 * math.sqrt(a / (2.0 - a))
    # Correlated samples: about N (1 - rho) / (1 + rho) independent ones.
    np.testing.assert_allclose(error.std(axis=0), expected_std, rtol=0.08)
    centred = error - error.mean(axis=0)
    lag1 = (centred[1:] * centred[:-1]).mean(axis=0) / centred.var(axis=0)
    np.testing.assert_allclose(lag1, 1.0 - a, atol=0.02)
    np.testing.assert_array_less(np.abs(error.mean(axis=0)), 0.02)


def test_an_ideal_config_reads_the_true_wrench():
    readings = _readings(ForceTorqueSensorConfig(), seed=0)
    np.testing.assert_array_equal(readings, np.tile(TRUE_WRENCH, (SAMPLES, 1)))


def test_same_seed_gives_identical_readings_and_another_seed_does_not():
    config = ForceTorqueSensorConfig(force_noise_std=0.2, lowpass_time_constant=0.004)
    first = _readings(config, seed=7)
    np.testing.assert_array_equal(first, _readings(config, seed=7))
    assert not np.array_equal(first, _readings(config, seed=8))
