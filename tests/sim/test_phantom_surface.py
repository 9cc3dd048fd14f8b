"""Skin ray casts on the phantom mesh vs the analytic elliptic cylinder."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.errors import SetupError
from sono_drake.sim.phantom_mesh import PhantomMeshConfig, build_tet_mesh
from sono_drake.sim.phantom_surface import PhantomSurface, probe_rotation

from .conftest import ELLIPSE_A, ELLIPSE_B, ELLIPSE_SPACING

# The label grid alone puts the skin anywhere within half a voxel of the ellipse.
TOLERANCE = 0.5 * ELLIPSE_SPACING + 0.0006


@pytest.fixture(scope="module")
def surface(elliptic_volume):
    return PhantomSurface.from_mesh(
        build_tet_mesh(elliptic_volume, PhantomMeshConfig(voxel_size=0.010))
    )


def _ellipse_point_and_normal(x: float):
    y = ELLIPSE_B * np.sqrt(1.0 - (x / ELLIPSE_A) ** 2)
    n = np.array([x / ELLIPSE_A**2, y / ELLIPSE_B**2, 0.0])
    return np.array([x, y, 0.0]), n / np.linalg.norm(n)


@pytest.mark.parametrize("x", [0.0, 0.02, -0.035])
def test_anterior_point_and_normal_match_the_ellipse(surface, x):
    point, normal = surface.anterior_point_B(x, 0.0)
    expected_point, expected_normal = _ellipse_point_and_normal(x)
    assert np.linalg.norm(point - expected_point) < TOLERANCE
    angle = np.degrees(np.arccos(np.clip(normal @ expected_normal, -1, 1)))
    assert angle < 4.0


def test_ray_missing_the_body_reports_no_hit(surface):
    points, normals, hit = surface.raycast_B(
        np.array([[0.5, 0.5, 0.0]]), np.array([0.0, -1.0, 0.0])
    )
    assert not hit[0] and np.all(np.isnan(points[0])) and np.all(np.isnan(normals[0]))
    with pytest.raises(SetupError, match="no anterior skin"):
        surface.anterior_point_B(0.5, 0.0)


def test_world_query_is_the_body_query_moved_by_X_WB(surface):
    # Supine: x_B -> -x_W, y_B -> z_W, z_B -> y_W; then shifted.
    X_WB = np.eye(4)
    X_WB[:3, :3] = [[-1, 0, 0], [0, 0, 1], [0, 1, 0]]
    X_WB[:3, 3] = [0.5, 0.1, 0.2]
    point_W, normal_W = surface.surface_point_W(X_WB, 0.5 - 0.02, 0.1)
    expected_B, expected_n_B = _ellipse_point_and_normal(0.02)
    assert (
        np.linalg.norm(point_W - (X_WB[:3, :3] @ expected_B + X_WB[:3, 3])) < TOLERANCE
    )
    assert normal_W @ (X_WB[:3, :3] @ expected_n_B) > np.cos(np.radians(4.0))


def test_probe_rotation_points_z_into_the_body():
    normal = np.array([0.0, 0.6, 0.8])
    R = probe_rotation(normal, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(R[:, 2], -normal, atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    with pytest.raises(SetupError, match="parallel"):
        probe_rotation(normal, normal)
