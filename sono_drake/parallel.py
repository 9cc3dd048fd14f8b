"""Run a plain function over tasks in a process pool, in order, with a progress bar.

The cohort and dataset builders hand it their per-patient task functions; results
come back in task order whatever the number of workers, so outputs stay
deterministic.  One worker runs in this process (no pool, easier debugging).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor


def map_with_progress(
    function: Callable,
    tasks: Sequence,
    workers: int | None = None,
    desc: str = "",
    unit: str = "task",
    progress: bool = True,
) -> list:
    """[function(task) for task in tasks] over up to ``workers`` processes."""
    from tqdm import tqdm

    workers = max(1, min(workers or os.cpu_count() or 1, len(tasks)))
    results = []
    with tqdm(total=len(tasks), desc=desc, unit=unit, disable=not progress) as bar:
        if workers == 1:
            for task in tasks:
                results.append(function(task))
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for result in pool.map(function, tasks):
                    results.append(result)
                    bar.update()
    return results
