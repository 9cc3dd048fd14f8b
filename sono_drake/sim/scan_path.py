"""The desired probe trajectory of a scan: skin waypoints -> smooth timed poses.

``make_scan_path(config, surface, X_WB)`` turns ``ScanPathConfig`` waypoints (x_B,
z_B offsets from the centre of the body's extent) into desired probe poses X_WP(t) on
the anterior skin: the polyline is densified, projected onto the phantom surface
along -y_B, re-parameterised by arc length on the skin, and timed with a smooth
velocity profile (cosine ramps of ``accel_time`` at both ends, ``speed`` between),
after ``start_dwell`` at the first point and followed by ``end_dwell`` at the last.
z_P is the inward skin normal (averaged over the probe footprint), tilted by
``tilt_deg`` about x_P; x_P is ``array_direction`` projected onto the tangent
plane.  Positions and orientations therefore change continuously; the
controller's reference ramp smooths whatever a later planner sends on top.

Pure numpy (the Drake source system is sim/systems/probe_pose_source.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sono_drake.errors import SetupError
from sono_drake.sim.phantom_surface import PhantomSurface, probe_rotation
from sono_drake.sim.scenario import ScanPathConfig

# Sample spacing of the path on the skin (m) and of the timed trajectory (s).
_PATH_STEP = 0.0005
_TIME_STEP = 0.01


@dataclass(frozen=True)
class ScanPath:
    """Timed desired probe poses in W (samples, linearly interpolated)."""

    # (N,) sample times (s), from 0.
    times: np.ndarray
    # (N, 3) desired probe-origin positions p_WP on the skin (m).
    positions_W: np.ndarray
    # (N, 3, 3) desired rotations R_WP (z_P into the body).
    rotations_W: np.ndarray
    # Piecewise-linear desired normal force: times (s) and values (N); empty = none.
    force_times: np.ndarray
    force_values: np.ndarray
    # Start standoff above the first skin point (m), along the normal.
    hover_height: float
    # Path length on the skin (m).
    length: float
    # When the probe starts and stops moving along the path (s).
    motion_start: float
    motion_end: float

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def pose_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(p_WP, R_WP) at time t (clamped to the path's time span)."""
        t = float(np.clip(t, self.times[0], self.times[-1]))
        i = int(np.clip(np.searchsorted(self.times, t) - 1, 0, len(self.times) - 2))
        a = (t - self.times[i]) / (self.times[i + 1] - self.times[i])
        p = (1 - a) * self.positions_W[i] + a * self.positions_W[i + 1]
        R = (1 - a) * self.rotations_W[i] + a * self.rotations_W[i + 1]
        u, _, vt = np.linalg.svd(R)
        return p, u @ vt

    def force_at(self, t: float, default: float) -> float:
        if len(self.force_times) == 0:
            return float(default)
        return float(np.interp(t, self.force_times, self.force_values))

    def constant_force_until(self, default: float) -> float:
        """The time up to which the desired force stays at ``default`` (inf if
        always)."""
        values, times = self.force_values, self.force_times
        if len(values) == 0:
            return np.inf
        changed = np.flatnonzero(np.abs(values - default) > 1e-9)
        if len(changed) == 0:
            return np.inf
        return float(times[max(changed[0] - 1, 0)]) if changed[0] > 0 else 0.0

    def start_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The probe's start pose: hover_height above the first skin point."""
        p, R = self.positions_W[0], self.rotations_W[0]
        return p - self.hover_height * R[:, 2], R


def _move_time(length: float, speed: float, accel_time: float) -> float:
    """Seconds ``_timing`` takes over ``length``: two ramps and the cruise."""
    if length <= 0:
        return 0.0
    ramp = float(accel_time)
    peak = min(float(speed), length / ramp)
    return 2 * ramp + (length - peak * ramp) / peak


def _timing(
    length: float, speed: float, accel_time: float
) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) and arc lengths (m) covering ``length`` with cosine speed ramps.

    The speed rises as V (1 - cos(pi t / T)) / 2 over T = accel_time (covering
    V T / 2), cruises at V = speed, and falls symmetrically; a path shorter than
    V T gets a lower peak speed and no cruise.
    """
    if length <= 0:
        return np.array([0.0]), np.array([0.0])
    ramp = float(accel_time)
    peak = min(float(speed), length / ramp)
    cruise = (length - peak * ramp) / peak
    total = 2 * ramp + cruise  # _move_time's

    def ramp_up(t: np.ndarray) -> np.ndarray:
        return 0.5 * peak * (t - ramp / np.pi * np.sin(np.pi * t / ramp))

    # _TIME_STEP steps, then total itself: arange's last step may round onto
    # total, and a repeated break aborts the Drake trajectory.
    t = np.arange(0.0, total, _TIME_STEP)
    t = np.append(t[t < total - 1e-9], total)
    s = np.where(
        t <= ramp,
        ramp_up(np.minimum(t, ramp)),
        np.where(
            t <= ramp + cruise,
            0.5 * peak * ramp + peak * (t - ramp),
            length - ramp_up(np.clip(total - t, 0.0, ramp)),
        ),
    )
    return t, np.clip(s, 0.0, length)


def make_scan_path(
    config: ScanPathConfig,
    surface: PhantomSurface,
    X_WB: np.ndarray,
    max_duration: float | None = None,
) -> ScanPath:
    """Desired probe poses for ``config`` on ``surface`` (module docstring).

    Args:
        config: the scenario's scan path.
        surface: the phantom skin in B.
        X_WB: 4x4 pose of B in W.
        max_duration: the longest the path (dwells included) may take, in s
            (None: no bound); checked before its samples are made.
    Raises:
        ValueError: a waypoint is not above the body.
        SetupError: the path takes longer than ``max_duration``.
    """
    X_WB = np.asarray(X_WB, dtype=np.float64)
    R_WB, p_WB = X_WB[:3, :3], X_WB[:3, 3]
    centre = 0.5 * (surface.lower_B + surface.upper_B)
    waypoints = np.asarray(config.waypoints, dtype=np.float64) + centre[[0, 2]]
    # Densify the (x_B, z_B) polyline.
    planar = [waypoints[0]]
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        count = max(1, int(np.ceil(np.linalg.norm(b - a) / _PATH_STEP)))
        planar.extend(a + (b - a) * (k / count) for k in range(1, count + 1))
    planar = np.array(planar)
    points_B, normals_B = [], []
    for x_B, z_B in planar:
        p, n = surface.anterior_point_B(x_B, z_B, config.normal_smoothing_radius)
        points_B.append(p)
        normals_B.append(n)
    points_B, normals_B = np.array(points_B), np.array(normals_B)
    arc = np.concatenate(
        [[0.0], np.cumsum(np.linalg.norm(np.diff(points_B, axis=0), axis=1))]
    )
    length = float(arc[-1])
    duration = (
        config.start_dwell
        + _move_time(length, config.speed, config.accel_time)
        + config.end_dwell
    )
    if max_duration is not None and duration > max_duration:
        raise SetupError(
            f"the scan path ({1e3 * length:.0f} mm at scan_path.speed "
            f"{config.speed:g} m/s) takes {duration:.0f} s, above the "
            f"{max_duration:.0f} s maximum (a run's logs grow with its length): "
            "raise the speed, shorten the path, or give the run a duration "
            "(simulation_duration, --duration)"
        )

    t_move, s_move = _timing(length, config.speed, config.accel_time)
    t0 = config.start_dwell
    times = [np.array([0.0]), t0 + t_move]
    arcs = [np.array([0.0]), s_move]
    end = t0 + t_move[-1]
    if config.end_dwell > 0:
        times.append(np.array([end + config.end_dwell]))
        arcs.append(np.array([length]))
    times = np.concatenate(times)
    arcs = np.concatenate(arcs)
    if times[1] <= times[0]:  # no start dwell: drop the duplicate first sample
        times, arcs = times[1:], arcs[1:]
    if len(times) == 1:
        times, arcs = np.array([0.0, 1e-3]), np.array([0.0, 0.0])

    array_B = np.asarray(config.array_direction, dtype=np.float64)
    tilt = np.radians(config.tilt_deg)
    c, s_ = np.cos(tilt), np.sin(tilt)
    R_tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s_], [0.0, s_, c]])  # about x_P
    positions, rotations = [], []
    for s in arcs:
        p_B = np.array([np.interp(s, arc, points_B[:, k]) for k in range(3)])
        n_B = np.array([np.interp(s, arc, normals_B[:, k]) for k in range(3)])
        R_BP = probe_rotation(n_B / np.linalg.norm(n_B), array_B) @ R_tilt
        positions.append(R_WB @ p_B + p_WB)
        rotations.append(R_WB @ R_BP)

    profile = np.asarray(config.force_profile, dtype=np.float64).reshape(-1, 2)
    return ScanPath(
        times=times,
        positions_W=np.array(positions),
        rotations_W=np.array(rotations),
        force_times=profile[:, 0].copy(),
        force_values=profile[:, 1].copy(),
        hover_height=float(config.hover_height),
        length=length,
        motion_start=float(t0),
        motion_end=float(end),
    )
