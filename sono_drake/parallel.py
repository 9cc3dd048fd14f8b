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
  complete.  Each task is attempted at most twice, so the loop is bounded (a
  task in flight beside one stopped at its time limit, below, runs once more
  per such stop: at most once per task stopped).
- ``time_limit`` (seconds per task, or one per task) bounds every wait: a task
  still running at its limit is stopped and becomes a ``TaskFailure`` ("stopped
  at its time limit"), never retried; the other tasks go on.  In a pool the
  driver kills that pool's worker processes (SIGKILL: even a worker stuck in
  native code stops; the executor itself may not notice a worker it started
  late dying), and the tasks that were in flight beside it run again in a fresh
  pool.  A task run in this process (one worker) is stopped by SIGALRM,
  raised in its Python code at the limit (the main thread on POSIX only; a
  native call that never returns to Python is not interrupted there).  On Ray
  the limit counts from a task's submission, and no more tasks than CPUs are in
  flight, so a task starts when it is submitted unless the cluster is busy
  with other work; a task at its limit is cancelled (its worker killed).
- workers start from a fork server (``WORKER_START``), not as forks of this
  process: a fork of a process whose torch has already run a multithreaded
  operation inherits an OpenMP thread pool without its threads, and its first
  multithreaded operation waits for them forever.  So, as with any spawned
  pool, a task function must be importable (module level), and a script that
  starts a pool guards its top level with ``if __name__ == "__main__":``.

``backend="ray"`` runs the same task functions on a Ray cluster instead
(``ray_address``; none: a Ray instance started here with ``workers`` CPUs, shut
down afterwards).  Results, and therefore every output file, are the same as on
the local pool: tasks are pure functions of their inputs and seeds.  On Ray:

- at most 2 x (the cluster's CPUs) tasks are in flight (submitted, not yet
  collected), or ``workers`` when that is fewer than the cluster's CPUs (with a
  time limit: at most one per CPU), so the driver's memory stays bounded however
  many tasks there are; the progress bar counts tasks completed anywhere in the
  cluster;
- a task that raises, or whose worker process dies, is retried by hand
  ``RAY_RETRIES`` times (``RAY_RETRIES + 1`` attempts in all; Ray's own retries are
  off so the count is exact), then becomes a ``TaskFailure`` (or, without
  ``collect_failures``, its error is raised) and the other tasks go on;
- ``remote`` (a ``RemoteRun``) says how a task that reads or writes files runs on
  a machine that cannot see the driver's disk: input files travel by content with
  their task, shared inputs through the object store once per worker, and the
  task's output folder is a scratch folder on the worker whose files come back to
  the driver, which alone writes them (atomically, in the order the task wrote
  them) into the real folder.  The
  local backend ignores ``remote``: its workers share the driver's disk.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import numbers
import os
import shutil
import signal
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path

from sono_drake.errors import SonoDrakeError

BACKENDS = ("local", "ray")
# How the local pool starts its workers (the module docstring says why not fork).
WORKER_START = "forkserver"
# Retries of a failed task on Ray: RAY_RETRIES + 1 attempts in all.
RAY_RETRIES = 2
RAY_INSTALL_HINT = 'pip install -e ".[ray]"'
# How often (s) a driver with a time limit looks at its running tasks.
TIME_LIMIT_POLL_S = 0.5
# After a task in this process passed its limit, SIGALRM again every so many
# seconds until it has stopped (code that catches everything gets another).
ALARM_REPEAT_S = 5.0


class BackendError(SonoDrakeError):
    """A backend that cannot be used: unknown, Ray not installed or unreachable."""


@dataclass(frozen=True)
class RemoteRun:
    """How a task's files travel when it runs on a Ray worker (module docstring).

    Names are fields of the task dataclass.  A field whose value is not an existing
    file or folder on the driver (None, "auto"), or that ``ships`` declines (a
    label-map name), travels as it is.
    """

    # Fields naming this task's own input files or folders: their bytes travel
    # with the task, and the worker sees them under a scratch folder.
    inputs: tuple[str, ...] = ()
    # Driver side: ships(field, value) says whether an ``inputs`` value is a path
    # at all (None: every existing file or folder is), so that a name the task
    # resolves itself travels as it is even where a file of that name exists.
    ships: Callable | None = None
    # The field naming the task's output folder (None: the task writes no files).
    output: str | None = None
    # Driver side, before a task is submitted: the result an earlier run left in
    # the output folder (resume), or None to run the task.
    reuse: Callable | None = None
    # Called once per worker process, before its first task, with ``shared``.
    install: Callable | None = None
    # A large input every task needs (loaded scenes, a model): put into the object
    # store once, fetched and installed once per worker process.
    shared: object = None


@dataclass(frozen=True)
class TaskFailure:
    """A task that raised, whose worker died or that was stopped at its time
    limit: what the caller reports per item."""

    index: int
    reason: str
    # "error" (it raised), "died" (its worker process), "timed_out" (stopped at
    # its limit): for callers that word a kind their own way.
    kind: str = dataclasses.field(default="error", compare=False)


def _failure(i: int, error: BaseException) -> TaskFailure:
    kind = (
        "timed_out"
        if isinstance(error, TaskTimedOut)
        else "died"
        if isinstance(error, WorkerDied)
        else "error"
    )
    return TaskFailure(i, _one_line(error), kind)


def _task_name(names: Sequence[str] | None, i: int) -> str:
    """``names[i]`` when given, else the task's position."""
    return names[i] if names is not None else f"task {i}"


def _timed_out(name: str, limit: float) -> TaskTimedOut:
    return TaskTimedOut(f"{name}: stopped at its time limit of {limit:g} s")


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
    backend: str = "local",
    ray_address: str | None = None,
    remote: RemoteRun | None = None,
    time_limit: float | Sequence[float | None] | None = None,
) -> list:
    """[function(task) for task in tasks] over up to ``workers`` processes.

    With ``collect_failures`` a failed task's slot holds a ``TaskFailure`` (module
    docstring); without it the first exception to happen propagates (a dead worker then
    raises ``WorkerDied``, a task stopped at its limit ``TaskTimedOut``: one-line
    user errors naming the task, ``names[i]`` when given, else its position).
    ``backend`` is "local" (a process pool here) or "ray" (module docstring;
    ``workers`` then caps the CPUs used, default all of the cluster's); ``remote``
    matters on Ray only.  ``time_limit``: seconds each task may run, one number
    for all or one per task (None or 0: no limit).

    Raises:
        BackendError: an unknown backend, Ray not installed or not reachable, or
            ``ray_address`` without the ray backend.
        ValueError: a negative or non-finite time limit, or one per task whose
            count is not the tasks'.
    """
    from tqdm import tqdm

    if backend not in BACKENDS:
        raise BackendError(
            f"unknown backend {backend!r} (one of {', '.join(BACKENDS)})"
        )
    limits = _time_limits(time_limit, len(tasks))
    if backend == "ray":
        remote = remote or RemoteRun()
        results = [None] * len(tasks)
        with tqdm(total=len(tasks), desc=desc, unit=unit, disable=not progress) as bar:
            # Resume first, on the driver: a rerun whose tasks are all done needs
            # no cluster (one that is gone by then is no error).
            todo = []
            for i, task in enumerate(tasks):
                try:
                    earlier = None if remote.reuse is None else remote.reuse(task)
                except OSError:  # e.g. an input gone: the task itself says so
                    earlier = None
                if earlier is None:
                    todo.append(i)
                else:
                    results[i] = earlier
                    bar.update()
            if todo:
                ray, started_here = connect_ray(ray_address, workers)
                try:
                    _map_on_ray(
                        ray,
                        function,
                        tasks,
                        todo,
                        results,
                        workers,
                        bar,
                        collect_failures,
                        names,
                        remote,
                        limits,
                    )
                finally:
                    if started_here:
                        ray.shutdown()
        return results
    if ray_address is not None:
        raise BackendError("--ray-address needs --backend ray")

    workers = max(1, min(workers or available_cpus(), len(tasks)))
    results: list = [None] * len(tasks)
    done = [False] * len(tasks)

    def record(i: int, value) -> None:
        results[i] = value
        done[i] = True
        bar.update()

    def fail(i: int, error: BaseException) -> None:
        if not collect_failures:
            raise error
        record(i, _failure(i, error))

    def timed_out(i: int) -> None:
        fail(i, _timed_out(_task_name(names, i), limits[i]))

    with tqdm(total=len(tasks), desc=desc, unit=unit, disable=not progress) as bar:
        if workers == 1:
            for i, task in enumerate(tasks):
                alarm = _alarm(limits[i])
                try:
                    with alarm:
                        value = function(task)
                except KeyboardInterrupt:
                    raise
                except (Exception, SystemExit, _Alarm) as error:  # reported per task
                    # SystemExit too: a native library's failed check may raise it.
                    # Past the limit, whatever the alarm turned into on its way
                    # out (a library may wrap it) is the limit.
                    timed_out(i) if alarm.expired else fail(i, error)
                else:
                    record(i, value)
                finally:  # also when the alarm rang on its way into the task
                    alarm.close()
            return results
        remaining = list(range(len(tasks)))
        while remaining:  # each round stops at least one task, or isolates
            broken, stopped = _run_pool(
                function, tasks, remaining, workers, record, fail, limits
            )
            for i in stopped:
                if not done[i]:
                    timed_out(i)
            remaining = [i for i in broken if not done[i]]
            if stopped:  # the pool broke because a task was stopped: go on
                continue
            for i in remaining:  # isolate: one fresh single-worker pool per task
                again, killed = _run_pool(function, tasks, [i], 1, record, fail, limits)
                if killed and not done[i]:
                    timed_out(i)
                elif again and not done[i]:
                    fail(
                        i,
                        WorkerDied(
                            f"{_task_name(names, i)}: worker process died "
                            "(killed for memory?)"
                        ),
                    )
            break
    return results


def _time_limits(time_limit, count: int) -> list[float | None]:
    """One limit (seconds, None for none) per task, checked."""
    import math

    if time_limit is None or isinstance(time_limit, numbers.Real):
        limits = [time_limit] * count
    else:
        limits = list(time_limit)
        if len(limits) != count:
            raise ValueError(f"time_limit: {len(limits)} limits for {count} tasks")
    for limit in limits:
        if limit is not None and not (math.isfinite(limit) and limit >= 0):
            raise ValueError(f"a time limit must be >= 0 s and finite, got {limit}")
    return [limit or None for limit in limits]


class _Alarm(BaseException):
    """Raised by SIGALRM in a task run in this process at its time limit.  Not an
    Exception, so a task's own ``except Exception`` does not swallow it."""


class _alarm:
    """Context: SIGALRM raises ``_Alarm`` after ``seconds``, and again every
    ``ALARM_REPEAT_S`` until the context ends (code that catches everything gets
    another).  No limit for None, off the main thread, without setitimer, or while
    another timer of this process is running (it is not ours to take).
    ``expired`` says whether it fired."""

    def __init__(self, seconds: float | None):
        self.seconds = seconds
        self.expired = False
        self.armed = False
        self.closing = False
        self.previous = None

    def __enter__(self) -> _alarm:
        usable = (
            self.seconds is not None
            and hasattr(signal, "setitimer")
            and threading.current_thread() is threading.main_thread()
            and signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
        )
        if usable:

            def ring(signum, frame):
                if self.closing:  # the task is over: nothing left to stop
                    return
                self.expired = True
                raise _Alarm()

            # Blocked while arming, so that a tiny limit cannot ring before the
            # context is entered (it rings once unblocked, inside it).
            blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
            try:
                self.previous = signal.signal(signal.SIGALRM, ring)
                signal.setitimer(signal.ITIMER_REAL, self.seconds, ALARM_REPEAT_S)
                self.armed = True
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Disarm and restore the earlier handler (idempotent)."""
        if not self.armed:
            return
        self.closing = True  # a ring from here on raises nothing
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
        try:
            signal.setitimer(signal.ITIMER_REAL, 0)
            # A handler set outside Python reads as None: the default then.
            signal.signal(signal.SIGALRM, self.previous or signal.SIG_DFL)
            self.armed = False
            # A ring pending for this thread is dropped with the handler it was
            # for (not waited for: another thread may have taken it).
            signal.sigtimedwait({signal.SIGALRM}, 0)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


def available_cpus() -> int:
    """The CPUs this process may run on: its CPU affinity where the platform has
    one (taskset, a container's cpuset), else the machine's count (at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity call on this platform
        return os.cpu_count() or 1


def add_cpu_argument(parser) -> None:
    """A benchmark's ``--cpu [CORE]``: pin to core CORE, or without CORE to this
    process's first allowed core (``pin_to_cpu``)."""
    parser.add_argument(
        "--cpu",
        nargs="?",
        type=int,
        const=-1,
        default=None,
        metavar="CORE",
        help="pin to core CORE (without CORE: this process's first allowed core)",
    )


def pin_to_cpu(parser, core: int | None) -> None:
    """Pin this process to ``core`` as ``add_cpu_argument`` parsed it (None: leave
    it; -1: the first allowed core); a core it may not use is the parser's
    one-line error."""
    if core is None:
        return
    if core < 0:
        core = sorted(os.sched_getaffinity(0))[0]
    try:
        os.sched_setaffinity(0, {core})
    except (OSError, ValueError) as error:
        parser.error(f"--cpu {core}: {error}")


def threads_per_worker(workers: int) -> int:
    """Torch threads for each of ``workers`` local processes: the available CPUs
    shared among them (at least 1).  More threads than that only make the
    workers wait for each other's cores."""
    return max(1, available_cpus() // max(1, workers))


class WorkerDied(SonoDrakeError):
    """A worker process exited while running a task (e.g. killed for memory)."""


class TaskTimedOut(SonoDrakeError):
    """A task still running at its time limit, stopped."""


# In a local pool's worker: the queue it reports each task's start on.
_STARTS = None


def _report_starts_on(queue) -> None:
    global _STARTS
    _STARTS = queue


def _started(function, index: int, task):
    """Runs in a worker: tell the driver which process started task ``index``
    when, then run it."""
    _STARTS.put((index, os.getpid(), time.monotonic()))
    return function(task)


def _run_pool(function, tasks, indices, workers, record, fail, limits):
    """Run ``indices`` in one pool: (the indices left unfinished if it broke, the
    indices whose worker was killed at their time limit)."""
    indices = list(indices)
    pending: dict = {}
    broken: list[int] = []
    context = multiprocessing.get_context(WORKER_START)
    limited = any(limits[i] is not None for i in indices)
    starts = context.SimpleQueue() if limited else None
    running: dict[int, tuple[int, float]] = {}  # index -> (worker pid, start)
    stopped: list[int] = []
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=context,
        initializer=_report_starts_on if limited else None,
        initargs=(starts,) if limited else (),
    ) as pool:

        def submit(i: int):
            if limited:
                return pool.submit(_started, function, i, tasks[i])
            return pool.submit(function, tasks[i])

        try:
            queue = iter(indices)
            # Keep at most 2 x workers tasks submitted so memory stays bounded.
            for i in queue:
                pending[submit(i)] = i
                if len(pending) >= 2 * workers:
                    break
            finished: dict[int, object] = {}
            next_to_report = 0
            while pending:
                complete, _ = wait(
                    pending,
                    timeout=TIME_LIMIT_POLL_S if limited else None,
                    return_when=FIRST_COMPLETED,
                )
                for future in complete:
                    i = pending.pop(future)
                    try:
                        finished[i] = ("ok", future.result())
                    except BrokenProcessPool:
                        broken.append(i)
                    except (Exception, SystemExit) as error:
                        # At once, not in task order: without collect_failures
                        # this raises, and an earlier task may never end.
                        _deliver(i, ("error", error), record, fail)
                        finished[i] = None  # delivered
                if limited and not broken:
                    overdue = _overdue(starts, running, pending, limits, stopped)
                    if overdue:
                        # Killing the overdue worker loses the pool: end it here,
                        # whole, rather than wait for it to notice (it may not
                        # watch a worker it started late), and run again what it
                        # had not finished.
                        stopped += list(overdue)
                        if not _kill_workers(pool):  # no process table to use
                            for pid in overdue.values():
                                try:
                                    os.kill(pid, signal.SIGKILL)
                                except ProcessLookupError:  # ended meanwhile
                                    pass
                        for future, i in list(pending.items()):
                            if not future.done():
                                continue
                            error = future.exception()
                            if isinstance(error, BrokenProcessPool):
                                continue  # lost with the pool: run again
                            if error is None:
                                finished[i] = ("ok", future.result())
                            else:
                                _deliver(i, ("error", error), record, fail)
                                finished[i] = None  # delivered
                            del pending[future]
                        broken += list(overdue)
                if broken:
                    broken += list(pending.values()) + list(queue)
                    for future in pending:
                        future.cancel()
                    pending.clear()
                    break
                for i in queue:
                    pending[submit(i)] = i
                    if len(pending) >= 2 * workers:
                        break
                # Report in task order (results are placed by index anyway).
                while (
                    next_to_report < len(indices)
                    and indices[next_to_report] in finished
                ):
                    i = indices[next_to_report]
                    outcome = finished.pop(i)
                    if outcome is not None:
                        _deliver(i, outcome, record, fail)
                    next_to_report += 1
            for i, outcome in sorted(finished.items()):
                if outcome is not None:
                    _deliver(i, outcome, record, fail)
        except BaseException:
            # A failure raised out of the pool (without collect_failures) or an
            # interrupt: stop the tasks still running instead of waiting for them
            # on the way out (one may never end).
            _kill_workers(pool)
            raise
    return sorted(set(broken)), stopped


def _kill_workers(pool: ProcessPoolExecutor) -> bool:
    """SIGKILL every worker process of ``pool`` (the executor then counts it as
    broken and fails its unfinished futures); False without its process table."""
    processes = getattr(pool, "_processes", None)
    for process in list((processes or {}).values()):
        process.kill()
    return processes is not None


def _overdue(starts, running, pending, limits, stopped) -> dict[int, int]:
    """{index: worker pid} of the pending tasks past their limits."""
    while not starts.empty():
        i, pid, start = starts.get()
        running[i] = (pid, start)
    now = time.monotonic()
    overdue = {}
    for future, i in pending.items():
        if future.done():  # finished after all: collected at the next wait
            continue
        if i in running and i not in stopped and limits[i] is not None:
            pid, start = running[i]
            if now - start > limits[i]:
                overdue[i] = pid
    return overdue


def _deliver(i: int, outcome: tuple, record, fail) -> None:
    kind, value = outcome
    if kind == "ok":
        record(i, value)
    else:
        fail(i, value)


# ---- the Ray backend ----------------------------------------------------------------
def connect_ray(address: str | None = None, cpus: int | None = None):
    """The ray module, connected: (ray, started_here).

    An already initialised Ray (a test's, a notebook's) is used as it is; else
    ``address`` (or the environment's ``RAY_ADDRESS``) is joined, or without one a
    Ray instance is started on this machine with ``cpus`` CPUs (default: every CPU
    this process may use) and shut down when the tasks are done.

    Raises:
        BackendError: Ray is not installed, or the cluster cannot be reached.
    """
    try:
        import ray
    except ImportError:
        raise BackendError(
            f"the ray backend needs Ray, which is not installed: {RAY_INSTALL_HINT}"
        ) from None
    if ray.is_initialized():
        return ray, False
    import logging

    options: dict = {"include_dashboard": False, "logging_level": logging.WARNING}
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        _check_reachable(address)
        options["address"] = address
    else:
        options["num_cpus"] = max(1, cpus or available_cpus())
    try:
        ray.init(**options)
    except (ConnectionError, RuntimeError, ValueError) as error:
        what = (
            f"cannot connect to the Ray cluster at {address}"
            if address
            else "cannot start a Ray instance on this machine"
        )
        raise BackendError(f"{what}: {_one_line(error)}") from None
    return ray, True


def _check_reachable(address: str) -> None:
    """Fail in seconds, not minutes, when nothing listens at a host:port address."""
    import re
    import socket

    match = re.fullmatch(r"([^/:]+):(\d+)", address)
    if match is None:  # "auto", ray://...: left to Ray
        return
    try:
        socket.create_connection((match[1], int(match[2])), timeout=5).close()
    except OSError as error:
        raise BackendError(
            f"cannot connect to the Ray cluster at {address}: nothing answers there "
            f"({_one_line(error)}; is `ray start --head` running?)"
        ) from None


def _map_on_ray(
    ray,
    function,
    tasks,
    todo,
    results,
    workers,
    bar,
    collect_failures,
    names,
    remote,
    limits,
) -> None:
    """Run ``tasks[i]`` for i in ``todo`` on Ray, filling ``results[i]``."""
    pending: dict = {}  # ObjectRef -> task index
    submitted: dict = {}  # ObjectRef -> when it was submitted (monotonic s)
    limited = any(limits[i] is not None for i in todo)
    try:
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        # 2 x CPUs keeps every CPU busy while results are collected; fewer
        # ``workers`` than the cluster's CPUs cap the tasks running at once.
        # ``workers`` below 1 (the API's; the commands refuse it) counts as 1, as
        # on the local pool, instead of never submitting anything.  With a time
        # limit, which counts from submission, no task waits for a CPU.
        in_flight = max(1, workers) if workers and workers < cpus else 2 * cpus
        if limited:
            in_flight = min(in_flight, cpus)
        call = ray.remote(num_cpus=1, max_retries=0, retry_exceptions=False)(
            _run_on_worker
        )
        # The function and the file rules once; the shared input once.
        setup = ray.put(
            (function, replace(remote, shared=None, reuse=None, ships=None))
        )
        shared = None if remote.install is None else [ray.put(remote.shared)]
        attempts = [0] * len(tasks)
        queue = deque(todo)

        def submit(i: int) -> None:
            attempts[i] += 1
            try:
                packed = _pack_task(tasks[i], remote)
            except OSError as error:  # an input file unreadable or gone
                cause = BackendError(
                    f"{_task_name(names, i)}: cannot read its input "
                    f"({_one_line(error)})"
                )
                if not collect_failures:
                    raise cause from None
                results[i] = _failure(i, cause)
                bar.update()
                return
            ref = call.remote(setup, packed, shared)
            pending[ref] = i
            submitted[ref] = time.monotonic()

        def stop_overdue() -> None:
            now = time.monotonic()
            for ref, i in list(pending.items()):
                if limits[i] is not None and now - submitted[ref] > limits[i]:
                    if ray.wait([ref], timeout=0)[0]:  # finished: collect it
                        continue
                    ray.cancel(ref, force=True)
                    del pending[ref]
                    del submitted[ref]
                    cause = _timed_out(_task_name(names, i), limits[i])
                    if not collect_failures:
                        raise cause
                    results[i] = _failure(i, cause)
                    bar.update()

        while queue or pending:
            while queue and len(pending) < in_flight:
                submit(queue.popleft())
            if not pending:
                continue
            ready, _ = ray.wait(
                list(pending),
                num_returns=1,
                timeout=TIME_LIMIT_POLL_S if limited else None,
            )
            for ref in ready:
                i = pending.pop(ref)
                del submitted[ref]
                try:
                    value, files = ray.get(ref)
                except Exception as error:  # the task's, or its worker died
                    if attempts[i] <= RAY_RETRIES:
                        submit(i)
                        continue
                    cause = _ray_cause(ray, error, _task_name(names, i))
                    if not collect_failures:
                        raise cause from None
                    results[i] = _failure(i, cause)
                else:
                    if remote.output is not None:
                        _write_outputs(Path(getattr(tasks[i], remote.output)), files)
                    results[i] = value
                bar.update()
            if limited:
                stop_overdue()
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)


def _ray_cause(ray, error: BaseException, name: str) -> BaseException:
    """The exception a task raised, WorkerDied when its worker process or node
    died, else Ray's own error (the task never ran to the end: cancelled, lost
    objects, an unschedulable task), named for the task."""
    if isinstance(error, ray.exceptions.RayTaskError):
        cause = getattr(error, "cause", None)
        if isinstance(cause, BaseException):
            return cause
        return error
    if isinstance(
        error, ray.exceptions.WorkerCrashedError | ray.exceptions.OutOfMemoryError
    ):
        return WorkerDied(f"{name}: worker process died (killed for memory?)")
    if isinstance(error, ray.exceptions.NodeDiedError):
        return WorkerDied(f"{name}: worker process died (its node left the cluster)")
    return BackendError(f"{name}: Ray could not run it ({_one_line(error)})")


def _pack_path(value):
    """("file", name, bytes) / ("folder", name, {relative: bytes}) / None."""
    if not isinstance(value, str | Path) or not str(value):
        return None
    path = Path(value)
    if path.is_file():
        return ("file", path.name, path.read_bytes())
    if path.is_dir():
        return ("folder", path.name, _read_tree(path))
    return None


def _pack_task(task, remote: RemoteRun) -> tuple:
    packed = {}
    for field in remote.inputs:
        value = getattr(task, field)
        if remote.ships is not None and not remote.ships(field, value):
            continue
        content = _pack_path(value)
        if content is not None:
            packed[field] = content
    return task, packed


def _read_tree(folder: Path) -> dict[str, bytes]:
    return {
        str(path.relative_to(folder)): path.read_bytes()
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


def _read_outputs(folder: Path) -> dict[str, bytes]:
    """A task's output files in the order it finished writing them, so that the
    driver writes a marker the task writes last (a trial's summary.json) last too:
    an interrupted copy never looks complete."""
    paths = [path for path in folder.rglob("*") if path.is_file()]
    paths.sort(key=lambda path: (path.stat().st_mtime_ns, str(path)))
    return {str(path.relative_to(folder)): path.read_bytes() for path in paths}


def _write_outputs(folder: Path, files: dict[str, bytes]) -> None:
    """Write a task's output files on the driver, atomically, in their order."""
    from sono_drake.atomic import atomic_write_bytes

    for relative, data in files.items():
        atomic_write_bytes(folder / relative, data)


# Per worker process: the shared inputs already installed (object ids).
_INSTALLED: set[str] = set()


def _run_on_worker(setup: tuple, payload: tuple, shared: list | None) -> tuple:
    """Runs in a Ray worker: (function(task), {relative path: bytes} written)."""
    function, remote = setup
    if shared is not None:  # a list, so Ray hands over the reference unresolved
        key = shared[0].hex()
        if key not in _INSTALLED:
            import ray

            remote.install(ray.get(shared[0]))
            _INSTALLED.add(key)
    task, packed = payload
    if not packed and remote.output is None:
        return function(task), {}
    scratch = Path(tempfile.mkdtemp(prefix="sono_drake_task_"))
    changes = {}
    try:
        for field, (kind, name, content) in packed.items():
            where = scratch / "inputs" / field / name
            if kind == "file":
                where.parent.mkdir(parents=True)
                where.write_bytes(content)
            else:
                _write_tree(where, content)
            changes[field] = str(where)
        if remote.output is not None:
            changes[remote.output] = str(scratch / "outputs")
            (scratch / "outputs").mkdir()
        value = function(replace(task, **changes))
        files = _read_outputs(scratch / "outputs") if remote.output is not None else {}
        return value, files
    except Exception as error:
        # The user knows the driver's paths, not this worker's scratch copies.
        _name_driver_paths(
            error, {v: str(getattr(task, k)) for k, v in changes.items()}
        )
        raise
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _name_driver_paths(error: BaseException, paths: dict[str, str]) -> None:
    """Replace scratch paths by the driver's in an exception's message (in place)."""

    def mapped(value):
        if not isinstance(value, str):
            return value
        for scratch, original in paths.items():
            value = value.replace(scratch, original)
        return value

    error.args = tuple(mapped(a) for a in error.args)
    if isinstance(error, OSError):
        error.filename, error.filename2 = (
            mapped(error.filename),
            mapped(error.filename2),
        )


def _write_tree(folder: Path, files: dict[str, bytes]) -> None:
    for relative, data in files.items():
        (folder / relative).parent.mkdir(parents=True, exist_ok=True)
        (folder / relative).write_bytes(data)
