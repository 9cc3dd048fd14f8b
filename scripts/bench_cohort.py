"""Benchmark: write the default synthetic cohort (24 patients, 1.5 mm).

Prints `N.N s for P patients` (goal: 24 patients in at most 120 s on 2 cores).
Usage: python scripts/bench_cohort.py [--patients 24] [--workers N]
"""

from __future__ import annotations

import argparse
import tempfile
import time

from sono_drake.anatomy.synthetic import MAX_SPACING_MM, MIN_SPACING_MM, write_cohort


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--patients", type=int, default=24, help="default 24")
    parser.add_argument(
        "--spacing-mm", type=float, default=1.5, help="voxel size (default 1.5)"
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="default: every allowed CPU"
    )
    args = parser.parse_args(argv)
    if args.patients < 1 or (args.workers is not None and args.workers < 1):
        parser.error("--patients and --workers must be >= 1")
    if not MIN_SPACING_MM <= args.spacing_mm <= MAX_SPACING_MM:
        parser.error(
            f"--spacing-mm must lie in {MIN_SPACING_MM:g}..{MAX_SPACING_MM:g}, "
            f"got {args.spacing_mm:g}"
        )
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        write_cohort(
            out,
            args.patients,
            seed=0,
            spacing_mm=args.spacing_mm,
            workers=args.workers,
            progress=False,
        )
        seconds = time.perf_counter() - start
    print(
        f"{seconds:.1f} s for {args.patients} patients "
        f"({args.spacing_mm} mm, goal <= 120 s for 24)"
    )


if __name__ == "__main__":
    main()
