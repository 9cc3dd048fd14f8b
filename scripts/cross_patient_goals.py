"""Which goal graphs does ``--goals other`` give each test patient, and can its
anatomy show them?

``sono-drake eval-navigation --goals other`` conditions test patient i's trials on
training patient (i mod n_train)'s goal graphs (``evaluation.navigation.
used_goal_set``) and still measures the final error to the test patient's OWN
target views.  Per test patient and target this prints:

- the organs of its own goal graphs and of the paired patient's;
- of the test patient's dataset waypoints (every trajectory of the test split on
  that patient, to either target), the share whose exact graph matches each goal
  set (d_goal <= tau) and the lowest d_goal: 0 % means no pose along the
  dataset's paths on this body shows the graph.  It is evidence, not a bound:
  the planner may find a matching pose off those paths;
- with ``--trials`` (a run's navigation_trials.json, any ``--goals``), per
  horizon: successes / trials, the median final error of the successes (mm, to
  the patient's own target views) and the median lowest observed d_goal of the
  failures; for a ``--goals others`` run also the successes per target and
  goal patient (whose goal graphs transfer to the test anatomies).

  python scripts/cross_patient_goals.py out/dataset \\
      [--trials out/nav_other/navigation_trials.json] [--planner world_model]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

GRAPH_ARRAYS = ("presence", "attributes", "pair_features", "relations")


def patient_waypoints(trajectories: np.ndarray, patient: int) -> np.ndarray:
    """Waypoint indices of every trajectory of ``patient`` (trajectories (T, 7):
    offset, length, patient, ...)."""
    rows = np.asarray(trajectories, np.int64)
    rows = rows[rows[:, 2] == patient]
    if not len(rows):
        return np.zeros(0, np.int64)
    return np.concatenate([np.arange(o, o + n) for o, n in rows[:, :2]])


def match_summary(distances: np.ndarray, tau: float) -> dict:
    """{share (%), count, min} of d_goal values at or below tau."""
    d = np.asarray(distances, float)
    if not len(d):
        return {"share": 0.0, "count": 0, "min": float("nan")}
    hits = int((d <= tau).sum())
    return {"share": 100.0 * hits / len(d), "count": hits, "min": float(d.min())}


def trial_table(trials: list[dict]) -> dict:
    """{(target, patient): {successes, trials, final_error_mm, failed_best_d}}:
    the median final error of the successes and the median lowest observed
    d_goal of the failures (nan where there are none)."""
    groups: dict = {}
    for record in trials:
        groups.setdefault((record["target"], record["patient"]), []).append(record)
    out = {}
    for key, records in sorted(groups.items()):
        won = [r for r in records if r["success"]]
        lost = [r for r in records if not r["success"]]
        out[key] = {
            "successes": len(won),
            "trials": len(records),
            "final_error_mm": float(np.median([r["final_error_mm"] for r in won]))
            if won
            else float("nan"),
            "failed_best_d": float(np.median([r["best_goal_distance"] for r in lost]))
            if lost
            else float("nan"),
        }
    return out


def goal_patient_table(trials: list[dict]) -> dict:
    """{(target, goal patient): (successes, trials)} (records without a
    ``goal_patient``: the navigated patient's own goals)."""
    out: dict = {}
    for record in trials:
        key = (record["target"], record.get("goal_patient", record["patient"]))
        won, total = out.get(key, (0, 0))
        out[key] = (won + bool(record["success"]), total + 1)
    return dict(sorted(out.items()))


def _organs(goals, names) -> str:
    sets = sorted({"+".join(names[i] for i in np.flatnonzero(p)) for p in goals})
    return " | ".join(sets) or "-"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument("dataset", type=Path, help="sono-drake dataset folder")
    parser.add_argument("--trials", type=Path, help="a run's navigation_trials.json")
    parser.add_argument(
        "--planner",
        default="world_model",
        help="whose records --trials reads (default world_model)",
    )
    args = parser.parse_args(argv)

    from sono_drake.data.store import DatasetSplit, dataset_sensing, read_manifest
    from sono_drake.errors import SonoDrakeError
    from sono_drake.evaluation.navigation import (
        NavigationConfig,
        _goal_batch,
        used_goal_set,
    )
    from sono_drake.graph.anatomy_graph import GraphBatch
    from sono_drake.graph.distance import batch_goal_distance

    trials = None
    if args.trials is not None:
        try:
            trials = json.loads(args.trials.read_text())[args.planner]
        except (OSError, ValueError, KeyError, TypeError) as error:
            parser.error(f"{args.trials}: no {args.planner} trials ({error})")
        needed = {"target", "patient", "success"}
        if not isinstance(trials, dict) or not all(
            isinstance(records, list)
            and all(isinstance(r, dict) and needed <= set(r) for r in records)
            for records in trials.values()
        ):
            parser.error(
                f"{args.trials}: {args.planner} is not a {{horizon: [trial records]}} "
                "(give navigation_trials.json, not navigation.json)"
            )
    try:
        manifest = read_manifest(args.dataset)
        splits = {s: DatasetSplit(args.dataset, s) for s in ("train", "test")}
    except SonoDrakeError as error:
        parser.error(f"{args.dataset}: not a built dataset ({error})")
    schema = dataset_sensing(manifest).schema
    names = schema.node_names
    tau = float(manifest["tau"]["tau"])
    test, targets = splits["test"], manifest["targets"]
    patients = manifest["splits"]["test"]["patients"]
    trains = manifest["splits"]["train"]["patients"]
    other = NavigationConfig(goals="other")

    tables = {} if trials is None else {h: trial_table(t) for h, t in trials.items()}
    print(f"tau {tau:.4f}; waypoints: the test split's trajectories on each patient")
    for p, patient in enumerate(patients):
        rows = patient_waypoints(test.trajectories, p)
        states = GraphBatch(
            *[np.asarray(getattr(test, a))[rows] for a in GRAPH_ARRAYS], schema=schema
        )
        for organ, target in enumerate(targets):
            own_set = p * len(targets) + organ
            _, other_set = used_goal_set(manifest, other, p, organ)
            paired = trains[other_set // len(targets)]
            print(f"\n{patient} {target} ({len(rows)} waypoints)")
            for label, split, index in (
                ("own", test, own_set),
                (f"other ({paired})", splits["train"], other_set),
            ):
                goals = _goal_batch(split, index, schema)
                if not len(goals.presence) or not len(rows):
                    print(f"  {label:22s} no goal graphs or no waypoints")
                    continue
                m = match_summary(batch_goal_distance(states, goals), tau)
                print(
                    f"  {label:22s} {_organs(goals.presence, names)}\n"
                    f"  {'':22s} waypoints matching: {m['share']:.2f} % "
                    f"({m['count']}), lowest d_goal {m['min']:.3f}"
                )
            for horizon, table in tables.items():
                row = table.get((target, patient))
                if row is not None:
                    error, best = row["final_error_mm"], row["failed_best_d"]
                    print(
                        f"  trials {horizon}: {row['successes']}/{row['trials']}; "
                        "successes' final error "
                        + ("-" if np.isnan(error) else f"{error:.1f} mm")
                        + " (median); failures' lowest d_goal "
                        + ("-" if np.isnan(best) else f"{best:.3f}")
                        + " (median)"
                    )
    for horizon, records in ({} if trials is None else trials).items():
        by_goals = goal_patient_table(records)
        if len({g for _, g in by_goals}) <= len(patients):
            continue  # own or one paired patient each: the rows above say it
        print(f"\nsuccesses per goal patient, {horizon}:")
        for target in targets:
            cells = [
                f"{g} {won}/{total}"
                for (t, g), (won, total) in by_goals.items()
                if t == target
            ]
            print(f"  {target}: " + ", ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
