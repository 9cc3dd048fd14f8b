"""scripts/sweep_scenario.py: one real Drake run per value of a scenario field, a
comparison of the runs, per-run failures on their row, reruns keep finished runs,
bad keys and values refused before anything runs."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from sono_drake.sim.scenario import DIAGRAMS_DIR, load_scenario
from tests.scripts import load_script

sweep = load_script("sweep_scenario")
SCAN_FILE = str(DIAGRAMS_DIR / "scan.yaml")


def run_sweep(out: Path, key: str, values: list[str], *extra: str) -> int:
    return sweep.main([key, *values, "--out", str(out), *extra])


def scan_sweep(out, key, values, cache, name="approach", duration="0.3"):
    return run_sweep(
        out,
        key,
        values,
        "--scenario-file",
        SCAN_FILE,
        "--scenario-name",
        name,
        "--duration",
        duration,
        "--cache-dir",
        str(cache),
    )


def test_a_softer_phantom_indents_deeper_at_the_same_force(tmp_path, phantom_cache):
    # Drake's hydroelastic pressure is modulus x depth / deepest depth, so at the
    # controller's 6 N the 1e5 Pa phantom must yield further than the 4e5 Pa one
    # (about 15 mm against 7 mm: docs/station.md's calibration).
    out = tmp_path / "sweep"
    values = ["1e5", "4e5"]
    key = "phantom.hydroelastic_modulus"
    assert scan_sweep(out, key, values, phantom_cache, duration="1.8") == 0
    report = json.loads((out / "sweep.json").read_text())
    assert report["key"] == key and report["kind"] == "scan"
    assert [r["value"] for r in report["runs"]] == [1e5, 4e5]
    depth = {}
    for run, text in zip(report["runs"], values, strict=True):
        folder = out / run["folder"]
        assert run["status"] == "done" and run["folder"].endswith(text)
        resolved = load_scenario(folder / "scenario.yaml", "approach")
        assert resolved.phantom.hydroelastic_modulus == float(text)
        assert resolved.simulation_duration == 1.8
        summary = json.loads((folder / "summary.json").read_text())
        assert run["force_max_n"] == summary["force"]["max_n"]
        with open(folder / "traces.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))
        force = np.array([float(r["normal_force_n"]) for r in rows])
        assert force.max() == pytest.approx(summary["force"]["max_n"], rel=1e-6)
        held = [r for r in rows if r["mode"] == "CONTACT" and float(r["time_s"]) > 1.4]
        assert held, "the probe must be holding contact by 1.4 s"
        assert np.mean([float(r["normal_force_n"]) for r in held]) == pytest.approx(
            6.0, abs=0.5
        )
        depth[text] = np.mean([float(r["indentation_mm"]) for r in held])
    assert depth["1e5"] > 1.5 * depth["4e5"] > 0
    table = (out / "sweep.md").read_text()
    assert "| 1e5 | 00_1e5 |" in table and "| 4e5 | 01_4e5 |" in table
    assert (out / "sweep_traces.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_failing_value_is_reported_on_its_row_and_the_rest_still_run(
    tmp_path, phantom_cache, capsys
):
    out = tmp_path / "sweep"
    off_body = "[[0.05, 3.0]]"  # 3 m up the body: no skin there
    code = scan_sweep(
        out, "scan_path.waypoints", [off_body, "[[0.05, 0.0]]"], phantom_cache
    )
    assert code == 0  # one of two ran
    runs = json.loads((out / "sweep.json").read_text())["runs"]
    assert [r["status"] for r in runs] == ["failed", "done"]
    assert "no anterior skin" in runs[0]["error"]
    assert not (out / runs[0]["folder"]).exists()  # no empty folder left behind
    assert (out / runs[1]["folder"] / "summary.json").is_file()
    assert "FAILED: no anterior skin" in (out / "sweep.md").read_text()
    assert "1 of 2 runs failed" in capsys.readouterr().out


def test_an_unexpected_error_fails_its_value_only_and_sweep_json_is_written(
    tmp_path, monkeypatch, capsys
):
    import sono_drake.sim.run
    from sono_drake.errors import SonoDrakeError

    def failing_run(scenario, folder, name, **_):
        if scenario.random_seed == 1:
            raise RuntimeError("solver diverged")
        raise SonoDrakeError("no contact")

    monkeypatch.setattr(sono_drake.sim.run, "run_scenario", failing_run)
    out = tmp_path / "sweep"
    scan = ["--scenario-file", SCAN_FILE, "--scenario-name", "approach"]
    code = run_sweep(out, "random_seed", ["1", "2"], *scan)
    assert code == 1  # every value failed, and the sweep still reported them
    runs = json.loads((out / "sweep.json").read_text())["runs"]
    assert [(r["status"], r["error"]) for r in runs] == [
        ("failed", "RuntimeError: solver diverged"),
        ("failed", "no contact"),
    ]
    assert not any((out / r["folder"]).exists() for r in runs)
    assert "FAILED: RuntimeError: solver diverged" in (out / "sweep.md").read_text()
    assert "2 of 2 runs failed" in capsys.readouterr().out


def test_a_rerun_keeps_finished_runs_and_reruns_a_changed_one(tmp_path, phantom_cache):
    out = tmp_path / "sweep"
    key, values = "random_seed", ["1", "2"]
    assert scan_sweep(out, key, values, phantom_cache) == 0
    first = [
        out / r["folder"] for r in json.loads((out / "sweep.json").read_text())["runs"]
    ]
    stamps = [(f / "summary.json").stat().st_mtime_ns for f in first]
    # The second folder's run was of another scenario: it must run again.
    (first[1] / "scenario.yaml").write_text("approach: {}\n")
    assert scan_sweep(out, key, values, phantom_cache) == 0
    runs = json.loads((out / "sweep.json").read_text())["runs"]
    assert [r["status"] for r in runs] == ["kept", "done"]
    assert (first[0] / "summary.json").stat().st_mtime_ns == stamps[0]
    assert load_scenario(first[1] / "scenario.yaml", "approach").random_seed == 2


def test_a_navigation_sweep_compares_the_closed_loop_runs(tmp_path, phantom_cache):
    out = tmp_path / "sweep"
    code = run_sweep(
        out,
        "navigation.observation_noise",
        ["0.1"],
        "--duration",
        "3",
        "--cache-dir",
        str(phantom_cache),
    )
    assert code == 0
    report = json.loads((out / "sweep.json").read_text())
    (run,) = report["runs"]
    assert report["kind"] == "navigation" and run["status"] == "done"
    folder = out / run["folder"]
    summary = json.loads((folder / "summary.json").read_text())
    assert (folder / "log.mcap").stat().st_size > 0
    assert run["outcome"] == summary["outcome"]
    assert run["force_in_band"] == summary["force"]["in_band_fraction"]
    scenario = load_scenario(folder / "scenario.yaml", "default")
    assert scenario.navigation.observation_noise == 0.1
    t, force, _ = sweep.traces(sweep.SweepRun(0.1, "0.1", folder, "", scenario, "done"))
    assert len(t) > 10 and np.nanmax(force) > 1.0  # the probe pressed the phantom


def test_with_trials_each_value_runs_phantom_trials_from_the_same_starts(
    tmp_path, phantom_cache
):
    out = tmp_path / "sweep"
    values = ["0", "0.2"]
    code = run_sweep(
        out,
        "navigation.observation_noise",
        values,
        "--trials",
        "1",
        "--targets",
        "gallbladder",
        "--duration",
        "2.5",
        "--cache-dir",
        str(phantom_cache),
    )
    assert code == 0
    report = json.loads((out / "sweep.json").read_text())
    assert report["trials"] == 1 and report["seed"] == 0
    starts = []
    for run, value in zip(report["runs"], values, strict=True):
        trials = json.loads((out / run["folder"] / "trials.json").read_text())
        overall = trials["summary"]["overall"]
        assert run["status"] == "done"
        assert run["successes"] == overall["successes"]
        assert run["trials"] == overall["trials"] == 1
        (row,) = trials["trials"]
        summary = json.loads(
            (out / run["folder"] / row["folder"] / "summary.json").read_text()
        )
        starts.append(summary["X_BP_start"])
        scenario = load_scenario(
            out / run["folder"] / row["folder"] / "scenario.yaml", row["folder"]
        )
        assert scenario.navigation.observation_noise == float(value)
    assert starts[0] == starts[1]  # the same draw of starts for every value
    assert "| 0.2 | 01_0.2 | " in (out / "sweep.md").read_text()
    assert (out / "sweep_trials.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "extra, message",
    [
        (
            ["--scenario-file", SCAN_FILE, "--scenario-name", "approach"],
            "--trials needs a navigation scenario",
        ),
        (["--targets", "spleen"], "unknown target organ(s) 'spleen'"),
        (["--trials", "1"], "--trials must be >= 2 (one per target)"),
        # Each trial sets these from its own draw: every value would run the
        # same trials (the table looked like a comparison).
        (["--key", "random_seed", "1"], "--trials sets random_seed trial by trial"),
        (
            ["--key", "navigation.target", "pancreas"],
            "--trials sets navigation.target trial",
        ),
    ],
)
def test_trial_settings_that_fail_every_value_are_refused_first(
    tmp_path, capsys, extra, message
):
    key, value = "navigation.observation_noise", "0.1"
    if extra[:1] == ["--key"]:
        (key, value), extra = extra[1:], []
    code = run_sweep(tmp_path / "sweep", key, [value], "--trials", "2", *extra)
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "sweep").exists()


@pytest.mark.parametrize(
    "key, values, message",
    [
        ("phantom.no_such_field", ["1"], "unknown field 'no_such_field'"),
        ("phantom.friction", ["0.2", "5"], "friction must lie in [0.0, 2.0]"),
        ("random_seed", ["1", "1"], "repeat a value"),
        ("phantom..friction", ["0.2"], "not a dotted scenario field name"),
    ],
)
def test_bad_keys_and_values_are_one_line_and_run_nothing(
    tmp_path, capsys, key, values, message
):
    out = tmp_path / "sweep"
    code = run_sweep(
        out, key, values, "--scenario-file", SCAN_FILE, "--scenario-name", "approach"
    )
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not out.exists()


def test_values_are_read_as_yaml_with_exponents_as_numbers():
    assert sweep.parse_value("1e5") == 1e5
    assert sweep.parse_value("0.2") == 0.2
    assert sweep.parse_value("true") is True
    assert sweep.parse_value("pancreas") == "pancreas"
    assert sweep.parse_value("[1, 2]") == [1, 2]
    assert sweep.folder_name(3, "[[0.05, 0.0]]") == "03_0.05_0.0"
