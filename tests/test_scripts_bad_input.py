"""scripts/*.py on bad input: one error line (exit 2) before any work, never a
traceback; a failing child's stderr shown; an existing prior bank kept."""

from __future__ import annotations

import importlib.util

import pytest

from sono_drake.sim.scenario import DIAGRAMS_DIR
from tests.scripts import load_script, refused_line


@pytest.mark.parametrize(
    "name, argv, message",
    [
        ("bench_closed_loop", ["--repeats", "0"], "--repeats >= 1"),
        ("bench_closed_loop", ["--duration", "0"], "--duration must be > 0"),
        ("bench_graph", ["--runs", "0"], "--runs must be >= 1"),
        ("bench_log", ["--minutes", "0"], "--minutes must be > 0"),
        ("bench_log", ["--runs", "0"], "--runs >= 1"),
        ("bench_label_load", ["--repeats", "0"], "--repeats >= 1"),
        ("bench_world_model", ["--repeats", "0"], "--repeats, --threads"),
        ("bench_cohort", ["--patients", "0"], "--patients and --workers"),
        ("bench_cohort", ["--spacing-mm", "0.5"], "--spacing-mm must lie in 0.75..5"),
        ("bench_label_load", ["--spacing-mm", "0.5"], "must lie in 0.75..5"),
        ("bench_planner", ["--repeats", "0"], "--repeats must be >= 1"),
        ("bench_station", ["--duration", "-1"], "--duration must be > 0"),
        # --cpu takes an optional core in both station benchmarks.
        ("bench_station", ["--cpu", "99999"], "--cpu 99999: "),
        ("bench_closed_loop", ["--cpu", "99999"], "--cpu 99999: "),
        ("calibrate_phantom", ["--moduli", "1e5", "0"], "--moduli must be > 0"),
        ("calibrate_phantom", ["--duration", "0"], "--duration must be > 0"),
        ("bench_scaling", ["--cohort", "c", "--runs", "gpu:1"], "'gpu:1'"),
        ("bench_scaling", ["--cohort", "c", "--runs", "local:0"], "'local:0'"),
        ("bench_scaling", ["--cohort", "c", "--runs", "local"], "'local'"),
        ("bench_scaling", ["--cohort", "c", "--runs", "local:1", "local:1"], "twice"),
        ("bench_scaling", ["--cohort", "c", "--patients", "0"], "--patients"),
    ],
)
def test_counts_and_durations_out_of_range_are_refused_first(
    name, argv, message, capsys, monkeypatch
):
    # bench_graph pins the thread counts in os.environ when it loads: undo it after.
    for variable in (
        "NUMBA_NUM_THREADS",
        "OMP_NUM_THREADS",
        "MKL_NUM_THREADS",
        "OPENBLAS_NUM_THREADS",
    ):
        monkeypatch.setenv(variable, "1")
    line = refused_line(capsys, load_script(name).main, argv)
    assert "error:" in line and message in line


@pytest.mark.parametrize(
    "name, argv",
    [
        ("bench_station", []),
        ("bench_closed_loop", []),
        ("calibrate_phantom", []),
    ],
)
def test_an_unknown_scenario_is_one_line(name, argv, capsys):
    line = refused_line(
        capsys, load_script(name).main, [*argv, "--scenario-name", "no_such"]
    )
    assert "no scenario named 'no_such'" in line


def test_a_missing_scenario_file_is_one_line(capsys, tmp_path):
    missing = tmp_path / "missing.yaml"
    main = load_script("bench_station").main
    line = refused_line(capsys, main, ["--scenario-file", str(missing)])
    assert str(missing) in line


def test_ray_runs_without_ray_say_how_to_get_it(capsys, monkeypatch):
    script = load_script("bench_scaling")
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "ray" else real(name, *a),
    )
    argv = ["--cohort", "c", "--runs", "local:1", "ray:2"]
    line = refused_line(capsys, script.main, argv)
    assert 'pip install -e ".[ray]"' in line and "--runs local:1 local:2" in line


def test_builds_are_compared_by_part_names_and_bytes(tmp_path):
    script = load_script("bench_scaling")

    def build(name, parts):
        (tmp_path / name / "parts").mkdir(parents=True)
        for part, data in parts.items():
            (tmp_path / name / "parts" / part).write_bytes(data)
        return tmp_path / name

    first = build("local1", {"a.npz": b"1", "b.npz": b"2"})
    same = build("ray2", {"a.npz": b"1", "b.npz": b"2"})
    assert script.same_parts(first, same) is None
    fewer = script.same_parts(first, build("local2", {"a.npz": b"1"}))
    assert "local2 has part files ['a.npz']" in fewer
    changed = script.same_parts(first, build("ray1", {"a.npz": b"1", "b.npz": b"3"}))
    assert changed == "parts/b.npz differs between local1 and ray1"


def test_a_failing_child_shows_its_stderr(tmp_path):
    script = load_script("bench_label_load")
    missing = tmp_path / "missing.nii.gz"
    with pytest.raises(SystemExit) as exit_:
        script.measure(missing, "load")
    message = str(exit_.value.code)
    assert message.startswith("bench_label_load: the load step failed (exit 1):")
    assert "missing.nii.gz" in message  # the child's own error, from its stderr
    assert len(message) < 2100


def test_an_existing_prior_bank_is_kept_without_force(capsys, tmp_path):
    script = load_script("prior_bank")
    checkpoint = tmp_path / "checkpoint"
    checkpoint.mkdir()
    (checkpoint / "model.json").write_text("{}")
    (checkpoint / "prior_bank.npz").write_bytes(b"the shipped bank")
    argv = [str(tmp_path / "no_dataset"), str(checkpoint)]
    line = refused_line(capsys, script.main, argv)
    assert line.endswith("prior_bank.npz exists; give --force to replace it")
    # With --force the next check speaks: there is no dataset.
    line = refused_line(capsys, script.main, [*argv, "--force"])
    assert "no manifest.json" in line
    assert (checkpoint / "prior_bank.npz").read_bytes() == b"the shipped bank"


def test_calibration_prints_the_scenarios_target_and_a_run_without_a_hold(
    capsys, tmp_path, monkeypatch
):
    # The simulation is replaced: this checks what the script reads and prints.
    import sono_drake.sim.diagram
    import sono_drake.sim.run

    monkeypatch.setattr(sono_drake.sim.diagram, "build_scan_diagram", lambda s, **_: s)
    monkeypatch.setattr(sono_drake.sim.run, "simulate", lambda scan, s, **_: None)
    no_hold = {
        "force": {"hold_n": {"samples": 0}, "hold_indentation_m": {"samples": 0}}
    }
    monkeypatch.setattr(sono_drake.sim.run, "summarize", lambda *_: no_hold)
    scenarios = tmp_path / "scan.yaml"
    scenarios.write_text(
        (DIAGRAMS_DIR / "scan.yaml").read_text()
        + "\nfirm:\n  controller: {force_target: 8.0}\n"
        "  scan_path: {waypoints: [[0.05, 0.0]], start_dwell: 3.0, end_dwell: 0.0}\n"
    )
    script = load_script("calibrate_phantom")
    argv = ["--scenario-file", str(scenarios), "--scenario-name", "firm"]
    assert script.main([*argv, "--moduli", "2e5"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "force target 8 N (firm)"
    assert lines[-1].split() == ["2e+05", "no", "hold", "within", "--duration"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--patients", "4"], "--patients must exceed the 4 test patients, got 4"),
        (["--workers", "0"], "--workers must be >= 1, got 0"),
    ],
)
def test_bench_dataset_refuses_a_run_it_cannot_make(argv, message, capsys):
    line = refused_line(capsys, load_script("bench_dataset").main, argv)
    assert message in line


def test_bench_dataset_checks_its_keep_folder_before_the_cohort(capsys, tmp_path):
    a_file = tmp_path / "kept"
    a_file.write_text("not a folder")
    main = load_script("bench_dataset").main
    line = refused_line(capsys, main, ["--keep", str(a_file)])
    assert f"--keep folder {a_file} is an existing file" in line


def test_bench_dataset_refuses_a_keep_folder_holding_an_earlier_build(capsys, tmp_path):
    (tmp_path / "dataset").mkdir()
    main = load_script("bench_dataset").main
    line = refused_line(capsys, main, ["--keep", str(tmp_path)])
    assert "already holds a cohort or a dataset" in line


def test_cross_patient_goals_refuses_the_summary_file_for_the_trials_file(
    capsys, tmp_path
):
    """navigation.json (the summary) sits beside navigation_trials.json; given
    for --trials it passed the check and ended in a TypeError traceback."""
    import json

    summary = tmp_path / "navigation.json"
    entry = {"near": {}, "far": {}, "overall": {"successes": 1, "trials": 2}}
    summary.write_text(
        json.dumps({"world_model": {"gallbladder": {"execute_1": entry}}})
    )
    line = refused_line(
        capsys,
        load_script("cross_patient_goals").main,
        [str(tmp_path / "no_dataset"), "--trials", str(summary)],
    )
    assert "give navigation_trials.json, not navigation.json" in line
