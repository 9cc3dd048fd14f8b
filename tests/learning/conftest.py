"""A tiny SG-pose dataset built once per session (3 synthetic patients at 3 mm, 2
start poses each: 2 training patients, 1 test patient) with the project's own
dataset builder, and small model configurations."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from sono_drake.anatomy.synthetic import write_cohort
from sono_drake.data.build import DatasetConfig, build_dataset
from sono_drake.trajectories.paths import PathConfig

TINY_DATASET_CONFIG = DatasetConfig(
    test_patients=1,
    seed=5,
    paths=replace(PathConfig(), starts_per_patient=2),
    pictures=False,
)


@pytest.fixture(autouse=True)
def one_thread():
    # The test machine is shared: keep every test on one thread.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    cohort = tmp_path_factory.mktemp("learning_cohort")
    write_cohort(cohort, 3, seed=11, spacing_mm=3.0, workers=1, progress=False)
    out = tmp_path_factory.mktemp("learning_dataset")
    cache = tmp_path_factory.mktemp("learning_cache")
    build_dataset(
        cohort,
        out,
        TINY_DATASET_CONFIG,
        workers=1,
        cache_dir=str(cache),
        progress=False,
    )
    return out
