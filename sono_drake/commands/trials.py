"""Phantom trials: repeated closed-loop Drake navigation trials, summarised.

  sono-drake trials --trials 20 --out DIR [--scenario-file diagrams/navigation.yaml
      --scenario-name default --seed S --workers N --targets gallbladder pancreas]

The paper's robot-phantom experiment as full Drake closed loops (observer,
world-model planner, hybrid force/position controller, hydroelastic phantom).
--trials are split evenly over the targets (default: the checkpoint's dataset
targets; 20 = 10 per target), each from a random free start pose (the dataset's
start-region rule, not already a goal view, in the arm's reach) on a patient the
model was not trained on (the checkpoint's test patients, for synthetic
patients; else the scenario's label map).  The base scenario gives everything
else (checkpoint, rates, latency, noise, phantom).

DIR gets one folder per trial (summary.json, log.mcap, traces.png,
scenario.yaml; --replay adds replay.html), then trials.md (the tables),
trials.png (each trial's executed path and final error against its start
distance, and the successes' actions) and trials.json (every trial and the
summaries: successes, actions to goal, final position error, contact force
mean/max, % of scanning time in the force band, planner latency, safety stops,
real-time factor; the successes' d0 and executed path, and SPL), written last.
Re-running with the same arguments reuses finished trials (resumable); a trial
whose base scenario or checkpoint changed is run again.  --seed seeds the start
poses and is every trial's random_seed (the scenario's own random_seed is not
used).  A trial that fails is reported with its reason and the rest go on.
Each trial takes about a minute or two of one core; --workers runs trials in
parallel processes,
--backend ray [--ray-address ADDR] on a Ray cluster (docs/scaling.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sono_drake.cli import UserError
from sono_drake.commands import (
    add_backend_arguments,
    add_time_limit_argument,
    backend_workers,
    check_backend_arguments,
    time_limit,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sono_drake.commands.run import add_scenario_arguments

    add_scenario_arguments(parser)  # the base navigation scenario
    parser.add_argument(
        "--trials",
        type=int,
        default=20,
        help="number of trials, split evenly over the targets (default 20)",
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seeds the start poses; also each trial's random_seed (sensor noise, "
        "planner candidates), in place of the scenario's (>= 0; default 0)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="parallel processes (default 1; with --backend ray: all the "
        "cluster's CPUs)",
    )
    parser.add_argument(
        "--targets",
        nargs="+",
        default=None,
        help="target organs (default: the checkpoint's dataset targets; the "
        "scenario's own navigation.target is not used: trials are split over these)",
    )
    parser.add_argument(
        "--cache-dir",
        "--cache_dir",
        dest="cache_dir",
        default=None,
        help="phantom mesh cache (default: $SONO_DRAKE_CACHE, else "
        "~/.cache/sono_drake)",
    )
    parser.add_argument(
        "--replay", action="store_true", help="also write replay.html per trial"
    )
    add_time_limit_argument(
        parser,
        "trial",
        "1800 + 20 x the trial's simulated duration: 5020 for the default "
        "navigation scenario's 161 s",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_arguments(parser)


def main(args: argparse.Namespace) -> int:
    check_backend_arguments(args)
    if args.trials < 1:
        raise UserError(f"--trials must be >= 1, got {args.trials}")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    from sono_drake.atomic import output_dir
    from sono_drake.commands.outputs import check_cache_dir
    from sono_drake.commands.run import default_scenario_file
    from sono_drake.sim.scenario import load_scenario
    from sono_drake.sim.trials import run_trials, trial_time_limit

    try:
        base = load_scenario(
            args.scenario_file or default_scenario_file(),
            args.scenario_name,
            args.scenario_text,
        )
    except (FileNotFoundError, ValueError) as error:
        raise UserError(str(error)) from None
    limit = time_limit(args, trial_time_limit(base))
    check_cache_dir(args.cache_dir, backend=args.backend)
    # After the scenario: a typo in it leaves no empty folder, nor does a run
    # refused before its first trial (an unknown target, a checkpoint without
    # navigation settings).
    with output_dir(args.out, what="--out folder") as out:
        result = run_trials(
            base,
            out,
            trials=args.trials,
            seed=args.seed,
            workers=backend_workers(args),
            targets=args.targets,
            cache_dir=args.cache_dir,
            replay=args.replay,
            backend=args.backend,
            ray_address=args.ray_address,
            time_limit=limit,
            progress=not args.no_progress,
        )
    for name, s in result["summary"].items():
        rate = "n/a" if s["success_rate"] is None else f"{s['success_rate']:.1f} %"
        band = s["in_band_percent_mean"]
        skipped = s.get("not_run", 0)
        print(
            f"{name}: {s['successes']}/{s['trials'] - skipped} successes ({rate}), "
            + (f"{skipped} not run, " if skipped else "")
            + f"{s['safety_stops']} safety stops, "
            f"in band {'n/a' if band is None else f'{band:.1f}'} % of scanning time",
            file=sys.stdout,
        )
    print(f"wrote {Path(out)}/trials.md, trials.png, trials.json", file=sys.stdout)
    overall = result["summary"]["overall"]
    if overall["trials"] and overall.get("not_run", 0) == overall["trials"]:
        # Not one trial could be posed: rather the settings (the phantom's place,
        # the start posture) than every patient's anatomy.
        from sono_drake.sim.trials import TrialsError

        reason = next(r["reason"] for r in result["trials"] if r.get("not_run"))
        raise TrialsError(
            f"no trial ran: all {overall['trials']} were NOT RUN (the first: "
            f"{reason}); when every trial stops so, a scenario setting "
            "(phantom.body_center_xy, robot.posture_seed) is the likely cause "
            f"(the reasons: {Path(out)}/trials.md)"
        )
    rows = result["trials"]
    failed = [r for r in rows if r["failed"]]
    if failed and all(r["failed"] or r.get("not_run") for r in rows):
        # Every trial posed raised, died or ran past its limit: most likely one
        # cause for all, and no result to read.
        from sono_drake.sim.trials import TrialsError

        raise TrialsError(
            f"no trial finished: {len(failed)} failed and "
            f"{len(rows) - len(failed)} were NOT RUN (the first failure, "
            f"{failed[0]['folder']}: {failed[0]['reason']}; the reasons: "
            f"{Path(out)}/trials.md)"
        )
    return 0
