"""The kinematic twin of a phantom-trials run: the same trials without the robot.

For every trial folder of ``sono-drake trials --out DIR`` this runs the kinematic
navigation environment (planning/kinematic_env.py: exact execution, no arm) from
the trial's own start pose on the same patient, target, checkpoint, planner
settings and observation-noise level (its own noise draws), all trials planned
in one batch at the trial's execution horizon, and
prints the Drake outcome beside the kinematic one.  From the MCAP log it also
reads how far the desired probe pose turned about its axis from the start pose
(min..max, degrees) and the share of the scanning time it spent within 1 degree
of either end: a trial that spends its budget there is held by the wrist's twist
range, not by the planner.  A gap between the two columns is what the robot adds
(its wrist range, joint limits, tracking, contact); the kinematic rates of
``sono-drake eval-navigation`` come from other starts.  A trial the trials run
could not pose (its summary.json says not_run) is listed as not run; a folder that
cannot be read or set up here is one FAILED line (exit code 1), the others go on.

  python scripts/kinematic_twin.py out/trials [--json twin.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from types import SimpleNamespace


def twist_trace(log_path: Path, start_s: float = 2.0):
    """(min, max, share near an end) of the desired pose's twist about the probe
    axis from the desired pose at ``start_s`` (deg; MCAP ``/probe/pose_desired``),
    None without a log."""
    import numpy as np

    from sono_drake.logs.mcap_read import pose_matrix, read_protobuf_topic
    from sono_drake.planning.closed_loop import twist_angle

    if not log_path.is_file():
        return None
    messages = read_protobuf_topic(log_path, "/probe/pose_desired")
    if not messages:
        return None
    times = np.array([t for t, _ in messages])
    poses = [pose_matrix(m.pose.orientation, m.pose.position) for _, m in messages]
    reference = poses[int(np.argmin(np.abs(times - start_s)))]
    twist = np.degrees([twist_angle(X, reference) for X in poses])[times > start_s]
    if len(twist) == 0:
        return None
    low, high = float(twist.min()), float(twist.max())
    near = (np.abs(twist - low) < 1.0) | (np.abs(twist - high) < 1.0)
    return low, high, float(near.mean())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="The twist share is only meaningful when the twist range is wider "
        "than a few degrees.",
    )
    parser.add_argument("trials_dir", help="a `sono-drake trials --out` folder")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="skin/mesh cache (default: $SONO_DRAKE_CACHE, else ~/.cache/sono_drake)",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args(argv)

    import numpy as np
    import torch
    from tqdm import tqdm

    from sono_drake.errors import SonoDrakeError
    from sono_drake.evaluation.navigation import run_planner_trials
    from sono_drake.planning.kinematic_env import KinematicEnv
    from sono_drake.planning.observation_noise import observation_model
    from sono_drake.sim.navigation import prepare_navigation
    from sono_drake.sim.scenario import scenario_from_yaml

    torch.set_num_threads(args.threads)
    root = Path(args.trials_dir)
    folders = (
        sorted(p for p in root.glob("trial_*") if (p / "summary.json").is_file())
        if root.is_dir()
        else []
    )
    if not folders:
        print(f"error: no trial folders with a summary.json in {root}", file=sys.stderr)
        return 2
    groups: dict[tuple, list] = {}
    rows = []
    skipped = []  # (folder name, why): not run by the trials, or failing here
    failed = 0
    for folder in tqdm(folders, desc="set-up", unit="trial"):
        try:
            summary = json.loads((folder / "summary.json").read_text())
            if summary.get("not_run"):  # sono_drake/sim/trials.py: not posed there
                skipped.append((folder.name, f"not run: {summary.get('reason')}"))
                continue
            scenario = scenario_from_yaml(
                (folder / "scenario.yaml").read_text(), folder.name
            )
            X_start = np.asarray(summary["X_BP_start"], float)
            setup = prepare_navigation(
                scenario, cache_dir=args.cache_dir, X_BP_start=X_start
            )
            patient = setup.patient
            env = KinematicEnv(
                patient.scene,
                patient.goals,
                patient.tau,
                patient.history,
                budget=scenario.navigation.budget,
                prior_C=patient.prior_C,
                # The trial's perception noise (its own draws, from the trial's
                # seed: not the Drake run's), so noise is not put on the robot.
                observe=observation_model(scenario.navigation.observation_noise),
                rng=np.random.default_rng(scenario.random_seed),
            )
            env.reset(X_start)
            row = {
                "trial": folder.name,
                "drake": summary["outcome"],
                "drake_actions": summary["actions"],
                "twist_deg": twist_trace(folder / "log.mcap"),
            }
        except (OSError, KeyError, ValueError, SonoDrakeError) as error:
            reason = " ".join(str(error).split()) or "-"
            skipped.append((folder.name, f"FAILED: {type(error).__name__}: {reason}"))
            failed += 1
            continue
        rows.append(row)
        key = (
            str(setup.checkpoint_dir),
            scenario.navigation.execute_steps,
            setup.planner_config,
        )
        groups.setdefault(key, []).append((row, env, setup.imaginer))
    for (_, horizon, config), members in groups.items():
        envs = [env for _, env, _ in members]
        specs = [SimpleNamespace(index=i) for i in range(len(envs))]
        with tqdm(total=len(envs), desc="kinematic twin", unit="trial") as bar:

            def progress(done: int) -> None:
                bar.update(done - bar.n)

            run_planner_trials(
                specs,
                envs,
                members[0][2],
                envs[0].tau,
                horizon,
                config,
                seed=0,
                progress=progress,
            )
        for row, env, _ in members:
            row["kinematic"] = "goal_reached" if env.success else "no_goal"
            row["kinematic_actions"] = int(env.actions)
    print(f"{'trial':26s} {'drake':14s} {'kinematic':14s} twist from start (deg)")
    for r in rows:
        twist = (
            f"{r['twist_deg'][0]:6.1f} .. {r['twist_deg'][1]:5.1f}, "
            f"{100 * r['twist_deg'][2]:3.0f} % at an end"
            if r["twist_deg"]
            else "-"
        )
        print(
            f"{r['trial']:26s} {r['drake']:12s}{r['drake_actions']:4d} "
            f"{r['kinematic']:12s}{r['kinematic_actions']:4d}  {twist}"
        )
    for name, why in skipped:
        print(f"{name:26s} {why}")
    wins = sum(r["drake"] == "goal_reached" for r in rows)
    twins = sum(r["kinematic"] == "goal_reached" for r in rows)
    print(f"successes: Drake {wins}/{len(rows)}, kinematic twin {twins}/{len(rows)}")
    if args.json:
        from sono_drake.atomic import atomic_write_json

        atomic_write_json(args.json, rows)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
