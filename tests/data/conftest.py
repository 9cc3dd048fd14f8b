"""A small dataset built once per session: 3 synthetic patients at 3 mm."""

from __future__ import annotations

from dataclasses import replace

import pytest

from sono_drake.anatomy.synthetic import write_cohort
from sono_drake.data.build import DatasetConfig, build_dataset
from sono_drake.trajectories.paths import PathConfig

SMALL_CONFIG = DatasetConfig(
    test_patients=1,
    seed=5,
    paths=replace(PathConfig(), starts_per_patient=3),
)


@pytest.fixture(scope="session")
def small_cohort(tmp_path_factory):
    root = tmp_path_factory.mktemp("cohort")
    write_cohort(root, 3, seed=11, spacing_mm=3.0, workers=1, progress=False)
    return root


@pytest.fixture(scope="session")
def small_dataset(small_cohort, tmp_path_factory):
    out = tmp_path_factory.mktemp("dataset")
    cache = tmp_path_factory.mktemp("cache")
    summary = build_dataset(
        small_cohort, out, SMALL_CONFIG, workers=1, cache_dir=str(cache), progress=False
    )
    return out, summary, cache
