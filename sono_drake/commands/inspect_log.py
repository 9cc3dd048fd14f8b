"""Summarise an MCAP log: its topics, metadata records and whether it was finished.

Prints one row per topic (schema, encoding, message count, first and last
simulation time in seconds), then each metadata record's name with its keys, then
for a navigation run the trial's figures from the log alone (``logs.plots.
log_figures``): its last planner status, the true pressing force while the probe
scanned (mean, max, share in its band), how far the F/T sensor's reading lay from
it, how long the probe's handle touched and how much of the force it carried, and
the planner's compute time.  A log
whose writer was killed has no footer: it is read up to the cut and reported as
truncated; one whose run raised is finished but says so ("run aborted by
RuntimeError", from its log_end record).  --plot also draws the run's traces
(pressing force and band, tracking error, planner compute time, planner mode)
from the log alone.  docs/logs.md describes the topics.  Example:

  sono-drake inspect out/run/log.mcap --plot out/run/traces.png
"""

from __future__ import annotations

import argparse
import json

from sono_drake.logs.mcap_io import LOG_END_RECORD


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG.mcap", help="the MCAP log to inspect")
    parser.add_argument("--plot", default=None, help="write the traces as this PNG")
    parser.add_argument(
        "--json", action="store_true", help="print JSON instead of a table"
    )


def _time(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def print_summary(summary: dict) -> None:
    """The inspect table of a summarize_log result."""
    state = "finished" if summary["valid"] else f"TRUNCATED: {summary['problem']}"
    end = next(
        (r["data"] for r in summary["metadata"] if r["name"] == LOG_END_RECORD), None
    )
    if summary["valid"] and end is not None and end.get("status") != "complete":
        # Finished as a file, but the run writing it ended with an exception.
        cause = f" by {end['exception']}" if end.get("exception") else ""
        state = f"finished, run {end.get('status', 'unknown')}{cause}"
    print(f"{summary['path']}  ({summary['message_count']} messages, {state})")
    rows = [
        (
            entry["topic"],
            entry["schema_name"],
            entry["message_encoding"],
            str(entry["count"]),
            _time(entry["first_time_s"]),
            _time(entry["last_time_s"]),
        )
        for entry in summary["topics"]
    ]
    header = ("topic", "schema", "encoding", "count", "first_s", "last_s")
    widths = [max(len(row[k]) for row in [header, *rows]) for k in range(6)]
    for row in [header, *rows]:
        left = "  ".join(
            cell.ljust(width) for cell, width in zip(row[:3], widths[:3], strict=True)
        )
        right = "  ".join(
            cell.rjust(width) for cell, width in zip(row[3:], widths[3:], strict=True)
        )
        print(f"{left}  {right}")
    print("metadata:")
    if not summary["metadata"]:
        print("  (none)")
    for record in summary["metadata"]:
        print(f"  {record['name']}: {', '.join(record['data']) or '(no keys)'}")


def _n(value: float | None, fmt: str = ".2f") -> str:
    return "n/a" if value is None else format(value, fmt)


def trial_lines(figures: dict) -> list[str]:
    """The inspect printout of ``log_figures`` (nothing for a log without a
    trial's topics)."""
    from sono_drake.logs.plots import SENSED_DRAWN_ABOVE_N, force_text

    if figures["mode"] is None and not figures["scanning_samples"]:
        return []
    lines = ["trial (from the log):"]
    if figures["mode"] is not None:
        actions = figures["actions"]
        lines.append(
            f"  last planner status: {figures['mode']}"
            + (f" after {actions} actions" if actions is not None else "")
            + f", from {figures['time_s']:.1f} s"
        )
    if not figures["scanning_samples"]:
        lines.append("  while scanning: no samples (the probe never scanned)")
        return lines
    band = figures["in_band_fraction"]
    lines.append(
        f"  while scanning ({figures['scanning_samples']} samples): true pressing "
        f"force mean {_n(figures['force_mean_n'])} N, max "
        f"{_n(figures['force_max_n'])} N, "
        f"{_n(None if band is None else 100 * band, '.1f')} % in its band"
    )
    offset = figures["sensor_offset_median_n"]
    if offset is not None:
        if abs(offset) <= SENSED_DRAWN_ABOVE_N:
            reading = (
                "matches the true force (median offset under "
                f"{SENSED_DRAWN_ABOVE_N:g} N)"
            )
        else:
            side = "above" if offset > 0 else "below"
            reading = f"reads {abs(offset):.2f} N {side} the true force (median)"
        lines.append(f"  F/T sensor: {reading}")
    handle = figures["handle_contact_fraction"]
    if handle:
        share = figures["handle_normal_mean_n"]
        lines.append(
            f"  probe's handle touching: {100 * handle:.1f} % of the scanning time"
            + (
                f", carrying {force_text(share)} of the force meanwhile"
                if share is not None
                else ""
            )
        )
    if figures["ticks_planned"]:
        lines.append(
            f"  planner: {figures['ticks_planned']} ticks planned, compute median "
            f"{figures['compute_ms_median']:.0f} ms, max "
            f"{figures['compute_ms_max']:.0f} ms"
        )
    return lines


def main(args: argparse.Namespace) -> int:
    from sono_drake.commands.outputs import check_output_file
    from sono_drake.logs.mcap_read import summarize_log

    if args.plot is not None:
        check_output_file(args.plot, "--plot", suffix=".png")
    summary = summarize_log(args.log)
    import warnings

    from sono_drake.logs.mcap_read import LogReadError, TruncatedLogWarning
    from sono_drake.logs.plots import log_figures, read_traces

    unreadable = None
    with warnings.catch_warnings():
        # the summary already says whether the log is truncated
        warnings.simplefilter("ignore", TruncatedLogWarning)
        try:
            traces = read_traces(args.log)  # read once: the figures and the plot
        except LogReadError as error:  # e.g. another tool's log, same topic names
            traces, unreadable = None, error
    figures = None if traces is None else log_figures(traces)
    if args.json:
        extra = {} if unreadable is None else {"trial_unavailable": str(unreadable)}
        print(json.dumps({**summary, "trial": figures, **extra}, indent=1))
    else:
        print_summary(summary)
        if unreadable is not None:
            print(f"trial figures unavailable: {unreadable}")
        for line in trial_lines(figures) if figures is not None else ():
            print(line)
    if unreadable is not None and args.plot is not None:
        raise unreadable  # nothing to draw: one line, exit 2, after the listing
    if args.plot is not None:
        from sono_drake.logs.plots import plot_traces

        plot_traces(traces, args.plot)
        if not args.json:
            print(f"wrote {args.plot}")
    return 0
