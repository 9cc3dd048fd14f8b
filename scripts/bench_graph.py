"""Benchmark: scene-graph extraction (slice + graph) throughput on one core.

Prints ``N graphs/s`` beside the goal (>= 2,000 on one core): the median over
``--runs`` timed calls of ``GraphExtractor.extract_at_poses`` on ``--poses`` probe
poses (default 256 x 256 grid, default extraction config), single-threaded
(NUMBA_NUM_THREADS=1 and one BLAS / OpenMP thread, set before numba / numpy
load).  The first call, which loads or compiles the numba kernels, is not timed.

Volume: synthetic patient 0 of seed 0 at 1.5 mm (``sono_drake.anatomy.synthetic``).
Poses: face on the anterior skin at random x, z over the abdomen (found by marching
posteriorly along -y_B to the first body voxel), beam tilted randomly around -y_B
(~17 deg std), array direction uniformly random about the beam, so the cache
behaviour is that of scattered poses, not of a smooth trajectory.

``--baseline`` also times a plain numpy path (``LabelVolume.lookup`` gather, then
per node scipy.ndimage labelling and numpy bbox / centroid, per pair a brute-force
boundary distance), the project's reference point (~120 graphs/s).

Usage: python scripts/bench_graph.py [--poses 2000] [--runs 7] [--baseline]
"""

from __future__ import annotations

import os

for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_name] = "1"
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

# docs/benchmarks.md's goal for this figure.
GOAL = "goal >= 2,000 graphs/s on one core"


def anterior_poses(volume, count: int, seed: int) -> np.ndarray:
    """(count, 4, 4) probe poses on the anterior skin (module docstring)."""
    from sono_drake.imaging.poses import pose_looking_along

    rng = np.random.default_rng(seed)
    lower, upper = volume.bounds_B()
    ys = np.arange(upper[1], lower[1], -0.001)
    poses = []
    while len(poses) < count:
        x, z = rng.uniform(-0.11, 0.11), rng.uniform(-0.10, 0.10)
        line = np.stack([np.full_like(ys, x), ys, np.full_like(ys, z)], axis=1)
        inside = volume.inside_body(line)
        if not inside.any():
            continue
        beam = np.array([0.0, -1.0, 0.0]) + rng.normal(0.0, 0.3, 3)
        angle = rng.uniform(0.0, np.pi)
        lateral = np.array([np.cos(angle), 0.0, np.sin(angle)])
        poses.append(pose_looking_along(line[np.argmax(inside)], beam, lateral))
    return np.array(poses)


def baseline_extract(volume, X_BP, probe, schema, config):
    """Plain numpy / scipy extraction of one pose (for reference only)."""
    from scipy import ndimage
    from scipy.spatial.distance import cdist

    points = probe.grid_points_P @ X_BP[:3, :3].T + X_BP[:3, 3]
    image = np.where(probe.sector_mask, volume.lookup(points), 0)
    row_mm, col_mm = probe.pixel_size_mm
    n = schema.num_nodes
    presence = np.zeros(n, bool)
    attributes = np.zeros((n, 8))
    boundaries = {}
    for k in range(n):
        mask = image == k + 1
        area = int(mask.sum())
        if area < config.presence_min_pixels:
            continue
        presence[k] = True
        parts, _ = ndimage.label(mask, structure=np.ones((3, 3)))
        sizes = np.bincount(parts.ravel())[1:]
        rows, cols = np.nonzero(mask)
        attributes[k] = [
            max(1, int((sizes >= config.component_min_pixels).sum())),
            cols.min() / probe.cols,
            rows.min() / probe.rows,
            (cols.max() - cols.min() + 1) / probe.cols,
            (rows.max() - rows.min() + 1) / probe.rows,
            (cols.mean() + 0.5) / probe.cols,
            (rows.mean() + 0.5) / probe.rows,
            area / probe.sector_pixel_count,
        ]
        edge = mask & ~ndimage.binary_erosion(mask)
        boundaries[k] = np.argwhere(edge) * [row_mm, col_mm]
    distances = {}
    for i, j in schema.pairs:
        if presence[i] and presence[j]:
            distances[i, j] = cdist(boundaries[i], boundaries[j]).min()
    return presence, attributes, distances


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--poses", type=int, default=2000, help="poses per timed call")
    parser.add_argument("--runs", type=int, default=7, help="timed calls (median)")
    parser.add_argument("--seed", type=int, default=0, help="pose sampling seed")
    parser.add_argument(
        "--baseline", action="store_true", help="also time the plain numpy path"
    )
    args = parser.parse_args(argv)
    if args.poses < 1 or args.runs < 1:
        parser.error("--poses and --runs must be >= 1")

    from sono_drake.anatomy.synthetic import generate_patient
    from sono_drake.graph.extract import GraphExtractor

    volume = generate_patient(seed=0, index=0, spacing_mm=1.5).volume
    poses = anterior_poses(volume, args.poses, args.seed)
    extractor = GraphExtractor()
    grid = f"{extractor.probe.rows} x {extractor.probe.cols}"
    print(
        f"volume {volume.shape} at 1.5 mm, {len(poses)} poses, grid {grid}, "
        f"{extractor.probe.sector_pixel_count} sector pixels, "
        f"{platform.processor() or platform.machine()}"
    )
    extractor.extract_at_poses(volume, poses[:4])  # numba load / compile: untimed
    rates = []
    for _ in range(args.runs):
        start = time.perf_counter()
        graphs = extractor.extract_at_poses(volume, poses)
        rates.append(len(poses) / (time.perf_counter() - start))
    print(
        f"runs: {', '.join(f'{r:.0f}' for r in rates)} graphs/s; "
        f"mean {graphs.presence.sum(1).mean():.2f} nodes and "
        f"{graphs.relations.sum(1).mean():.1f} relations per graph"
    )
    if args.baseline:
        count = min(50, len(poses))
        start = time.perf_counter()
        for X in poses[:count]:
            baseline_extract(
                volume, X, extractor.probe, extractor.schema, extractor.config
            )
        baseline = count / (time.perf_counter() - start)
        print(f"baseline (numpy gather + per-node loop): {baseline:.0f} graphs/s")
    print(f"{np.median(rates):.0f} graphs/s ({GOAL})")


if __name__ == "__main__":
    main()
