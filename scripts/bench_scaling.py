"""Local pool vs Ray on this machine: a dataset build and the per-task overhead.

  python scripts/bench_scaling.py --cohort out/cohort [--patients 4]

1. The same ``--patients``-patient dataset (the first patients of the cohort,
   default settings but 1 test patient, pictures on) is built four times, each in
   a fresh process with an empty skin-mesh cache: local pool with 1 and 2 workers,
   Ray (a Ray instance started by the build) with 1 and 2 CPUs.  Printed: wall
   time, wall time per patient, the per-patient build time averaged over patients
   (the compute), the overhead per patient ((wall - compute / workers) /
   patients: start-up, shipping, the merge, idle workers) and the 1-minute load
   average before and after each build (the machine may be shared).
2. The scheduling overhead alone: ``--tiny-tasks`` tasks that do nothing, on each
   backend of ``--runs`` with 2 workers (Ray's start-up timed separately), in ms
   per task.
3. The cost of a 1,000-patient build, extrapolated from the measured per-patient
   build time of the first run (local, 1 worker by default) with ideal scaling over
   the cluster's cores: the measured scheduling overhead (ms per task) is
   negligible next to it.

Every build must give the same part files (checked).  Figures are for this machine
only; docs/scaling.md quotes them.  Ray runs need ``pip install -e ".[ray]"``;
without it, ``--runs local:1 local:2``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

BUILD = """
import json, sys, time
from sono_drake.data.build import DatasetConfig, build_dataset
cohort, out, cache, workers, backend = sys.argv[1:6]
started = time.perf_counter()
summary = build_dataset(cohort, out, DatasetConfig(test_patients=1),
                        workers=int(workers), cache_dir=cache, progress=False,
                        backend=backend)
wall = time.perf_counter() - started
print(json.dumps({"wall_s": wall, "patients": summary["patients_with_data"],
                  "compute_s": sum(p["seconds"] for p in summary["per_patient"])}))
"""

TINY = """
import json, sys, time
from sono_drake.parallel import connect_ray, map_with_progress
backend, count = sys.argv[1], int(sys.argv[2])
started = time.perf_counter()
if backend == "ray":
    connect_ray(None, 2)
ready = time.perf_counter()
map_with_progress(abs, list(range(count)), 2, progress=False, backend=backend)
done = time.perf_counter()
print(json.dumps({"startup_s": ready - started,
                  "per_task_ms": 1e3 * (done - ready) / count}))
"""


def _run(code: str, *args: str) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if result.returncode != 0:
        sys.exit(f"bench_scaling: a run failed:\n{result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def _sub_cohort(cohort: Path, patients: int, folder: Path) -> Path:
    if not (cohort / "cohort.json").is_file():
        sys.exit(f"bench_scaling: {cohort} is not a cohort folder (no cohort.json)")
    manifest = json.loads((cohort / "cohort.json").read_text())
    if len(manifest["patients"]) < patients:
        sys.exit(f"bench_scaling: {cohort} has fewer than {patients} patients")
    manifest["patients"] = manifest["patients"][:patients]
    for record in manifest["patients"]:
        record["labels"] = str((cohort / record["labels"]).resolve())
    folder.mkdir(parents=True)
    (folder / "cohort.json").write_text(json.dumps(manifest))
    return folder


def parse_runs(parser: argparse.ArgumentParser, texts: list[str]) -> list[tuple]:
    """--runs as (backend, workers) pairs, or one parser error."""
    runs = []
    for text in texts:
        backend, _, workers = text.partition(":")
        if backend not in ("local", "ray") or not workers.isdigit() or int(workers) < 1:
            parser.error(
                f"--runs {text!r}: each run is BACKEND:WORKERS, BACKEND local or "
                "ray, WORKERS >= 1 (e.g. local:2)"
            )
        if (backend, int(workers)) in runs:
            parser.error(f"--runs gives {text} twice")
        runs.append((backend, int(workers)))
    if any(b == "ray" for b, _ in runs) and importlib.util.find_spec("ray") is None:
        parser.error(
            'Ray is not installed: pip install -e ".[ray]", or give --runs '
            "local:1 local:2"
        )
    return runs


def same_parts(reference: Path, other: Path) -> str | None:
    """None when the two builds' parts/*.npz have the same names and bytes, else
    what differs."""
    ours = sorted(p.name for p in (reference / "parts").glob("*.npz"))
    theirs = sorted(p.name for p in (other / "parts").glob("*.npz"))
    if ours != theirs:
        return f"{other.name} has part files {theirs}, {reference.name} {ours}"
    for name in ours:
        if (reference / "parts" / name).read_bytes() != (
            other / "parts" / name
        ).read_bytes():
            return f"parts/{name} differs between {reference.name} and {other.name}"
    return None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cohort", required=True, help="a sono-drake cohort folder")
    parser.add_argument(
        "--patients", type=int, default=4, help="patients built per run (default 4)"
    )
    parser.add_argument(
        "--tiny-tasks",
        type=int,
        default=400,
        help="near-empty tasks timed for the per-task overhead (default 400)",
    )
    parser.add_argument(
        "--runs",
        nargs="+",
        default=["local:1", "local:2", "ray:1", "ray:2"],
        help="BACKEND:WORKERS builds, in order (the first is the reference)",
    )
    args = parser.parse_args(argv)
    args.runs = parse_runs(parser, args.runs)
    if args.patients < 1 or args.tiny_tasks < 1:
        parser.error("--patients and --tiny-tasks must be >= 1")
    # The builds (a dataset and a mesh cache each) are removed afterwards.
    with tempfile.TemporaryDirectory(prefix="bench_scaling_") as folder:
        _bench(args, Path(folder))


def _bench(args: argparse.Namespace, scratch: Path) -> None:
    cohort = _sub_cohort(Path(args.cohort), args.patients, scratch / "cohort")
    runs = args.runs
    rows = {}
    for backend, workers in runs:
        out, cache = (
            scratch / f"{backend}{workers}",
            scratch / f"cache_{backend}{workers}",
        )
        load = os.getloadavg()[0]  # the machine may be shared: say how busy it was
        rows[backend, workers] = _run(
            BUILD, str(cohort), str(out), str(cache), str(workers), backend
        )
        rows[backend, workers]["load"] = (load, os.getloadavg()[0])
    first = scratch / f"{runs[0][0]}{runs[0][1]}"
    for backend, workers in runs[1:]:
        difference = same_parts(first, scratch / f"{backend}{workers}")
        if difference is not None:
            sys.exit(f"bench_scaling: the builds differ: {difference}")
    print(
        f"dataset build, {args.patients} patients of {args.cohort} (part files "
        f"byte-identical across all {len(runs)} runs):"
    )
    print(
        "| backend | workers | wall s | wall s / patient | compute s / patient | "
        "overhead s / patient | load before / after |"
    )
    print("|---|---|---|---|---|---|---|")
    for (backend, workers), row in rows.items():
        n = row["patients"]
        # What the wall time holds beyond the patients' own compute spread over
        # the workers: start-up, shipping, stage 2 (the merge) and idle workers.
        overhead = (row["wall_s"] - row["compute_s"] / workers) / n
        print(
            f"| {backend} | {workers} | {row['wall_s']:.1f} | "
            f"{row['wall_s'] / n:.1f} | {row['compute_s'] / n:.1f} | "
            f"{overhead:.2f} | {row['load'][0]:.1f} / {row['load'][1]:.1f} |"
        )
    for workers in sorted({w for b, w in rows if ("local", w) in rows}):
        if ("ray", workers) not in rows:
            continue
        extra = rows["ray", workers]["wall_s"] - rows["local", workers]["wall_s"]
        print(
            f"ray - local with {workers} worker(s): {extra:+.1f} s in all, "
            f"{extra / args.patients:+.2f} s per patient (includes Ray's start-up)"
        )
    backends = sorted({b for b, _ in runs})  # local before ray
    tiny = {b: _run(TINY, b, str(args.tiny_tasks)) for b in backends}
    print(f"\nscheduling overhead, {args.tiny_tasks} empty tasks, 2 workers:")
    for backend, row in tiny.items():
        print(
            f"  {backend}: {row['per_task_ms']:.2f} ms per task "
            f"(start-up {row['startup_s']:.1f} s)"
        )
    first_row = rows[runs[0]]
    per_patient = first_row["compute_s"] / first_row["patients"]
    print(f"\n1,000 patients at {per_patient:.1f} s of one core each (measured):")
    for cores in (2, 16, 64, 256):
        core_hours = 1000 * per_patient / 3600
        hours = core_hours / cores
        print(f"  {cores:>3} cores: {hours:.2f} h ({core_hours:.1f} core-h)")


if __name__ == "__main__":
    main()
