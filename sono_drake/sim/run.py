"""Run one scenario: build, simulate, summarise, plot, write outputs atomically.

``run_scenario(scenario, out_dir, name)`` is the pipeline behind ``sono-drake run``:

1. build the scan diagram (station, scan path, controller, wrench sensor, loggers);
2. seed every random source from the scenario's random_seed (Drake's
   RandomGenerator), put the arm at its start configuration (probe hovering above
   the first skin point) and simulate ``simulation_duration`` seconds, timing the
   wall clock;
3. summarise the logged traces (force statistics per phase, tracking error,
   real-time factor, safety events) and plot them;
4. write scenario.yaml, traces.csv (the logged signals, one row per log period:
   ``TRACE_COLUMNS``), traces.png, replay.html (a Meshcat animation of the logged
   joint angles with the desired scan path drawn on the skin, sim/replay.py;
   unless ``scenario.write_replay`` is false or ``replay=False``) and, last,
   summary.json into ``out_dir``, each through a temporary file renamed into place
   (sono_drake.atomic), so a run that fails leaves no summary.json (the marker of a
   complete run).

Force figures in the summary are of the true contact force on the probe (face and
handle: the ideal wrench along z_P); ``force.sensor_slide_n`` is what the
controller's F/T sensor reported, noise and bias included,
``force.handle_contact_fraction`` the part of the contact time in which the handle
touched the phantom too, ``force.handle_touching_normal_mean_n`` the handle's mean
share of the pressing force while it touched (the face's is the rest) and
``force.handle_force_magnitude_max_n`` the largest force on the handle (a second, ideal
sensor on the handle alone: a flange F/T sensor cannot tell it from the face's).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

from sono_drake.atomic import (
    atomic_write,
    atomic_write_csv,
    atomic_write_json,
    atomic_write_text,
    prepare_output_dir,
    remove_earlier_outputs,
)
from sono_drake.control.hybrid_force_position import (
    STATUS_INDEX,
    Mode,
    SafetyEvent,
)
from sono_drake.sim.diagram import CONTACT_SIGNALS, ScanDiagram, build_scan_diagram
from sono_drake.sim.replay import write_replay_html
from sono_drake.sim.scenario import Scenario, dump_scenario
from sono_drake.sim.station import PROBE_FRAME

# Force band (N) around the target counted as "settled".
SETTLE_BAND = 0.5
# The desired scan path in replay.html: drawn this far (m) outside the skin, along
# the outward normal, so the phantom's surface does not hide it; its colour.
REPLAY_PATH_LIFT = 0.002
REPLAY_PATH_RGBA = (0.1, 0.8, 0.2, 1.0)


@dataclass
class Traces:
    """Logged signals of one run, sampled every scenario.log_period."""

    times: np.ndarray  # (N,) s
    status: np.ndarray  # (N, len(STATUS_FIELDS))
    torque: np.ndarray  # (N, 7) N m
    # (N, 6) [torque N m; force N] the environment exerts on the probe (face and
    # handle), about P, in W: the true (ideal) wrench, and what the F/T sensor
    # reports.
    wrench: np.ndarray
    wrench_measured: np.ndarray
    # (N, 6) the handle's share of ``wrench`` (a second ideal sensor on the
    # handle alone; the face's share is the difference).
    handle_wrench: np.ndarray
    state: np.ndarray  # (N, 14) q rad, v rad/s
    # (N,) contacts with the phantom of the wrist links / holder, of the probe's
    # face and of its handle.
    arm_contact: np.ndarray
    face_contact: np.ndarray
    handle_contact: np.ndarray
    simulated_s: float
    wall_s: float

    def column(self, name: str) -> np.ndarray:
        return self.status[:, STATUS_INDEX[name]]

    @property
    def real_time_factor(self) -> float:
        return self.simulated_s / max(self.wall_s, 1e-9)


# What run_scenario writes into its folder (summary.json last).
SCAN_OUTPUTS = (
    "summary.json",
    "replay.html",
    "traces.csv",
    "traces.png",
    "scenario.yaml",
)


def simulate(
    scan: ScanDiagram,
    scenario: Scenario,
    duration: float | None = None,
    progress: bool = False,
) -> Traces:
    """Simulate a built scan diagram from its start configuration.

    Args:
        scan: from build_scan_diagram.
        scenario: the scenario it was built from (simulator settings, duration).
        duration: simulated seconds (default: scenario.simulation_duration, or the
            scan path's own length when that is 0).
        progress: print the simulated time to stderr while running.
    """
    if duration is None:
        duration = scenario.simulation_duration or scan.path.duration
    if not (duration > 0 and np.isfinite(duration)):
        raise ValueError(f"duration must be > 0 s, got {duration}")
    simulator = Simulator(scan.diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    context = simulator.get_mutable_context()
    # Seed every random source (this also resets the state to its defaults, so
    # it comes before the initial conditions).
    scan.diagram.SetRandomContext(context, RandomGenerator(scenario.random_seed))
    scan.set_initial_conditions(context)
    simulator.Initialize()
    # Advance in 1 s chunks only to report progress; the result is the same.  On a
    # terminal the line is rewritten; otherwise a line per 5 simulated seconds.
    tty = progress and sys.stderr.isatty()
    start = time.perf_counter()
    t = 0.0
    while t < duration - 1e-12:
        t = min(duration, t + 1.0)
        simulator.AdvanceTo(t)
        if tty:
            print(f"\r  simulated {t:6.2f} / {duration:.2f} s", end="", file=sys.stderr)
        elif progress and (t % 5.0 < 1e-9 or t >= duration):
            print(f"  simulated {t:6.2f} / {duration:.2f} s", file=sys.stderr)
    wall = time.perf_counter() - start
    if tty:
        print(file=sys.stderr)
    logs = {name: logger.FindLog(context) for name, logger in scan.loggers.items()}
    times = logs["status"].sample_times().copy()
    signals = {
        name: logs[name].data().T.copy() for name in ("status", "torque", "state")
    }
    for name in CONTACT_SIGNALS:
        # Logged every plant step: take, at each log time, the sample that holds.
        logger = scan.loggers[name]
        final = logger.get_input_port().Eval(logger.GetMyContextFromRoot(context))
        signals[name] = samples_at(
            logs[name].sample_times(), logs[name].data().T, times, final
        )
    return Traces(
        times=times,
        status=signals["status"],
        torque=signals["torque"],
        wrench=signals["wrench"],
        wrench_measured=signals["wrench_measured"],
        handle_wrench=signals["handle_wrench"],
        state=signals["state"],
        arm_contact=signals["arm_contact"][:, 0].copy(),
        face_contact=signals["face_contact"][:, 0].copy(),
        handle_contact=signals["handle_contact"][:, 0].copy(),
        simulated_s=float(duration),
        wall_s=float(wall),
    )


def samples_at(
    sample_times: np.ndarray,
    samples: np.ndarray,
    times: np.ndarray,
    final: np.ndarray,
) -> np.ndarray:
    """A signal logged at every plant step, at other (log) times.

    A plant step at time s reads the state that holds since the previous step, and
    a log at the same time s is published before that step, so the value at time t
    is the first sample logged at or after t; past the last sample it is ``final``
    (the signal at the end of the simulation).

    Args:
        sample_times: (N,) s, increasing: when the signal was logged.
        samples: (N, K) the logged values.
        times: (M,) s, increasing: where the signal is wanted.
        final: (K,) the signal's value at the end of the simulation.
    Returns:
        (M, K) values at ``times``.
    """
    index = np.searchsorted(sample_times, times, side="left")  # (M,)
    values = np.empty((len(times), samples.shape[1]))  # (M, K)
    inside = index < len(sample_times)
    values[inside] = samples[index[inside]]
    values[~inside] = np.asarray(final, dtype=np.float64)
    return values


# ---- summary ----------------------------------------------------------------------
def _stats(values: np.ndarray) -> dict:
    if len(values) == 0:
        return {"samples": 0}
    return {
        "samples": int(len(values)),
        "mean": float(values.mean()),
        "std": float(values.std()),
        "min": float(values.min()),
        "max": float(values.max()),
    }


def settle_time(
    times: np.ndarray, force: np.ndarray, target: float, until: float
) -> float | None:
    """First time after which |force - target| <= SETTLE_BAND holds up to ``until``
    (None if it never does)."""
    window = times <= until + 1e-9
    t, f = times[window], force[window]
    if len(t) == 0 or abs(f[-1] - target) > SETTLE_BAND:
        return None
    outside = np.flatnonzero(np.abs(f - target) > SETTLE_BAND)
    return float(t[0] if len(outside) == 0 else t[min(outside[-1] + 1, len(t) - 1)])


def safety_events(traces: Traces) -> list[dict]:
    """Safety events in time order: the first time each SafetyEvent bit latched,
    plus every later FORCE_LIMIT / CONTACT_LOST (from their counters), so events
    shorter than the log period are never missed."""
    t = traces.times
    if len(t) == 0:
        return []
    latched = traces.column("safety_events").astype(np.int64)
    events = []
    for event in SafetyEvent:
        on = np.flatnonzero((latched & int(event)) != 0)
        if len(on):
            events.append({"time_s": float(t[on[0]]), "event": event.name})
    for name, event in (
        ("force_limit_count", SafetyEvent.FORCE_LIMIT),
        ("contact_loss_count", SafetyEvent.CONTACT_LOST),
    ):
        # Each rise of the counter is that many events at that sample (two in
        # one log period are two); the very first is the latched one above.
        rises = np.diff(traces.column(name).astype(np.int64), prepend=0)
        at = np.repeat(np.arange(len(t)), np.maximum(rises, 0))[1:]
        events += [{"time_s": float(t[i]), "event": event.name} for i in at]
    return sorted(events, key=lambda e: e["time_s"])


def true_normal_force(
    traces: Traces, scan: ScanDiagram, wrench: np.ndarray | None = None
) -> np.ndarray:
    """-(f . z_P) per sample from the true probe wrench (face and handle; or the
    given (N, 6) ``wrench``, e.g. ``traces.handle_wrench``), z_P by forward
    kinematics of the logged joint angles (N)."""
    plant = scan.controlled.controller_plant
    context = plant.CreateDefaultContext()
    frame_P = plant.GetFrameByName(PROBE_FRAME)
    world = plant.world_frame()
    wrenches = traces.wrench if wrench is None else wrench
    force = np.empty(len(traces.times))
    for i, (state, w) in enumerate(zip(traces.state, wrenches, strict=True)):
        if not w[3:].any():  # no contact: no kinematics needed
            force[i] = 0.0
            continue
        plant.SetPositions(context, state[:7])
        z_P = plant.CalcRelativeTransform(context, world, frame_P).rotation().col(2)
        force[i] = -float(np.dot(w[3:], z_P))
    return force


def handle_force_figures(traces: Traces, scan: ScanDiagram, during: np.ndarray) -> dict:
    """The handle's share of the probe's force over the samples ``during`` (a
    mask): ``handle_touching_normal_mean_n``, its mean pressing force (along z_P,
    as the total's) over those samples in which it touched (None: it never did),
    and ``handle_force_magnitude_max_n``, the largest magnitude of its force (None: no
    samples)."""
    touching = during & (traces.handle_contact > 0)
    normal = true_normal_force(traces, scan, traces.handle_wrench)[touching]
    magnitude = np.linalg.norm(traces.handle_wrench[during, 3:], axis=1)
    return {
        "handle_touching_normal_mean_n": (
            float(normal.mean()) if len(normal) else None
        ),
        "handle_force_magnitude_max_n": float(magnitude.max())
        if len(magnitude)
        else None,
    }


def handle_fraction(handle_contact: np.ndarray, during: np.ndarray) -> float | None:
    """The fraction of the samples ``during`` (a mask) in which the probe's handle
    touched the phantom; None when there are none."""
    if not during.any():
        return None
    return float(np.mean(handle_contact[during] > 0))


def summarize(traces: Traces, scan: ScanDiagram, scenario: Scenario) -> dict:
    """The run's summary.json content (see module docstring)."""
    t = traces.times
    mode = traces.column("mode").astype(int)
    force = true_normal_force(traces, scan)
    sensed = traces.column("normal_force_measured")
    tangential = traces.column("tangential_error")
    orientation = traces.column("orientation_error")
    path = scan.path
    target = scenario.controller.force_target
    in_contact = mode == Mode.CONTACT
    contact_times = t[in_contact]
    first_contact = float(contact_times[0]) if len(contact_times) else None
    # Settling is judged while the target is constant and the probe still.
    hold_end = min(path.motion_start, path.constant_force_until(target))
    settled = settle_time(t, force, target, until=hold_end)
    slide = (t >= path.motion_start) & (t <= path.motion_end) & (path.length > 0)
    hold = (t >= (settled if settled is not None else hold_end)) & (t < hold_end)
    events = safety_events(traces)
    latched = int(traces.column("safety_events")[-1]) if len(t) else 0
    mesh_meta = scan.station.phantom_mesh.meta
    slide_force = force[slide]
    summary = {
        "simulated_s": traces.simulated_s,
        "wall_s": traces.wall_s,
        "real_time_factor": traces.real_time_factor,
        "force": {
            "target_n": target,
            "first_contact_s": first_contact,
            "settle_time_s": settled,
            "settle_band_n": SETTLE_BAND,
            "hold_n": _stats(force[hold]),
            "slide_n": _stats(slide_force),
            "slide_within_2n_fraction": (
                float(np.mean(np.abs(slide_force - target) <= 2.0))
                if len(slide_force)
                else None
            ),
            "in_contact_n": _stats(force[in_contact]),
            "handle_contact_fraction": handle_fraction(
                traces.handle_contact, in_contact
            ),
            **handle_force_figures(traces, scan, in_contact),
            # The controller's F/T reading while sliding (noise, bias, filter).
            "sensor_slide_n": _stats(sensed[slide]),
            "max_n": float(force.max()) if len(force) else None,
            # Depth of P beyond the undeformed skin point while holding (m).
            "hold_indentation_m": _stats(traces.column("indentation")[hold]),
        },
        "tracking": {
            "slide_tangential_error_rms_m": (
                float(np.sqrt(np.mean(tangential[slide] ** 2))) if slide.any() else None
            ),
            "slide_tangential_error_max_m": (
                float(tangential[slide].max()) if slide.any() else None
            ),
            "slide_orientation_error_max_rad": (
                float(orientation[slide].max()) if slide.any() else None
            ),
        },
        "path": {
            "length_m": path.length,
            "motion_start_s": path.motion_start,
            "motion_end_s": path.motion_end,
            "speed_m_per_s": scenario.scan_path.speed,
        },
        "safety": {
            "arm_contact_s": next(
                (e["time_s"] for e in events if e["event"] == "ARM_CONTACT"), None
            ),
            "arm_contact_at_end": bool(traces.arm_contact[-1] > 0) if len(t) else None,
            "events": events[:200],
            "events_latched": [e.name for e in SafetyEvent if latched & int(e)],
            "force_limit_count": int(traces.column("force_limit_count")[-1]),
            "contact_loss_count": int(traces.column("contact_loss_count")[-1]),
            "final_mode": Mode(int(mode[-1])).name if len(mode) else None,
        },
        "torque": {
            "max_abs_nm": np.abs(traces.torque).max(axis=0).round(4).tolist(),
        },
        "phantom": {
            "num_tetrahedra": mesh_meta["num_tetrahedra"],
            "num_vertices": mesh_meta["num_vertices"],
            "voxel_size_m": scenario.phantom.mesh.voxel_size,
            "hydroelastic_modulus_pa": scenario.phantom.hydroelastic_modulus,
            "probe_face_resolution_hint_m": scenario.probe.resolution_hint,
            "cache_key": mesh_meta["cache_key"],
            "X_WB": scan.station.X_WB.GetAsMatrix4().round(9).tolist(),
        },
        "q_initial_rad": np.round(scan.q_initial, 6).tolist(),
    }
    return summary


# ---- traces.csv -------------------------------------------------------------------
# The columns of traces.csv, in order (units in the names; the force is the true
# contact force along z_P, as in the summary, beside what the F/T sensor read).
TRACE_COLUMNS: tuple[str, ...] = (
    "time_s",
    "mode",
    "normal_force_n",
    "normal_force_measured_n",
    "normal_force_reference_n",
    "tangential_error_mm",
    "orientation_error_deg",
    "indentation_mm",
    "safety_flags",
    "arm_contact",
    "face_contact",
    "handle_contact",
    "handle_normal_force_n",
    *(f"q{j}_rad" for j in range(1, 8)),
    *(f"torque{j}_nm" for j in range(1, 8)),
)


def write_traces_csv(
    traces: Traces, force: np.ndarray, handle_force: np.ndarray, path: Path
) -> Path:
    """traces.csv: one row per logged sample (``TRACE_COLUMNS``); mode by name;
    ``force`` is ``true_normal_force(traces, scan)``, ``handle_force`` the
    handle's share of it (``true_normal_force(traces, scan,
    traces.handle_wrench)``)."""
    status = traces.column
    numeric = np.column_stack(
        [
            traces.times,
            force,
            status("normal_force_measured"),
            status("normal_force_reference"),
            1e3 * status("tangential_error"),
            np.rad2deg(status("orientation_error")),
            1e3 * status("indentation"),
            status("safety_flags"),
            traces.arm_contact,
            traces.face_contact,
            traces.handle_contact,
            handle_force,
            traces.state[:, :7],
            traces.torque,
        ]
    )
    modes = [Mode(int(m)).name for m in status("mode")]
    rows = []
    for mode, row in zip(modes, numeric + 0.0, strict=True):  # + 0.0: no "-0"
        time, *rest = (f"{v:.9g}" for v in row)  # "mode" is the second column
        rows.append(dict(zip(TRACE_COLUMNS, [time, mode, *rest], strict=True)))
    return atomic_write_csv(path, rows)


# ---- plot -----------------------------------------------------------------------
def plot_traces(
    traces: Traces,
    scan: ScanDiagram,
    scenario: Scenario,
    path: Path,
    force,
    handle_force=None,
):
    """traces.png: normal force, tangential tracking error, joint torques vs time
    (``force``: ``true_normal_force(traces, scan)``; ``handle_force``, the
    handle's share of it, drawn when the handle touched)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = traces.times
    target = scenario.controller.force_target
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True, constrained_layout=True)
    ax = axes[0]
    ax.plot(t, force, lw=1, label="contact (true)")
    if handle_force is not None and np.any(traces.handle_contact > 0):
        ax.plot(t, handle_force, lw=0.8, color="0.35", label="handle's share")
    ax.plot(
        t, traces.column("normal_force_measured"), lw=0.6, alpha=0.6, label="sensor"
    )
    ax.plot(
        t, traces.column("normal_force_reference"), lw=1, ls="--", label="reference"
    )
    ax.axhspan(
        target - 2, target + 2, color="tab:green", alpha=0.08, label="target ±2 N"
    )
    ax.axhline(scenario.controller.safety.force_limit, color="tab:red", lw=0.8, ls=":")
    for event in safety_events(traces):
        if event["event"] in ("FORCE_LIMIT", "CONTACT_LOST", "APPROACH_FAILED"):
            ax.axvline(event["time_s"], color="tab:red", lw=0.8)
    ax.set_ylabel("normal force (N)")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[1]
    ax.plot(t, 1e3 * traces.column("tangential_error"), lw=1)
    ax.set_ylabel("tangential error (mm)")
    ax = axes[2]
    for j in range(traces.torque.shape[1]):
        ax.plot(t, traces.torque[:, j], lw=0.8, label=f"joint {j + 1}")
    ax.set_ylabel("joint torque (N m)")
    ax.set_xlabel("time (s)")
    ax.legend(loc="upper right", fontsize=7, ncol=4)
    for ax in axes:
        ax.axvspan(
            scan.path.motion_start, scan.path.motion_end, color="0.5", alpha=0.07
        )
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"{traces.simulated_s:.1f} s simulated at {traces.real_time_factor:.2f}x real "
        "time (shaded: probe moving)",
        fontsize=10,
    )
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


# ---- replay -----------------------------------------------------------------------
def write_scan_replay(
    traces: Traces,
    scan: ScanDiagram,
    scenario: Scenario,
    path: Path,
    cache_dir: str | Path | None = None,
) -> Path:
    """replay.html: the logged arm motion, with the desired probe path on the skin
    (``/plan/scan_path``, shown from the start)."""
    desired = scan.path
    # The moving part of the path (the dwells repeat its ends), at most ~200
    # points of the 10 ms samples.
    moving = np.flatnonzero(
        (desired.times >= desired.motion_start) & (desired.times <= desired.motion_end)
    )
    if len(moving):
        moving = np.union1d(moving[:: max(1, len(moving) // 200)], moving[-1:])
    outward_W = -desired.rotations_W[moving, :, 2]  # (k, 3); z_P points inward
    points_W = desired.positions_W[moving] + REPLAY_PATH_LIFT * outward_W
    polylines = []
    if len(points_W) >= 2 and desired.length > 0:
        polylines.append(
            {
                "name": "scan_path",
                "points": points_W,
                "rgba": REPLAY_PATH_RGBA,
                "time_s": 0.0,
                "width": 3.0,
            }
        )
    return write_replay_html(
        scenario,
        traces.times,
        traces.state[:, :7],
        path,
        polylines_W=polylines,
        volume=scan.station.volume,
        cache_dir=cache_dir,
    )


# ---- pipeline -------------------------------------------------------------------
def run_scenario(
    scenario: Scenario,
    out_dir: str | Path,
    name: str = "scenario",
    duration: float | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = False,
    replay: bool | None = None,
) -> dict:
    """Build, simulate and write summary.json, traces.csv, traces.png,
    scenario.yaml and replay.html.

    Args:
        replay: write replay.html (default: ``scenario.write_replay``).
    Returns:
        The summary dict (also in ``out_dir/summary.json``).
    """
    out_dir = prepare_output_dir(out_dir)
    if replay is None:
        replay = scenario.write_replay
    if duration:  # recorded with the run: its scenario.yaml runs as long again
        scenario = replace(scenario, simulation_duration=float(duration))

    def say(message: str) -> None:
        if progress:
            print(message, file=sys.stderr)

    say("building the station (the phantom mesh is cached after the first run)...")
    # Building checks the settings (waypoints, reach) and writes only into the
    # cache: a refusal leaves the earlier run whole.
    scan = build_scan_diagram(scenario, cache_dir=cache_dir)
    # An earlier run's files must neither pass for this run's (a failed run leaves
    # none of them) nor sit beside them; a navigation run's log.mcap among them,
    # which `inspect` would take for this run's.
    remove_earlier_outputs(out_dir, SCAN_OUTPUTS + ("log.mcap",))
    say(
        f"phantom: {scan.station.phantom_mesh.meta['num_tetrahedra']} tets; "
        f"simulating..."
    )
    traces = simulate(scan, scenario, duration=duration, progress=progress)
    summary = summarize(traces, scan, scenario)
    summary = {"scenario_name": name, **summary}
    atomic_write_text(out_dir / "scenario.yaml", dump_scenario(scenario, name))
    # Once, for the CSV and the plot.
    force = true_normal_force(traces, scan)
    handle_force = true_normal_force(traces, scan, traces.handle_wrench)
    write_traces_csv(traces, force, handle_force, out_dir / "traces.csv")
    plot_traces(traces, scan, scenario, out_dir / "traces.png", force, handle_force)
    if replay:
        say("writing replay.html...")
        write_scan_replay(traces, scan, scenario, out_dir / "replay.html", cache_dir)
    atomic_write_json(out_dir / "summary.json", summary, indent=2)
    return summary
