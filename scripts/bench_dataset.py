"""Benchmark: the paper-scale dataset build on the default synthetic cohort.

Writes a 24-patient cohort (1.5 mm; not timed as part of the figure), then times
`build_dataset` end to end (target views + trajectories + SGs + samples) with a cold
skin-mesh cache.  Prints e.g.
  `dataset: 24 patients, 1919 trajectories, 77209 waypoints, 75290 samples in 70.0 s,
  one run (goal: >= 1800 / >= 50000 in <= 600 s)`
Goal: >= 1,800 trajectories and >= 50,000 waypoints in <= 600 s on 2 cores; also
prints the waypoint and step statistics (goal: 25-45 waypoints per trajectory on
average, a K = 10 future spanning >= 35 mm) and the peak memory per patient.
Usage: python scripts/bench_dataset.py [--patients 24] [--workers 2] [--keep DIR]

With --keep DIR the cohort and the dataset stay, as DIR/cohort and DIR/dataset (the
dataset's manifest points at that cohort's label maps, so later commands can use
it); without it both are written to a temporary folder and removed.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

# The documented peak memory per worker process (docs/dataset.md).
WORKER_BOUND_MB = 1024


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--patients", type=int, default=24, help="synthetic patients (default 24)"
    )
    parser.add_argument(
        "--workers", type=int, default=2, help="worker processes (default 2)"
    )
    parser.add_argument(
        "--keep",
        default=None,
        metavar="DIR",
        help="keep the cohort and the dataset in DIR/cohort and DIR/dataset",
    )
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")

    from sono_drake.anatomy.synthetic import write_cohort
    from sono_drake.atomic import prepare_output_dir
    from sono_drake.data.build import DatasetConfig, build_dataset
    from sono_drake.errors import SonoDrakeError

    held_out = DatasetConfig().test_patients
    if args.patients <= held_out:
        parser.error(
            f"--patients must exceed the {held_out} test patients, got {args.patients}"
        )

    if args.keep:  # refused now, not after the cohort's minutes
        try:
            prepare_output_dir(args.keep, "--keep folder")
        except SonoDrakeError as error:
            parser.error(str(error))
        if any((Path(args.keep) / name).exists() for name in ("cohort", "dataset")):
            # A build into an earlier one would reuse its parts: not a build time.
            parser.error(f"--keep {args.keep} already holds a cohort or a dataset")
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        root = Path(args.keep) if args.keep else scratch
        write_cohort(
            root / "cohort",
            args.patients,
            seed=0,
            workers=args.workers,
            progress=False,
        )
        start = time.perf_counter()
        summary = build_dataset(
            root / "cohort",
            root / "dataset",
            DatasetConfig(),
            workers=args.workers,
            cache_dir=str(scratch / "cache"),  # cold: timed with the meshing
            progress=False,
        )
        seconds = time.perf_counter() - start
    samples = sum(summary["samples"].values())
    print(
        f"dataset: {summary['patients']} patients, {summary['trajectories']} "
        f"trajectories, {summary['waypoints']} waypoints, {samples} samples "
        f"in {seconds:.1f} s, one run (goal: >= 1800 / >= 50000 in <= 600 s)"
    )
    w = summary["waypoints_per_trajectory"]
    print(
        f"waypoints per trajectory: mean {w['mean']:.1f}, median {w['median']:.0f}, "
        f"max {w['max']} (goal: mean 25-45); K={summary['future_travel_mm']['k']} "
        f"future travel {summary['future_travel_mm']['mean']:.1f} mm (goal >= 35)"
    )
    print(
        f"steps: {summary['step_mm']['mean']:.2f} mm (p95 "
        f"{summary['step_mm']['p95']:.2f}), {summary['step_deg']['mean']:.2f} deg "
        f"(p95 {summary['step_deg']['p95']:.2f}); rejected {summary['rejected']}; "
        f"relation slots {summary['relation_slots']['pruned']} of "
        f"{summary['relation_slots']['layout_size']}; tau "
        f"{summary['tau']['tau']:.3f}; peak RSS per patient "
        f"{summary['peak_rss_mb']:.0f} MB (bound {WORKER_BOUND_MB} MB per worker)"
    )
    if args.keep:
        print(f"kept {root / 'cohort'} and {root / 'dataset'}")


if __name__ == "__main__":
    main()
