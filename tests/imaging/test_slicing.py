"""Slicing a label volume at probe poses, against hand-derived images."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.anatomy.label_maps import DEFAULT_NODE_NAMES
from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.imaging.poses import pose_from_xyz_mm_rpy_deg, pose_looking_along
from sono_drake.imaging.probe import ConvexProbe
from sono_drake.imaging.slicing import slice_volume

SPACING = 0.002
# Voxel centres: x = -119, -117, ..., 119 mm; y = -199, ..., 29 mm; z = -4 .. 4 mm.
SHAPE = (120, 115, 5)


def _affine() -> np.ndarray:
    affine = np.diag([SPACING, SPACING, SPACING, 1.0])
    affine[:3, 3] = [-0.119, -0.199, -0.004]
    return affine


def _centres():
    i, j, k = np.meshgrid(*(np.arange(s) for s in SHAPE), indexing="ij")
    return -0.119 + SPACING * i, -0.199 + SPACING * j, -0.004 + SPACING * k


def _volume(labels: np.ndarray) -> LabelVolume:
    return LabelVolume(labels.astype(np.uint8), _affine(), DEFAULT_NODE_NAMES)


def _anterior_pose(x_m: float = 0.0) -> np.ndarray:
    # Face at y = 10 mm, beam toward -y_B (posterior), x_P along +x_B.
    return pose_looking_along([x_m, 0.010, 0.0], [0, -1, 0], [1, 0, 0])


def _pixel_x_z(probe: ConvexProbe):
    points = probe.grid_points_P
    return points[..., 0], points[..., 2]


def test_left_and_right_halves_map_to_image_left_and_right():
    x, _, _ = _centres()
    volume = _volume(np.where(x < 0, 1, 2))
    probe = ConvexProbe()
    image = slice_volume(volume, _anterior_pose(), probe)
    assert image.shape == (1, 256, 256) and image.dtype == np.uint8
    cols = np.arange(256)[None, :]
    expected = np.where(probe.sector_mask, np.where(cols < 128, 1, 2), 0)
    np.testing.assert_array_equal(image[0], expected)


def test_depth_maps_to_rows():
    _, y, _ = _centres()
    volume = _volume(np.where(y > -0.050, 1, 2))
    probe = ConvexProbe()
    image = slice_volume(volume, _anterior_pose(), probe)[0]
    # y_B = 10 mm - z_P: label 2 deeper than z_P = 60 mm, i.e. from row 104 on
    # (row centres z = -8.319 + (row + 0.5) * 0.6575 mm: row 103 -> 59.7, 104 -> 60.4).
    rows = np.arange(256)[:, None]
    expected = np.where(probe.sector_mask, np.where(rows >= 104, 2, 1), 0)
    np.testing.assert_array_equal(image, expected)


def test_oblique_pose_agrees_with_nearest_voxel_lookup(rng):
    labels = rng.integers(0, 8, size=SHAPE).astype(np.uint8)
    volume = _volume(labels)
    probe = ConvexProbe(grid_size=(96, 80))
    X = pose_from_xyz_mm_rpy_deg([3.3, -40.0, 0.7], [12.0, 80.0, 25.0])
    image = slice_volume(volume, X, probe)[0]
    p_B = probe.grid_points_P @ X[:3, :3].T + X[:3, 3]
    expected = np.where(probe.sector_mask, volume.lookup(p_B), 0)
    np.testing.assert_array_equal(image, expected)


def test_pose_partly_outside_gives_a_partial_image():
    volume = _volume(np.full(SHAPE, 2))
    probe = ConvexProbe()
    image = slice_volume(volume, _anterior_pose(x_m=0.200), probe)[0]
    # The last voxel (x = 119 mm) covers x_B < 120 mm, i.e. x_P < -80 mm.
    x_P, z_P = _pixel_x_z(probe)
    inside_volume = (x_P < -0.080) & (0.010 - z_P > -0.200)
    np.testing.assert_array_equal(
        image, np.where(probe.sector_mask & inside_volume, 2, 0)
    )


def test_pose_wholly_outside_gives_an_empty_image():
    volume = _volume(np.full(SHAPE, 3))
    images = slice_volume(
        volume, pose_from_xyz_mm_rpy_deg([1000, 1000, 1000], [0, 0, 0])
    )
    assert images.shape == (1, 256, 256) and not images.any()


def test_far_away_pose_never_overflows():
    volume = _volume(np.full(SHAPE, 3))
    X = pose_from_xyz_mm_rpy_deg([1e20, -1e20, 1e19], [0, 0, 0])
    assert not slice_volume(volume, X).any()


def test_batched_poses_equal_single_poses():
    x, y, _ = _centres()
    volume = _volume(((x > 0.02) + 2 * (y < -0.08)).astype(np.uint8))
    poses = np.stack([_anterior_pose(dx) for dx in (-0.03, 0.0, 0.045)])
    batch = slice_volume(volume, poses)
    for n, X in enumerate(poses):
        np.testing.assert_array_equal(batch[n], slice_volume(volume, X)[0])


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_pose_raises(bad):
    volume = _volume(np.ones(SHAPE))
    poses = np.stack([_anterior_pose(), _anterior_pose()])
    poses[1, 0, 0] = bad
    with pytest.raises(ValueError, match=r"X_BP\[1\].*NaN or inf"):
        slice_volume(volume, poses)
