"""Skin contact of a probe pose: signed distance, inward normal and beam angle,
against hand-derived geometry of half-space bodies."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.imaging.poses import pose_from_xyz_mm_rpy_deg, pose_looking_along
from sono_drake.imaging.skin_contact import skin_contact

SPACING_M = 0.002


@pytest.fixture(scope="module")
def half_space():
    """Body = every voxel with y < 0 (B, metres); 2 mm voxels whose centres lie at
    odd millimetres (..., -3, -1, 1, 3, ...) on every axis: x and z from -59 to 59
    mm, y from -139 to 59 mm (the body is 140 mm thick)."""
    shape = (60, 100, 60)
    affine = np.diag([SPACING_M] * 3 + [1.0])
    affine[:3, 3] = [-0.059, -0.139, -0.059]
    y = -0.139 + SPACING_M * np.arange(100)
    body = np.broadcast_to((y < 0)[None, :, None], shape).copy()
    labels = np.zeros(shape, np.uint8)
    labels[28:32, 10:14, 28:32] = 1
    return LabelVolume(labels, affine, ("liver",), body)


def test_outside_distance_is_to_the_nearest_body_voxel_centre(half_space):
    contact = skin_contact(half_space, pose_from_xyz_mm_rpy_deg([0, 20, 0], [90, 0, 0]))
    # Nearest body-voxel centres: (+-1, -1, +-1) mm -> sqrt(21^2 + 1 + 1) mm.
    assert contact.signed_distance_m == pytest.approx(np.sqrt(21**2 + 2) * 1e-3)
    np.testing.assert_allclose(contact.inward_normal_B, [0, -1, 0], atol=1e-12)
    assert contact.beam_angle_deg == pytest.approx(0.0, abs=1e-6)


def test_inside_distance_is_negative(half_space):
    contact = skin_contact(
        half_space, pose_from_xyz_mm_rpy_deg([0, -30, 0], [90, 0, 0])
    )
    # Nearest centres outside the body: (+-1, +1, +-1) mm.
    assert contact.signed_distance_m == pytest.approx(-np.sqrt(31**2 + 2) * 1e-3)
    np.testing.assert_allclose(contact.inward_normal_B, [0, -1, 0], atol=1e-12)


@pytest.mark.parametrize("roll_deg", [90.0, 45.0, 0.0, -45.0, -90.0])
def test_beam_angle_is_measured_from_the_inward_normal(half_space, roll_deg):
    # Roll about x turns the beam +z_P towards -y_B: at roll 90 it points straight
    # into the body, so the angle to the inward normal (0, -1, 0) is 90 - roll.
    X_BP = pose_from_xyz_mm_rpy_deg([0, 0, 0], [roll_deg, 0, 0])
    contact = skin_contact(half_space, X_BP)
    assert contact.beam_angle_deg == pytest.approx(90.0 - roll_deg, abs=1e-6)


def test_far_poses_report_infinity(half_space):
    for xyz_mm in ([0, 80, 0], [1e20, 0, 0], [0, 0, -1e6]):
        contact = skin_contact(half_space, pose_from_xyz_mm_rpy_deg(xyz_mm, [0, 0, 0]))
        assert contact.signed_distance_m == np.inf
        assert contact.inward_normal_B is None and contact.beam_angle_deg is None
    # Exact up to the search radius: 21.05 mm is reported with radius 30 mm, not 20.
    X_BP = pose_from_xyz_mm_rpy_deg([0, 20, 0], [90, 0, 0])
    assert np.isfinite(skin_contact(half_space, X_BP, 0.03).signed_distance_m)
    assert skin_contact(half_space, X_BP, 0.02).signed_distance_m == np.inf


def test_deep_inside_beyond_the_radius_is_minus_infinity(half_space):
    X_BP = pose_from_xyz_mm_rpy_deg([0, -40, 0], [90, 0, 0])
    assert skin_contact(half_space, X_BP, 0.01).signed_distance_m == -np.inf


def test_oblique_grid(half_space):
    # The same kind of half-space on a grid rotated 30 deg about z: the body is
    # every voxel with index j < 30.  A point 5 voxels (10 mm) above the top body
    # voxel centre along the grid's j axis is 10 mm out; the inward normal is -j.
    angle = np.deg2rad(30.0)
    R = np.array(
        [
            [np.cos(angle), -np.sin(angle), 0.0],
            [np.sin(angle), np.cos(angle), 0.0],
            [0.0, 0.0, 1.0],
        ]
    )
    affine = np.eye(4)
    affine[:3, :3] = R * SPACING_M
    affine[:3, 3] = [0.01, -0.02, 0.03]
    body = np.zeros((60, 60, 60), bool)
    body[:, :30, :] = True
    labels = np.zeros(body.shape, np.uint8)
    labels[20:25, 5:10, 20:25] = 1
    volume = LabelVolume(labels, affine, ("liver",), body)
    p_B = volume.voxel_to_B(np.array([[30.0, 29.0 + 5.0, 30.0]]))[0]
    beam = -R[:, 1]  # straight into the body
    X_BP = pose_looking_along(p_B, beam, R[:, 0])
    contact = skin_contact(volume, X_BP)
    assert contact.signed_distance_m == pytest.approx(0.010)
    np.testing.assert_allclose(contact.inward_normal_B, -R[:, 1], atol=1e-9)
    assert contact.beam_angle_deg == pytest.approx(0.0, abs=1e-5)
