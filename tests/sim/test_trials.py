"""sono-drake trials: specs, a tiny run, resuming."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sono_drake.sim.scenario import DIAGRAMS_DIR, load_scenario

QUICK = "{patient: {spacing_mm: 3.0}, navigation: {budget: 2, hold_after_end: 0.1}}"


def base():
    return load_scenario(DIAGRAMS_DIR / "navigation.yaml", "default", QUICK)


def test_specs_split_targets_and_spread_test_patients():
    from sono_drake.learning.checkpoint import read_checkpoint_info
    from sono_drake.sim.navigation import checkpoint_directory
    from sono_drake.sim.trials import make_specs, test_patient_indices

    info = read_checkpoint_info(checkpoint_directory(base()))
    patients = test_patient_indices(info)
    specs = make_specs(base(), info, trials=20, seed=3)
    assert [s.target for s in specs].count("gallbladder") == 10
    assert [s.target for s in specs].count("pancreas") == 10
    first = [s for s in specs if s.target == "gallbladder"]
    # Round robin over the held-out patients, then the next start of each.
    assert [s.patient for s in first[: len(patients)]] == [p for p, _ in patients]
    assert first[len(patients)].start_index == 1
    assert all(s.start_seed == 3 for s in specs)
    with pytest.raises(Exception, match="--trials"):
        make_specs(base(), info, trials=1, seed=0)


def test_a_checkpoint_from_ct_cases_is_refused_not_run_on_synthetic_namesakes():
    """Test patient case_00012 ran synthetic patient 12 under that name."""
    import copy

    from sono_drake.learning.checkpoint import read_checkpoint_info
    from sono_drake.sim.navigation import checkpoint_directory
    from sono_drake.sim.trials import TrialsError, test_patient_indices

    info = read_checkpoint_info(checkpoint_directory(base()))
    assert [i for _, i in test_patient_indices(info)] == [
        int(p.split("_")[1]) for p in info["provenance"]["navigation"]["test_patients"]
    ]
    ct = copy.deepcopy(info)
    ct["provenance"]["navigation"]["test_patients"] = ["case_00012", "patient_004"]
    with pytest.raises(TrialsError, match="'case_00012' is not a synthetic cohort"):
        test_patient_indices(ct)


def test_a_scenario_label_map_names_its_patient_as_the_dataset_builder_does():
    from sono_drake.learning.checkpoint import read_checkpoint_info
    from sono_drake.sim.navigation import checkpoint_directory
    from sono_drake.sim.trials import make_specs

    info = read_checkpoint_info(checkpoint_directory(base()))
    for label_file, patient in (
        ("/data/case_17/labels.nii.gz", "case_17"),  # a patient folder
        ("/data/case_18/labels.nii", "case_18"),  # uncompressed, as the builder
        ("/data/s0042.nii.gz", "s0042"),  # a file of a folder of label maps
        ("s0043.nii", "s0043"),
    ):
        scenario = base()
        scenario.patient.label_file = label_file
        specs = make_specs(scenario, info, trials=4, seed=0)
        assert {s.patient for s in specs} == {patient}
        assert [s.start_index for s in specs] == [0, 1, 0, 1]


def test_a_tiny_trial_run_writes_tables_and_resumes(tmp_path, phantom_cache):
    from sono_drake.sim.trials import run_trials

    result = run_trials(
        base(),
        tmp_path,
        trials=2,
        seed=0,
        workers=1,
        cache_dir=phantom_cache,
        progress=False,
    )
    assert set(result["summary"]) == {"gallbladder", "pancreas", "overall"}
    assert result["summary"]["overall"]["trials"] == 2
    rows = result["trials"]
    assert all(not r["failed"] for r in rows), rows
    assert all(r["actions"] <= 2 for r in rows)
    table = (tmp_path / "trials.md").read_text()
    assert "| overall |" in table and "14/19" in table
    assert (tmp_path / "trials.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Each trial's branch ends (8 per plan) and their sum over the trials.
    for r in rows:
        assert r["plans"] >= 1
        assert sum(r["branch_ends"].values()) == 8 * r["plans"]
    # The start's surface distance to the nearest view, and a path of at most
    # one dataset step (5 mm) per action plus the probe's tracking slack.
    for r in rows:
        assert r["d0_mm"] > 0 and 0 <= r["path_mm"] <= 5.0 * r["actions"] + 5.0
        assert 0 < r["nearest_view_mm"] <= r["start_position_error_mm"] + 1.0
        assert 0.0 <= r["soft_zone_fraction"] <= 1.0
        assert 0.0 <= r["handle_contact_fraction"] <= 1.0
        # The handle's share of the force exactly when it touched.
        touched = r["handle_contact_fraction"] > 0
        assert (r["handle_normal_mean_n"] is not None) == touched
    assert "joint soft zone % mean (trials)" in table
    assert "handle touching % mean (trials)" in table
    assert "| overall |" in table.split("Paths (successes")[1]
    overall = result["summary"]["overall"]["branch_ends"]
    assert sum(overall.values()) == 8 * sum(r["plans"] for r in rows)
    assert "- overall: " in table and f"({sum(overall.values())} branches)" in table
    stored = json.loads((tmp_path / "trials.json").read_text())
    assert stored["trials"] == rows
    stamps = {
        r["folder"]: (tmp_path / r["folder"] / "summary.json").stat().st_mtime_ns
        for r in rows
    }
    again = run_trials(
        base(),
        tmp_path,
        trials=2,
        seed=0,
        workers=1,
        cache_dir=phantom_cache,
        progress=False,
    )
    assert again["trials"] == rows
    for folder, stamp in stamps.items():
        assert (tmp_path / folder / "summary.json").stat().st_mtime_ns == stamp


def test_trial_tasks_travel_to_worker_processes():
    import pickle

    from sono_drake.sim.scenario import dump_scenario, scenario_from_yaml
    from sono_drake.sim.trials import TrialSpec, TrialTask, trial_scenario

    spec = TrialSpec(3, "pancreas", "patient_010", 10, 1, 5, 5)
    task = TrialTask(dump_scenario(base(), "base"), spec, "out", None, False)
    again = pickle.loads(pickle.dumps(task))
    scenario = trial_scenario(scenario_from_yaml(again.base_yaml, "base"), again.spec)
    assert scenario.navigation.target == "pancreas"
    assert scenario.patient.index == 10 and scenario.navigation.start_index == 1
    assert scenario.patient.spacing_mm == 3.0  # the base's own fields survive
    assert scenario.plant_config.time_step == base().plant_config.time_step


def test_a_trial_folder_is_reused_only_for_the_same_scenario_and_checkpoint(
    tmp_path, monkeypatch
):
    """A finished trial used to be reused after the base scenario changed (a
    larger budget, another imaginer): its old summary passed for the new run's."""
    from dataclasses import asdict, replace

    from sono_drake.sim.scenario import dump_scenario
    from sono_drake.sim.trials import TrialSpec, TrialTask, reusable_trial, trial_key

    spec = TrialSpec(0, "gallbladder", "patient_004", 4, 0, 0, 0)
    task = TrialTask(dump_scenario(base(), "base"), spec, str(tmp_path), None, False)
    task = replace(task, inputs_id="a")
    folder = tmp_path / spec.folder
    folder.mkdir()
    summary = {
        "outcome": "no_goal",
        "trial": asdict(spec),
        "trial_key": trial_key(task),
    }
    (folder / "summary.json").write_text(json.dumps(summary))
    assert reusable_trial(task) == summary
    changed = base()
    changed.navigation.budget = 5
    assert (
        reusable_trial(replace(task, base_yaml=dump_scenario(changed, "base"))) is None
    )
    assert reusable_trial(replace(task, inputs_id="b")) is None
    assert reusable_trial(replace(task, spec=replace(spec, start_index=1))) is None
    # --replay added on a resume: a trial run without its replay runs again (it
    # was reused, and no replay.html written); one with its replay is reused.
    wants_replay = replace(task, replay=True)
    assert reusable_trial(wants_replay) is None
    (folder / "replay.html").write_text("<html></html>")
    (folder / "summary.json").write_text(
        json.dumps({**summary, "replay": "replay.html"})
    )
    assert reusable_trial(wants_replay)["replay"] == "replay.html"
    (folder / "replay.html").unlink()  # listed, but gone
    assert reusable_trial(wants_replay) is None
    # Asked for and not possible where it ran (no replay module: null): running
    # again would not write it either, so every resume ran the trial again.
    (folder / "summary.json").write_text(json.dumps({**summary, "replay": None}))
    assert reusable_trial(wants_replay)["replay"] is None
    (folder / "summary.json").write_text(json.dumps(summary))
    # A folder from before a change to what outcomes depend on (the results
    # version: the handle's collision, the idle rule) is run again.
    import sono_drake.sim.trials as trials

    with monkeypatch.context() as patch:
        patch.setattr(trials, "TRIAL_RESULTS_VERSION", "before")
        assert reusable_trial(task) is None
    assert reusable_trial(task) == summary
    # A folder written before the key was recorded is run again.
    del summary["trial_key"]
    (folder / "summary.json").write_text(json.dumps(summary))
    assert reusable_trial(task) is None


def test_a_misspelt_target_is_refused_before_any_trial():
    from sono_drake.learning.checkpoint import read_checkpoint_info
    from sono_drake.sim.navigation import checkpoint_directory
    from sono_drake.sim.trials import TrialsError, make_specs

    info = read_checkpoint_info(checkpoint_directory(base()))
    with pytest.raises(TrialsError, match="unknown target organ.*'gallblader'"):
        make_specs(base(), info, 2, 0, targets=["gallblader"])
    with pytest.raises(TrialsError, match="named twice"):
        make_specs(base(), info, 2, 0, targets=["pancreas", "pancreas"])


def test_a_refused_trials_command_leaves_no_out_folder(tmp_path, capsys):
    from sono_drake.cli import main

    out = tmp_path / "new" / "trials"
    argv = ["trials", "--trials", "1", "--targets", "gallblader", "--out", str(out)]
    assert main(argv) == 2
    assert "unknown target organ" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()
    # Into an earlier run's folder: its trials.json stays.
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "trials.json").write_text('{"an": "earlier run"}')
    assert main(argv[:-1] + [str(earlier)]) == 2
    assert (earlier / "trials.json").read_text() == '{"an": "earlier run"}'


def _row(success, d0, path, local=0):
    return dict(
        failed=False,
        success=success,
        actions=10,
        final_position_error_mm=5.0,
        in_band_fraction=1.0,
        compute_ms_median=1.0,
        compute_ms_max=2.0,
        force_mean_n=6.0,
        force_max_n=6.5,
        safety_stop=False,
        real_time_factor=1.0,
        real_time_factor_excluding_planner=1.1,
        d0_mm=d0,
        path_mm=path,
        local_actions=local,
    )


def test_trial_summary_paths_and_spl():
    from sono_drake.sim.trials import summarize_trials

    rows = [
        _row(True, 100.0, 200.0, local=4),  # a detour: 0.5
        _row(True, 50.0, 40.0),  # shorter than d0: 1
        _row(False, 80.0, 300.0, local=2),  # a failure: 0
        {"failed": True, "success": False},  # crashed: a failure, 0
        {"failed": True, "success": False, "not_run": True},  # not counted
        dict(_row(False, None, None, local=2), d0_mm=None, path_mm=None),  # 0
    ]
    summary = summarize_trials(rows)
    # Over the 5 trials run (the crash and the unmeasured failure weigh 0; these
    # two used to be left out, which raised the SPL above the success rate).
    assert summary["spl"] == pytest.approx(100 * 1.5 / 5, abs=0.01)
    assert summary["spl"] <= summary["success_rate"]
    assert summary["d0_mm_mean"] == pytest.approx(75.0)  # successes only
    assert summary["path_mm_mean"] == pytest.approx(120.0)
    assert summary["local_actions_mean"] == pytest.approx(2.0)
    # Rows from before paths were measured: no SPL.
    old = [dict(_row(True, None, None), d0_mm=None, path_mm=None)]
    assert summarize_trials(old)["spl"] is None
    # Soft-zone time: the mean over the trials that measured it, and how many
    # had any; rows from before it was measured count in neither.
    assert summary["soft_zone_percent_mean"] is None
    zoned = [
        dict(_row(True, 1.0, 1.0), soft_zone_fraction=0.25, soft_zone_joints=[5, 7]),
        dict(_row(True, 1.0, 1.0), soft_zone_fraction=0.0, soft_zone_joints=[]),
        _row(False, 1.0, 1.0),
    ]
    summary = summarize_trials(zoned)
    assert summary["soft_zone_percent_mean"] == pytest.approx(12.5)
    assert summary["soft_zone_trials"] == 1
    # The error to the views' triangle over the successes; none where a reused
    # trial's summary predates it.
    regions = [
        dict(_row(True, 1.0, 1.0), final_region_error_mm=2.0),
        dict(_row(True, 1.0, 1.0), final_region_error_mm=4.0),
        dict(_row(False, 1.0, 1.0), final_region_error_mm=50.0),
    ]
    summary = summarize_trials(regions)
    assert summary["final_region_error_mm_mean"] == pytest.approx(3.0)
    assert summary["final_region_error_mm_sd"] == pytest.approx(np.sqrt(2.0))  # n-1
    mixed = summarize_trials(regions + [_row(True, 1.0, 1.0)])
    assert mixed["final_region_error_mm_mean"] is None


def test_the_final_error_is_also_given_over_all_trials_as_the_paper_does():
    """The paper's robot-phantom error is "across all trials": 30.77 mm is
    (10 x 37.70 + 9 x 23.07) / 19 over its 19 trials, not over its 14
    successes.  Table II's (final_error_mm) stays over the successes."""
    from sono_drake.sim.trials import summarize_trials, trials_markdown

    rows = [
        dict(_row(True, 1.0, 1.0), final_position_error_mm=10.0),
        dict(_row(True, 1.0, 1.0), final_position_error_mm=20.0),
        dict(_row(False, 1.0, 1.0), final_position_error_mm=80.0),
        {"failed": True, "success": False},  # crashed: no error to count
    ]
    summary = summarize_trials(rows)
    assert summary["final_error_mm_mean"] == pytest.approx(15.0)
    assert summary["final_error_mm_sd"] == pytest.approx(np.sqrt(50.0))
    assert summary["final_error_all_mm_mean"] == pytest.approx(110 / 3)
    all_sd = np.sqrt(((np.array([10, 20, 80]) - 110 / 3) ** 2).sum() / 2)
    assert summary["final_error_all_mm_sd"] == pytest.approx(all_sd)
    table = trials_markdown({"summary": {"overall": summary}, "trials": []})
    assert "36.7 ± 37.9" in table and "15.0 ± 7.1" in table


def test_the_trials_table_shows_each_trials_soft_zone_time():
    from sono_drake.sim.trials import summarize_trials, trials_markdown

    head = dict(index=0, target="pancreas", patient="patient_004", start_index=0)
    extra = dict(outcome="goal_reached", safety_events=[])
    rows = [
        dict(
            _row(True, 1.0, 1.0),
            **head,
            **extra,
            soft_zone_fraction=0.25,
            soft_zone_joints=[5, 7],
            branch_ends={},
        ),
        dict(_row(True, 1.0, 1.0), **dict(head, index=1), **extra, branch_ends={}),
    ]
    table = trials_markdown(
        {"summary": {"overall": summarize_trials(rows)}, "trials": rows}
    )
    lines = table.splitlines()
    assert "| 0 | pancreas | patient_004 | 0 | goal_reached |" in table
    assert next(x for x in lines if x.startswith("| 0 |")).endswith(
        "| 25.0 (5, 7) | none |"
    )
    assert next(x for x in lines if x.startswith("| 1 |")).endswith("| n/a | none |")
    overall = next(x for x in lines if x.startswith("| overall |"))
    assert "| 25.0 (1) |" in overall


def test_the_trials_table_shows_the_handles_contact_time():
    # Per trial its share of the scanning time; per group the mean over the
    # trials that measured it (a reused folder from before the handle collided
    # has none) and how many trials had any.
    from sono_drake.sim.trials import summarize_trials, trials_markdown

    head = dict(target="gallbladder", patient="patient_004", start_index=0)
    extra = dict(outcome="goal_reached", safety_events=[], branch_ends={})
    # The handle's share of the pressing force while it touched: none where it
    # never did (trial 1) or where the folder predates it (trial 3).
    shares = (1.5, None, 0.004)
    rows = [
        dict(
            _row(True, 1.0, 1.0),
            **head,
            **extra,
            index=i,
            handle_contact_fraction=f,
            handle_normal_mean_n=n,
        )
        for i, (f, n) in enumerate(zip((0.1, 0.0, 0.5), shares, strict=True))
    ] + [dict(_row(True, 1.0, 1.0), **head, **extra, index=3)]
    summary = summarize_trials(rows)
    assert summary["handle_contact_percent_mean"] == pytest.approx(20.0)
    assert summary["handle_contact_trials"] == 2
    assert summary["handle_normal_mean_n"] == pytest.approx(0.752)
    assert summarize_trials(rows[3:])["handle_contact_percent_mean"] is None
    assert summarize_trials(rows[3:])["handle_normal_mean_n"] is None
    table = trials_markdown({"summary": {"overall": summary}, "trials": rows})
    lines = table.splitlines()
    cells = {i: next(x for x in lines if x.startswith(f"| {i} |")) for i in range(4)}
    assert "| 100.0 | 10.0 (1.50) | n/a | none |" in cells[0]
    assert "| 100.0 | 0.0 | n/a | none |" in cells[1]
    assert "| 100.0 | 50.0 (<0.01) | n/a | none |" in cells[2]
    assert "| 100.0 | n/a | n/a | none |" in cells[3]
    overall = next(x for x in lines if x.startswith("| overall |"))
    assert "| 20.0 (2), 0.75 |" in overall


def test_tick_samples_are_the_last_trace_sample_at_or_before_each_tick():
    import numpy as np

    from sono_drake.sim.navigation import tick_sample_indices

    trace = np.arange(0.0, 1.0001, 0.25)  # 0, .25, .5, .75, 1
    index = tick_sample_indices(trace, [-0.1, 0.0, 0.3, 0.5, 2.0])
    assert index.tolist() == [0, 0, 1, 2, 4]


def test_a_trial_that_cannot_be_posed_is_not_run_and_not_in_the_rate(
    tmp_path, monkeypatch
):
    """A label map without the target: the trial is NOT RUN with its reason, the
    rate is over the trials that ran; a crash still counts as a failed trial."""
    from sono_drake.planning.patient_setup import PatientSetupError
    from sono_drake.sim import navigation
    from sono_drake.sim.scenario import dump_scenario
    from sono_drake.sim.trials import (
        TrialSpec,
        TrialTask,
        run_trial,
        summarize_trials,
        trial_row,
        trials_markdown,
    )

    def no_pancreas(scenario, *args, **kwargs):
        raise PatientSetupError("labels.nii.gz: no pancreas in the label map")

    monkeypatch.setattr(navigation, "run_navigation", no_pancreas)
    spec = TrialSpec(1, "pancreas", "case_1", -1, 0, 0, 0)
    task = TrialTask(dump_scenario(base(), "base"), spec, str(tmp_path), None, False)
    result = run_trial(task)
    assert result == {
        "not_run": True,
        "reason": "labels.nii.gz: no pancreas in the label map",
    }
    head = dict(target="pancreas", patient="case_1", start_index=0)
    skipped = trial_row(spec, result)
    assert skipped["not_run"] and not skipped["failed"] and not skipped["success"]
    won = dict(_row(True, 1.0, 1.0), index=0, **head, outcome="goal_reached")
    crashed = dict(index=2, **head, failed=True, success=False, reason="boom")
    rows = [dict(won, safety_events=[], branch_ends={}), skipped, crashed]
    summary = summarize_trials(rows)
    assert summary["trials"] == 3 and summary["not_run"] == 1
    assert summary["failed"] == 1 and summary["completed"] == 1
    assert summary["success_rate"] == pytest.approx(50.0)  # 1 of the 2 that ran
    table = trials_markdown({"summary": {"overall": summary}, "trials": rows})
    assert "| overall | 1/2 | 50.0 |" in table
    assert "NOT RUN: labels.nii.gz: no pancreas in the label map" in table
    assert "FAILED: boom" in table and "Not run (" in table and "overall 1." in table
    # Nothing ran at all: no rate.
    assert summarize_trials([skipped])["success_rate"] is None


def test_settings_that_fail_every_trial_stop_the_command_before_any_trial(
    tmp_path, monkeypatch
):
    """A prior bank the scenario asks for and the checkpoint lacks, or a
    checkpoint without navigation settings, are the user's to fix: the command
    stops before a trial runs, instead of reporting every trial NOT RUN.  Inside
    a trial such a NavigationError is a failure, not NOT RUN; only NotPosedError
    (and the setup errors) are."""
    from sono_drake.planning.prior_bank import BANK_FILE
    from sono_drake.sim import navigation
    from sono_drake.sim.navigation import NavigationError, NotPosedError
    from sono_drake.sim.scenario import dump_scenario
    from sono_drake.sim.trials import TrialSpec, TrialTask, run_trial, run_trials

    calls = []
    monkeypatch.setattr(
        navigation, "run_navigation", lambda *a, **k: calls.append(a) or {}
    )
    shipped = navigation.checkpoint_directory(base())

    def checkpoint_without(name: str):
        """The shipped checkpoint's files but ``name`` (linked, in tmp_path)."""
        folder = tmp_path / f"without_{name}"
        folder.mkdir()
        for item in shipped.iterdir():
            if item.name != name:
                (folder / item.name).symlink_to(item)
        return folder

    def scenario(navigation_text: str):
        text = f"{{navigation: {{{navigation_text}}}}}"
        return load_scenario(DIAGRAMS_DIR / "navigation.yaml", "default", text)

    folder = checkpoint_without(BANK_FILE)
    with pytest.raises(NavigationError, match="scripts/prior_bank.py"):
        run_trials(
            scenario(f"checkpoint: '{folder}', prior: retrieval"),
            tmp_path / "trials",
            trials=2,
            progress=False,
        )
    # A checkpoint trained before checkpoints carried their navigation settings.
    old = checkpoint_without("model.json")
    info = json.loads((shipped / "model.json").read_text())
    del info["provenance"]["navigation"]
    (old / "model.json").write_text(json.dumps(info))
    with pytest.raises(NavigationError, match="no navigation settings"):
        run_trials(
            scenario(f"checkpoint: '{old}'"), tmp_path / "trials", 2, progress=False
        )
    assert calls == [] and not (tmp_path / "trials" / "trials.json").exists()

    # A label file that is not there, or a label-map YAML that is not: every
    # trial failed "file not found", and the command ended 0/N with exit code 0.
    def with_patient(patient_text: str):
        return load_scenario(
            DIAGRAMS_DIR / "navigation.yaml", "default", f"{{patient: {patient_text}}}"
        )

    typo = tmp_path / "typo.nii.gz"
    with pytest.raises(NavigationError, match="typo.nii.gz: no such file"):
        run_trials(
            with_patient(f"{{label_file: '{typo}'}}"), tmp_path / "trials", 2,
            progress=False,
        )  # fmt: skip
    typo.write_bytes(b"a label map")
    with pytest.raises(NavigationError, match="patient.label_map: .*mine.yaml"):
        navigation.check_navigation_inputs(
            with_patient(f"{{label_file: '{typo}', label_map: '{tmp_path}/mine.yaml'}}")
        )
    assert calls == []
    # "auto" without a bank keeps the atlas prior: no error.
    navigation.check_navigation_inputs(scenario(f"checkpoint: '{folder}', prior: auto"))

    spec = TrialSpec(0, "gallbladder", "case_1", -1, 0, 0, 0)
    task = TrialTask(dump_scenario(base(), "base"), spec, str(tmp_path), None, False)

    def raising(error):
        def run(*args, **kwargs):
            raise error

        return run

    monkeypatch.setattr(
        navigation, "run_navigation", raising(NavigationError("checkpoint x: bad"))
    )
    with pytest.raises(NavigationError, match="checkpoint x"):
        run_trial(task)
    monkeypatch.setattr(
        navigation, "run_navigation", raising(NotPosedError("only 0 free starts"))
    )
    assert run_trial(task) == {"not_run": True, "reason": "only 0 free starts"}
    # The setup's leftovers go, and the reason stays for a resumed run to reuse.
    folder = tmp_path / spec.folder
    folder.mkdir()
    (folder / "scenario.yaml").write_text("left by the setup")
    (folder / "log.mcap").write_bytes(b"aborted")
    assert run_trial(task)["not_run"]
    assert sorted(p.name for p in folder.iterdir()) == ["summary.json"]
    monkeypatch.setattr(
        navigation, "run_navigation", raising(AssertionError("ran again"))
    )
    reused = run_trial(task)
    assert reused["not_run"] and reused["reason"] == "only 0 free starts"


def test_a_trial_past_its_time_limit_fails_and_the_others_go_on(tmp_path, monkeypatch):
    import time

    from sono_drake.sim import navigation
    from sono_drake.sim.navigation import NotPosedError
    from sono_drake.sim.trials import run_trials

    calls = []

    def first_never_ends(scenario, *args, **kwargs):
        calls.append(scenario.navigation.target)
        if len(calls) == 1:
            time.sleep(3600)  # stuck, as in a native call that never returns
        raise NotPosedError("only 0 free starts")

    monkeypatch.setattr(navigation, "run_navigation", first_never_ends)
    result = run_trials(
        base(), tmp_path, trials=2, seed=0, workers=1, progress=False, time_limit=2
    )
    first, second = result["trials"]
    assert first["failed"] and not first["success"]
    assert first["reason"] == f"{first['folder']}: stopped at its time limit of 2 s"
    assert second["not_run"] and second["reason"] == "only 0 free starts"
    assert len(calls) == 2
    # A stopped trial left no summary: a rerun runs it again.
    assert not (tmp_path / first["folder"] / "summary.json").exists()
    assert json.loads((tmp_path / "trials.json").read_text())["trials"][0] == first


def test_every_trial_not_run_ends_the_command_with_an_error(
    tmp_path, monkeypatch, capsys
):
    """A phantom placed out of reach made every trial NOT RUN, and the command
    said "0/0 successes (n/a)" with exit code 0."""
    from sono_drake.cli import main
    from sono_drake.errors import SetupError
    from sono_drake.sim import navigation

    def out_of_reach(*args, **kwargs):
        raise SetupError("no start pose in the arm's reach")

    monkeypatch.setattr(navigation, "run_navigation", out_of_reach)
    out = tmp_path / "trials"
    code = main(["trials", "--trials", "2", "--out", str(out), "--time-limit", "0"])
    captured = capsys.readouterr()
    assert code == 2
    line = captured.err.strip().splitlines()[-1]  # after the progress bar
    assert line.startswith("sono-drake trials: error: no trial ran: all 2 were NOT RUN")
    assert "no start pose in the arm's reach" in line
    # The record is written all the same, with each trial's reason.
    rows = json.loads((out / "trials.json").read_text())["trials"]
    assert [r["not_run"] for r in rows] == [True, True]


def test_a_fixed_segmentation_or_a_new_prior_bank_runs_the_trials_again(tmp_path):
    """The reuse key held the base scenario and the checkpoint only: a label map
    fixed in place, or a prior bank regenerated for `prior: retrieval`, reused
    every earlier result as if it were new."""
    from sono_drake.planning.prior_bank import BANK_FILE
    from sono_drake.sim.navigation import checkpoint_directory
    from sono_drake.sim.trials import checkpoint_identity, inputs_identity

    shipped = checkpoint_directory(base())
    # The synthetic patient with the atlas prior: the checkpoint's identity, so
    # the folders of earlier runs keep their keys.
    assert inputs_identity(base()) == checkpoint_identity(shipped)
    folder = tmp_path / "checkpoint"
    folder.mkdir()
    for item in shipped.iterdir():
        if item.name != BANK_FILE:
            (folder / item.name).symlink_to(item)
    (folder / BANK_FILE).write_bytes(b"bank one")

    def scenario(text: str):
        return load_scenario(DIAGRAMS_DIR / "navigation.yaml", "default", text)

    atlas = scenario(f"{{navigation: {{checkpoint: '{folder}'}}}}")
    retrieval = scenario(
        f"{{navigation: {{checkpoint: '{folder}', prior: retrieval}}}}"
    )
    first = inputs_identity(retrieval)
    assert inputs_identity(atlas) == checkpoint_identity(folder) != first
    (folder / BANK_FILE).write_bytes(b"bank two")
    assert inputs_identity(retrieval) != first
    assert inputs_identity(atlas) == checkpoint_identity(folder)  # it reads no bank

    labels = tmp_path / "seg.nii.gz"
    labels.write_bytes(b"a segmentation")
    label_map = tmp_path / "mine.yaml"
    label_map.write_text("a label map")
    patient = scenario(
        f"{{patient: {{label_file: '{labels}', label_map: '{label_map}'}}}}"
    )
    before = inputs_identity(patient)
    labels.write_bytes(b"the segmentation, fixed")
    fixed = inputs_identity(patient)
    label_map.write_text("the label map, edited")
    assert len({before, fixed, inputs_identity(patient)}) == 3


def test_a_rerun_that_stops_midway_leaves_no_earlier_tables(tmp_path, monkeypatch):
    """Only trials.json went when a rerun started: stopped midway, it left the
    earlier trials.md and trials.png describing trials whose folders were now
    partly new."""
    import sono_drake.parallel as parallel
    from sono_drake.sim.trials import run_trials

    out = tmp_path / "trials"
    out.mkdir()
    for name in ("trials.json", "trials.md", "trials.png", "notes.txt"):
        (out / name).write_text("an earlier run's")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(parallel, "map_with_progress", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_trials(base(), out, trials=2, progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_trial_folders_of_an_earlier_run_are_named_not_taken_for_this_one(
    tmp_path, monkeypatch, capsys
):
    """Folders are numbered over all targets, so another --trials or --targets
    leaves an earlier run's trial folders beside this run's, complete-looking,
    that a glob over trial_* takes for this run's: the run names them."""
    from sono_drake.learning.checkpoint import read_checkpoint_info
    from sono_drake.sim import navigation
    from sono_drake.sim.navigation import NotPosedError
    from sono_drake.sim.trials import make_specs, run_trials

    def not_posed(*args, **kwargs):
        raise NotPosedError("only 0 free starts")

    monkeypatch.setattr(navigation, "run_navigation", not_posed)

    info = read_checkpoint_info(navigation.checkpoint_directory(base()))
    mine = [s.folder for s in make_specs(base(), info, 2, 0)]
    for name in (mine[0], "trial_019_pancreas"):
        (tmp_path / name).mkdir()
    (tmp_path / "trial_notes.txt").write_text("a file, not a trial folder")
    run_trials(base(), tmp_path, trials=2, seed=0, progress=False)
    err = capsys.readouterr().err
    assert "note: 1 trial folder(s)" in err and "(trial_019_pancreas)" in err


def test_every_trial_failing_ends_the_command_with_an_error(
    tmp_path, monkeypatch, capsys
):
    """Every trial raising (here the diagram) printed "0/2 successes" and ended
    with exit code 0, as if the planner had failed twice."""
    from sono_drake.cli import main
    from sono_drake.sim import navigation

    def broken(*args, **kwargs):
        raise RuntimeError("the diagram could not be built")

    monkeypatch.setattr(navigation, "run_navigation", broken)
    out = tmp_path / "trials"
    code = main(["trials", "--trials", "2", "--out", str(out), "--time-limit", "0"])
    assert code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith(
        "sono-drake trials: error: no trial finished: 2 failed and 0 were NOT RUN"
    )
    assert "the diagram could not be built" in line
    rows = json.loads((out / "trials.json").read_text())["trials"]
    assert [r["failed"] for r in rows] == [True, True]
