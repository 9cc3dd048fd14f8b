"""Benchmark: the paper-scale dataset build on the default synthetic cohort.

Writes a 24-patient cohort (1.5 mm; not timed as part of the figure), then times
`build_dataset` end to end (target views + trajectories + SGs + samples) with a cold
skin-mesh cache.  Prints e.g.
  `dataset: 24 patients, 1872 trajectories, 170000 waypoints, 168000 samples in 95.0 s`
Goal: >= 1,800 trajectories and >= 60,000 waypoints in <= 600 s on 2 cores.
Usage: python scripts/bench_dataset.py [--patients 24] [--workers 2] [--keep DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from sono_drake.anatomy.synthetic import write_cohort
from sono_drake.data.build import DatasetConfig, build_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--patients", type=int, default=24)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--keep", default=None, help="keep the dataset in this folder")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        write_cohort(
            scratch / "cohort",
            args.patients,
            seed=0,
            workers=args.workers,
            progress=False,
        )
        out = Path(args.keep) if args.keep else scratch / "dataset"
        start = time.perf_counter()
        summary = build_dataset(
            scratch / "cohort",
            out,
            DatasetConfig(),
            workers=args.workers,
            cache_dir=str(scratch / "cache"),
            progress=False,
        )
        seconds = time.perf_counter() - start
    samples = sum(summary["samples"].values())
    print(
        f"dataset: {summary['patients']} patients, {summary['trajectories']} "
        f"trajectories, {summary['waypoints']} waypoints, {samples} samples "
        f"in {seconds:.1f} s (goal: >= 1800 / >= 60000 in <= 600 s)"
    )


if __name__ == "__main__":
    main()
