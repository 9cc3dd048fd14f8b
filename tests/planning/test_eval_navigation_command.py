"""The eval-navigation command: flags, bad input, and (slow) an end-to-end run."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from sono_drake.cli import build_parser, main
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.parallel import threads_per_worker
from tests.scripts import load_script, refused_line

DASHED = re.compile(r"^--[a-z0-9]+(-[a-z0-9]+)*$")


def test_every_flag_uses_dashes():
    parser = build_parser(["eval-navigation"])
    action = next(a for a in parser._actions if a.dest == "command")
    flags = [
        option
        for a in action.choices["eval-navigation"]._actions
        for option in a.option_strings
        if option not in ("-h", "--help")
    ]
    assert "--observation-noise" in flags and "--workers" in flags
    assert [f for f in flags if not DASHED.match(f)] == []


def test_a_missing_dataset_is_one_line_and_exit_2(tmp_path, capsys):
    code = main(
        [
            "eval-navigation",
            "--dataset",
            str(tmp_path / "none"),
            "--out",
            str(tmp_path / "out"),
            "--planner",
            "random",
        ]
    )
    assert code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "navigation.json").exists()


@pytest.mark.slow
def test_end_to_end_on_a_tiny_dataset_and_model(tmp_path, capsys):
    from dataclasses import replace

    from sono_drake.anatomy.synthetic import write_cohort
    from sono_drake.data.build import DatasetConfig, build_dataset
    from sono_drake.planning.planner import INVALID_CHECKS
    from sono_drake.trajectories.paths import PathConfig

    cohort, dataset, cache = tmp_path / "c", tmp_path / "d", str(tmp_path / "s")
    write_cohort(cohort, 3, seed=11, spacing_mm=3.0, workers=1, progress=False)
    config = DatasetConfig(
        test_patients=1,
        seed=5,
        paths=replace(PathConfig(), starts_per_patient=2),
        pictures=False,
    )
    build_dataset(cohort, dataset, config, workers=1, cache_dir=cache, progress=False)
    model = tmp_path / "m"
    assert (
        main(
            [
                "train",
                "--dataset",
                str(dataset),
                "--out",
                str(model),
                "--preset",
                "tiny",
                "--epochs",
                "1",
                "--max-train-samples",
                "256",
                "--threads",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    out = tmp_path / "nav"
    out.mkdir()
    (out / "navigation_noise.png").write_text("an earlier run's noise sweep")
    args = [
        "eval-navigation",
        "--checkpoint",
        str(model),
        "--dataset",
        str(dataset),
        "--trials",
        "2",
        "--execute",
        "1",
        "5",
        "--planner",
        "world_model",
        "oracle",
        "greedy",
        "random",
        "--budget",
        "6",
        "--threads",
        "1",
        "--cache-dir",
        cache,
        "--no-progress",
    ]
    assert main(args + ["--out", str(out)]) == 0
    # This run made no noise sweep: the earlier run's picture is gone.
    assert not (out / "navigation_noise.png").exists()
    result = json.loads((out / "navigation.json").read_text())
    for planner in ("world_model", "oracle", "greedy", "random"):
        for target in ("gallbladder", "pancreas"):
            for h in (1, 5):
                entry = result[planner][target][f"execute_{h}"]
                assert set(entry) == {"near", "far", "overall"}
                assert entry["overall"]["trials"] == 2
    pictures = ("navigation_paths.png", "navigation_success.png")
    for name in ("navigation.md", *pictures, "navigation_efficiency.png"):
        assert (out / name).stat().st_size > 0
    # Beside the paper's metrics: paths, SPL and the dataset's reference paths
    # (one row per target, counting every test trajectory of that target).
    assert 0.0 <= result["random"]["pancreas"]["execute_1"]["overall"]["spl"] <= 100
    reference = json.loads((out / "navigation_config.json").read_text())[
        "reference_paths"
    ]
    test_rows = np.load(dataset / "test" / "trajectories.npy")
    for organ, target in enumerate(("gallbladder", "pancreas")):
        assert reference[target]["paths"] == int((test_rows[:, 3] == organ).sum())
        assert 0 < reference[target]["reached"] <= reference[target]["paths"]
    assert (out / "navigation.md").read_text().count("| reference path |") == 2
    # Where the failed trials ended: one row per target, planner and h (P = 0:
    # exact observations, so no failure passed an exact match).
    ended = [
        line.split(" | ")
        for line in (out / "navigation.md").read_text().splitlines()
        if line.startswith("| ")
        and line.endswith(" |")
        and " | 0 | " in line
        and line.split(" | ")[1] in ("world_model", "oracle", "greedy", "random")
    ]
    assert len(ended) == 2 * 4 * 2
    assert all(row[-1] == "0 |" for row in ended)
    # The planners' trials count their plans (at least one each); the baselines'
    # do not plan.
    trials = json.loads((out / "navigation_trials.json").read_text())
    for record in trials["world_model"]["execute_1"] + trials["oracle"]["execute_5"]:
        assert 1 <= record["plans"] and 0 <= record["plans_set_aside"] < record["plans"]
        assert 0 <= record["goal_plans"] <= record["plans"]
        # Every plan's 8 branches ended one way or another.
        assert sum(record["branch_ends"].values()) == 8 * record["plans"]
        assert set(record["branch_ends"]) <= {"goal", "limit", *INVALID_CHECKS}
    assert all("plans" not in r for r in trials["greedy"]["execute_1"])
    # The baselines ran once for both h: their trials are filed once (execute_1),
    # their summary under each h.
    for baseline in ("greedy", "random"):
        assert set(trials[baseline]) == {"execute_1"}
        assert result[baseline]["pancreas"]["execute_5"]["overall"]["errors"] == 0
    for record in trials["random"]["execute_1"]:  # every move is a nominal step
        assert record["path_mm"] > 0 and record["actions"] > 0
    # A noise sweep keeps every level's trials; its first level's are the
    # navigation_trials.json of the run.
    noisy = tmp_path / "nav_noise"
    sweep_args = args[: args.index("--execute")] + ["--execute", "1", "5"]
    sweep_args += ["--planner", "greedy"] + args[args.index("--budget") :]
    sweep_args += ["--observation-noise", "0", "0.5"]
    assert main(sweep_args + ["--out", str(noisy)]) == 0
    levels = json.loads((noisy / "navigation_noise_trials.json").read_text())
    assert set(levels) == {"0", "0.5"}
    assert levels["0"] == json.loads((noisy / "navigation_trials.json").read_text())
    assert levels["0"]["greedy"]["execute_1"] == trials["greedy"]["execute_1"]
    assert len(levels["0.5"]["greedy"]["execute_1"]) == 4  # 2 trials x 2 targets
    for record in levels["0"]["greedy"]["execute_1"]:  # exact observations
        assert record["best_exact_goal_distance"] == record["best_goal_distance"]
    noisy_records = levels["0.5"]["greedy"]["execute_1"]
    for record in noisy_records:
        assert 0.0 <= record["nearest_view_mm"] <= record["final_error_mm"]
        assert record["best_exact_goal_distance"] >= 0.0
    report = (noisy / "navigation.md").read_text()
    assert "| target | planner | h | P | failed | within 10 mm of a view |" in report
    from sono_drake.evaluation.navigation import failure_ends

    tau = json.loads((noisy / "navigation_config.json").read_text())["tau"]
    for target in ("gallbladder", "pancreas"):
        mine = [r for r in noisy_records if r["target"] == target]
        ends = failure_ends(mine, tau)
        cells = [ends["failed"], ends["near_view"], ends["passed_match"]]
        row = f"| {target} | greedy | 1 | 0.5 | " + " | ".join(map(str, cells)) + " |"
        assert row in report.splitlines()
        # A baseline runs once for every h: its h = 5 row is the same trials'.
        assert row.replace("| 1 | 0.5 |", "| 5 | 0.5 |") in report.splitlines()
    assert any(  # the noise shows: observed and exact d_goal part
        r["best_exact_goal_distance"] != r["best_goal_distance"] for r in noisy_records
    )
    sweep = json.loads((noisy / "navigation_noise.json").read_text())
    won = sum(r["success"] for r in levels["0.5"]["greedy"]["execute_1"])
    assert won == sum(
        sweep["0.5"]["greedy"][t]["execute_1"]["overall"]["successes"]
        for t in ("gallbladder", "pancreas")
    )
    # Same seed -> same trials, with one or two worker processes.
    again = tmp_path / "nav2"
    assert main(args + ["--out", str(again), "--workers", "2"]) == 0
    assert json.loads((again / "navigation_trials.json").read_text()) == json.loads(
        (out / "navigation_trials.json").read_text()
    )
    assert json.loads((again / "navigation_config.json").read_text())["threads"] == 1
    # One group over two workers: its trials split in two, the same records
    # (the oracle imagines without the model, so no batch can round otherwise).
    split = tmp_path / "nav_split"
    oracle_only = args[: args.index("--execute")] + ["--execute", "1"]
    oracle_only += ["--planner", "oracle"] + args[args.index("--budget") :]
    assert main(oracle_only + ["--out", str(split), "--workers", "2"]) == 0
    assert (
        json.loads((split / "navigation_trials.json").read_text())["oracle"][
            "execute_1"
        ]
        == json.loads((out / "navigation_trials.json").read_text())["oracle"][
            "execute_1"
        ]
    )
    # Two worker processes with the progress bar on: one bar of finished trials
    # over every group (2 groups x 4 trials), the same trials.
    bars = tmp_path / "nav3"
    # No --threads: the two workers share this machine's CPUs (the model-free
    # planners' trials do not depend on it).
    quiet = [a for a in args if a != "--no-progress"]
    del quiet[quiet.index("--threads") : quiet.index("--threads") + 2]
    planners = quiet.index("--planner")
    quiet[planners + 1 : planners + 5] = ["greedy", "random"]
    capsys.readouterr()
    assert main(quiet + ["--out", str(bars), "--workers", "2"]) == 0
    err = capsys.readouterr().err
    assert "8/8" in err and "trial" in err
    first = json.loads((out / "navigation_trials.json").read_text())
    third = json.loads((bars / "navigation_trials.json").read_text())
    assert third == {k: first[k] for k in ("greedy", "random")}
    settings = json.loads((bars / "navigation_config.json").read_text())
    assert settings["threads"] == threads_per_worker(2)
    # The training patients, for choosing planner settings (with the prior on).
    train = tmp_path / "nav_train"
    train_args = args[: args.index("--planner")] + ["--planner", "world_model"]
    train_args += args[args.index("--budget") :] + ["--prior-radius-mm", "30"]
    train_args += ["--tau", "0.4"]  # not the manifest's
    train_args += ["--prior-shift-mm", "50"]  # the atypical-anatomy stress test
    train_args += ["--prior", "retrieval"]  # from the checkpoint's goal graphs
    assert main(train_args + ["--out", str(train), "--patients", "train"]) == 0
    settings = json.loads((train / "navigation_config.json").read_text())
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert manifest["tau"]["tau"] != 0.4
    assert settings["tau"] == 0.4 and settings["tau_source"] == "--tau"
    assert "tau = 0.4000 (set by --tau)" in (train / "navigation.md").read_text()
    first_settings = json.loads((out / "navigation_config.json").read_text())
    assert first_settings["tau"] == manifest["tau"]["tau"]
    assert first_settings["tau_source"] == "manifest"
    assert settings["navigated_patients"] == manifest["splits"]["train"]["patients"]
    assert settings["test_patients"] == [] and settings["patients_split"] == "train"
    assert settings["navigation"]["planner"]["prior_radius_mm"] == 30.0
    assert settings["navigation"]["prior_shift_mm"] == 50.0
    assert first_settings["navigation"]["prior_shift_mm"] == 0.0
    assert settings["navigation"]["prior"] == "retrieval"
    assert first_settings["navigation"]["prior"] == "atlas"
    # Training wrote the Drake loop's bank of the retrieval prior; the script
    # rewrites it for the same dataset (the same numbers) and prints the priors.
    from sono_drake.planning.prior_bank import PriorBank

    written = PriorBank.load(model / "prior_bank.npz", DEFAULT_SCHEMA)
    capsys.readouterr()
    assert load_script("prior_bank").main([str(dataset), str(model)]) == 0
    printed = capsys.readouterr().out
    assert "waypoints ->" in printed and "retrieval prior" in printed
    again = PriorBank.load(model / "prior_bank.npz", DEFAULT_SCHEMA)
    np.testing.assert_array_equal(again.positions_C, written.positions_C)
    assert "**Stress test**" in (train / "navigation.md").read_text()
    trials = json.loads((train / "navigation_trials.json").read_text())
    for record in trials["world_model"]["execute_1"]:
        assert record["best_goal_distance"] <= record["final_goal_distance"]
        assert record["best_view_error_mm"] >= 0.0
        assert record["prior_error_mm"] >= 0.0
        assert record["prior_source"] == "retrieval"
    patients = {r["patient"] for r in trials["world_model"]["execute_1"]}
    assert patients <= set(manifest["splits"]["train"]["patients"]) and patients
    assert "**Training patients**" in (train / "navigation.md").read_text()


@pytest.mark.parametrize("tau", ["0", "-0.1", "nan"])
def test_a_bad_tau_is_one_line_and_exit_2(tmp_path, capsys, tau):
    argv = ["eval-navigation", "--dataset", str(tmp_path), "--out", str(tmp_path)]
    code = main(argv + ["--tau", tau])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "tau" in err[0]


def test_training_patients_with_other_goals_is_one_line_and_exit_2(tmp_path, capsys):
    argv = ["eval-navigation", "--dataset", str(tmp_path), "--out", str(tmp_path)]
    code = main(argv + ["--patients", "train", "--goals", "other"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "--goals other (training patients' goals) needs --patients test" in err[0]


def test_planner_flags_override_the_planner_config():
    from sono_drake.commands.eval_navigation import planner_config
    from sono_drake.planning.planner import PlannerConfig

    argv = ["eval-navigation", "--dataset", "d", "--out", "o"]
    args = build_parser(argv).parse_args(
        argv + ["--max-states", "40", "--skin-band-mm", "8", "--spread-candidates", "2"]
    )
    config = planner_config(args)
    assert (config.max_states, config.skin_band_mm, config.spread_candidates) == (
        40,
        8.0,
        2,
    )
    assert config.candidates == PlannerConfig().candidates
    unset = planner_config(build_parser(argv).parse_args(argv))
    assert unset == PlannerConfig()


def test_boolean_planner_flags_read_true_and_false():
    from sono_drake.commands.eval_navigation import planner_config

    argv = ["eval-navigation", "--dataset", "d", "--out", "o"]
    for text, value in (
        ("false", False),
        ("False", False),
        ("0", False),
        ("yes", True),
    ):
        args = build_parser(argv).parse_args(argv + ["--project-imagined", text])
        assert planner_config(args).project_imagined is value
    with pytest.raises(SystemExit):
        build_parser(argv).parse_args(argv + ["--project-imagined", "maybe"])


def test_a_bad_planner_flag_is_one_line_and_exit_2(tmp_path, capsys):
    argv = ["eval-navigation", "--dataset", str(tmp_path), "--out", str(tmp_path)]
    assert main(argv + ["--spread-candidates", "99", "--planner", "random"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # Named by the flags that set the values.
    assert len(err) == 1 and "--spread-candidates 99 must lie in" in err[0]
    assert "--candidates = 8" in err[0]


def _report(queue, group, counts):
    for count in counts:
        queue.put((group, count))


def test_the_trial_bar_sums_the_latest_count_of_every_group():
    import multiprocessing

    from sono_drake.evaluation.navigation import _TrialProgress

    progress = _TrialProgress(7, enabled=True)
    with progress as queue:
        workers = [
            multiprocessing.Process(target=_report, args=(queue, "a", [1, 2, 4])),
            multiprocessing.Process(target=_report, args=(queue, "b", [1, 3])),
        ]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
    assert progress._bar.n == 7  # 4 + 3: counts replace, they do not add up
    with _TrialProgress(7, enabled=False) as queue:
        assert queue is None


def test_the_prior_bank_script_refuses_a_folder_without_a_checkpoint(tmp_path, capsys):
    main = load_script("prior_bank").main
    line = refused_line(capsys, main, [str(tmp_path), str(tmp_path)])
    assert "not a checkpoint" in line


def test_a_patient_without_a_view_of_a_target_leaves_its_trials_to_the_others(
    tmp_path, capsys, monkeypatch
):
    # A real label map may lack an organ: the dataset keeps the patient (with a
    # warning) and the evaluation must spread that target's trials over the test
    # patients that have a view of it, and say so.
    from dataclasses import replace

    import nibabel as nib

    from sono_drake.anatomy.label_maps import load_label_map
    from sono_drake.anatomy.synthetic import write_cohort
    from sono_drake.data.build import DatasetConfig, build_dataset
    from sono_drake.trajectories.paths import PathConfig

    cohort, dataset, cache = tmp_path / "c", tmp_path / "d", str(tmp_path / "s")
    write_cohort(cohort, 3, seed=11, spacing_mm=3.0, workers=1, progress=False)
    path = cohort / "patient_002" / "labels.nii.gz"
    image = nib.load(path)
    labels = np.asarray(image.dataobj).copy()
    pancreas = list(load_label_map("cads").node_ids["pancreas"])
    assert np.isin(labels, pancreas).any()
    labels[np.isin(labels, pancreas)] = 0
    nib.save(nib.Nifti1Image(labels, image.affine, image.header), path)
    config = DatasetConfig(
        test_patient_ids=("patient_001", "patient_002"),
        seed=5,
        paths=replace(PathConfig(), starts_per_patient=2),
        pictures=False,
    )
    build_dataset(cohort, dataset, config, workers=1, cache_dir=cache, progress=False)
    out = tmp_path / "nav"
    args = ["eval-navigation", "--dataset", str(dataset), "--out", str(out)]
    args += ["--trials", "4", "--execute", "1", "--planner", "random"]
    args += ["--budget", "2", "--cache-dir", cache, "--no-progress"]
    assert main(args) == 0
    stdout = capsys.readouterr().out
    assert "warning: pancreas: no view on patient_002" in stdout
    settings = json.loads((out / "navigation_config.json").read_text())
    assert settings["patients_left_out"] == {"pancreas": ["patient_002"]}
    records = json.loads((out / "navigation_trials.json").read_text())
    records = records["random"]["execute_1"]
    patients = {
        target: [r["patient"] for r in records if r["target"] == target]
        for target in ("gallbladder", "pancreas")
    }
    assert patients["pancreas"] == ["patient_001"] * 4
    assert sorted(patients["gallbladder"]) == ["patient_001"] * 2 + ["patient_002"] * 2
    assert settings["trials_per_target"] == {"gallbladder": 4, "pancreas": 4}

    # A group that never ends is stopped at 0.5 s + 0.25 s for each of its 8
    # trials, and the evaluation ends naming it (on the same dataset).
    import time

    from sono_drake.evaluation import navigation

    real_run_group = navigation.run_group
    monkeypatch.setattr(navigation, "GROUP_SET_UP_S", 0.5)
    monkeypatch.setattr(navigation, "run_group", lambda task: time.sleep(3600))
    args[args.index(str(out))] = str(tmp_path / "nav_stuck")
    assert main([*args, "--time-limit", "0.25"]) == 2
    assert (
        "random h=1: 8 trials stopped at their time limit of 2.5 s (0.5 s + 0.25 s "
        "per trial, --time-limit)" in capsys.readouterr().err
    )
    assert not (tmp_path / "nav_stuck" / "navigation.json").exists()

    # One group failing (here greedy's worker raising) cost every other group's
    # results: they are written, the failed group listed with its reason, and the
    # command still ends with an error naming it.
    def greedy_fails(task):
        if task.planner == "greedy":
            raise MemoryError("no memory left for the greedy group")
        return real_run_group(task)

    monkeypatch.setattr(navigation, "run_group", greedy_fails)
    partial = tmp_path / "nav_partial"
    args[args.index(str(tmp_path / "nav_stuck"))] = str(partial)
    at = args.index("random")
    args = [*args[:at], "greedy", "random", *args[at + 1 :]]  # --planner greedy random
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "1 group(s) did not finish" in err and "greedy h=1 P=0: " in err
    assert "no memory left for the greedy group" in err
    result = json.loads((partial / "navigation.json").read_text())
    assert list(result) == ["random"]
    settings = json.loads((partial / "navigation_config.json").read_text())
    (failed,) = settings["failed_groups"]
    assert (failed["planner"], failed["execute"], failed["noise"]) == ("greedy", 1, 0)
    assert "no memory left for the greedy group" in failed["reason"]
    assert "- greedy h = 1, P = 0: " in (partial / "navigation.md").read_text()
    # The random walk's trials are those of the run without greedy beside it.
    again = json.loads((partial / "navigation_trials.json").read_text())
    assert (
        again["random"]
        == json.loads((out / "navigation_trials.json").read_text())["random"]
    )


def test_goals_others_takes_the_training_patients_in_turn(tmp_path, capsys):
    """--goals others: the k-th trial of a target is conditioned on the k-th
    training patient's goal graphs (from the test patient's index on, mod their
    number); --goals other on one; own on the patient's own.  Trials say whose
    goals they had, and the final error is to the test patient's own views."""
    from dataclasses import replace

    from sono_drake.anatomy.synthetic import write_cohort
    from sono_drake.data.build import DatasetConfig, build_dataset
    from sono_drake.trajectories.paths import PathConfig

    cohort, dataset, cache = tmp_path / "c", tmp_path / "d", str(tmp_path / "s")
    write_cohort(cohort, 4, seed=11, spacing_mm=3.0, workers=1, progress=False)
    config = DatasetConfig(
        test_patient_ids=("patient_002",),
        seed=5,
        paths=replace(PathConfig(), starts_per_patient=2),
        pictures=False,
    )
    build_dataset(cohort, dataset, config, workers=1, cache_dir=cache, progress=False)
    manifest = json.loads((dataset / "manifest.json").read_text())
    train = manifest["splits"]["train"]["patients"]
    assert train == ["patient_000", "patient_001", "patient_003"]
    args = ["eval-navigation", "--dataset", str(dataset), "--trials", "5"]
    args += ["--execute", "1", "--planner", "random", "--budget", "2"]
    args += ["--cache-dir", cache, "--no-progress"]
    records = {}
    for goals in ("own", "other", "others"):
        out = tmp_path / goals
        assert main(args + ["--out", str(out), "--goals", goals]) == 0
        trials = json.loads((out / "navigation_trials.json").read_text())
        records[goals] = trials["random"]["execute_1"]
        assert goals in (out / "navigation.md").read_text()
    capsys.readouterr()
    for target in ("gallbladder", "pancreas"):
        used = {
            goals: [r["goal_patient"] for r in rows if r["target"] == target]
            for goals, rows in records.items()
        }
        assert used["own"] == ["patient_002"] * 5
        assert used["other"] == ["patient_000"] * 5  # test patient 0 -> train 0
        assert used["others"] == train + train[:2]
        # Starts and views are the test patient's whatever the goals.
        for goals in ("other", "others"):
            rows = [r for r in records[goals] if r["target"] == target]
            assert {r["patient"] for r in rows} == {"patient_002"}


def test_a_negative_seed_and_an_infinite_step_are_refused():
    from sono_drake.evaluation.navigation import NavigationConfig
    from sono_drake.planning.planner import PlannerConfig

    with pytest.raises(ValueError, match="seed must be >= 0"):
        NavigationConfig(seed=-1)
    with pytest.raises(ValueError, match="nominal_step_mm must be finite"):
        PlannerConfig(nominal_step_mm=float("inf"))


def test_the_default_checkpoint_is_the_one_eval_prediction_uses(tmp_path, monkeypatch):
    """eval-navigation's default ignored $SONO_DRAKE_MODELS, eval-prediction's and
    the closed loop's did not: the two evaluations could use two models."""
    import shutil

    from sono_drake.evaluation.navigation import default_checkpoint
    from sono_drake.learning.checkpoint import shipped_checkpoint_dir

    shipped = shipped_checkpoint_dir()
    other = tmp_path / "models"
    target = other / shipped.relative_to(shipped.parents[1])
    target.parent.mkdir(parents=True)
    shutil.copytree(shipped, target)
    monkeypatch.setenv("SONO_DRAKE_MODELS", str(other))
    assert shipped_checkpoint_dir() == target
    assert default_checkpoint() == target


def test_planner_flags_are_explained_by_their_fields_comments():
    from dataclasses import dataclass

    from sono_drake.commands.eval_navigation import field_comments

    @dataclass
    class Settings:
        # The first sentence (mm, e.g. 0.5 of it). The rest is left out.
        width_mm: float = 1.0
        height_mm: float = 2.0  # the line right after shares the comment
        """A docstring between fields breaks the sharing."""
        depth_mm: float = 3.0
        # Two lines of comment
        # make one sentence.
        flag: bool = False

    assert field_comments(Settings) == {
        "width_mm": "The first sentence (mm, e.g. 0.5 of it).",
        "height_mm": "The first sentence (mm, e.g. 0.5 of it).",
        "flag": "Two lines of comment make one sentence.",
    }


def test_every_planner_flag_has_help_text(capsys):
    from dataclasses import fields

    from sono_drake.cli import main
    from sono_drake.planning.planner import PlannerConfig

    with pytest.raises(SystemExit):
        main(["eval-navigation", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for item in fields(PlannerConfig):
        if item.name != "random_seed":
            assert f"(PlannerConfig.{item.name}, default" in text, item.name
    assert "--project-imagined true|false" in text
    assert "Candidate first actions = branches per trial" in text
