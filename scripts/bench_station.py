"""Benchmark: real-time factor of the Drake scan scenario.

Builds the scenario once (the phantom mesh comes from the cache after the first
run), then simulates it ``--repeats`` times from its start configuration and prints
the median real-time factor (simulated seconds / wall seconds of the simulation
loop, build excluded) as ``N.NNx real time``.  The simulation is single-threaded;
``--cpu`` pins the process to one core.

  python scripts/bench_station.py [--scenario_name scan] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario_file", default=str(REPO / "diagrams" / "scan.yaml"))
    parser.add_argument("--scenario_name", default="scan")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--duration", type=float, default=None, help="simulated s (default: scenario)"
    )
    parser.add_argument("--cache_dir", default=None, help="phantom mesh cache")
    parser.add_argument("--cpu", type=int, default=None, help="pin to this core")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})

    from sono_drake.sim.diagram import build_scan_diagram
    from sono_drake.sim.run import simulate
    from sono_drake.sim.scenario import load_scenario

    scenario = load_scenario(args.scenario_file, args.scenario_name)
    start = time.perf_counter()
    scan = build_scan_diagram(scenario, cache_dir=args.cache_dir)
    meta = scan.station.phantom_mesh.meta
    print(
        f"built {args.scenario_name} in {time.perf_counter() - start:.1f} s: "
        f"{meta['num_tetrahedra']} tets, tip hint {scenario.probe.resolution_hint} m, "
        f"{scenario.plant_config.discrete_contact_approximation}, "
        f"dt {scenario.plant_config.time_step} s",
        file=sys.stderr,
    )
    factors = []
    for i in range(args.repeats):
        traces = simulate(scan, scenario, duration=args.duration)
        factors.append(traces.real_time_factor)
        print(
            f"run {i + 1}: {traces.simulated_s:.2f} s simulated in "
            f"{traces.wall_s:.2f} s = {traces.real_time_factor:.2f}x",
            file=sys.stderr,
        )
    print(f"{statistics.median(factors):.2f}x real time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
