"""Run one Drake scenario once per value of one of its fields, and compare the runs.

A sensitivity study in one command: how does the force control hold up on a
softer phantom, under F/T sensor noise, with a payload the controller
mis-models; how does a navigation trial fare under perception noise or with
another target?  For each VALUE of the dotted scenario field KEY (any field of
diagrams/*.yaml: `phantom.hydroelastic_modulus`, `force_torque_sensor.force_noise_std`,
`robot.payload_mass_error`, `navigation.observation_noise`, `random_seed`, ...)
the scenario runs as `sono-drake run` would run it (a navigation scenario: the
closed loop with its MCAP log; a scan scenario: the controller along its scan
path), each in its own folder DIR/NN_VALUE/ with that run's usual outputs.
Then, in DIR:

  sweep.md     a table: per value, the outcome (navigation: outcome, actions,
               final position error; scan: the controller's final mode), the
               contact force mean and max, the share of the scanning / sliding
               time within 2 N of the target, safety events, real-time factor
  sweep_traces.png  the contact force and the tracking error against time, one
               line per value (navigation runs: read back from log.mcap; scan
               runs: from traces.csv)
  sweep.json   the same figures per value, the key, the base scenario; written
               last, so its presence marks a finished sweep

With `--trials N` (navigation scenarios) each value runs N phantom trials
instead of one run, as `sono-drake trials` does (random free starts on the
checkpoint's held-out patients, split over the targets; the same starts for every
value, drawn from --seed), and the table compares their success rate, actions,
final error, SPL, force band and safety stops; sweep_trials.png plots the success
rate, the actions and the final error per value.  The fields each trial sets from
its own draw (random_seed, navigation.target, the start fields, patient.index)
cannot be swept with --trials: use --targets and --seed for those.

Every value is checked against the scenario's own validation before the first
run starts (an unknown field or a value out of range is one line and exit 2).
A run that fails (a start out of the arm's reach, ...) is reported on its row and
the sweep goes on.  A rerun with the same arguments keeps every finished run
whose folder holds its summary.json and the same resolved scenario, and runs the
rest.  The same seed gives the same runs.

  python scripts/sweep_scenario.py phantom.hydroelastic_modulus 1e5 2e5 4e5 \\
      --scenario-file diagrams/scan.yaml --scenario-name scan --out out/sweep_modulus
  python scripts/sweep_scenario.py navigation.observation_noise 0 0.1 0.2 \\
      --out out/sweep_noise            # the default navigation trial
  python scripts/sweep_scenario.py phantom.hydroelastic_modulus 1e5 4e5 \\
      --trials 20 --workers 2 --out out/sweep_modulus_trials
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from sono_drake.atomic import atomic_write, atomic_write_json, atomic_write_text
from sono_drake.errors import SonoDrakeError

# FORCE_BAND_N: the band (N) either side of the force target that both kinds of
# summary count (navigation: in_band_fraction; scan: slide_within_2n_fraction).
from sono_drake.sim.navigation import FORCE_BAND_N


@dataclass
class SweepRun:
    """One value of the sweep: its scenario, folder and, once run, its figures."""

    value: object
    text: str  # the VALUE as given on the command line
    folder: Path
    scenario_text: str  # the resolved scenario (dump_scenario), as run
    scenario: object = field(repr=False, default=None)
    status: str = "pending"  # pending | done | kept | failed
    error: str | None = None
    summary: dict | None = field(repr=False, default=None)


def parse_value(text: str):
    """A command-line VALUE as YAML (0.2 -> float, true -> bool, [1, 2] -> list,
    pancreas -> str); "1e5", which YAML 1.1 reads as a string, is a number."""
    value = yaml.safe_load(text)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def nested(key: str, value) -> dict:
    """{"a": {"b": value}} from "a.b"."""
    parts = key.split(".")
    if not all(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", p) for p in parts):
        raise SonoDrakeError(f"KEY {key!r} is not a dotted scenario field name")
    out: object = value
    for part in reversed(parts):
        out = {part: out}
    return out  # type: ignore[return-value]


def folder_name(index: int, text: str) -> str:
    """NN_VALUE, with every character outside [A-Za-z0-9.+-] replaced by '_'."""
    return f"{index:02d}_" + (re.sub(r"[^A-Za-z0-9.+-]+", "_", text).strip("_") or "v")


def plan_runs(args) -> list[SweepRun]:
    """Every value's scenario, loaded and validated before anything runs."""
    from sono_drake.sim.scenario import dump_scenario, load_scenario, merge_mappings

    try:
        base = yaml.safe_load(args.scenario_text) if args.scenario_text else {}
    except yaml.YAMLError as error:
        raise SonoDrakeError(f"--scenario-text is not valid YAML: {error}") from None
    if not isinstance(base, dict):
        raise SonoDrakeError("--scenario-text must be a YAML mapping of fields")
    if args.duration is not None:
        base = merge_mappings(base, {"simulation_duration": args.duration})
    values = [parse_value(v) for v in args.values]
    seen = [yaml.safe_dump(v) for v in values]
    if len(set(seen)) != len(seen):
        raise SonoDrakeError(f"VALUES repeat a value: {' '.join(args.values)}")
    runs = []
    for index, (value, given) in enumerate(zip(values, args.values, strict=True)):
        text = yaml.safe_dump(merge_mappings(base, nested(args.key, value)))
        try:
            scenario = load_scenario(args.scenario_file, args.scenario_name, text)
        except (FileNotFoundError, ValueError) as error:
            raise SonoDrakeError(f"{args.key} = {given}: {error}") from None
        runs.append(
            SweepRun(
                value=value,
                text=given,
                folder=args.out / folder_name(index, given),
                scenario_text=dump_scenario(scenario, args.scenario_name),
                scenario=scenario,
            )
        )
    return runs


def check_trials(args, scenario) -> None:
    """--trials settings that would fail every value, refused before any run."""
    if not scenario.navigation.enabled:
        raise SonoDrakeError("--trials needs a navigation scenario")
    from sono_drake.learning.checkpoint import read_checkpoint_info
    from sono_drake.sim.navigation import checkpoint_directory
    from sono_drake.sim.trials import TRIAL_SET_FIELDS, make_specs

    if args.key in TRIAL_SET_FIELDS:
        # Every trial sets it from its own spec: each value would run the same
        # trials, in a table that looks like a comparison.
        raise SonoDrakeError(
            f"--trials sets {args.key} trial by trial (the targets from --targets, "
            "the seeds from --seed): sweep it without --trials, one run per value"
        )

    info = read_checkpoint_info(checkpoint_directory(scenario))
    make_specs(scenario, info, args.trials, args.seed, args.targets)


def finished(run: SweepRun) -> bool:
    """The folder holds a complete run of exactly this scenario."""
    scenario_file = run.folder / "scenario.yaml"
    return (
        (run.folder / "summary.json").is_file()
        and scenario_file.is_file()
        and scenario_file.read_text() == run.scenario_text
    )


def execute(run: SweepRun, name: str, cache_dir, replay: bool, trials=None) -> None:
    """Run one value as `sono-drake run` does, or as `sono-drake trials` does with
    ``trials`` = (N, seed, workers, targets); an exception (not a
    KeyboardInterrupt) fails this value only."""
    import json

    from sono_drake.atomic import output_dir

    if trials is None and finished(run):
        run.summary = json.loads((run.folder / "summary.json").read_text())
        run.status = "kept"
        return
    scenario = run.scenario
    try:
        if trials is not None:
            from sono_drake.sim.trials import run_trials

            count, seed, workers, targets = trials
            # Finished trials of the same scenario are reused by run_trials.
            run.summary = run_trials(
                scenario,
                run.folder,
                trials=count,
                seed=seed,
                workers=workers,
                targets=targets,
                cache_dir=cache_dir,
                replay=replay,
            )
        else:
            # A run that fails before writing anything leaves no empty folder.
            with output_dir(run.folder, "run folder") as folder:
                if scenario.navigation.enabled:
                    from sono_drake.sim.navigation import run_navigation as run_one
                else:
                    from sono_drake.sim.run import run_scenario as run_one
                run.summary = run_one(
                    scenario, folder, name, cache_dir=cache_dir, replay=replay
                )
        run.status = "done"
    except SonoDrakeError as error:
        run.status, run.error = "failed", " ".join(str(error).split())
    except Exception as error:  # any other failure: this value only, the rest run
        message = " ".join(str(error).split())  # one line (Drake's span several)
        run.status, run.error = "failed", f"{type(error).__name__}: {message}"


# ---- figures --------------------------------------------------------------------
def _get(data: dict | None, *path, default=None):
    for key in path:
        if not isinstance(data, dict) or key not in data:
            return default
        data = data[key]
    return data


def figures(run: SweepRun) -> dict:
    """The compared figures of one run (None where its kind has no such figure)."""
    s = run.summary
    if run.scenario.navigation.enabled:
        row = {
            "outcome": _get(s, "outcome"),
            "success": _get(s, "success"),
            "actions": _get(s, "actions"),
            "final_error_mm": _get(s, "final_position_error_mm"),
            "force_mean_n": _get(s, "force", "scanning_mean_n"),
            "force_max_n": _get(s, "force", "scanning_max_n"),
            "force_in_band": _get(s, "force", "in_band_fraction"),
            "real_time_factor": _get(s, "timing", "real_time_factor"),
        }
    else:
        row = {
            "outcome": _get(s, "safety", "final_mode"),
            "success": None,
            "actions": None,
            "final_error_mm": None,
            "force_mean_n": _get(s, "force", "slide_n", "mean"),
            "force_max_n": _get(s, "force", "max_n"),
            "force_in_band": _get(s, "force", "slide_within_2n_fraction"),
            "real_time_factor": _get(s, "real_time_factor"),
        }
    row["safety_events"] = list(_get(s, "safety", "events_latched", default=[]))
    return row


def trial_figures(run: SweepRun) -> dict:
    """The compared figures of one value's phantom trials (trials.json "overall")."""
    s = run.summary["summary"]["overall"]
    keys = (
        "successes",
        "trials",
        "not_run",
        "success_rate",
        "actions_mean",
        "actions_sd",
        "final_error_mm_mean",
        "final_error_mm_sd",
        "spl",
        "in_band_percent_mean",
        "safety_stops",
        "real_time_factor_median",
    )
    return {key: s.get(key) for key in keys}


def _mean_sd(mean, sd) -> str:
    if mean is None:
        return "-"
    return format(mean, ".1f") + ("" if sd is None else f" ± {sd:.1f}")


def trials_table(key: str, runs: list[SweepRun]) -> list[str]:
    """sweep.md's table rows with --trials."""
    lines = [
        f"| {key} | folder | successes | success rate | actions to goal "
        "| final error (mm) | SPL | force in band | safety stops | real time |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        if run.status == "failed":
            lines.append(
                f"| {run.text} | {run.folder.name} | FAILED: {run.error} "
                "| | | | | | | |"
            )
            continue
        f = trial_figures(run)
        ran = f["trials"] - f["not_run"]
        lines.append(
            f"| {run.text} | {run.folder.name} | {f['successes']}/{ran} "
            f"| {_cell(f['success_rate'], '.1f')} % "
            f"| {_mean_sd(f['actions_mean'], f['actions_sd'])} "
            f"| {_mean_sd(f['final_error_mm_mean'], f['final_error_mm_sd'])} "
            f"| {_cell(f['spl'], '.1f')} % "
            f"| {_cell(f['in_band_percent_mean'], '.1f')} % "
            f"| {f['safety_stops']} | {_cell(f['real_time_factor_median'], '.2f')}x |"
        )
    return lines


def plot_trials(key: str, runs: list[SweepRun], path: Path) -> Path:
    """sweep_trials.png: success rate, actions and final error per value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in runs if r.status != "failed"]
    labels = [r.text for r in done]
    f = [trial_figures(r) for r in done]
    x = np.arange(len(done))

    def series(name):
        return np.array([np.nan if v[name] is None else v[name] for v in f], float)

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6), constrained_layout=True)
    axes[0].bar(x, series("success_rate"), color="tab:blue")
    axes[0].set_ylim(0, 100)
    axes[0].set_ylabel("success rate (%)")
    axes[1].errorbar(
        x, series("actions_mean"), series("actions_sd"), fmt="o", capsize=4
    )
    axes[1].set_ylabel("actions to goal (successes)")
    axes[2].errorbar(
        x,
        series("final_error_mm_mean"),
        series("final_error_mm_sd"),
        fmt="o",
        capsize=4,
        color="tab:orange",
    )
    axes[2].set_ylabel("final position error (mm)")
    for ax in axes:
        ax.set_xticks(x, labels)
        ax.set_xlabel(key)
        ax.grid(alpha=0.3)
    fig.suptitle(f"phantom trials per value of {key}", fontsize=10)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def traces(run: SweepRun) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(time s, contact force N, tracking error mm) of a finished run."""
    if run.status not in ("done", "kept"):
        return None
    if run.scenario.navigation.enabled:
        from sono_drake.logs.plots import read_traces

        t = read_traces(run.folder / "log.mcap")
        return t.wrench_t_s, t.normal_force_n, t.tracking_error_mm
    with open(run.folder / "traces.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    column = lambda name: np.array([float(r[name]) for r in rows])  # noqa: E731
    return column("time_s"), column("normal_force_n"), column("tangential_error_mm")


def _cell(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, fmt)


def table(key: str, runs: list[SweepRun]) -> list[str]:
    """sweep.md's table rows."""
    lines = [
        f"| {key} | run | outcome | actions | final error (mm) | force mean / max (N) "
        f"| within {FORCE_BAND_N:g} N of the target | safety events | real time |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        if run.status == "failed":
            lines.append(
                f"| {run.text} | {run.folder.name} | FAILED: {run.error} | | | | | | |"
            )
            continue
        f = figures(run)
        band = f["force_in_band"]
        lines.append(
            f"| {run.text} | {run.folder.name} | {f['outcome'] or '-'} "
            f"| {_cell(f['actions'], 'd')} | {_cell(f['final_error_mm'], '.1f')} "
            f"| {_cell(f['force_mean_n'], '.2f')} / {_cell(f['force_max_n'], '.2f')} "
            f"| {'-' if band is None else format(100 * band, '.1f') + ' %'} "
            f"| {', '.join(f['safety_events']) or 'none'} "
            f"| {_cell(f['real_time_factor'], '.2f')}x |"
        )
    return lines


def plot(key: str, runs: list[SweepRun], target_n: float, path: Path) -> Path:
    """sweep_traces.png: force and tracking error per value against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        2, 1, figsize=(9, 6.5), sharex=True, constrained_layout=True
    )
    axes[0].axhspan(
        target_n - FORCE_BAND_N,
        target_n + FORCE_BAND_N,
        color="tab:green",
        alpha=0.08,
        label=f"target ±{FORCE_BAND_N:g} N",
    )
    for run in runs:
        series = traces(run)
        if series is None:
            continue
        t, force, error = series
        label = f"{key} = {run.text}"
        line = axes[0].plot(t, force, lw=0.9, label=label)[0]
        axes[1].plot(t, error, lw=0.9, color=line.get_color(), label=label)
    axes[0].set_ylabel("contact force (N)")
    axes[1].set_ylabel("tracking error (mm)")
    axes[1].set_xlabel("simulated time (s)")
    axes[0].legend(loc="upper right", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"sweep of {key}", fontsize=10)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def report(args, runs: list[SweepRun]) -> None:
    """sweep.md, sweep_traces.png (sweep_trials.png with --trials) and, last,
    sweep.json."""
    kind = "navigation" if runs[0].scenario.navigation.enabled else "scan"
    target_n = runs[0].scenario.controller.force_target
    trials = (
        f"{args.trials} phantom trials per value (seed {args.seed}); "
        if args.trials
        else ""
    )
    header = [
        f"# Sweep of `{args.key}` ({kind} scenario `{args.scenario_name}` of "
        f"{Path(args.scenario_file).name})",
        "",
        f"Values {', '.join(r.text for r in runs)}; {trials}"
        + (f"--scenario-text `{args.scenario_text}`; " if args.scenario_text else "")
        + "force: the true contact force along the probe axis while scanning "
        "(navigation) or sliding (scan); each value's own outputs are in its folder.",
        "",
    ]
    if args.trials:
        picture = "sweep_trials.png"
        plot_trials(args.key, runs, args.out / picture)
        rows = trials_table(args.key, runs)
    else:
        picture = "sweep_traces.png"
        plot(args.key, runs, target_n, args.out / picture)
        rows = table(args.key, runs)
    lines = header + rows + ["", f"![{picture}]({picture})", ""]
    atomic_write_text(args.out / "sweep.md", "\n".join(lines))
    atomic_write_json(
        args.out / "sweep.json",
        {
            "key": args.key,
            "kind": kind,
            "scenario_file": str(args.scenario_file),
            "scenario_name": args.scenario_name,
            "scenario_text": args.scenario_text,
            "trials": args.trials,
            "seed": args.seed if args.trials else None,
            "runs": [
                {
                    "value": r.value,
                    "folder": r.folder.name,
                    "status": r.status,
                    "error": r.error,
                    **(
                        {}
                        if r.status == "failed"
                        else (trial_figures(r) if args.trials else figures(r))
                    ),
                }
                for r in runs
            ],
        },
        indent=2,
    )


def main(argv: list[str] | None = None) -> int:
    from sono_drake.commands.run import add_scenario_arguments, default_scenario_file

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("key", metavar="KEY", help="dotted scenario field")
    parser.add_argument("values", metavar="VALUE", nargs="+", help="its values (YAML)")
    parser.add_argument("--out", type=Path, required=True, help="the sweep's folder")
    add_scenario_arguments(parser)  # the scenario every value is merged over
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="simulated seconds per run (default: the scenario's own)",
    )
    parser.add_argument(
        "--cache-dir", "--cache_dir", type=Path, default=None, help="phantom cache"
    )
    parser.add_argument(
        "--replay", action="store_true", help="also write each run's replay.html"
    )
    parser.add_argument(
        "--trials",
        type=int,
        default=0,
        metavar="N",
        help="N phantom trials per value instead of one run (navigation scenarios)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="with --trials: the start draw's seed"
    )
    parser.add_argument(
        "--workers", type=int, default=1, help="with --trials: worker processes"
    )
    parser.add_argument(
        "--targets",
        nargs="+",
        default=None,
        help="with --trials: target organs (default: the checkpoint's)",
    )
    args = parser.parse_args(argv)
    args.scenario_file = Path(args.scenario_file or default_scenario_file())
    if args.trials < 0 or args.seed < 0 or args.workers < 1:
        parser.error("--trials and --seed must be >= 0, --workers >= 1")
    from tqdm import tqdm

    from sono_drake.atomic import prepare_output_dir

    try:
        runs = plan_runs(args)
        if args.trials:
            check_trials(args, runs[0].scenario)
        prepare_output_dir(args.out, "--out folder")
    except SonoDrakeError as error:
        print(f"sweep_scenario: error: {error}", file=sys.stderr)
        return 2
    (args.out / "sweep.json").unlink(missing_ok=True)  # this sweep is not finished
    trials = (
        (args.trials, args.seed, args.workers, args.targets) if args.trials else None
    )
    # With --trials every value shows its own trial progress bar instead.
    for run in tqdm(runs, desc="sweep", unit="value", disable=bool(trials)):
        if trials:
            print(f"{args.key} = {run.text}:", file=sys.stderr)
        execute(run, args.scenario_name, args.cache_dir, args.replay, trials)
        if run.status == "failed":
            tqdm.write(f"{args.key} = {run.text}: FAILED: {run.error}")
    report(args, runs)
    rows = trials_table(args.key, runs) if trials else table(args.key, runs)
    print("\n".join(rows))
    failed = sum(r.status == "failed" for r in runs)
    picture = "sweep_trials.png" if trials else "sweep_traces.png"
    print(
        f"wrote {args.out}/sweep.md, {picture}, sweep.json"
        + (f"; {failed} of {len(runs)} runs failed" if failed else "")
    )
    return 1 if failed == len(runs) else 0


if __name__ == "__main__":
    sys.exit(main())
