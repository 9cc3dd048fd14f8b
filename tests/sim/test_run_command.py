"""`sono-drake run`: outputs written (replay.html unless --no-replay), failures
leave no summary.json, unusable output paths and bad names are one line on
stderr."""

from __future__ import annotations

import base64
import json
import os
import re
from pathlib import Path

import pytest

from sono_drake.cli import build_parser, main
from sono_drake.sim.run import TRACE_COLUMNS
from sono_drake.sim.scenario import DIAGRAMS_DIR, load_scenario

SCENARIOS = str(DIAGRAMS_DIR / "scan.yaml")


def test_run_writes_summary_traces_and_the_resolved_scenario(tmp_path, phantom_cache):
    out = tmp_path / "out"
    code = main(
        [
            "run",
            "--scenario-file",
            SCENARIOS,
            "--scenario-name",
            "approach",
            "--out",
            str(out),
            "--duration",
            "0.3",
            "--cache-dir",
            str(phantom_cache),
        ]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario_name"] == "approach"
    assert summary["simulated_s"] == 0.3
    assert summary["real_time_factor"] > 0
    assert {"force", "tracking", "safety", "phantom"} <= set(summary)
    assert (out / "traces.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # traces.csv: a row per 5 ms log period over the 0.3 s, t = 0 included.
    rows = (out / "traces.csv").read_text().splitlines()
    assert rows[0].split(",") == list(TRACE_COLUMNS)
    times = [float(row.split(",")[0]) for row in rows[1:]]
    assert len(times) == 61 and times[-1] == pytest.approx(0.3)
    # The handle stays clear of the skin on the way down: its column is zero.
    share = TRACE_COLUMNS.index("handle_normal_force_n")
    assert {row.split(",")[share] for row in rows[1:]} == {"0"}
    assert "set_animation" in _decoded_commands(out / "replay.html")
    again = load_scenario(out / "scenario.yaml", "approach")
    assert again.scan_path.waypoints == [[0.05, 0.0]]
    assert again.simulation_duration == 0.3  # --duration: the file runs as long
    assert not list(out.glob(".*"))  # no temporary files left behind


def test_no_replay_skips_replay_html_and_removes_a_stale_one(tmp_path, phantom_cache):
    out = tmp_path / "out"
    out.mkdir()
    (out / "replay.html").write_text("from an earlier run")
    # A navigation run's log in the same folder: `inspect` would read it as this
    # scan's.
    (out / "log.mcap").write_text("from an earlier navigation run")
    code = main(
        [
            "run",
            "--scenario-file",
            SCENARIOS,
            "--scenario-name",
            "approach",
            "--out",
            str(out),
            "--duration",
            "0.05",
            "--cache-dir",
            str(phantom_cache),
            "--no-replay",
        ]
    )
    assert code == 0
    assert (out / "summary.json").exists()
    assert not (out / "replay.html").exists()
    assert not (out / "log.mcap").exists()


def test_a_scan_path_too_long_is_refused_and_leaves_the_earlier_run(
    tmp_path, phantom_cache, capsys
):
    """A slow scan path had no bound on its length (logs grow with it); and like
    every refused setting, the refusal must leave the earlier run's files."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("an earlier run's")
    # Back and forth over the scan's 5 cm nine times at the slowest speed: 4,500 s.
    there_and_back = ", ".join(["[0.05, -0.025], [0.05, 0.025]"] * 5)
    slow = (
        "{simulation_duration: 0, "  # the path's own length
        f"scan_path: {{speed: 0.0001, waypoints: [{there_and_back}]}}}}"
    )
    args = ["run", "--scenario_file", SCENARIOS, "--scenario_name", "scan"]
    args += ["--scenario_text", slow, "--out", str(out), "--no-replay"]
    code = main([*args, "--cache-dir", str(phantom_cache)])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert re.search(r"takes 45\d\d s, above the 3600 s maximum", err[-1])
    assert (out / "summary.json").read_text() == "an earlier run's"


def _decoded_commands(html: Path) -> str:
    """The static Meshcat page's embedded viewer commands, decoded (latin-1)."""
    payloads = re.findall(
        r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", html.read_text()
    )
    return "".join(base64.b64decode(p).decode("latin-1") for p in payloads)


def test_unknown_scenario_fails_with_one_line_and_no_summary(tmp_path, capsys):
    out = tmp_path / "out"
    code = main(
        [
            "run",
            "--scenario_file",
            SCENARIOS,
            "--scenario_name",
            "nope",
            "--out",
            str(out),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no scenario named 'nope'" in err[0]
    assert not (out / "summary.json").exists()


def test_a_bad_label_file_fails_in_one_line_and_leaves_no_empty_folder(
    tmp_path, capsys
):
    bad = tmp_path / "labels.nii.gz"
    bad.write_text("not a NIfTI file")
    out = tmp_path / "new_out"
    text = f"{{patient: {{label_file: {bad}}}}}"
    code = main(["run", "--scenario_text", text, "--out", str(out), "--no-replay"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("sono-drake run: error: cannot read NIfTI file")
    assert not any("Traceback" in line for line in err)
    assert not out.exists()


def test_bad_duration_is_a_user_error(tmp_path):
    code = main(
        [
            "run",
            "--scenario_file",
            SCENARIOS,
            "--scenario_name",
            "scan",
            "--out",
            str(tmp_path),
            "--duration",
            "-1",
        ]
    )
    assert code == 2
    assert not (tmp_path / "summary.json").exists()


@pytest.mark.parametrize(
    "spelling",
    [
        ["--scenario-file", "F", "--scenario-name", "N", "--cache-dir", "C"],
        ["--scenario_file", "F", "--scenario_name", "N", "--cache_dir", "C"],
    ],
    ids=["dashes", "drake_underscores"],
)
def test_both_option_spellings_are_accepted(spelling):
    argv = ["run", *spelling, "--out", "O"]
    args = build_parser(argv).parse_args(argv)
    assert (args.scenario_file, args.scenario_name, args.cache_dir) == ("F", "N", "C")


def _run_into(out, capsys) -> tuple[int, list[str]]:
    code = main(
        [
            "run",
            "--scenario-file",
            SCENARIOS,
            "--scenario-name",
            "approach",
            "--out",
            str(out),
        ]
    )
    return code, capsys.readouterr().err.strip().splitlines()


def test_out_that_is_an_existing_file_is_one_line_and_exit_2(tmp_path, capsys):
    out = tmp_path / "taken"
    out.write_text("not a folder")
    code, err = _run_into(out, capsys)
    assert code == 2
    assert len(err) == 1 and "is an existing file" in err[0]
    assert out.read_text() == "not a folder"


def test_out_under_a_file_is_one_line_and_exit_2(tmp_path, capsys):
    parent = tmp_path / "file"
    parent.write_text("x")
    code, err = _run_into(parent / "sub" / "out", capsys)
    assert code == 2
    assert len(err) == 1 and "lies under the file" in err[0]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_out_in_a_read_only_folder_is_one_line_and_exit_2(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        code, err = _run_into(locked / "out", capsys)
    finally:
        locked.chmod(0o700)
    assert code == 2
    assert len(err) == 1 and "cannot create" in err[0]


def test_out_not_writable_is_refused_before_work(tmp_path, capsys, unwritable):
    out = tmp_path / "out"
    unwritable(out)
    code, err = _run_into(out, capsys)
    assert code == 2
    assert len(err) == 1 and f"{out} is not writable" in err[0]
    assert not out.exists()  # created, refused, and removed again


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux /proc")
def test_out_that_cannot_be_created_is_one_line_and_exit_2(capsys):
    # /proc refuses new folders even for root.
    code, err = _run_into(Path("/proc") / "sono_drake_out", capsys)
    assert code == 2
    assert len(err) == 1 and "cannot create" in err[0]


def _summary(success: bool) -> dict:
    return {
        "outcome": "goal_reached" if success else "no_goal",
        "target": "gallbladder",
        "success": success,
        "actions": 48 if success else 150,
        "final_d_goal": 0.25 if success else 0.61,
        "tau": 0.2898,
        "final_position_error_mm": 47.9,
        "start_position_error_mm": 49.5,
        "d0_mm": 60.2,
        "nearest_view_mm": 30.4,
        "path_mm": 212.0,
        "force": {
            "in_band_fraction": 0.97,
            "scanning_mean_n": 6.0,
            "scanning_max_n": 7.5,
            "band_n": [4.0, 8.0],
        },
        "planner": {
            "compute_ms_median": 21.0,
            "compute_ms_max": 70.0,
            "latency_s": 0.5,
        },
        "timing": {
            "real_time_factor": 1.1,
            "real_time_factor_excluding_planner": 1.2,
            "simulated_s": 37.5,
            "wall_s": 34.0,
        },
        "joints": None,
        "safety": {"events_latched": [], "safety_stop": False},
    }


def test_the_printed_outcome_says_success_is_the_graph_match():
    from sono_drake.commands.run import navigation_lines

    won, position, *_ = navigation_lines(_summary(True), Path("out/default"))
    assert won.startswith("outcome goal_reached (gallbladder): success after 48")
    assert "matched the goal graphs (d_goal 0.250 <= tau 0.290)" in won
    assert position.startswith("position: 47.9 mm from the nearest target-view")
    assert "start 49.5 mm, 60 mm along the skin" in position
    assert "nearest on the way 30.4 mm; path 212 mm" in position
    assert "Success is the graph match" in position
    lost, position, *_ = navigation_lines(_summary(False), Path("out/default"))
    assert "no success after 150 actions: last observed d_goal 0.610, tau 0.290" in lost
    assert "Success is" not in position
    # A summary from before the path was measured.
    old = {k: v for k, v in _summary(True).items() if k != "nearest_view_mm"}
    assert "nearest on the way n/a mm" in navigation_lines(old, Path("o"))[1]
    # Under observation noise the exact graph's d_goal is given beside it, and a
    # match the exact graph does not make is called the noise's.
    assert "exact graph" not in won  # no noise: final_d_goal is the exact one
    for exact, noise_made in ((0.21, False), (0.35, True)):
        noisy = dict(_summary(True), final_exact_d_goal=exact)
        line = navigation_lines(noisy, Path("o"))[0]
        assert f"the exact graph's d_goal there {exact:.3f}" in line
        assert ("of the noise's making" in line) == noise_made
    lost = navigation_lines(dict(_summary(False), final_exact_d_goal=0.1), Path("o"))
    assert "0.100" in lost[0] and "noise's making" not in lost[0]


def test_the_printed_outcome_gives_the_start_postures_twist_room():
    from sono_drake.commands.run import navigation_lines

    summary = _summary(True)
    summary["start_posture"] = {
        "rule": "twist_prior",
        "expected_twist_deg": -96.4,
        "twist_range_deg": [-175.0, 41.2],
        "array_prior": True,
    }
    lines = navigation_lines(summary, Path("o"))
    posture = [line for line in lines if line.startswith("start posture")]
    assert posture == [
        "start posture (twist_prior): the probe may turn -175 .. +41 deg about its "
        "axis; the array prior expects -96 deg"
    ]
    summary["start_posture"].update(array_prior=False, expected_twist_deg=0.0)
    assert "the checkpoint has no array prior" in "\n".join(
        navigation_lines(summary, Path("o"))
    )
    # A summary from before the start posture was recorded: no such line.
    assert not any(
        line.startswith("start posture")
        for line in navigation_lines(_summary(True), Path("o"))
    )


def test_the_printed_force_line_gives_the_handles_time_and_share():
    from sono_drake.commands.run import navigation_lines

    def force_line(**force):
        summary = _summary(True)
        summary["force"].update(force)
        return next(
            line
            for line in navigation_lines(summary, Path("o"))
            if line.startswith("contact force")
        )

    # No note while the handle stays clear, or in a summary from before it.
    assert force_line().endswith("% of scanning time in 4..8 N")
    assert force_line(handle_contact_fraction=0.0).endswith("in 4..8 N")
    touched = force_line(
        handle_contact_fraction=0.033, handle_touching_normal_mean_n=0.4567
    )
    assert touched.endswith(
        "in 4..8 N; the probe's handle touched the phantom too in 3.3 % of it, "
        "carrying 0.46 N of the pressing force meanwhile"
    )
    brushed = force_line(
        handle_contact_fraction=0.033, handle_touching_normal_mean_n=0.0012
    )
    assert brushed.endswith("carrying under 0.01 N of the pressing force meanwhile")
    # A biased sensor's mean reading is given beside the true force.
    biased = force_line(sensed_scanning_mean_n=5.75)
    assert "in 4..8 N (true force; the F/T sensor read a mean 5.75 N)" in biased
    assert "F/T" not in force_line(sensed_scanning_mean_n=6.01)
    # A summary from before the handle had its own sensor: the time alone.
    assert force_line(handle_contact_fraction=0.5).endswith("in 50.0 % of it")


def test_safety_events_count_every_rise_of_the_counters():
    """Two force-limit trips inside one log period are two events: the events of
    a kind number the counter's final value, the first at the latch."""
    from types import SimpleNamespace

    import numpy as np

    from sono_drake.control.hybrid_force_position import SafetyEvent
    from sono_drake.sim.run import safety_events

    columns = {
        "safety_events": np.array([0, 1, 1, 1]) * int(SafetyEvent.FORCE_LIMIT),
        "force_limit_count": np.array([0, 1, 3, 3]),
        "contact_loss_count": np.zeros(4),
    }
    traces = SimpleNamespace(
        times=np.array([0.0, 0.005, 0.01, 0.015]), column=columns.__getitem__
    )
    events = safety_events(traces)
    assert [(e["time_s"], e["event"]) for e in events] == [
        (0.005, "FORCE_LIMIT"),
        (0.01, "FORCE_LIMIT"),
        (0.01, "FORCE_LIMIT"),
    ]
    # Tripped before the first sample: the latch is at t = 0 and still counts once.
    columns["safety_events"] = np.ones(4, int) * int(SafetyEvent.FORCE_LIMIT)
    columns["force_limit_count"] = np.array([1, 1, 2, 2])
    assert [e["time_s"] for e in safety_events(traces)] == [0.0, 0.01]


def test_a_bad_diagram_svg_path_leaves_the_earlier_run_as_it_was(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text('{"an": "earlier run"}')
    code = main(
        ["run", "--out", str(out), "--diagram-svg", str(tmp_path / "no" / "d.svg")]
    )
    assert code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "--diagram-svg" in line and "not a file path in an existing folder" in line
    assert (out / "summary.json").read_text() == '{"an": "earlier run"}'
