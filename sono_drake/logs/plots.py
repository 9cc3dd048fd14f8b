"""Traces of a run, drawn from its MCAP log alone.

Four stacked panels against simulation time: the pressing force with its desired
value and accepted band, grey where the probe's handle touched the phantom too,
the handle's part of that force and, where it differs, what the controller's F/T
sensor read (/probe/wrench); the tangential tracking
error (/probe/wrench); the planner's compute time per tick (/planner/timing, at
the tick's plan time); and the navigation mode (/planner/status, a step plot).  A
panel whose topic has no messages says "no data".
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sono_drake.atomic import atomic_write
from sono_drake.logs.mcap_read import LogReadError, read_json_topics
from sono_drake.logs.schemas import PLANNER_MODES

TRACE_TOPICS = ("/probe/wrench", "/planner/timing", "/planner/status")
# The F/T sensor's reading is drawn beside the true force when the two differ by
# more than this in the median over the log (a noisy or biased sensor; an ideal
# one differs only by its sampling: about 0.001 N in the median, 0.2 N at the
# impact of the approach).
SENSED_DRAWN_ABOVE_N = 0.02


def force_text(value: float, unit: str = " N", small: str = "under 0.01 N") -> str:
    """A force to 0.01 N for a printout; ``small`` for one that would print as
    0.00 (or -0.00)."""
    return f"{value:.2f}{unit}" if abs(value) >= 0.005 else small


@dataclass(frozen=True)
class Traces:
    """The series the trace plot draws; every time is simulation time, s."""

    # /probe/wrench: message times and fields (NaN where the log has null).
    wrench_t_s: np.ndarray
    normal_force_n: np.ndarray
    # What the controller's F/T sensor reported (NaN in a log from before the
    # field).
    normal_force_sensed_n: np.ndarray
    force_desired_n: np.ndarray
    force_band_low_n: np.ndarray
    force_band_high_n: np.ndarray
    tracking_error_mm: np.ndarray
    # 1 where the probe's handle touched the phantom, 0 where not, NaN in a log
    # from before the field.
    handle_contact: np.ndarray
    # The handle's share of normal_force_n (NaN in a log from before the field).
    handle_normal_force_n: np.ndarray
    # /planner/timing: each tick's plan time and wall-clock compute time.
    plan_time_s: np.ndarray
    compute_ms: np.ndarray
    # /planner/status: message times and the mode names.
    status_t_s: np.ndarray
    mode: tuple[str, ...]
    # /planner/status: actions executed so far (NaN where a message lacks it).
    actions: np.ndarray


def _column(payloads: list[dict], key: str) -> np.ndarray:
    return np.array(
        [np.nan if p.get(key) is None else p[key] for p in payloads], dtype=float
    )


def read_traces(path: str | Path) -> Traces:
    """The plotted series of a log (one pass over the file).

    Raises:
        LogReadError: no MCAP file, or trace topics that do not hold this
            project's layout (a log from another tool using the same names).
    """
    messages = read_json_topics(path, TRACE_TOPICS)
    try:
        return _traces(messages)
    except (TypeError, ValueError) as error:
        raise LogReadError(
            f"{path}: its {', '.join(TRACE_TOPICS)} messages are not sono_drake's "
            f"trace layout ({error})"
        ) from None


def _traces(messages: dict) -> Traces:
    wrench = [payload for _, payload in messages["/probe/wrench"]]
    timing = [payload for _, payload in messages["/planner/timing"]]
    status = messages["/planner/status"]
    band = np.array(
        [p.get("force_band_n") or [None, None] for p in wrench], dtype=float
    ).reshape(-1, 2)  # (n, 2); None -> NaN
    return Traces(
        wrench_t_s=np.array([t for t, _ in messages["/probe/wrench"]], float),
        normal_force_n=_column(wrench, "normal_force_n"),
        normal_force_sensed_n=_column(wrench, "normal_force_sensed_n"),
        force_desired_n=_column(wrench, "force_desired_n"),
        force_band_low_n=band[:, 0],
        force_band_high_n=band[:, 1],
        tracking_error_mm=_column(wrench, "tracking_error_mm"),
        handle_contact=_column(wrench, "handle_contact"),
        handle_normal_force_n=_column(wrench, "handle_normal_force_n"),
        plan_time_s=_column(timing, "plan_time_s"),
        compute_ms=_column(timing, "compute_ms"),
        status_t_s=np.array([t for t, _ in status], float),
        mode=tuple(str(payload.get("mode", "unknown")) for _, payload in status),
        actions=_column([payload for _, payload in status], "actions"),
    )


# The planner modes in which the probe scans (planning or executing a plan).
SCANNING_MODES = ("planning", "executing")


def _finite_mean(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return float(values.mean()) if len(values) else None


def log_figures(traces: Traces) -> dict:
    """A trial's figures from its log alone (``sono-drake inspect``): the last
    planner status (``mode``, ``actions``; ``time_s``, when that mode began: the
    planner repeats its last status until the run stops); over the /probe/wrench
    samples while the probe scans (``SCANNING_MODES``, the mode of the last status
    at or before each sample): ``scanning_samples``, the true pressing force's
    ``force_mean_n`` / ``force_max_n`` and ``in_band_fraction``, the F/T sensor's
    ``sensor_offset_median_n`` (its reading minus the true force; None in a log
    from before the field), ``handle_contact_fraction`` and
    ``handle_normal_mean_n`` (the handle's part of the force while it touched;
    None: never, or a log from before the fields); and the planner's
    ``ticks_planned`` with their ``compute_ms_median`` / ``compute_ms_max``.
    Figures without samples (or without finite values) are None."""
    t = traces.wrench_t_s
    index = np.searchsorted(traces.status_t_s, t, side="right") - 1
    modes = np.array(traces.mode, dtype=object)
    scanning = np.array(
        [i >= 0 and modes[i] in SCANNING_MODES for i in index], dtype=bool
    )
    force = traces.normal_force_n[scanning]
    low = traces.force_band_low_n[scanning]
    high = traces.force_band_high_n[scanning]
    finite = force[np.isfinite(force)]
    banded = np.isfinite(force) & np.isfinite(low) & np.isfinite(high)
    offset = (traces.normal_force_sensed_n - traces.normal_force_n)[scanning]
    offset = offset[np.isfinite(offset)]
    handle = traces.handle_contact[scanning]
    known = np.isfinite(handle)
    touching = known & (handle == 1.0)
    compute = traces.compute_ms[np.isfinite(traces.compute_ms)]
    last = len(traces.mode) - 1
    began = last
    while began > 0 and traces.mode[began - 1] == traces.mode[last]:
        began -= 1
    return {
        "mode": traces.mode[last] if last >= 0 else None,
        "actions": (
            int(traces.actions[last])
            if last >= 0 and np.isfinite(traces.actions[last])
            else None
        ),
        "time_s": float(traces.status_t_s[began]) if last >= 0 else None,
        "scanning_samples": int(scanning.sum()),
        "force_mean_n": float(finite.mean()) if len(finite) else None,
        "force_max_n": float(finite.max()) if len(finite) else None,
        "in_band_fraction": (
            float(((force >= low) & (force <= high))[banded].mean())
            if banded.any()
            else None
        ),
        "sensor_offset_median_n": float(np.median(offset)) if len(offset) else None,
        "handle_contact_fraction": (
            float(np.mean(handle[known] == 1.0)) if known.any() else None
        ),
        "handle_normal_mean_n": _finite_mean(
            traces.handle_normal_force_n[scanning][touching]
        ),
        "ticks_planned": int(len(compute)),
        "compute_ms_median": float(np.median(compute)) if len(compute) else None,
        "compute_ms_max": float(compute.max()) if len(compute) else None,
    }


def no_data(ax, text: str = "no data") -> None:
    """``text`` in grey at the centre of an empty panel."""
    ax.text(
        0.5,
        0.5,
        text,
        transform=ax.transAxes,
        ha="center",
        va="center",
        color="0.5",
    )


def plot_traces(path_or_traces: str | Path | Traces, out_png: str | Path) -> Path:
    """Draw the four trace panels of a log (or of read_traces' result) as a PNG.

    The PNG is written atomically; returns its path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    traces = (
        path_or_traces
        if isinstance(path_or_traces, Traces)
        else read_traces(path_or_traces)
    )
    fig = Figure(figsize=(9.0, 9.0), layout="constrained")
    FigureCanvasAgg(fig)
    force_ax, error_ax, compute_ax, mode_ax = fig.subplots(4, 1, sharex=True)

    t = traces.wrench_t_s
    force_ax.set_ylabel("normal force (N)")
    if len(t):
        force_ax.fill_between(
            t,
            traces.force_band_low_n,
            traces.force_band_high_n,
            step="post",
            color="tab:green",
            alpha=0.2,
            label="accepted band",
        )
        force_ax.step(
            t, traces.force_desired_n, where="post", color="tab:green", label="desired"
        )
        force_ax.plot(t, traces.normal_force_n, color="tab:blue", label="true")
        sensed = traces.normal_force_sensed_n
        gap = np.abs(sensed - traces.normal_force_n)
        if np.isfinite(gap).any() and np.nanmedian(gap) > SENSED_DRAWN_ABOVE_N:
            force_ax.plot(
                t, sensed, color="tab:purple", lw=0.6, alpha=0.7, label="F/T sensor"
            )
        touching = traces.handle_contact == 1.0
        if touching.any():
            # A sample holds until the next (step "post"): fill from a touching
            # sample to the one after it.
            shade = touching.copy()
            shade[1:] |= touching[:-1]
            force_ax.fill_between(
                t,
                0.0,
                1.0,
                where=shade,
                step="post",
                transform=force_ax.get_xaxis_transform(),
                color="0.5",
                alpha=0.25,
                label="handle touching",
            )
            if np.isfinite(traces.handle_normal_force_n).any():
                force_ax.plot(
                    t,
                    traces.handle_normal_force_n,
                    color="0.3",
                    lw=0.8,
                    label="handle's share",
                )
        force_ax.legend(loc="upper right", fontsize="small")
    else:
        no_data(force_ax)

    error_ax.set_ylabel("tracking error (mm)")
    if len(t):
        error_ax.plot(t, traces.tracking_error_mm, color="tab:orange")
    else:
        no_data(error_ax)

    compute_ax.set_ylabel("planner compute (ms)")
    timed = np.isfinite(traces.plan_time_s) & np.isfinite(traces.compute_ms)
    if timed.any():  # ticks that planned (the others have no compute time)
        compute_ax.plot(
            traces.plan_time_s[timed],
            traces.compute_ms[timed],
            "o",
            markersize=3,
            color="tab:red",
        )
    else:
        no_data(compute_ax)

    mode_ax.set_ylabel("planner mode")
    if traces.mode:
        # Known modes keep their fixed rows; a mode the log names but this version
        # does not know gets a row above them instead of failing.
        names = list(PLANNER_MODES) + sorted(set(traces.mode) - set(PLANNER_MODES))
        rows = [names.index(mode) for mode in traces.mode]
        mode_ax.step(traces.status_t_s, rows, where="post", color="tab:purple")
        mode_ax.set_yticks(range(len(names)), names)
        mode_ax.set_ylim(-0.5, len(names) - 0.5)
    else:
        no_data(mode_ax)
    mode_ax.set_xlabel("simulation time (s)")

    if isinstance(path_or_traces, str | Path):
        fig.suptitle(Path(path_or_traces).name)
    return atomic_write(out_png, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
