"""trials.png: the phantom trials at a glance, from trials.json's rows alone.

Three panels, one colour per target:

- executed path against the start's surface distance to the nearest target view
  (d0), with the line path = d0 that a path straight along the skin would lie on:
  successes filled, trials that ended without a goal hollow;
- the final position error (to the nearest target-view position) against d0;
- the actions of the successes, per target, with the budget drawn.

Trials that did not run (NOT RUN, FAILED) are counted in the title; a trial
without one of a panel's numbers (a summary from before d0 or the path was
recorded, or no final pose) is left out of that panel, which says how many it
left out.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sono_drake.atomic import atomic_write
from sono_drake.logs.plots import no_data

TARGET_COLOURS = ("tab:green", "tab:blue", "tab:orange", "tab:purple", "tab:red")


def _completed(rows: list[dict]) -> list[dict]:
    return [r for r in rows if not r.get("failed") and not r.get("not_run")]


def _points(rows: list[dict], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d0, rows[key], success) over the rows that have both numbers."""
    kept = [r for r in rows if r.get("d0_mm") is not None and r.get(key) is not None]
    return (
        np.array([r["d0_mm"] for r in kept], float),
        np.array([r[key] for r in kept], float),
        np.array([bool(r["success"]) for r in kept], bool),
    )


def _scatter(ax, d0, value, success, colour, label) -> None:
    ax.scatter(d0[success], value[success], s=22, color=colour, label=label)
    if (~success).any():
        ax.scatter(
            d0[~success],
            value[~success],
            s=22,
            facecolors="none",
            edgecolors=colour,
            label=f"{label}: no goal",
        )


def plot_trials(result: dict, path: str | Path, budget: int | None = None) -> Path:
    """Draw trials.png from a trials result (``run_trials``' return, the content
    of trials.json) atomically; returns its path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = result["trials"]
    done = _completed(rows)
    targets = list(dict.fromkeys(r["target"] for r in rows))
    colours = dict(zip(targets, TARGET_COLOURS * len(targets), strict=False))

    fig = Figure(figsize=(13.5, 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    path_ax, error_ax, actions_ax = fig.subplots(1, 3)
    for ax, key in ((path_ax, "path_mm"), (error_ax, "final_position_error_mm")):
        drawn = 0
        for target in targets:
            mine = [r for r in done if r["target"] == target]
            d0, value, success = _points(mine, key)
            _scatter(ax, d0, value, success, colours[target], target)
            drawn += len(d0)
        if drawn and ax is path_ax:
            top = max(ax.get_xlim()[1], ax.get_ylim()[1])
            ax.plot([0, top], [0, top], color="0.5", lw=0.8, ls="--", label="path = d0")
        if drawn:
            ax.legend(fontsize="small")
        else:
            no_data(ax)
        if (left := len(done) - drawn) > 0:
            ax.text(
                0.01,
                0.99,
                f"{left} trial{'s' if left > 1 else ''} without these numbers left out",
                transform=ax.transAxes,
                va="top",
                fontsize="small",
                color="0.4",
            )
    path_ax.set_xlabel("start's surface distance to the nearest view d0 (mm)")
    path_ax.set_ylabel("executed path (mm)")
    path_ax.set_title("path against start distance")
    error_ax.set_xlabel("d0 (mm)")
    error_ax.set_ylabel("final error to the nearest view (mm)")
    error_ax.set_title("final position error")

    actions = [
        [r["actions"] for r in done if r["target"] == t and r["success"]]
        for t in targets
    ]
    if any(actions):
        high = max(max(a, default=0) for a in actions)
        bins = np.linspace(0, max(high, budget or 0, 1), 16)
        actions_ax.hist(
            [np.array(a, float) for a in actions],
            bins=bins,
            color=[colours[t] for t in targets],
            label=targets,
        )
        actions_ax.legend(fontsize="small")
    else:
        no_data(actions_ax, "no successes")
    if budget:
        actions_ax.axvline(budget, color="tab:red", lw=0.8, ls=":")
        actions_ax.text(
            budget,
            0.98,
            " budget",
            transform=actions_ax.get_xaxis_transform(),
            va="top",
            ha="right",
            color="tab:red",
            fontsize="small",
        )
    actions_ax.set_xlabel("actions to the goal")
    actions_ax.set_ylabel("successful trials")
    actions_ax.set_title("actions of the successes")

    successes = sum(1 for r in done if r["success"])
    run = sum(1 for r in rows if not r.get("not_run"))
    skipped = len(rows) - run
    fig.suptitle(
        f"phantom trials: {successes}/{run} successes"
        + (f" ({skipped} not run)" if skipped else "")
        + (f", {run - len(done)} failed to run" if run > len(done) else "")
    )
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    return path
