"""Summarise an MCAP log: its topics, metadata records and whether it was finished.

Prints one row per topic (schema, encoding, message count, first and last
simulation time in seconds), then each metadata record's name with its keys.  A log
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


def main(args: argparse.Namespace) -> int:
    from sono_drake.commands.outputs import check_output_file
    from sono_drake.logs.mcap_read import summarize_log

    if args.plot is not None:
        check_output_file(args.plot, "--plot", suffix=".png")
    summary = summarize_log(args.log)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print_summary(summary)
    if args.plot is not None:
        import warnings

        from sono_drake.logs.mcap_read import TruncatedLogWarning
        from sono_drake.logs.plots import plot_traces

        with warnings.catch_warnings():
            # the summary above already says the log is truncated
            warnings.simplefilter("ignore", TruncatedLogWarning)
            plot_traces(args.log, args.plot)
        if not args.json:
            print(f"wrote {args.plot}")
    return 0
