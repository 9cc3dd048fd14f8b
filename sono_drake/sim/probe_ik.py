"""Inverse kinematics of a probe pose (start configurations), damped Newton steps."""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, JacobianWrtVariable

from sono_drake.control.hybrid_force_position import RobotLimits, rotation_log
from sono_drake.errors import SetupError


def solve_probe_ik(
    plant: MultibodyPlant,
    probe_frame: Frame,
    X_WP_target: RigidTransform,
    q_seed: np.ndarray,
    limits: RobotLimits,
    tolerance: float = 1e-6,
    max_iterations: int = 200,
) -> np.ndarray:
    """Joint angles placing ``probe_frame`` at ``X_WP_target``.

    Damped least squares from ``q_seed`` with a small pull toward the seed in the
    null space, joints clipped to their limits less 0.15 rad (clear of the
    controller's soft joint-limit zone).

    Raises:
        ValueError: the pose is out of reach (residual above 1 mm / 0.01 rad).
    """
    context = plant.CreateDefaultContext()
    world = plant.world_frame()
    lower = limits.position_lower + 0.15
    upper = limits.position_upper - 0.15
    # From within the limits: a seed past them that already placed the probe
    # would otherwise be returned as it is.
    q_seed = np.clip(np.asarray(q_seed, dtype=np.float64), lower, upper)
    q = q_seed.copy()
    p_target = X_WP_target.translation()
    R_target = X_WP_target.rotation().matrix()
    damping = 1e-3
    error = np.full(6, np.inf)

    def pose_error(q: np.ndarray) -> None:
        plant.SetPositions(context, q)
        X = plant.CalcRelativeTransform(context, world, probe_frame)
        error[:3] = rotation_log(R_target @ X.rotation().matrix().T)
        error[3:] = p_target - X.translation()

    for _ in range(max_iterations):
        pose_error(q)
        if np.linalg.norm(error) < tolerance:
            break
        J = plant.CalcJacobianSpatialVelocity(
            context, JacobianWrtVariable.kV, probe_frame, np.zeros(3), world, world
        )
        JJt = J @ J.T + damping * np.eye(6)
        dq = J.T @ np.linalg.solve(JJt, error)
        # Null-space pull toward the seed keeps the elbow where the seed put it.
        N = np.eye(len(q)) - J.T @ np.linalg.solve(JJt, J)
        dq += 0.1 * N @ (q_seed - q)
        q = np.clip(q + dq, lower, upper)
    pose_error(q)  # the error of what is returned (after the last step too)
    if np.linalg.norm(error[3:]) > 1e-3 or np.linalg.norm(error[:3]) > 1e-2:
        raise SetupError(
            "the start probe pose is out of the arm's reach: position error "
            f"{np.linalg.norm(error[3:]) * 1e3:.1f} mm, orientation error "
            f"{np.linalg.norm(error[:3]):.3f} rad at p_WP = "
            f"{p_target.round(3).tolist()}"
        )
    return q
