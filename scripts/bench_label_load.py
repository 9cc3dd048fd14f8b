"""Benchmark: time and peak memory of loading a fine label map and meshing its skin.

A CT's native grid (0.7-0.8 mm in-plane) holds 5-10x the voxels of the default
cohort's 1.5 mm, so what a load costs per voxel decides whether a real map fits.
This writes synthetic patient 0 of seed 0 at ``--spacing-mm`` (default 0.75) as a
uint8 NIfTI file in a temporary folder, then, in a fresh process each (so that one
peak does not hide the next):

- ``load``: ``load_label_volume`` (ids, node labels, body hull);
- ``load + skin``: the same, then ``BodySurface.from_volume`` without the cache.

Printed per step: wall time (median over ``--repeats``), the process's peak
resident memory, and that peak less the interpreter's own (the imports) per voxel.

  python scripts/bench_label_load.py [--spacing-mm 0.75] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = r"""
import json, resource, sys, time
from sono_drake.anatomy.nifti import load_label_volume
from sono_drake.anatomy.surface import BodySurface

def peak():
    # VmHWM: this process's own peak (ru_maxrss can carry the parent's over exec).
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

baseline = peak()
start = time.perf_counter()
volume = load_label_volume(sys.argv[1])
if sys.argv[2] == "skin":
    BodySurface.from_volume(volume, use_cache=False)
print(json.dumps({
    "seconds": time.perf_counter() - start,
    "peak": peak(),
    "baseline": baseline,
    "voxels": int(volume.labels.size),
    "shape": list(volume.shape),
}))
"""


def measure(path: Path, step: str) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(path), step],
        check=False,
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        sys.exit(
            f"bench_label_load: the {step} step failed (exit {done.returncode}):\n"
            + done.stderr[-2000:]
        )
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--spacing-mm", type=float, default=0.75, help="voxel size (default 0.75)"
    )
    parser.add_argument("--repeats", type=int, default=3, help="default 3")
    args = parser.parse_args(argv)
    from sono_drake.anatomy.synthetic import MAX_SPACING_MM, MIN_SPACING_MM

    if not MIN_SPACING_MM <= args.spacing_mm <= MAX_SPACING_MM or args.repeats < 1:
        parser.error(
            f"--spacing-mm must lie in {MIN_SPACING_MM:g}..{MAX_SPACING_MM:g} and "
            "--repeats >= 1"
        )

    from sono_drake.anatomy.nifti import save_label_map
    from sono_drake.anatomy.synthetic import generate_patient

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "labels.nii.gz"
        patient = generate_patient(0, 0, args.spacing_mm)
        save_label_map(path, patient.ids, patient.affine_mm)
        del patient
        for step, name in (("load", "load"), ("skin", "load + skin")):
            runs = [measure(path, step) for _ in range(args.repeats)]
            voxels = runs[0]["voxels"]
            peak = float(np.median([r["peak"] for r in runs]))
            extra = float(np.median([r["peak"] - r["baseline"] for r in runs]))
            print(
                f"{name}: {np.median([r['seconds'] for r in runs]):.1f} s, peak "
                f"{peak / 2**20:.0f} MB ({extra / voxels:.1f} bytes per voxel beyond "
                f"the imports), {voxels / 1e6:.1f} M voxels {tuple(runs[0]['shape'])} "
                f"at {args.spacing_mm:g} mm"
            )


if __name__ == "__main__":
    main()
