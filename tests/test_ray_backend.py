"""The Ray backend: same outputs as the local pool, retries, per-task failures.

A Ray instance with 2 CPUs is started once for the module (no external cluster).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import pytest

ray = pytest.importorskip(
    "ray", reason='the ray backend is optional: pip install -e ".[ray]"'
)

from sono_drake.anatomy.synthetic import write_cohort  # noqa: E402
from sono_drake.data.build import DatasetConfig, build_dataset  # noqa: E402
from sono_drake.parallel import (  # noqa: E402
    RAY_RETRIES,
    RemoteRun,
    TaskFailure,
    map_with_progress,
)
from sono_drake.trajectories.paths import PathConfig  # noqa: E402

CONFIG = DatasetConfig(
    test_patients=1, seed=5, paths=replace(PathConfig(), starts_per_patient=2)
)


@pytest.fixture(scope="module", autouse=True)
def ray_instance():
    # This module's task functions travel by value: the workers cannot import it.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def cohort_and_local_build(tmp_path_factory):
    """A 2-patient cohort (3 mm) and its dataset built on the local backend."""
    cohort = tmp_path_factory.mktemp("ray_cohort")
    write_cohort(cohort, 2, seed=11, spacing_mm=3.0, workers=1, progress=False)
    local = tmp_path_factory.mktemp("ray_local_dataset")
    cache = str(tmp_path_factory.mktemp("ray_cache"))
    build_dataset(cohort, local, CONFIG, workers=1, cache_dir=cache, progress=False)
    return cohort, local, cache


def _record_attempt(task: tuple[str, int]) -> int:
    """Leaves one file per attempt; task 3 always raises."""
    folder, value = task
    attempt = len(list(Path(folder).glob(f"{value}_*")))
    (Path(folder) / f"{value}_{attempt}").touch()
    if value == 3:
        raise RuntimeError("three is bad")
    return value * value


def test_results_come_back_in_task_order():
    tasks = list(range(7))
    assert map_with_progress(abs, tasks, backend="ray", progress=False) == tasks


def test_a_worker_count_below_one_runs_the_tasks_one_at_a_time():
    import signal

    def hung(signum, frame):
        raise TimeoutError("map_with_progress never submitted the tasks")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(60)
    try:
        results = map_with_progress(
            abs, [-1, -2], workers=-1, backend="ray", progress=False
        )
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert results == [1, 2]


def test_a_raising_task_is_retried_then_reported_and_the_others_complete(tmp_path):
    tasks = [(str(tmp_path), v) for v in (1, 3, 4)]
    results = map_with_progress(
        _record_attempt,
        tasks,
        backend="ray",
        progress=False,
        collect_failures=True,
        names=["patient_a", "patient_b", "patient_c"],
    )
    assert results[0] == 1 and results[2] == 16
    assert results[1] == TaskFailure(1, "RuntimeError: three is bad")
    attempts = sorted(p.name for p in tmp_path.iterdir())
    assert attempts == ["1_0"] + [f"3_{k}" for k in range(RAY_RETRIES + 1)] + ["4_0"]


@dataclass(frozen=True)
class _FileTask:
    path: str


def _file_size(task: _FileTask) -> int:
    return len(Path(task.path).read_bytes())


def test_an_input_file_the_driver_cannot_read_fails_that_task_alone(
    tmp_path, monkeypatch
):
    """Reading a task's input to ship it (an unreadable file) fails that task
    alone, by name, and it is never submitted."""
    import sono_drake.parallel as parallel

    readable, locked = tmp_path / "a.bin", tmp_path / "b.bin"
    readable.write_bytes(b"abc")
    locked.write_bytes(b"defg")
    real = parallel._pack_path

    def pack(value):
        if str(value) == str(locked):
            raise PermissionError(13, "Permission denied", str(value))
        return real(value)

    monkeypatch.setattr(parallel, "_pack_path", pack)
    results = map_with_progress(
        _file_size,
        [_FileTask(str(readable)), _FileTask(str(locked))],
        backend="ray",
        progress=False,
        collect_failures=True,
        names=["patient_a", "patient_b"],
        remote=RemoteRun(inputs=("path",)),
    )
    assert results[0] == 3
    assert isinstance(results[1], TaskFailure) and results[1].index == 1
    assert results[1].reason.startswith("patient_b: cannot read its input")
    assert "Permission denied" in results[1].reason


def _die_on_five(task: int) -> int:
    if task == 5:
        os._exit(9)  # the worker process dies, as when killed for memory
    return task


def test_a_task_whose_worker_dies_is_reported_by_name():
    results = map_with_progress(
        _die_on_five,
        [4, 5, 6],
        backend="ray",
        progress=False,
        collect_failures=True,
        names=["patient_a", "patient_b", "patient_c"],
    )
    assert results[0] == 4 and results[2] == 6
    assert results[1] == TaskFailure(
        1, "patient_b: worker process died (killed for memory?)"
    )


@dataclass(frozen=True)
class _WritingTask:
    out_dir: str


def _write_data_then_marker(task: _WritingTask) -> None:
    (Path(task.out_dir) / "z_data.bin").write_bytes(b"data")
    time.sleep(0.05)  # beyond the file system's timestamp granularity
    (Path(task.out_dir) / "a_done.json").write_text("{}")


def test_the_driver_writes_a_tasks_files_in_the_order_the_task_did(
    tmp_path, monkeypatch
):
    import sono_drake.atomic

    written = []
    write = sono_drake.atomic.atomic_write_bytes

    def recording(path, data):
        written.append(Path(path).name)
        return write(path, data)

    monkeypatch.setattr(sono_drake.atomic, "atomic_write_bytes", recording)
    map_with_progress(
        _write_data_then_marker,
        [_WritingTask(str(tmp_path))],
        backend="ray",
        progress=False,
        remote=RemoteRun(output="out_dir"),
    )
    # The marker last, as the task wrote it, though it sorts first by name.
    assert written == ["z_data.bin", "a_done.json"]


def test_a_ray_failure_that_is_not_a_dead_worker_is_named_as_it_is():
    from sono_drake.parallel import _ray_cause

    lost = ray.exceptions.RaySystemError("the object store was lost")
    cause = _ray_cause(ray, lost, "patient_b")
    assert "worker process died" not in str(cause)
    assert str(cause).startswith("patient_b: Ray could not run it (RaySystemError:")


def test_a_dataset_built_on_ray_is_byte_identical(cohort_and_local_build, tmp_path):
    cohort, local, cache = cohort_and_local_build
    on_ray = tmp_path / "ray"
    build_dataset(
        cohort, on_ray, CONFIG, cache_dir=cache, progress=False, backend="ray"
    )
    files = [
        p.relative_to(local)
        for p in sorted(local.rglob("*"))
        if p.is_file() and p.name != "summary.json"  # it records build times
    ]
    assert any(f.parts[0] == "parts" for f in files)
    assert any(f.parts[0] == "pictures" for f in files)
    assert sorted(files) == sorted(
        p.relative_to(on_ray)
        for p in on_ray.rglob("*")
        if p.is_file() and p.name != "summary.json"
    )
    for name in files:
        assert (local / name).read_bytes() == (on_ray / name).read_bytes(), name
    summary = json.loads((on_ray / "summary.json").read_text())
    assert summary["failed_patients"] == []


def test_a_failing_patient_on_ray_is_reported_and_the_others_kept(
    cohort_and_local_build, tmp_path
):
    cohort, local, cache = cohort_and_local_build
    broken = tmp_path / "broken"
    shutil.copytree(cohort, broken)
    (broken / "patient_bad").mkdir()
    (broken / "patient_bad" / "labels.nii.gz").write_bytes(b"not a nifti at all")
    manifest = json.loads((broken / "cohort.json").read_text())
    manifest["patients"].append(
        {"id": "patient_bad", "labels": "patient_bad/labels.nii.gz"}
    )
    # A listed label map that is gone: nothing to ship, and the worker's task
    # names the driver's path.
    manifest["patients"].append(
        {"id": "patient_gone", "labels": "patient_gone/labels.nii.gz"}
    )
    (broken / "cohort.json").write_text(json.dumps(manifest))
    out = tmp_path / "out"
    summary = build_dataset(
        broken, out, CONFIG, cache_dir=cache, progress=False, backend="ray"
    )
    failure, gone = summary["failed_patients"]
    assert failure["patient"] == "patient_bad"
    # The reason names the driver's file, not a worker's scratch copy.
    bad = broken / "patient_bad" / "labels.nii.gz"
    assert f"cannot read NIfTI file {bad}" in failure["reason"]
    assert gone["patient"] == "patient_gone"
    missing = broken / "patient_gone" / "labels.nii.gz"
    assert gone["reason"] == f"file not found: {missing}"
    for part in sorted((local / "parts").glob("*.npz")):
        assert part.read_bytes() == (out / "parts" / part.name).read_bytes()


def test_eval_navigation_on_ray_gives_the_same_navigation_json(
    cohort_and_local_build, tmp_path
):
    from sono_drake.evaluation.navigation import (
        NavigationConfig,
        default_checkpoint,
        evaluate_navigation,
    )

    _, dataset, cache = cohort_and_local_build
    # The shipped checkpoint, when there is one, travels to the workers as a model.
    checkpoint = default_checkpoint()
    planners = ("world_model", "greedy") if checkpoint else ("oracle", "greedy")
    config = NavigationConfig(trials=2, execute=(1,), planners=planners, budget=8)
    results = {}
    for backend, workers in (("local", 1), ("ray", None)):
        out = tmp_path / backend
        evaluate_navigation(
            checkpoint,
            dataset,
            out,
            config,
            cache_dir=cache,
            workers=workers,
            progress=False,
            backend=backend,
        )
        results[backend] = (out / "navigation.json").read_bytes()
        trials = (out / "navigation_trials.json").read_bytes()
        results[backend + "_trials"] = trials
    assert results["local"] == results["ray"]
    assert results["local_trials"] == results["ray_trials"]


def test_phantom_trials_on_ray_write_the_same_rows_and_resume(tmp_path):
    from sono_drake.sim.scenario import DIAGRAMS_DIR, load_scenario
    from sono_drake.sim.trials import run_trials

    quick = "{patient: {spacing_mm: 3.0}, navigation: {budget: 1, hold_after_end: 0}}"
    base = load_scenario(DIAGRAMS_DIR / "navigation.yaml", "default", quick)
    cache = str(tmp_path / "phantom_cache")
    rows = {}
    for backend in ("local", "ray"):
        result = run_trials(
            base,
            tmp_path / backend,
            trials=2,
            workers=2,
            cache_dir=cache,
            progress=False,
            backend=backend,
        )
        rows[backend] = result["trials"]
    # Wall-clock fields differ between any two runs; everything else is the same.
    timing = {"wall_s", "real_time_factor", "real_time_factor_excluding_planner"}
    timing |= {"compute_ms_median", "compute_ms_max"}
    assert [{k: v for k, v in r.items() if k not in timing} for r in rows["ray"]] == [
        {k: v for k, v in r.items() if k not in timing} for r in rows["local"]
    ]
    assert not any(r["failed"] for r in rows["ray"])
    for row in rows["ray"]:  # the driver wrote each trial folder
        folder = tmp_path / "ray" / row["folder"]
        assert {"summary.json", "log.mcap", "scenario.yaml"} <= {
            p.name for p in folder.iterdir()
        }
    stamp = (tmp_path / "ray" / rows["ray"][0]["folder"] / "summary.json").stat()
    again = run_trials(
        base, tmp_path / "ray", trials=2, cache_dir=cache, progress=False, backend="ray"
    )
    assert again["trials"] == rows["ray"]  # reused, not rerun
    folder = tmp_path / "ray" / rows["ray"][0]["folder"]
    assert (folder / "summary.json").stat().st_mtime_ns == stamp.st_mtime_ns


def test_phantom_trials_on_ray_read_no_checkpoint_from_the_workers_disk(tmp_path):
    """The model travels through the object store: a trial runs on Ray after its
    checkpoint folder is gone from disk (the driver loaded it before)."""
    from sono_drake.learning.checkpoint import (
        read_checkpoint_info,
        shipped_checkpoint_dir,
    )
    from sono_drake.sim import navigation
    from sono_drake.sim.scenario import DIAGRAMS_DIR, dump_scenario, load_scenario
    from sono_drake.sim.trials import (
        TrialTask,
        install_shipped,
        make_specs,
        reusable_trial,
        run_trial,
        shipped_inputs,
    )

    copy = tmp_path / "checkpoint"
    shutil.copytree(shipped_checkpoint_dir(), copy)
    quick = (
        "{patient: {spacing_mm: 3.0}, navigation: {budget: 1, hold_after_end: 0, "
        f"checkpoint: '{copy}'}}}}"
    )
    base = load_scenario(DIAGRAMS_DIR / "navigation.yaml", "default", quick)
    specs = make_specs(base, read_checkpoint_info(copy), 1, 0, ["gallbladder"])
    remote = RemoteRun(
        output="out_dir",
        reuse=reusable_trial,
        install=install_shipped,
        shared=shipped_inputs(base),
    )
    shutil.rmtree(copy)
    navigation._MODEL_CACHE.clear()  # nor may the driver's cache serve the task
    out = tmp_path / "out"
    out.mkdir()
    cache = str(tmp_path / "phantom_cache")
    tasks = [TrialTask(dump_scenario(base, "base"), specs[0], str(out), cache, False)]
    (summary,) = map_with_progress(
        run_trial, tasks, workers=1, progress=False, backend="ray", remote=remote
    )
    assert summary["checkpoint"]["path"] == str(copy)
    assert (out / specs[0].folder / "summary.json").exists()


def _sleep_long_on_five(task: int) -> int:
    if task == 5:
        time.sleep(3600)
    return task


def test_a_task_past_its_limit_is_cancelled_and_the_others_complete():
    # Limits count from submission on Ray: the others' are roomy (a worker's
    # start-up counts too), the stuck task's short.
    results = map_with_progress(
        _sleep_long_on_five,
        [4, 5, 6, 7],
        backend="ray",
        progress=False,
        collect_failures=True,
        names=["a", "b", "c", "d"],
        time_limit=[120, 4, 120, 120],
    )
    assert results[0] == 4 and results[2:] == [6, 7]
    assert results[1] == TaskFailure(1, "b: stopped at its time limit of 4 s")
    # Without collecting, the same stop is a named error.
    from sono_drake.parallel import TaskTimedOut

    with pytest.raises(TaskTimedOut, match="b: stopped at its time limit of 4 s"):
        map_with_progress(
            _sleep_long_on_five,
            [4, 5],
            backend="ray",
            progress=False,
            names=["a", "b"],
            time_limit=[120, 4],
        )
