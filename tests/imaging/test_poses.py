"""SE(3) helpers against hand-derived rotations."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.imaging.poses import (
    as_pose_batch,
    invert_pose,
    pose_from_xyz_mm_rpy_deg,
    pose_looking_along,
    rotation_from_rpy,
    rotation_matrix_from_vector,
    rotation_vector_from_matrix,
    rpy_from_rotation,
)


def test_yaw_90_maps_x_to_y():
    R = rotation_from_rpy([0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_roll_90_turns_the_beam_posterior():
    # Rx(90 deg): z -> -y (the anterior-abdomen view of the view command's help).
    X = pose_from_xyz_mm_rpy_deg([10, 20, 30], [90, 0, 0])
    np.testing.assert_allclose(X[:3, 2], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(X[:3, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(X[:3, 3], [0.010, 0.020, 0.030])


def test_rpy_is_fixed_axis_x_then_y_then_z():
    roll, pitch, yaw = 0.3, -0.4, 1.1
    c, s = np.cos, np.sin
    Rx = np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]])
    Ry = np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
    Rz = np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(rotation_from_rpy([roll, pitch, yaw]), Rz @ Ry @ Rx)
    np.testing.assert_allclose(rpy_from_rotation(Rz @ Ry @ Rx), [roll, pitch, yaw])


def test_rotation_vector_of_a_half_turn_about_z():
    R = np.diag([-1.0, -1.0, 1.0])
    w = rotation_vector_from_matrix(R)
    np.testing.assert_allclose(np.abs(w), [0, 0, np.pi], atol=1e-9)
    np.testing.assert_allclose(rotation_matrix_from_vector(w), R, atol=1e-9)


def test_rotation_vector_round_trip(rng):
    w = rng.normal(size=(50, 3))
    w *= (rng.uniform(0, np.pi - 1e-3, 50) / np.linalg.norm(w, axis=1))[:, None]
    R = rotation_matrix_from_vector(w)
    np.testing.assert_allclose(rotation_vector_from_matrix(R), w, atol=1e-9)


def test_invert_pose_gives_identity():
    X = pose_from_xyz_mm_rpy_deg([5, -7, 9], [10, 20, 30])
    np.testing.assert_allclose(invert_pose(X) @ X, np.eye(4), atol=1e-12)


def test_pose_looking_along_builds_a_right_handed_frame():
    X = pose_looking_along([0, 0, 0], beam_B=[0, -2, 0], lateral_B=[1, 0.5, 0])
    np.testing.assert_allclose(X[:3, 2], [0, -1, 0])
    np.testing.assert_allclose(X[:3, 0], [1, 0, 0])
    np.testing.assert_allclose(X[:3, 1], [0, 0, 1])  # y = z x x


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_poses_raise(bad):
    X = np.eye(4)
    X[1, 3] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        as_pose_batch(X)


def test_scaled_rotation_is_not_a_pose():
    with pytest.raises(ValueError, match="rigid"):
        as_pose_batch(np.diag([2.0, 1.0, 1.0, 1.0]))
