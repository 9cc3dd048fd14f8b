"""Closed-loop navigation of a checkpoint on a dataset's test patients, the paper's
Table II protocol (sono_drake/evaluation/navigation.py pins every definition):
starts drawn with the dataset's start-region rule, spread over the test patients;
the recursive-imagination planner (world_model), its perfect-imagination bound
(oracle) and model-free baselines (greedy, random) in the same kinematic
environment; execute h = 1, 5, 10 planned steps before replanning; budget 150
actions; success only on an observed goal match; near / far split at the median d0
of the training trajectories.

Writes DIR/navigation.json, DIR/navigation_trials.json, DIR/navigation_config.json,
DIR/navigation.md (beside the paper's Table II, with the successes' mean d0, their
executed path, SPL and the dataset's own reference paths), DIR/navigation_paths.png,
DIR/navigation_success.png and DIR/navigation_efficiency.png (executed path vs
d0).  --checkpoint defaults to the shipped
models/checkpoints/small when it exists.  Example:

  sono-drake eval-navigation --dataset out/dataset --out out/navigation \\
      --planner world_model oracle greedy random --trials 120 --execute 1 5 10

Beyond the paper: --goals other conditions on one training patient's goal graphs,
--goals others on each training patient's in turn (every pairing measured);
--observation-noise 0 0.1 0.2 corrupts every observed graph (the noise model of
sono_drake/planning/observation_noise.py) and adds a sweep table (success per
level), DIR/navigation_noise.json, DIR/navigation_noise_trials.json and
DIR/navigation_noise.png.  navigation.md also says where the failed trials
ended, per level: near a view, past an exact match that a noisy observation
missed.

Choosing planner settings: --patients train navigates the TRAINING patients
instead (same protocol; each patient's atlas prior leaves its own views out), so
settings can be compared without looking at the test patients.  Its rates are
optimistic (the model has seen those anatomies); only the test run is the table.
--prior-shift-mm D displaces each trial's atlas prior by D mm (an atypical anatomy,
whose target lies D mm from where the training patients' lie), on any patients.

Every PlannerConfig field has its flag (--persist-actions, --local-tau-scale, ...;
listed below): --local-tau-scale 0 switches off the local search near an observed
near-match (sono_drake/planning/local_search.py), --local-actions bounds it.

--backend ray [--ray-address ADDR] runs the groups on a Ray cluster
(docs/scaling.md); navigation.json is the same as on the local pool.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sono_drake.commands import (
    add_backend_arguments,
    backend_workers,
    check_backend_arguments,
    field_flags,
    flag_words,
    time_limit,
)
from sono_drake.planning.prior_bank import PRIORS

# Seconds one kinematic trial may take (--time-limit): a trial takes about a
# second of one core, an oracle trial a few.
TRIAL_TIME_LIMIT_S = 600.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint folder (default: models/checkpoints/small when shipped)",
    )
    parser.add_argument("--dataset", required=True, help="SG-pose dataset folder")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument(
        "--trials", type=int, default=120, help="trials per target (default 120)"
    )
    parser.add_argument(
        "--execute",
        type=int,
        nargs="+",
        default=[1, 5, 10],
        help="execution horizons h (default 1 5 10)",
    )
    parser.add_argument(
        "--planner",
        nargs="+",
        default=["world_model"],
        choices=["world_model", "oracle", "greedy", "random"],
        help="planners to run (default world_model)",
    )
    parser.add_argument(
        "--goals",
        choices=["own", "other", "others"],
        default="own",
        help="goal graphs of the test patient (own, default), of one training "
        "patient (other: test patient i gets training patient i mod n_train) or "
        "of the training patients in turn, trial by trial (others)",
    )
    parser.add_argument(
        "--patients",
        choices=["test", "train"],
        default="test",
        help="patients navigated: the held-out test patients (default) or the "
        "training ones, to choose planner settings without the test patients "
        "(optimistic rates: the model has seen them)",
    )
    parser.add_argument(
        "--observation-noise",
        type=float,
        nargs="+",
        default=[0.0],
        metavar="P",
        help="perception-noise levels in [0, 1]; the first fills navigation.json, "
        "several give a sweep (e.g. 0 0.1 0.2; default 0)",
    )
    parser.add_argument(
        "--prior-shift-mm",
        type=float,
        default=0.0,
        metavar="MM",
        help="stress test for an atypical anatomy: displace every trial's atlas "
        "prior this far (mm) in a seeded direction of the coronal plane, as if "
        "the patient's target lay that far from the training patients' "
        "(default 0: the protocol)",
    )
    parser.add_argument(
        "--prior",
        choices=PRIORS,
        default="atlas",
        help="target prior of the planner's prior rules: atlas = the training "
        "patients' mean target-view position; retrieval = where training views "
        "that look like the trial's goal graphs were seen; auto = atlas unless "
        "the retrieved prior lies beyond the default goal radius (90 mm) from it "
        "(sono_drake/planning/prior_bank.py; default atlas)",
    )
    parser.add_argument(
        "--budget", type=int, default=150, help="actions per trial (default 150)"
    )
    parser.add_argument(
        "--tau",
        type=float,
        default=None,
        help="goal-match threshold tau (default: the dataset manifest's); set the "
        "model's dataset's tau when navigating a dataset built for validation",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes over (planner, horizon, noise) groups; with more workers "
        "than groups each group's trials are split among them (default 1; with "
        "--backend ray: all the cluster's CPUs)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads per worker (default: torch's own with one worker; "
        "with several, this machine's CPUs shared among them)",
    )
    parser.add_argument(
        "--cache-dir",
        default=None,
        help="skin-mesh cache (default: $SONO_DRAKE_CACHE, else ~/.cache/sono_drake)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="SECONDS",
        help="wall-clock seconds per trial: a group of N trials (one planner, "
        "horizon and noise level, or a worker's share of one) still running after "
        "600 + N x SECONDS is stopped, and the evaluation fails naming it once "
        f"the other groups are done (0: no limit; default {TRIAL_TIME_LIMIT_S:g})",
    )
    add_backend_arguments(parser)
    _add_planner_arguments(parser)


def _add_planner_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per PlannerConfig field (--max-states, --skin-band-mm, ...); an
    unset flag keeps the PlannerConfig default."""
    from dataclasses import fields

    from sono_drake.planning.planner import PlannerConfig

    group = parser.add_argument_group(
        "planner", "PlannerConfig overrides (sono_drake/planning/planner.py)"
    )
    defaults = PlannerConfig()
    comments = field_comments(PlannerConfig)
    for item in fields(PlannerConfig):
        if item.name == "random_seed":  # --seed seeds the planner
            continue
        default = getattr(defaults, item.name)
        boolean = isinstance(default, bool)
        what = comments.get(item.name, "").replace("%", "%%")  # argparse formats
        group.add_argument(
            "--" + item.name.replace("_", "-"),
            dest=f"planner_{item.name}",
            type=_boolean if boolean else type(default),
            default=None,
            metavar="true|false" if boolean else "VALUE",
            help=(f"{what} " if what else "")
            + f"(PlannerConfig.{item.name}, default {default})",
        )


def field_comments(cls) -> dict[str, str]:
    """The first sentence of the comment above each field of a dataclass, from its
    source ({} when the source cannot be read, e.g. in a zipped install); a field
    on the line right after another shares that one's comment."""
    import inspect
    import re

    try:
        lines = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return {}
    comments: dict[str, str] = {}
    block: list[str] = []
    last = ""
    for line in lines:
        text = line.strip()
        if text.startswith("#"):
            block.append(text.lstrip("#").strip())
            continue
        field = re.match(r"([a-z_][a-z0-9_]*)\s*:", text)
        if field and block:
            words = " ".join(block)
            # Up to the first full stop that ends a sentence: before a capital, a
            # digit or the end (not "e.g.", "i.e." or "0.5").
            end = re.search(r"(?<!e\.g)(?<!i\.e)\.(?=\s+[A-Z0-9(`]|$)", words)
            comments[field.group(1)] = last = words[: end.start() + 1] if end else words
        elif field and last:
            comments[field.group(1)] = last
        else:
            last = ""
        block = []
    return comments


def _boolean(text: str) -> bool:
    """true / false (also yes / no, on / off, 1 / 0) for a boolean flag's value
    (``bool("False")`` would be True)."""
    value = text.strip().lower()
    if value in ("true", "yes", "on", "1"):
        return True
    if value in ("false", "no", "off", "0"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def planner_config(args: argparse.Namespace):
    """The PlannerConfig of the parsed flags (ValueError for a bad value)."""
    from dataclasses import fields

    from sono_drake.planning.planner import PlannerConfig

    overrides = {
        item.name: getattr(args, f"planner_{item.name}")
        for item in fields(PlannerConfig)
        if getattr(args, f"planner_{item.name}", None) is not None
    }
    return PlannerConfig(**overrides)


# The NavigationConfig fields a flag sets.
_NAVIGATION_FIELDS = (
    "trials",
    "execute",
    "planners",
    "budget",
    "seed",
    "goals",
    "patients",
    "observation_noise",
    "tau",
    "prior_shift_mm",
    "prior",
)


def config_flags() -> dict[str, str]:
    """``PlannerConfig.x_y`` / ``NavigationConfig.x_y`` -> the flag that sets it."""
    from dataclasses import fields

    from sono_drake.planning.planner import PlannerConfig

    planner = [f.name for f in fields(PlannerConfig) if f.name != "random_seed"]
    return {  # --seed seeds the planner; --planner names the planners
        **field_flags("PlannerConfig", planner),
        **field_flags(
            "NavigationConfig", _NAVIGATION_FIELDS, {"planners": "--planner"}
        ),
    }


def main(args: argparse.Namespace) -> int:
    check_backend_arguments(args)
    from sono_drake.commands.outputs import check_cache_dir
    from sono_drake.evaluation.navigation import (
        NavigationConfig,
        NavigationEvalError,
        default_checkpoint,
        evaluate_navigation,
    )

    for name in ("trials", "budget", "threads", "workers"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise NavigationEvalError(f"--{name} must be >= 1")
    if min(args.execute) < 1:
        raise NavigationEvalError("--execute horizons must be >= 1")
    limit = time_limit(args, TRIAL_TIME_LIMIT_S)
    if not all(0.0 <= p <= 1.0 for p in args.observation_noise):
        raise NavigationEvalError("--observation-noise levels must lie in [0, 1]")
    try:
        planner = planner_config(args)
    except ValueError as error:
        raise NavigationEvalError(flag_words(str(error), config_flags())) from None
    checkpoint = args.checkpoint
    if checkpoint is None:
        checkpoint = default_checkpoint()
    try:
        config = NavigationConfig(
            trials=args.trials,
            execute=tuple(dict.fromkeys(args.execute)),
            planners=tuple(dict.fromkeys(args.planner)),
            budget=args.budget,
            seed=args.seed,
            goals=args.goals,
            patients=args.patients,
            observation_noise=tuple(dict.fromkeys(args.observation_noise)),
            tau=args.tau,
            prior_shift_mm=args.prior_shift_mm,
            prior=args.prior,
            planner=planner,
        )
    except ValueError as error:
        raise NavigationEvalError(flag_words(str(error), config_flags())) from None
    check_cache_dir(args.cache_dir)  # the driver meshes the training patients too
    result = evaluate_navigation(
        checkpoint,
        args.dataset,
        args.out,
        config,
        cache_dir=args.cache_dir,
        threads=args.threads,
        workers=backend_workers(args),
        progress=not args.no_progress,
        backend=args.backend,
        ray_address=args.ray_address,
        time_limit=limit,
    )
    for planner, targets in result.items():
        for target, horizons in targets.items():
            cells = ", ".join(
                f"{key.replace('execute_', 'h=')}: {entry['overall']['successes']}/"
                f"{entry['overall']['trials']}"
                for key, entry in horizons.items()
            )
            print(f"{planner} {target}: {cells}")
    settings = json.loads((Path(args.out) / "navigation_config.json").read_text())
    for target, count in settings["trials_per_target"].items():
        if count < args.trials:
            print(
                f"warning: {target}: {count} of {args.trials} trials (too few usable "
                "start poses: the starts' spacing or start matches of the goal)"
            )
    for target, patients in settings.get("patients_left_out", {}).items():
        print(
            f"warning: {target}: no view on {', '.join(patients)}; its trials went "
            "to the other patients"
        )
    print(f"-> {args.out}/navigation.md")
    if failed := settings.get("failed_groups"):
        first = failed[0]
        raise NavigationEvalError(
            f"{len(failed)} group(s) did not finish and are missing from the "
            f"results (the others' are written); the first, {first['planner']} "
            f"h={first['execute']} P={first['noise']:g}: {first['reason']}"
        )
    return 0
