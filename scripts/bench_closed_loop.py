"""Benchmark: real-time factor of the closed-loop navigation diagram on one core.

Builds the navigation diagram of a scenario once (setup and phantom mesh outside
the timing), simulates ``--duration`` seconds ``--repeats`` times from its start
configuration with the MCAP recorder off, and prints per run and as medians:

- the wall-clock real-time factor (simulated / wall seconds of the loop);
- the real-time factor excluding the planner's compute (its latency is simulated,
  so the simulated run does not depend on it: wall minus the planner's wall time);
- the simulated seconds per CPU second of this process (agrees with the wall
  figure on an idle core; robust to other jobs on a shared machine);
- the planner's wall time per tick (median, max) and the observer's per frame.

  python scripts/bench_closed_loop.py [--scenario-name default] [--duration 20]
      [--repeats 3] [--cpu]

Goal (the project's, for the closed loop): >= 1x real time excluding the
planner's compute.
"""

from __future__ import annotations

import argparse
import statistics
import time

from sono_drake.parallel import add_cpu_argument, pin_to_cpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--scenario-file",
        "--scenario_file",
        default=None,
        help="default: diagrams/navigation.yaml",
    )
    parser.add_argument(
        "--scenario-name", "--scenario_name", default="default", help="default: default"
    )
    parser.add_argument(
        "--scenario-text",
        "--scenario_text",
        default=None,
        help="YAML merged over the scenario",
    )
    parser.add_argument(
        "--duration", type=float, default=20.0, help="simulated s (default 20)"
    )
    parser.add_argument(
        "--repeats", type=int, default=3, help="runs; the median is printed (default 3)"
    )
    add_cpu_argument(parser)
    args = parser.parse_args(argv)
    if not args.duration > 0 or args.repeats < 1:
        parser.error("--duration must be > 0 and --repeats >= 1")
    pin_to_cpu(parser, args.cpu)

    import numpy as np

    from sono_drake.commands.run import default_scenario_file
    from sono_drake.errors import SonoDrakeError
    from sono_drake.sim.diagram import build_navigation_diagram
    from sono_drake.sim.navigation import prepare_navigation, simulate_navigation
    from sono_drake.sim.scenario import load_scenario

    try:
        scenario = load_scenario(
            args.scenario_file or default_scenario_file(),
            args.scenario_name,
            args.scenario_text,
        )
    except (FileNotFoundError, ValueError, SonoDrakeError) as error:
        parser.error(str(error))
    if not scenario.navigation.enabled:
        parser.error(f"scenario {args.scenario_name!r} is not a navigation scenario")
    try:
        setup = prepare_navigation(scenario)
    except SonoDrakeError as error:
        parser.error(str(error))
    observer_ms = []
    rows = []
    for run in range(args.repeats):
        handles = build_navigation_diagram(scenario, setup)
        cpu0 = time.process_time()
        traces = simulate_navigation(handles, scenario, duration=args.duration)
        cpu = time.process_time() - cpu0
        records = handles.planner.records.values()
        compute = [r.compute_ms for r in records if r.compute_ms]
        rtf = traces.simulated_s / traces.wall_s
        rtf_ex = traces.simulated_s / max(traces.wall_s - traces.planner_wall_s, 1e-9)
        rows.append((rtf, rtf_ex, traces.simulated_s / cpu, compute))
        print(
            f"run {run + 1}: {traces.simulated_s:.1f} s simulated in "
            f"{traces.wall_s:.1f} s: {rtf:.2f}x real time, {rtf_ex:.2f}x without the "
            f"planner's {traces.planner_wall_s:.1f} s, "
            f"{traces.simulated_s / cpu:.2f} sim s per CPU s",
            flush=True,
        )
    # The observer's work per coupled frame: slice + graph (+ image) at a pose.
    extractor = setup.patient.scene.extractor
    X = setup.patient.scene.project(handles.X_BP_start)[0]
    for _ in range(50):
        start = time.perf_counter()
        extractor.extract_at_poses(setup.volume, X, return_images=True)
        observer_ms.append(1e3 * (time.perf_counter() - start))
    compute = [c for row in rows for c in row[3]]
    print(
        f"median: {statistics.median(r[0] for r in rows):.2f}x real time; "
        f"{statistics.median(r[1] for r in rows):.2f}x excluding the planner "
        f"(goal >= 1x); {statistics.median(r[2] for r in rows):.2f} sim s per CPU s"
    )
    planner = (
        f"median {np.median(compute):.0f} ms, max {np.max(compute):.0f} ms over "
        f"{len(compute)} ticks"
        if compute
        else "no ticks within --duration"
    )
    print(
        f"planner per tick: {planner}; observer per frame: "
        f"median {np.median(observer_ms):.2f} ms, max {np.max(observer_ms):.2f} ms"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
