"""One module per `sono-drake` subcommand (see sono_drake.cli), plus the argument
groups several of them share."""

from __future__ import annotations

import argparse


def field_flags(
    config: str, names, renamed: dict[str, str] | None = None
) -> dict[str, str]:
    """``{"<config>.<name>": flag}`` for the fields ``names`` of the config class
    named ``config`` that a flag sets: the field's name, dashed (``batch_size`` ->
    ``--batch-size``), unless ``renamed`` gives another (``learning_rate`` ->
    ``--lr``); for :func:`flag_words`."""
    renamed = renamed or {}
    return {
        f"{config}.{name}": renamed.get(name, "--" + name.replace("_", "-"))
        for name in names
    }


def flag_words(message: str, flags: dict[str, str]) -> str:
    """A config error in the words of the command line: each config field named in
    ``flags`` (``"TrainConfig.batch_size"``) replaced by the flag that sets it
    (``"--batch-size"``)."""
    import re

    for name in sorted(flags, key=len, reverse=True):  # longest first
        message = re.sub(rf"\b{re.escape(name)}\b", flags[name], message)
    return message


def add_label_map_arguments(parser: argparse.ArgumentParser) -> None:
    """PATH, --label-map, --ct and --body: how a subcommand is given a label map."""
    parser.add_argument("path", help="label map (.nii/.nii.gz) or per-class folder")
    parser.add_argument(
        "--label-map",
        default="auto",
        help="totalsegmentator | cads | <path.yaml> | auto (default)",
    )
    parser.add_argument("--ct", default=None, help="CT image (HU) for the body mask")
    parser.add_argument(
        "--body",
        default=None,
        help="body (skin) mask file on the label map's grid: the dataset's "
        "body.nii.gz beside a patient's labels (before --ct; default: none)",
    )


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """--backend and --ray-address: where the tasks run (docs/scaling.md)."""
    parser.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: a process pool on this machine (default); ray: a Ray cluster "
        '(needs pip install -e ".[ray]"; --workers then caps the CPUs used)',
    )
    parser.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="Ray cluster to join (HEAD:6379, or auto on a cluster node; default: "
        "$RAY_ADDRESS, else start a Ray instance on this machine); needs "
        "--backend ray",
    )


def add_time_limit_argument(
    parser: argparse.ArgumentParser,
    item: str,
    default_text: str,
    then: str = "report it as failed and go on with the others",
) -> None:
    """--time-limit SECONDS: how long one ``item`` (a patient, a trial) may run,
    and what ``then`` happens to one that runs longer."""
    parser.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="SECONDS",
        help=f"stop a {item} still running after SECONDS, {then} (0: no limit; "
        f"default {default_text})",
    )


def time_limit(args: argparse.Namespace, default: float) -> float | None:
    """--time-limit checked: ``default`` when unset, None for 0 (no limit)."""
    import math

    from sono_drake.errors import SonoDrakeError

    value = default if args.time_limit is None else args.time_limit
    if not (math.isfinite(value) and value >= 0):
        raise SonoDrakeError(f"--time-limit must be >= 0 seconds, got {value:g}")
    return value or None


def backend_workers(args: argparse.Namespace) -> int | None:
    """--workers as given; unset, 1 on the local pool, None (all of the cluster's
    CPUs) on Ray."""
    if args.workers is not None:
        return args.workers
    return None if args.backend == "ray" else 1


def check_backend_arguments(args: argparse.Namespace) -> None:
    """Refuse --ray-address without --backend ray before any work starts."""
    if args.ray_address is not None and args.backend != "ray":
        from sono_drake.parallel import BackendError

        raise BackendError("--ray-address needs --backend ray")
