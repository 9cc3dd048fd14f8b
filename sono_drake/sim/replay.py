"""replay.html: a self-contained Meshcat animation of a run, viewable offline.

``write_replay_html(scenario, times, q, out_path)`` rebuilds the station of
``scenario`` (build_station: iiwa7, probe, phantom .obj visual, table), shows it
through a MeshcatVisualizer (sim/diagram.py, build_replay_diagram) on an offline
Meshcat (listening on localhost only, closed when done), records the logged joint
angles as a Meshcat animation, draws optional polylines (planned or scanned paths)
under ``/plan/<name>``, points the camera at the probe and the phantom from the
side and above, and writes Meshcat's StaticHtml (the viewer's JavaScript and every
mesh inlined, no network access needed) to ``out_path`` atomically.
docs/replay.md says what it shows and how to open it.

Frames: the animation has ``frame_rate`` frames per simulated second, the joint
angles linearly interpolated at the frame times, but never more than MAX_FRAMES
(a longer run gets a lower frame rate so the file stays a few MB); see
``replay_frame_times``.  A polyline with ``time_s`` after the first frame is
hidden until that time in the animation, one with ``until_s`` before the last
frame from that time on (Meshcat animates the ``visible`` property; a navigation
run shows each followed plan until the next); outside the animation every
polyline is shown.
"""

from __future__ import annotations

import gc
import logging
import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, MeshcatParams, Rgba

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.atomic import atomic_write_text
from sono_drake.sim.diagram import build_replay_diagram
from sono_drake.sim.scenario import Scenario
from sono_drake.sim.station import Station, build_station

# Most animation frames one replay holds: each frame stores a pose per link, about
# 1.3 kB of HTML for the iiwa7 + probe, so 2,000 frames add about 2.6 MB to the
# 2.2 MB of Meshcat's viewer.
MAX_FRAMES = 2000
# Meshcat scene-tree folder of the polylines.
PLAN_PATH = "/plan"
# Polyline defaults for keys a polyline dict leaves out.
DEFAULT_LINE_RGBA = (0.1, 0.8, 0.2, 1.0)
DEFAULT_LINE_WIDTH = 3.0
# Camera: direction from the target to the camera in W (from the patient's
# feet side of the arm, -y_W, and above), and Meshcat's default vertical field
# of view (deg) used to fit the scene in the picture.
CAMERA_DIRECTION_W = np.array([0.35, -1.0, 0.7])
CAMERA_FOV_DEG = 75.0
# Margin around the framed points (fraction of their bounding radius).
CAMERA_MARGIN = 0.15


def replay_frame_times(
    times: np.ndarray, frame_rate: float, max_frames: int = MAX_FRAMES
) -> tuple[np.ndarray, float]:
    """Frame times covering ``times`` at ``frame_rate``, at most ``max_frames``.

    Args:
        times: (N,) non-decreasing sample times (s).
        frame_rate: frames per simulated second wanted.
        max_frames: bound on the frame count; a longer run gets a lower rate.
    Returns:
        (F,) frame times t0 + k / rate (s), F <= max_frames, the last one within
        one frame period of times[-1]; and the rate used (frames per second).
    """
    if not (math.isfinite(frame_rate) and frame_rate > 0):
        raise ValueError(f"frame_rate must be > 0 frames/s, got {frame_rate!r}")
    if max_frames < 2:
        raise ValueError(f"max_frames must be >= 2, got {max_frames}")
    start, end = float(times[0]), float(times[-1])
    duration = end - start
    rate = float(frame_rate)
    # The small slack keeps a frame that lands on times[-1] up to rounding.
    count = int(math.floor(duration * rate + 1e-9)) + 1
    if count > max_frames:
        rate = (max_frames - 1) / duration
        count = max_frames
    frames = start + np.arange(count) / rate
    return np.minimum(frames, end), rate


def interpolate_joint_angles(
    times: np.ndarray, q: np.ndarray, frame_times: np.ndarray
) -> np.ndarray:
    """Joint angles at ``frame_times`` (F,), linear between the (N,) samples of
    ``q`` (N, J), held at the ends.  Returns (F, J) (rad)."""
    return np.stack(
        [np.interp(frame_times, times, q[:, j]) for j in range(q.shape[1])], axis=1
    )


def write_replay_html(
    scenario: Scenario,
    times: np.ndarray,
    q: np.ndarray,
    out_path: str | Path,
    polylines_W: list[dict] | None = None,
    frame_rate: float = 20.0,
    volume: LabelVolume | None = None,
    cache_dir: str | Path | None = None,
) -> Path:
    """Write a self-contained Meshcat HTML replay of a run (module docstring).

    Args:
        scenario: the scenario the run used (its station is rebuilt).
        times: (N,) sample times (s), non-decreasing.
        q: (N, 7) iiwa joint angles (rad) at ``times``.
        out_path: the HTML file to write (atomically; parents are created).
        polylines_W: lines to draw, each a dict with ``points`` ((k, 3) in W, m),
            ``name`` (unique, no "/"; drawn at /plan/<name>) and optionally
            ``rgba`` ((4,), default green), ``time_s`` (s; when the line appears
            in the animation, default: from the start), ``until_s`` (s, after
            ``time_s``; when it disappears, default: never) and ``width``
            (pixels; browsers may draw 1 px whatever the value).
        frame_rate: animation frames per simulated second (at most MAX_FRAMES
            frames in all).
        volume: the patient's LabelVolume if already loaded (else from
            ``scenario.patient``).
        cache_dir: phantom mesh cache root (build_station's).
    Returns:
        ``out_path``.
    Raises:
        ValueError: mismatched or non-finite inputs, a bad polyline.
    """
    times = np.asarray(times, dtype=float)
    q = np.asarray(q, dtype=float)
    _check_trajectory(times, q)
    lines = [_checked_polyline(i, line) for i, line in enumerate(polylines_W or [])]
    names = [line["name"] for line in lines]
    if len(set(names)) != len(names):
        raise ValueError(f"polyline names must be unique, got {names}")
    frame_times, rate = replay_frame_times(times, frame_rate)
    station = build_station(scenario, cache_dir=cache_dir, volume=volume)
    q_frames = interpolate_joint_angles(times, q, frame_times)  # (F, 7)
    html = _record_static_html(station, frame_times, q_frames, rate, lines)
    # The visualizer's diagram and the station's diagram reference each other
    # (pydrake keeps a subsystem's owner alive), so only the cycle collector frees
    # them, and with them the Meshcat server: collect now, not at some later time.
    del station
    gc.collect()
    return atomic_write_text(out_path, html)


def visibility_keys(
    time_s: float, until_s: float, start: float, last: float
) -> list[tuple[float, bool]]:
    """(recording time, visible) keys of a polyline shown from ``time_s`` until
    ``until_s`` in an animation whose frames run from ``start`` to ``last``: none
    for a line shown throughout; a line due after the last frame appears on it."""
    if until_s <= start:
        return [(start, False)]
    keys = []
    if time_s > start:
        keys += [(start, False), (min(time_s, last), True)]
    if until_s < last:
        keys = keys or [(start, True)]
        keys.append((until_s, False))
    return keys


# ---- recording ------------------------------------------------------------------
def _record_static_html(
    station: Station,
    frame_times: np.ndarray,
    q_frames: np.ndarray,
    rate: float,
    lines: list[dict],
) -> str:
    """Animate ``q_frames`` (F, 7) at ``frame_times`` on a fresh Meshcat and return
    its StaticHtml; the Meshcat (and its server) is gone when this returns."""
    with _quiet_drake_log():
        meshcat = Meshcat(MeshcatParams(host="localhost"))
    try:
        diagram, visualizer = build_replay_diagram(station, meshcat, 1.0 / rate)
        context = diagram.CreateDefaultContext()
        visualizer_context = visualizer.GetMyContextFromRoot(context)
        plant = station.plant
        plant_context = plant.GetMyMutableContextFromRoot(context)
        arm_bodies = [plant.get_body(i) for i in plant.GetBodyIndices(station.iiwa)]
        probe_W = np.empty((len(frame_times), 3))
        arm_W = np.empty((len(frame_times), len(arm_bodies), 3))

        def show(k: int, time_s: float) -> None:
            plant.SetPositions(plant_context, station.iiwa, q_frames[k])
            context.SetTime(time_s)
            visualizer.ForcedPublish(visualizer_context)
            probe_W[k] = plant.CalcPointsPositions(
                plant_context,
                station.probe_frame,
                np.zeros(3),
                plant.world_frame(),
            )[:, 0]
            for b, body in enumerate(arm_bodies):
                arm_W[k, b] = plant.EvalBodyPoseInWorld(
                    plant_context, body
                ).translation()

        # The first publish (not recorded) sends the meshes and the start pose:
        # the scene a viewer shows before or without the animation.
        show(0, frame_times[0])
        for line in lines:
            meshcat.SetLine(
                f"{PLAN_PATH}/{line['name']}",
                line["points"].T.copy(order="F"),
                line["width"],
                Rgba(*line["rgba"]),
            )
        start = float(frame_times[0])
        meshcat.StartRecording(
            frames_per_second=rate, set_visualizations_while_recording=False
        )
        meshcat.get_mutable_recording().set_start_time(start)
        for k in range(len(frame_times)):
            # Frame k is floor((t - start) * rate): stamp it mid-frame so rounding
            # never puts two frames in one slot.  The pose is that of frame_times[k].
            show(k, start + (k + 0.5) / rate)
        # A line due after the last frame appears on it (a key beyond it would
        # lengthen the animation past the run).
        last = start + (len(frame_times) - 0.5) / rate
        for line in lines:
            path = f"{PLAN_PATH}/{line['name']}"
            for time, visible in visibility_keys(
                line["time_s"], line["until_s"], start, last
            ):
                meshcat.SetProperty(path, "visible", visible, time_in_recording=time)
        meshcat.StopRecording()
        meshcat.PublishRecording()
        _set_camera(meshcat, station, probe_W, arm_W.reshape(-1, 3))
        return meshcat.StaticHtml()
    finally:
        meshcat.DeleteRecording()
        meshcat.Delete()


def _set_camera(
    meshcat: Meshcat, station: Station, probe_W: np.ndarray, arm_W: np.ndarray
) -> None:
    """Look at the middle of the phantom and the probe's path (probe_W, (F, 3))
    from the side and above, far enough back to frame the phantom and the arm's
    link origins (arm_W, (M, 3)) in every frame."""
    vertices_B = station.phantom_mesh.mesh.vertices
    lower, upper = vertices_B.min(axis=0), vertices_B.max(axis=0)
    corners_B = np.array(
        [[(lower, upper)[(i >> a) & 1][a] for a in range(3)] for i in range(8)]
    )
    corners_W = station.X_WB.multiply(corners_B.T).T  # (8, 3)
    target = 0.5 * (corners_W.mean(axis=0) + probe_W.mean(axis=0))
    framed = np.vstack([corners_W, probe_W, arm_W])
    radius = (1.0 + CAMERA_MARGIN) * np.linalg.norm(framed - target, axis=1).max()
    distance = radius / math.sin(math.radians(CAMERA_FOV_DEG) / 2)
    direction = CAMERA_DIRECTION_W / np.linalg.norm(CAMERA_DIRECTION_W)
    meshcat.SetCameraPose(target + distance * direction, target)


@contextmanager
def _quiet_drake_log() -> Iterator[None]:
    """Mute Meshcat's "listening for connections" line: nobody connects to this
    server, its content leaves through StaticHtml."""
    logger = logging.getLogger("drake")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)


# ---- input checks -----------------------------------------------------------------
def _check_trajectory(times: np.ndarray, q: np.ndarray) -> None:
    if times.ndim != 1 or len(times) == 0:
        raise ValueError(f"times must be a non-empty (N,) array, got {times.shape}")
    if q.shape != (len(times), 7):
        raise ValueError(f"q must be (N, 7) = ({len(times)}, 7), got {q.shape}")
    if not (np.isfinite(times).all() and np.isfinite(q).all()):
        raise ValueError("times and q must be finite")
    if np.any(np.diff(times) < 0):
        raise ValueError("times must be non-decreasing")


def _checked_polyline(index: int, line: dict) -> dict:
    """The polyline with its defaults filled in, or ValueError naming it."""
    where = f"polylines_W[{index}]"
    unknown = set(line) - {"points", "rgba", "time_s", "until_s", "name", "width"}
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}")
    name = line.get("name")
    if not isinstance(name, str) or not name or "/" in name:
        raise ValueError(f"{where}: name must be a non-empty string without '/'")
    points = np.asarray(line.get("points"), dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
        raise ValueError(f"{where} ({name}): points must be (k >= 2, 3)")
    rgba = np.asarray(line.get("rgba", DEFAULT_LINE_RGBA), dtype=float)
    if rgba.shape != (4,) or np.any((rgba < 0) | (rgba > 1)):
        raise ValueError(f"{where} ({name}): rgba must be 4 values in [0, 1]")
    time_s = float(line.get("time_s", -math.inf))
    until_s = float(line.get("until_s", math.inf))
    width = float(line.get("width", DEFAULT_LINE_WIDTH))
    if not (np.isfinite(points).all() and width > 0 and not math.isnan(time_s)):
        raise ValueError(f"{where} ({name}): non-finite points, or width <= 0")
    if not until_s > time_s:
        raise ValueError(f"{where} ({name}): until_s must come after time_s")
    return {
        "name": name,
        "points": points,
        "rgba": tuple(rgba),
        "time_s": time_s,
        "until_s": until_s,
        "width": width,
    }
