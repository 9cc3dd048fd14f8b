"""Timed desired probe poses along the skin."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.sim.phantom_mesh import PhantomMeshConfig, build_tet_mesh
from sono_drake.sim.phantom_surface import PhantomSurface
from sono_drake.sim.scan_path import make_scan_path
from sono_drake.sim.scenario import ScanPathConfig

from .conftest import ELLIPSE_B


@pytest.fixture(scope="module")
def surface(elliptic_volume):
    return PhantomSurface.from_mesh(
        build_tet_mesh(elliptic_volume, PhantomMeshConfig(voxel_size=0.010))
    )


def test_straight_scan_has_the_commanded_length_and_timing(surface):
    config = ScanPathConfig(
        waypoints=[[0.0, -0.02], [0.0, 0.02]], speed=0.01, accel_time=0.5
    )
    path = make_scan_path(config, surface, np.eye(4))
    # Along z on the cylinder's top line the skin is straight: 4 cm.
    assert path.length == pytest.approx(0.04, abs=1e-4)
    # Cosine ramps of T each lose T/2 at full speed: duration L / V + T.
    assert path.motion_end - path.motion_start == pytest.approx(4.0 + 0.5, abs=0.011)
    assert path.duration == pytest.approx(path.motion_end + config.end_dwell)
    steps = np.linalg.norm(np.diff(path.positions_W, axis=0), axis=1)
    speeds = steps / np.diff(path.times)
    assert speeds.max() <= 0.01 * 1.001
    np.testing.assert_allclose(path.positions_W[:, 1], ELLIPSE_B, atol=0.0021)


def test_a_short_path_s_times_never_repeat():
    """A path shorter than speed x accel_time takes 2 accel_time; where that
    is a whole number of 10 ms steps plus rounding, arange's last step fell on
    the end time, which came twice, and Drake's trajectory aborted."""
    from sono_drake.sim.scan_path import _timing

    for accel_time in (0.5, 0.56, 1.11, 1.12, 2.22, 2.24):  # 5 mm < 10 mm/s x T
        t, s = _timing(0.005, 0.01, accel_time)
        assert t[-1] == pytest.approx(2 * accel_time)
        assert np.diff(t).min() > 1e-9, accel_time
        assert np.diff(t).max() <= 0.01 + 1e-12
        assert s[-1] == pytest.approx(0.005) and (np.diff(s) >= 0).all()


def test_probe_starts_hovering_above_the_first_skin_point(surface):
    config = ScanPathConfig(waypoints=[[0.0, 0.0]], hover_height=0.01)
    path = make_scan_path(config, surface, np.eye(4))
    p, R = path.start_pose()
    np.testing.assert_allclose(R[:, 2], [0.0, -1.0, 0.0], atol=0.02)
    assert p[1] == pytest.approx(path.positions_W[0][1] + 0.01, abs=2e-4)


def test_force_profile_is_interpolated_and_its_departure_found(surface):
    config = ScanPathConfig(
        waypoints=[[0.0, 0.0]], force_profile=[[0.0, 6.0], [2.0, 6.0], [4.0, 30.0]]
    )
    path = make_scan_path(config, surface, np.eye(4))
    assert path.force_at(1.0, default=3.0) == pytest.approx(6.0)
    assert path.force_at(3.0, default=3.0) == pytest.approx(18.0)
    assert path.constant_force_until(6.0) == pytest.approx(2.0)
    plain = make_scan_path(ScanPathConfig(waypoints=[[0.0, 0.0]]), surface, np.eye(4))
    assert plain.force_at(1.0, default=3.0) == 3.0
    assert plain.constant_force_until(6.0) == np.inf
