"""Run one Drake scenario: a closed-loop navigation trial (the default) or a scan.

  sono-drake run
  sono-drake run --scenario-file diagrams/navigation.yaml --scenario-name NAME --out DIR
  sono-drake run --scenario-file diagrams/scan.yaml --scenario-name scan --out DIR

With no arguments it runs the embedded default: the `default` scenario of
diagrams/navigation.yaml (the gallbladder of synthetic patient 4, a patient the
shipped world model never saw, from a random free start; the shipped checkpoint;
no external data), writing into out/default.

A navigation scenario (one with navigation.target) builds the station (iiwa7 +
convex probe + hydroelastic phantom of the scenario's patient, meshed once and
cached under --cache-dir), closes the loop through the scene-graph observer and
the world-model planner, and writes into DIR:

  summary.json   outcome (goal_reached / no_goal / safety_stop, or unfinished
                 when the simulated time ran out), actions, final position
                 error and the nearest approach to a target view, contact force
                 and time in the force band, the handle's contact time and its
                 part of the force, planner wall latency, how the imagined
                 branches ended, real-time factor (with and without the
                 planner's compute), safety events
  log.mcap       the whole trial for Foxglove / Rerun (docs/logs.md); inspect it
                 with `sono-drake inspect DIR/log.mcap`
  traces.png     normal force with its band, tracking error, planner latency and
                 mode vs time (redrawn from log.mcap)
  replay.html    a Meshcat replay (any browser, offline) with the plans drawn
  scenario.yaml  the resolved scenario (loadable again with --scenario-file
                 DIR/scenario.yaml --scenario-name NAME)

A scan scenario (diagrams/scan.yaml) runs the controller along its scan path and
writes summary.json, traces.csv (force and the handle's part of it, tracking
error, indentation, mode, contact counts, joint angles and torques per log
period), traces.png, replay.html and scenario.yaml.

summary.json is written last; a run that fails leaves none (log.mcap is still
finalized and readable).  --scenario-text merges YAML over the named scenario,
like Drake's hardware_sim: --scenario-text '{navigation: {target: pancreas}}'.
DIR must be a folder this process can write.  Drake's underscore spellings
--scenario_file, --scenario_name, --scenario_text, --cache_dir, --diagram_svg work
too.  Relative paths are taken from the current folder.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sono_drake.atomic import output_dir
from sono_drake.cli import UserError

DEFAULT_SCENARIO = "default"
# The longest --duration (s), as the scenario's simulation_duration.
MAX_DURATION_S = 3600.0


def default_scenario_file() -> Path:
    from sono_drake.sim.scenario import DIAGRAMS_DIR

    return DIAGRAMS_DIR / "navigation.yaml"


def add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    """--scenario_file, --scenario_name, --scenario_text (Drake's spellings and
    the dashed ones), shared with `sono-drake trials`."""
    parser.add_argument(
        "--scenario-file",
        "--scenario_file",
        dest="scenario_file",
        default=None,
        help="scenario YAML (default: diagrams/navigation.yaml)",
    )
    parser.add_argument(
        "--scenario-name",
        "--scenario_name",
        dest="scenario_name",
        default=DEFAULT_SCENARIO,
        help=f"name of a scenario in that file (default: {DEFAULT_SCENARIO})",
    )
    parser.add_argument(
        "--scenario-text",
        "--scenario_text",
        dest="scenario_text",
        default=None,
        help="YAML merged over the named scenario, e.g. '{random_seed: 3}'; "
        "relative paths in it are taken from the current folder",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scenario_arguments(parser)
    parser.add_argument(
        "--out", default=None, help="output folder (default: out/<scenario name>)"
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="simulated seconds (default: the scenario's simulation_duration; for "
        "navigation, until the trial ends)",
    )
    parser.add_argument(
        "--cache-dir",
        "--cache_dir",
        dest="cache_dir",
        default=None,
        help="phantom mesh cache (default: $SONO_DRAKE_CACHE, else "
        "~/.cache/sono_drake)",
    )
    parser.add_argument(
        "--diagram-svg",
        "--diagram_svg",
        dest="diagram_svg",
        default=None,
        help="also write the diagram's graphviz picture here (.svg; .dot when "
        "graphviz is missing)",
    )
    parser.add_argument(
        "--no-replay",
        action="store_true",
        help="skip replay.html (also the scenario field write_replay: false)",
    )


def main(args: argparse.Namespace) -> int:
    if args.duration is not None and not 0 < args.duration <= MAX_DURATION_S:
        raise UserError(
            f"--duration must lie in (0, {MAX_DURATION_S:g}] s, got {args.duration}"
        )
    scenario_file = args.scenario_file or default_scenario_file()
    from sono_drake.sim.scenario import load_scenario

    # The scenario first: a typo in its name or fields leaves no empty folder.
    try:
        scenario = load_scenario(scenario_file, args.scenario_name, args.scenario_text)
    except (FileNotFoundError, ValueError) as error:
        raise UserError(str(error)) from None
    if args.diagram_svg and not scenario.navigation.enabled:
        raise UserError("--diagram-svg applies to navigation scenarios only")
    from sono_drake.commands.outputs import check_cache_dir

    check_cache_dir(args.cache_dir)
    # A run that fails before writing anything (a bad label file, a patient
    # without the target) leaves no empty folder behind.
    with output_dir(
        args.out or Path("out") / args.scenario_name, what="--out folder"
    ) as out:
        if scenario.navigation.enabled:
            return _run_navigation(args, scenario, out)
        return _run_scan(args, scenario, out)


def _run_options(args) -> dict:
    """The keyword arguments both kinds of run take from the command line."""
    return {
        "name": args.scenario_name,
        "duration": args.duration,
        "cache_dir": args.cache_dir,
        "progress": True,
    }


def _run_navigation(args, scenario, out: Path) -> int:
    from sono_drake.sim.navigation import run_navigation

    # A start out of reach, a patient without the target: SonoDrakeError
    # subclasses (SetupError, PatientSetupError), printed on one line by the CLI.
    summary = run_navigation(
        scenario,
        out,
        **_run_options(args),
        replay=not args.no_replay and scenario.write_replay,
        diagram_svg=args.diagram_svg,
    )
    print("\n".join(navigation_lines(summary, out)), file=sys.stdout)
    return 0


def _joint_line(joints: dict | None) -> str:
    if not joints or not joints["samples"]:
        return "joint limits: n/a"
    inside = ", ".join(map(str, joints["joints_in_zone"])) or "none"
    return (
        f"joint limits: {100 * joints['zone_share']:.1f} % of the run with a joint "
        f"in the soft zone (joints: {inside}); least room per joint "
        + " / ".join(f"{r:.0f}" for r in joints["min_room_deg"])
        + " deg"
    )


def _posture_lines(posture: dict | None) -> list[str]:
    """The start posture's twist room (none for a summary that predates it)."""
    if not posture:
        return []
    low, high = posture["twist_range_deg"]
    expected = (
        f"the array prior expects {posture['expected_twist_deg']:+.0f} deg"
        if posture["array_prior"]
        else "the checkpoint has no array prior"
    )
    return [
        f"start posture ({posture['rule']}): the probe may turn {low:+.0f} .. "
        f"{high:+.0f} deg about its axis; {expected}"
    ]


def handle_note(force: dict, of: str) -> str:
    """The printout's note when the probe's handle touched the phantom too ("" when
    it did not), from a summary's ``force``; ``of`` names the time it is a share
    of."""
    fraction = force.get("handle_contact_fraction")
    if not fraction:
        return ""
    note = (
        f"the probe's handle touched the phantom too in {100 * fraction:.1f} % of {of}"
    )
    share = force.get("handle_touching_normal_mean_n")
    if share is not None:
        from sono_drake.logs.plots import force_text

        note += f", carrying {force_text(share)} of the pressing force meanwhile"
    return note


def _sensed_note(force: dict) -> str:
    """The printout's note when the F/T sensor's mean reading differs from the
    true force's by more than ``SENSED_DRAWN_ABOVE_N`` (a biased or noisy
    sensor), else ""."""
    from sono_drake.logs.plots import SENSED_DRAWN_ABOVE_N

    sensed, true = force.get("sensed_scanning_mean_n"), force.get("scanning_mean_n")
    if sensed is None or true is None or abs(sensed - true) <= SENSED_DRAWN_ABOVE_N:
        return ""
    return f" (true force; the F/T sensor read a mean {sensed:.2f} N)"


def navigation_lines(summary: dict, out: Path) -> list[str]:
    """The printed outcome of a navigation trial."""
    force, planner, timing = summary["force"], summary["planner"], summary["timing"]

    def number(value, fmt):
        return "n/a" if value is None else format(value, fmt)

    in_band = force["in_band_fraction"]
    d_goal, tau = summary.get("final_d_goal"), summary.get("tau")
    match = (
        f"the observed scene graph matched the goal graphs (d_goal "
        f"{number(d_goal, '.3f')} <= tau {number(tau, '.3f')})"
        if summary["success"]
        else f"last observed d_goal {number(d_goal, '.3f')}, tau {number(tau, '.3f')}"
    )
    exact = summary.get("final_exact_d_goal")
    if exact is not None:  # under observation noise
        match += f"; the exact graph's d_goal there {exact:.3f}" + (
            " (a match of the noise's making)"
            if summary["success"] and tau is not None and exact > tau
            else ""
        )
    return [
        f"outcome {summary['outcome']} ({summary['target']}): "
        f"{'success' if summary['success'] else 'no success'} after "
        f"{summary['actions']} actions: {match}",
        f"position: {number(summary['final_position_error_mm'], '.1f')} mm from the "
        f"nearest target-view position at the end (start "
        f"{summary['start_position_error_mm']:.1f} mm, "
        f"{number(summary.get('d0_mm'), '.0f')} mm along the skin; nearest on the "
        f"way {number(summary.get('nearest_view_mm'), '.1f')} mm; path "
        f"{number(summary.get('path_mm'), '.0f')} mm)"
        + (
            ". Success is the graph match (the paper's test); views that match can "
            "lie tens of mm from the target views"
            if summary["success"]
            else ""
        ),
        f"contact force mean {number(force['scanning_mean_n'], '.2f')} N, max "
        f"{number(force['scanning_max_n'], '.2f')} N; "
        f"{number(None if in_band is None else 100 * in_band, '.1f')} % of "
        f"scanning time in {force['band_n'][0]:g}..{force['band_n'][1]:g} N"
        + _sensed_note(force)
        + (f"; {note}" if (note := handle_note(force, "it")) else ""),
        f"planner wall latency median {number(planner['compute_ms_median'], '.0f')} "
        f"ms, max {number(planner['compute_ms_max'], '.0f')} ms "
        f"(simulated latency {planner['latency_s']:g} s)",
        f"real time factor {timing['real_time_factor']:.2f}x "
        f"({timing['real_time_factor_excluding_planner']:.2f}x without the planner's "
        f"compute; {timing['simulated_s']:.1f} s simulated in "
        f"{timing['wall_s']:.1f} s)",
        _joint_line(summary.get("joints")),
        *_posture_lines(summary.get("start_posture")),
        "safety events: "
        + (", ".join(summary["safety"]["events_latched"]) or "none")
        + ("; SAFETY STOP" if summary["safety"]["safety_stop"] else ""),
        f"wrote {out}/summary.json, log.mcap, traces.png"
        + (", replay.html" if summary.get("replay") else "")
        + ", scenario.yaml",
    ]


def _run_scan(args, scenario, out: Path) -> int:
    from sono_drake.sim.run import run_scenario

    summary = run_scenario(
        scenario,
        out,
        **_run_options(args),
        replay=False if args.no_replay else None,
    )
    force = summary["force"]
    slide = force["slide_n"]
    settle = force["settle_time_s"]
    contact = force["first_contact_s"]
    depth = force["hold_indentation_m"].get("mean")
    lines = [
        f"real time factor {summary['real_time_factor']:.2f}x "
        f"({summary['simulated_s']:.1f} s simulated in {summary['wall_s']:.1f} s)",
        "first contact at {}, settled to {:.1f} +- 0.5 N at {}{}".format(
            f"{contact:.3f} s" if contact is not None else "never",
            force["target_n"],
            f"{settle:.3f} s" if settle is not None else "never",
            f", holding at {depth * 1e3:.1f} mm indentation" if depth else "",
        ),
    ]
    if summary["path"]["length_m"] > 0 and slide.get("samples"):
        lines.append(
            f"sliding: force {slide['min']:.2f}..{slide['max']:.2f} N "
            f"(mean {slide['mean']:.2f}), tangential error rms "
            f"{summary['tracking']['slide_tangential_error_rms_m'] * 1e3:.2f} mm"
        )
    if note := handle_note(force, "the contact time"):
        lines.append(note)
    firsts = {}
    for event in summary["safety"]["events"]:
        firsts.setdefault(event["event"], event["time_s"])
    lines.append(
        "safety events: "
        + (", ".join(f"{e} at {t:.3f} s" for e, t in firsts.items()) or "none")
        + (f"; max force {force['max_n']:.2f} N" if force["max_n"] else "")
    )
    written = ["summary.json", "traces.csv", "traces.png", "scenario.yaml"]
    if (out / "replay.html").exists():
        written.append("replay.html")
    lines.append(f"wrote {out}/{', '.join(written)}")
    print("\n".join(lines), file=sys.stdout)
    return 0
