"""Benchmark: real-time factor of the Drake scan scenario, and where a step goes.

Builds the scenario once (the phantom mesh comes from the cache after the first
run), simulates it ``--repeats`` times from its start configuration and prints the
median real-time factor (simulated seconds / wall seconds of the simulation loop,
build excluded; the best run too, the figure least disturbed by other jobs on a
shared machine).  With ``--legacy-tamsi`` the same station is also built with the
first station's plant (Drake's deprecated TAMSI solver at 1 ms, sampled output
ports, 1 ms control period) and measured in the same process, runs interleaved,
so the two figures share the machine's state.

Per-step split (default on; ``--no-split`` skips it): at ``--split-time`` (in
contact) it times, on the simulator's own context and per iteration (medians), the
SceneGraph's contact-surface query (geometry), one plant discrete update (geometry
+ contact solver; solver = the difference), and, right after that update as in a
simulated step, the controller's update with the Python systems it reads (probe
wrench, arm contact, scan path; the F/T model too): the Python systems.  "other"
is the rest of a simulated step (simulator, loggers).  ``--cpu`` pins the process
to one core.

  python scripts/bench_station.py [--scenario-name scan] [--repeats 3] [--legacy-tamsi]

The summary lines give the wall-clock real-time factor and, because this machine
is shared, the simulated seconds per CPU second of this process as well (the
two agree on an idle core; the CPU time includes each run's simulator set-up);
with --legacy-tamsi, the TAMSI figures and the ratios follow.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

from sono_drake.parallel import add_cpu_argument, pin_to_cpu

REPO = Path(__file__).resolve().parents[1]
# docs/benchmarks.md's goal for the scan scenario on one core.
GOAL = "goal >= 1.5x real time, stretch 2x"


def step_split(scan, scenario, at_time: float, calls: int = 300) -> dict:
    """Seconds per plant step spent in geometry, solver, Python systems.

    At ``at_time`` (in contact) every iteration gives the plant fresh caches (same
    state) and times, each piece on its own (the median over ``calls``): the
    SceneGraph's contact-surface query (geometry); one plant discrete update
    (geometry + contact solver; solver = the difference); then, as in a simulated
    step, the controller's update right after the plant's, which evaluates the
    Python systems it reads (probe wrench, arm contact, scan path) and the
    contact results they read; the F/T sensor model's update too, when present.
    """
    from pydrake.common import RandomGenerator
    from pydrake.geometry import HydroelasticContactRepresentation
    from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

    simulator = Simulator(scan.diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    root = simulator.get_mutable_context()
    scan.diagram.SetRandomContext(root, RandomGenerator(scenario.random_seed))
    scan.set_initial_conditions(root)
    simulator.Initialize()
    simulator.AdvanceTo(at_time)
    plant, scene_graph = scan.station.plant, scan.station.scene_graph
    plant_context = plant.GetMyMutableContextFromRoot(root)
    sg_context = scene_graph.GetMyContextFromRoot(root)
    controller = scan.controller
    controller_context = controller.GetMyContextFromRoot(root)
    ft = scan.controlled.ft_sensor
    ft_context = ft.GetMyContextFromRoot(root) if ft is not None else None
    q = plant.GetPositions(plant_context).copy()
    representation = HydroelasticContactRepresentation.kPolygon
    geometry, plant_step, python_control, python_ft = [], [], [], []
    for _ in range(calls):
        plant.SetPositions(plant_context, q)  # same values, fresh caches
        start = time.perf_counter()
        query = scene_graph.get_query_output_port().Eval(sg_context)
        surfaces = query.ComputeContactSurfaces(representation)
        geometry.append(time.perf_counter() - start)
        plant.SetPositions(plant_context, q)
        start = time.perf_counter()
        plant.EvalUniquePeriodicDiscreteUpdate(plant_context)
        plant_done = time.perf_counter()
        if ft is not None:
            ft.EvalUniquePeriodicDiscreteUpdate(ft_context)
        ft_done = time.perf_counter()
        controller.EvalUniquePeriodicDiscreteUpdate(controller_context)
        python_control.append(time.perf_counter() - ft_done)
        python_ft.append(ft_done - plant_done)
        plant_step.append(plant_done - start)
    steps_per_control = round(
        scenario.controller.control_period / scenario.plant_config.time_step
    )
    t_geometry = statistics.median(geometry)
    return {
        "geometry": t_geometry,
        "solver": max(statistics.median(plant_step) - t_geometry, 0.0),
        # The F/T model runs every plant step, the controller every control period.
        "python": statistics.median(python_ft)
        + statistics.median(python_control) / steps_per_control,
        "polygons": sum(s.num_faces() for s in surfaces),
    }


def run_once(scan, scenario, duration, label: str, i: int) -> dict:
    from sono_drake.sim.run import simulate

    cpu_start = time.process_time()
    traces = simulate(scan, scenario, duration=duration)
    cpu = time.process_time() - cpu_start
    print(
        f"  {label} run {i + 1}: {traces.simulated_s:.2f} s simulated in "
        f"{traces.wall_s:.2f} s = {traces.real_time_factor:.2f}x "
        f"({traces.simulated_s / cpu:.2f}x per CPU second)",
        file=sys.stderr,
    )
    steps = traces.simulated_s / scenario.plant_config.time_step
    return {
        "rtf": traces.real_time_factor,
        "cpu_rtf": traces.simulated_s / cpu,
        "step": traces.wall_s / steps,
    }


def summarise_runs(runs: list[dict]) -> dict:
    return {
        "rtf": statistics.median(r["rtf"] for r in runs),
        "best_rtf": max(r["rtf"] for r in runs),
        "cpu_rtf": statistics.median(r["cpu_rtf"] for r in runs),
        "step": statistics.median(r["step"] for r in runs),
    }


def print_split(scan, scenario, label: str, split_time: float, result: dict) -> None:
    if scenario.plant_config.use_sampled_output_ports:
        # A plant with sampled output ports has no unique periodic update to time.
        print(f"{label} per step: split not available (sampled output ports)")
        return
    split = step_split(scan, scenario, split_time)
    other = result["step"] - split["geometry"] - split["solver"] - split["python"]
    print(
        f"{label} per step ({scenario.plant_config.time_step * 1e3:g} ms, "
        f"{split['polygons']} contact polygons at t = {split_time} s): "
        f"geometry {split['geometry'] * 1e3:.3f} ms, solver "
        f"{split['solver'] * 1e3:.3f} ms, Python systems "
        f"{split['python'] * 1e3:.3f} ms, other {max(other, 0.0) * 1e3:.3f} ms, "
        f"total {result['step'] * 1e3:.3f} ms (whole-run median)"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--scenario-file",
        "--scenario_file",
        dest="scenario_file",
        default=str(REPO / "diagrams" / "scan.yaml"),
    )
    parser.add_argument(
        "--scenario-name", "--scenario_name", dest="scenario_name", default="scan"
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--duration", type=float, default=None, help="simulated s (default: scenario)"
    )
    parser.add_argument(
        "--legacy-tamsi",
        action="store_true",
        help="also measure the first station's TAMSI 1 ms plant, same process",
    )
    parser.add_argument(
        "--no-split", action="store_true", help="skip the per-step split"
    )
    parser.add_argument(
        "--split-time", type=float, default=1.5, help="sim time (s) of the split"
    )
    parser.add_argument(
        "--cache-dir", "--cache_dir", dest="cache_dir", help="phantom mesh cache"
    )
    add_cpu_argument(parser)
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    if args.duration is not None and not args.duration > 0:
        parser.error("--duration must be > 0")
    pin_to_cpu(parser, args.cpu)

    from sono_drake.errors import SonoDrakeError
    from sono_drake.sim.diagram import build_scan_diagram
    from sono_drake.sim.scenario import legacy_tamsi_plant_config, load_scenario

    try:
        scenario = load_scenario(args.scenario_file, args.scenario_name)
    except (FileNotFoundError, ValueError, SonoDrakeError) as error:
        parser.error(str(error))
    configs = [("lagged", scenario)]
    if args.legacy_tamsi:
        legacy = copy.deepcopy(scenario)
        legacy.plant_config = legacy_tamsi_plant_config()
        legacy.controller.control_period = legacy.plant_config.time_step
        legacy.allow_legacy_tamsi = True
        configs.append(("tamsi", legacy))
    split_time = None if args.no_split else args.split_time
    built = []
    for label, config in configs:
        start = time.perf_counter()
        scan = build_scan_diagram(config, cache_dir=args.cache_dir)
        # A diagram's first context costs about a second more than later ones
        # (geometry set up once); pay it here, not in the first run's CPU time.
        scan.diagram.CreateDefaultContext()
        meta = scan.station.phantom_mesh.meta
        plant = config.plant_config
        print(
            f"built {args.scenario_name} ({label}) in "
            f"{time.perf_counter() - start:.1f} s: {meta['num_tetrahedra']} tets, "
            f"face hint {config.probe.resolution_hint} m, "
            f"{plant.discrete_contact_approximation}, dt {plant.time_step} s",
            file=sys.stderr,
        )
        built.append((label, config, scan))
    # Interleave the configurations' runs so that both see the same machine load.
    runs = {label: [] for label, _, _ in built}
    for i in range(args.repeats):
        for label, config, scan in built:
            runs[label].append(run_once(scan, config, args.duration, label, i))
    results = {label: summarise_runs(r) for label, r in runs.items()}
    if split_time is not None:
        for label, config, scan in built:
            print_split(scan, config, label, split_time, results[label])
    name = args.scenario_name
    dt = scenario.plant_config.time_step * 1e3
    new = results["lagged"]
    print(
        f"{name}: {new['rtf']:.2f}x real time (median; best {new['best_rtf']:.2f}x), "
        f"{new['cpu_rtf']:.2f}x per CPU second "
        f"({scenario.plant_config.discrete_contact_approximation} {dt:g} ms; {GOAL})"
    )
    if "tamsi" in results:
        old = results["tamsi"]
        print(
            f"{name}: {old['rtf']:.2f}x real time (median; best "
            f"{old['best_rtf']:.2f}x), {old['cpu_rtf']:.2f}x per CPU "
            f"second (legacy tamsi 1 ms); default / legacy = "
            f"{new['rtf'] / old['rtf']:.2f} (wall), "
            f"{new['cpu_rtf'] / old['cpu_rtf']:.2f} (CPU)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
