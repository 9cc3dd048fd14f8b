"""ConvexProbe geometry against hand-computed values (46 mm, 70 deg, 160 mm)."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.imaging.probe import ConvexProbe

# Hand values: r = 46 mm, h = 35 deg, D = 160 mm.
SIN35, COS35 = 0.5735764363510461, 0.8191520442889918
X_MAX_MM = 206.0 * SIN35  # (r + D) sin h
Z_MIN_MM = -46.0 * (1.0 - COS35)  # -r (1 - cos h)


def test_bounding_box_is_the_annular_sector_hull():
    x_min, x_max, z_min, z_max = (1e3 * b for b in ConvexProbe().bounds_P)
    assert x_max == pytest.approx(X_MAX_MM)
    assert x_min == pytest.approx(-X_MAX_MM)
    assert z_min == pytest.approx(Z_MIN_MM)
    assert z_max == pytest.approx(160.0)


def test_pixel_size_of_the_default_grid():
    row_mm, col_mm = ConvexProbe().pixel_size_mm
    assert row_mm == pytest.approx((160.0 - Z_MIN_MM) / 256)
    assert col_mm == pytest.approx(2 * X_MAX_MM / 256)


def test_face_footprint():
    probe = ConvexProbe()
    assert probe.face_lateral_m * 1e3 == pytest.approx(2 * 46.0 * SIN35)
    assert probe.face_sag_m * 1e3 == pytest.approx(-Z_MIN_MM)
    face = probe.face_points_P(5)
    np.testing.assert_allclose(np.hypot(face[:, 0], face[:, 2] + 0.046), 0.046)
    np.testing.assert_allclose(face[2], [0, 0, 0], atol=1e-15)


def test_sector_pixel_count_matches_the_sector_area():
    probe = ConvexProbe()
    area_mm2 = np.deg2rad(70.0) / 2 * (206.0**2 - 46.0**2)
    row_mm, col_mm = probe.pixel_size_mm
    assert probe.sector_pixel_count == pytest.approx(
        area_mm2 / (row_mm * col_mm), rel=3e-3
    )


def test_sector_mask_at_known_pixels():
    probe = ConvexProbe()
    mask = probe.sector_mask
    assert mask[128, 128]  # centre line, mid depth
    assert mask[255, 128]  # deepest centre pixel (z = 160 mm - half a row)
    assert not mask[0, 128]  # above the face centre (z < 0 on the axis)
    assert not mask[255, 0] and not mask[0, 0]  # box corners
    # Row 0 (z = -8.0 mm) lies between the face ends and the face centre: two spans.
    starts = probe.row_spans[0, :, 0]
    assert probe.row_spans[0, 1, 1] > probe.row_spans[0, 1, 0] > 0 and starts[0] > 0


def test_row_spans_reproduce_the_mask():
    probe = ConvexProbe(grid_size=(64, 80))
    rebuilt = np.zeros((64, 80), bool)
    for row in range(64):
        for start, stop in probe.row_spans[row]:
            rebuilt[row, start:stop] = True
    np.testing.assert_array_equal(rebuilt, probe.sector_mask)


def test_uv_round_trip_and_corners():
    probe = ConvexProbe()
    np.testing.assert_allclose(
        probe.uv_to_P([[0, 0], [1, 1]]),
        [[-X_MAX_MM / 1e3, 0, Z_MIN_MM / 1e3], [X_MAX_MM / 1e3, 0, 0.160]],
    )
    uv = np.array([[0.3, 0.7], [0.9, 0.1]])
    np.testing.assert_allclose(probe.P_to_uv(probe.uv_to_P(uv)), uv)


@pytest.mark.parametrize(
    "field, value",
    [("radius_m", 0.0), ("depth_m", -1.0), ("sector_angle_deg", 180.0)],
)
def test_bad_geometry_raises(field, value):
    with pytest.raises(ValueError, match=field):
        ConvexProbe(**{field: value})
