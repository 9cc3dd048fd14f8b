"""`sono-drake run`: outputs written, failures leave no summary.json."""

from __future__ import annotations

import json

from sono_drake.cli import main
from sono_drake.sim.scenario import DIAGRAMS_DIR, load_scenario

SCENARIOS = str(DIAGRAMS_DIR / "scan.yaml")


def test_run_writes_summary_traces_and_the_resolved_scenario(tmp_path, phantom_cache):
    out = tmp_path / "out"
    code = main(
        [
            "run",
            "--scenario_file",
            SCENARIOS,
            "--scenario_name",
            "approach",
            "--out",
            str(out),
            "--duration",
            "0.3",
            "--cache_dir",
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
    again = load_scenario(out / "scenario.yaml", "approach")
    assert again.scan_path.waypoints == [[0.05, 0.0]]
    assert not list(out.glob(".*"))  # no temporary files left behind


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
