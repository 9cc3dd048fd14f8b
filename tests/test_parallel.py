"""The process-pool runner: order, per-task failures, and a worker that dies."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sono_drake.parallel import (
    BackendError,
    TaskFailure,
    TaskTimedOut,
    WorkerDied,
    map_with_progress,
    threads_per_worker,
)


def _square_or_fail(task: int) -> int:
    if task == 3:
        raise ValueError("three is bad")
    if task == 5:
        os._exit(9)  # the worker process dies, as when killed for memory
    return task * task


@pytest.mark.parametrize("workers", [1, 2])
def test_results_come_back_in_task_order(workers):
    tasks = [0, 1, 2, 4, 6, 7]
    assert map_with_progress(_square_or_fail, tasks, workers, progress=False) == [
        t * t for t in tasks
    ]


def _exit_on_two(task: int) -> int:
    if task == 2:
        raise SystemExit("Failure at native_check.cc:12 in Solve()")
    return task


@pytest.mark.parametrize("workers", [1, 2])
def test_a_task_raising_systemexit_is_a_failure_of_that_task(workers):
    """A native library's failed check may raise SystemExit: it used to end the
    whole run, without the other tasks' results."""
    results = map_with_progress(
        _exit_on_two, [1, 2, 3], workers, progress=False, collect_failures=True
    )
    assert results[0] == 1 and results[2] == 3
    assert isinstance(results[1], TaskFailure)
    assert "SystemExit: Failure at native_check.cc" in results[1].reason


def test_a_raising_task_is_reported_in_its_slot():
    results = map_with_progress(
        _square_or_fail, [1, 3, 4], 1, progress=False, collect_failures=True
    )
    assert results[0] == 1 and results[2] == 16
    assert results[1] == TaskFailure(1, "ValueError: three is bad")


def test_a_dead_worker_is_named_and_the_others_complete():
    tasks = [1, 2, 5, 6, 7, 8]
    results = map_with_progress(
        _square_or_fail, tasks, 2, progress=False, collect_failures=True
    )
    assert [r for r in results if not isinstance(r, TaskFailure)] == [1, 4, 36, 49, 64]
    failure = results[2]
    assert isinstance(failure, TaskFailure) and failure.index == 2
    assert "worker process died" in failure.reason


def test_without_collecting_a_dead_worker_raises_a_named_error():
    with pytest.raises(WorkerDied, match="task 1: worker process died"):
        map_with_progress(_square_or_fail, [2, 5], 2, progress=False)
    with pytest.raises(WorkerDied, match="patient_b: worker process died"):
        map_with_progress(
            _square_or_fail, [2, 5], 2, progress=False, names=["patient_a", "patient_b"]
        )


def test_the_ray_backend_without_ray_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(BackendError, match=r'pip install -e "\.\[ray\]"'):
        map_with_progress(abs, [1, 2], backend="ray", progress=False)


def test_an_unknown_backend_or_an_address_without_ray_is_refused():
    with pytest.raises(BackendError, match="unknown backend 'dask'"):
        map_with_progress(abs, [1], backend="dask", progress=False)
    with pytest.raises(BackendError, match="--ray-address needs --backend ray"):
        map_with_progress(abs, [1], progress=False, ray_address="head:6379")


def test_a_label_map_name_is_not_shipped_as_a_folder_of_that_name(
    tmp_path, monkeypatch
):
    from sono_drake.data.build import PATIENT_REMOTE_RUN, DatasetConfig, PatientTask
    from sono_drake.parallel import _pack_task

    monkeypatch.chdir(tmp_path)
    (tmp_path / "cads").mkdir()  # e.g. the CADS data set's own folder
    (tmp_path / "cads" / "big.nii.gz").write_bytes(b"not part of the task")
    labels = tmp_path / "labels.nii.gz"
    labels.write_bytes(b"labels")
    task = PatientTask("p", 0, str(labels), "cads", "out", DatasetConfig())
    _, packed = _pack_task(task, PATIENT_REMOTE_RUN)
    assert packed == {"labels_path": ("file", "labels.nii.gz", b"labels")}


def test_a_ray_rerun_with_every_task_done_needs_no_cluster(monkeypatch):
    from sono_drake.parallel import RemoteRun

    monkeypatch.setitem(sys.modules, "ray", None)  # no Ray to connect to
    results = map_with_progress(
        abs,
        [1, 2],
        backend="ray",
        ray_address="head:6379",
        progress=False,
        remote=RemoteRun(reuse=lambda task: 10 * task),  # both left by a run
    )
    assert results == [10, 20]


def test_workers_run_torch_after_this_process_has_run_it(tmp_path):
    # A forked worker of a process whose torch has run a multithreaded product
    # waits forever in its own first one (the OpenMP pool's threads are not
    # forked); the pool's workers must not start that way.
    script = tmp_path / "pool.py"
    script.write_text(
        "import torch\n"
        "from sono_drake.parallel import map_with_progress\n"
        "def product(n):\n"
        "    x = torch.ones(300, 300)\n"
        "    return float((x @ x)[0, 0]) + n\n"
        "if __name__ == '__main__':\n"
        "    torch.set_num_threads(2)\n"
        "    x = torch.ones(300, 300)\n"
        "    assert float((x @ x).sum()) == 300.0**3\n"
        "    print(map_with_progress(product, [0, 1, 2, 3], 2, progress=False))\n"
    )
    result = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[300.0, 301.0, 302.0, 303.0]"


def test_threads_per_worker_share_this_machines_cpus():
    cpus = len(os.sched_getaffinity(0))
    assert threads_per_worker(1) == cpus
    assert threads_per_worker(cpus) == 1
    assert threads_per_worker(10 * cpus) == 1  # never 0
    assert 1 <= threads_per_worker(2) and 2 * threads_per_worker(2) <= max(cpus, 2)


def _worker_pid(task: int) -> int:
    return os.getpid()


def test_the_default_pool_is_sized_by_the_cpus_this_process_may_use(monkeypatch):
    # Restricted to one CPU (taskset, a container's cpuset), a machine with more
    # must not start a pool: the one worker runs here, in this process.
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    pids = map_with_progress(_worker_pid, [0, 1, 2], progress=False)
    assert pids == [os.getpid()] * 3
    assert threads_per_worker(1) == 1
    # Two CPUs allowed: two worker processes, neither of them this one.
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    pids = map_with_progress(_worker_pid, [0, 1, 2, 3], progress=False)
    assert os.getpid() not in pids
    assert threads_per_worker(1) == 2


def _stuck_on_two(task: int) -> int:
    """Task 2 never ends: in native code that holds the GIL (so neither a signal
    nor a thread of its own process gets a word in); the others end at once."""
    if task == 2:
        import ctypes

        ctypes.PyDLL(None).sleep(3600)  # libc sleep(3), the GIL held
    return task * 10


def test_a_pooled_task_past_its_limit_is_stopped_and_the_others_complete():
    tasks = [0, 1, 2, 3, 4, 5]
    results = map_with_progress(
        _stuck_on_two, tasks, 2, progress=False, collect_failures=True, time_limit=3
    )
    assert results[:2] + results[3:] == [0, 10, 30, 40, 50]
    assert results[2] == TaskFailure(2, "task 2: stopped at its time limit of 3 s")


def _spin_and_swallow(task: int) -> int:
    """Task 1 loops in Python and catches every Exception it meets."""
    if task == 1:
        while True:
            try:
                sum(range(1000))
            except Exception:
                pass
    return task + 100


def test_a_task_in_this_process_past_its_limit_is_stopped_even_if_it_catches():
    import signal

    handler = signal.getsignal(signal.SIGALRM)
    results = map_with_progress(
        _spin_and_swallow,
        [0, 1, 2],
        1,
        progress=False,
        collect_failures=True,
        names=["a", "b", "c"],
        time_limit=1.5,
    )
    assert results[0] == 100 and results[2] == 102
    assert results[1] == TaskFailure(1, "b: stopped at its time limit of 1.5 s")
    # The alarm is gone afterwards: its timer off, the handler the one before.
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    assert signal.getsignal(signal.SIGALRM) is handler


def _swallow_even_the_first_alarm(task: int) -> int:
    """Catches everything once (a bare except in a library), then spins on."""
    try:
        while True:
            pass
    except BaseException:
        pass
    while True:
        sum(range(1000))


def test_a_task_that_swallows_the_first_alarm_is_stopped_by_the_next():
    results = map_with_progress(
        _swallow_even_the_first_alarm,
        [0],
        1,
        progress=False,
        collect_failures=True,
        time_limit=0.5,
    )
    assert results == [TaskFailure(0, "task 0: stopped at its time limit of 0.5 s")]


def _stuck_or_count(task: tuple[str, int]) -> int:
    """Value 3 leaves one file per attempt, then naps 12 s; value 2 waits until
    value 3 has started (both in flight at once), then never ends."""
    folder, value = task
    if value == 2:
        while not (Path(folder) / "3_0").exists():
            time.sleep(0.01)
        _stuck_on_two(2)
    attempt = len(list(Path(folder).glob(f"{value}_*")))
    (Path(folder) / f"{value}_{attempt}").touch()
    time.sleep(12.0)
    return value


def test_a_task_in_flight_beside_a_stopped_one_runs_again_and_completes(tmp_path):
    # Task 2 is stopped 8 s after it started (room for the second worker to
    # start on a loaded machine), while task 3 naps beside it in the same pool:
    # the pool breaks, and task 3 runs again, whole, in a fresh one.
    results = map_with_progress(
        _stuck_or_count,
        [(str(tmp_path), 2), (str(tmp_path), 3)],
        2,
        progress=False,
        collect_failures=True,
        time_limit=[8, 60],
    )
    assert results == [TaskFailure(0, "task 0: stopped at its time limit of 8 s"), 3]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["3_0", "3_1"]


@pytest.mark.parametrize("workers", [1, 2])
def test_without_collecting_a_task_past_its_limit_raises_a_named_error(workers):
    task = _stuck_on_two if workers == 2 else _spin_and_swallow
    with pytest.raises(TaskTimedOut, match="patient_b: stopped at its time limit"):
        map_with_progress(
            task,
            [0, 1 if workers == 1 else 2],
            workers,
            progress=False,
            names=["patient_a", "patient_b"],
            time_limit=1,
        )


def test_limits_per_task_stop_only_the_task_past_its_own():
    # Task 2 may run 3 s; task 3 sleeps 1 s under a 30 s limit and completes.
    results = map_with_progress(
        _nap_or_stick,
        [1, 2, 3],
        2,
        progress=False,
        collect_failures=True,
        time_limit=[None, 3, 30],
    )
    assert results[0] == 1 and results[2] == 3
    assert isinstance(results[1], TaskFailure)
    assert "time limit of 3 s" in results[1].reason


def _nap_or_stick(task: int) -> int:
    if task == 2:
        _stuck_on_two(2)
    time.sleep(1.0 if task == 3 else 0.0)
    return task


def test_time_limits_are_checked():
    with pytest.raises(ValueError, match="2 limits for 3 tasks"):
        map_with_progress(abs, [1, 2, 3], 1, progress=False, time_limit=[1, 2])
    with pytest.raises(ValueError, match="must be >= 0 s and finite, got -1"):
        map_with_progress(abs, [1], 1, progress=False, time_limit=-1)
    with pytest.raises(ValueError, match="got nan"):
        map_with_progress(abs, [1], 1, progress=False, time_limit=float("nan"))
    # 0 and None are no limit at all; a numpy number is a number.
    assert map_with_progress(abs, [-1, -2], 2, progress=False, time_limit=0) == [1, 2]
    import numpy as np

    assert map_with_progress(abs, [-3], 1, progress=False, time_limit=np.int64(5)) == [
        3
    ]


def test_a_failure_raised_out_of_the_pool_does_not_wait_for_a_stuck_task(tmp_path):
    # Without collecting, task 3's error ends the run: the pool used to wait on
    # its way out for task 2, which never ends (no time limit here).
    script = tmp_path / "raise_beside_stuck.py"
    script.write_text(
        "import sys\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from test_parallel import _stuck_or_bad\n"
        "from sono_drake.parallel import map_with_progress\n"
        "if __name__ == '__main__':\n"
        "    try:\n"
        "        map_with_progress(_stuck_or_bad, [2, 3], 2, progress=False)\n"
        "    except ValueError as error:\n"
        "        print('raised:', error)\n"
    )
    result = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "raised: three is bad"


def _stuck_or_bad(task: int) -> int:
    if task == 3:
        time.sleep(1.0)  # task 2 is running by then
        raise ValueError("three is bad")
    return _stuck_on_two(task)
