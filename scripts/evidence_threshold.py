"""How near a target view is a view that nearly matches the goal graphs?

For every waypoint of a dataset's TRAINING trajectories: its observed d_goal
against the trajectory's goal set (``goal_distance.npy``) and the distance of its
face centre from the nearest of that goal set's target-view positions.  For each
scale k it prints the share of waypoints with d_goal <= k x tau and how far those
lie from a target view (median, 90th / 95th / 99th percentile, max; mm).  This
is what ``PlannerConfig.evidence_tau_scale`` rests on: an observed view with
d_goal <= k x tau moves the centre of the planner's prior rules to where it was
seen, so at the chosen k such views must lie well inside the goal radius
(``prior_goal_radius_mm``) of a target view.  Test patients are never read.

  python scripts/evidence_threshold.py out/dataset [--scales 1 1.5 2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

PERCENTILES = (50, 90, 95, 99, 100)
# The training split's arrays this script reads (sono_drake/data/store.py).
FILES = ("trajectories", "goal_distance", "poses", "goal_poses", "goal_mask")


def view_distance_table(
    trajectories: np.ndarray,
    goal_distance: np.ndarray,
    positions: np.ndarray,
    goal_positions: np.ndarray,
    goal_mask: np.ndarray,
    tau: float,
    scales,
) -> list[dict]:
    """Rows {scale, share, count, mm: {percentile: distance}} (distance in mm).

    trajectories (T, 7) as the dataset stores them (offset, length, ..., goal set
    in the last column); goal_distance (W,); positions (W, 3) face centres (m);
    goal_positions (G, M, 3); goal_mask (G, M).  A trajectory whose goal set has
    no view (its mask all false) is left out.
    """
    nearest = np.full(len(goal_distance), np.nan)
    for offset, length, *_, goal in np.asarray(trajectories, np.int64):
        views = goal_positions[goal][goal_mask[goal]]
        if len(views) == 0:
            continue
        span = slice(offset, offset + length)
        gaps = np.linalg.norm(positions[span, None] - views[None], axis=2)
        nearest[span] = 1e3 * gaps.min(1)
    covered = np.isfinite(nearest)
    d, nearest = np.asarray(goal_distance)[covered], nearest[covered]
    rows = []
    for k in scales:
        chosen = d <= k * tau
        mm = (
            {p: float(np.percentile(nearest[chosen], p)) for p in PERCENTILES}
            if chosen.any()
            else {}
        )
        rows.append(
            {
                "scale": float(k),
                "count": int(chosen.sum()),
                "share": float(chosen.mean()) if len(d) else 0.0,
                "mm": mm,
            }
        )
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="sono-drake dataset folder")
    parser.add_argument(
        "--scales",
        type=float,
        nargs="+",
        default=[1.0, 1.25, 1.5, 2.0, 2.5, 3.0],
        help="evidence thresholds tried, in units of tau (default 1 1.25 1.5 2 2.5 3)",
    )
    args = parser.parse_args(argv)
    from sono_drake.data.store import read_manifest
    from sono_drake.errors import SonoDrakeError

    try:
        tau = float(read_manifest(args.dataset)["tau"]["tau"])
    except (KeyError, TypeError, ValueError, SonoDrakeError) as error:
        parser.error(f"{args.dataset} is not a built dataset ({error})")
    train = args.dataset / "train"
    missing = [f"{name}.npy" for name in FILES if not (train / f"{name}.npy").is_file()]
    if missing:
        parser.error(f"{train}: missing {', '.join(missing)}; rebuild the dataset")
    try:
        arrays = {name: np.load(train / f"{name}.npy", mmap_mode="r") for name in FILES}
    except (OSError, ValueError, EOFError) as error:
        parser.error(f"{train}: not readable .npy arrays ({error})")
    rows = view_distance_table(
        arrays["trajectories"],
        arrays["goal_distance"],
        np.asarray(arrays["poses"][:, :3, 3]),
        np.asarray(arrays["goal_poses"][:, :, :3, 3]),
        np.asarray(arrays["goal_mask"], bool),
        tau,
        args.scales,
    )
    print(f"training waypoints of {args.dataset}, tau {tau:.4f}")
    print("  k x tau   share    distance to the nearest target view (mm)")
    print("                     median   p90    p95    p99    max")
    for row in rows:
        mm = row["mm"]
        cells = "  ".join(f"{mm[p]:5.1f}" for p in PERCENTILES) if mm else "-"
        print(f"  {row['scale']:5.2f}   {100 * row['share']:5.1f} %   {cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
