"""Run a plain function over tasks in a process pool, in order, with a progress bar.

The cohort and dataset builders hand it their per-patient task functions; results
come back in task order whatever the number of workers, so outputs stay
deterministic.  One worker runs in this process (no pool, easier debugging).

Failures are per task, never a traceback of the pool:
- with ``collect_failures=True`` an exception raised by ``function(task)`` becomes a
  ``TaskFailure`` in that task's place (its type and one-line message) and the other
  tasks go on;
- a worker process that dies (killed for memory, a crash in native code) breaks the
  pool for every task in flight.  The tasks that had not finished are then rerun one
  at a time, each in a fresh one-worker pool, so the task that kills its worker is
  identified: it becomes a ``TaskFailure`` ("worker process died") and the others
  complete.  Each task is attempted at most twice, so the loop is bounded.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

from sono_drake.errors import SonoDrakeError


@dataclass(frozen=True)
class TaskFailure:
    """A task that raised or whose worker died: what the caller reports per item."""

    index: int
    reason: str


def _one_line(error: BaseException) -> str:
    message = " ".join(str(error).split()) or "(no message)"
    if isinstance(error, SonoDrakeError):
        return message
    return f"{type(error).__name__}: {message}"


def map_with_progress(
    function: Callable,
    tasks: Sequence,
    workers: int | None = None,
    desc: str = "",
    unit: str = "task",
    progress: bool = True,
    collect_failures: bool = False,
    names: Sequence[str] | None = None,
) -> list:
    """[function(task) for task in tasks] over up to ``workers`` processes.

    With ``collect_failures`` a failed task's slot holds a ``TaskFailure`` (module
    docstring); without it the first exception propagates (a dead worker then
    raises ``WorkerDied``, a one-line user error naming the task: ``names[i]`` when
    given, else its position).
    """
    from tqdm import tqdm

    workers = max(1, min(workers or os.cpu_count() or 1, len(tasks)))
    results: list = [None] * len(tasks)
    done = [False] * len(tasks)

    def record(i: int, value) -> None:
        results[i] = value
        done[i] = True
        bar.update()

    def fail(i: int, error: BaseException) -> None:
        if not collect_failures:
            raise error
        record(i, TaskFailure(i, _one_line(error)))

    with tqdm(total=len(tasks), desc=desc, unit=unit, disable=not progress) as bar:
        if workers == 1:
            for i, task in enumerate(tasks):
                try:
                    value = function(task)
                except KeyboardInterrupt:
                    raise
                except Exception as error:  # reported per task
                    fail(i, error)
                else:
                    record(i, value)
            return results
        broken = _run_pool(function, tasks, range(len(tasks)), workers, record, fail)
        for i in broken:  # isolate: one fresh single-worker pool per task
            if done[i]:
                continue
            again = _run_pool(function, tasks, [i], 1, record, fail)
            if again:
                name = names[i] if names is not None else f"task {i}"
                fail(i, WorkerDied(f"{name}: worker process died (killed for memory?)"))
    return results


class WorkerDied(SonoDrakeError):
    """A worker process exited while running a task (e.g. killed for memory)."""


def _run_pool(function, tasks, indices, workers, record, fail) -> list[int]:
    """Run ``indices`` in one pool; returns the indices left unfinished if it broke."""
    indices = list(indices)
    pending: dict = {}
    broken: list[int] = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        queue = iter(indices)
        # Keep at most 2 x workers tasks submitted so memory stays bounded.
        for i in queue:
            pending[pool.submit(function, tasks[i])] = i
            if len(pending) >= 2 * workers:
                break
        finished: dict[int, object] = {}
        next_to_report = 0
        while pending:
            complete, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in complete:
                i = pending.pop(future)
                try:
                    finished[i] = ("ok", future.result())
                except BrokenProcessPool:
                    broken.append(i)
                except Exception as error:
                    finished[i] = ("error", error)
            if broken:
                broken += list(pending.values()) + list(queue)
                for future in pending:
                    future.cancel()
                pending.clear()
                break
            for i in queue:
                pending[pool.submit(function, tasks[i])] = i
                if len(pending) >= 2 * workers:
                    break
            # Report in task order (results are placed by index anyway).
            while next_to_report < len(indices) and indices[next_to_report] in finished:
                i = indices[next_to_report]
                _deliver(i, finished.pop(i), record, fail)
                next_to_report += 1
        for i, outcome in sorted(finished.items()):
            _deliver(i, outcome, record, fail)
    return sorted(set(broken))


def _deliver(i: int, outcome: tuple, record, fail) -> None:
    kind, value = outcome
    if kind == "ok":
        record(i, value)
    else:
        fail(i, value)
