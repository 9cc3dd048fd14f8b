"""Shared fixtures: small label maps built in the test, a session-wide synthetic
patient (generated once, 1.5 mm, the cohort's default)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session")
def synthetic_patient():
    from sono_drake.anatomy.synthetic import generate_patient

    return generate_patient(seed=0, index=0, spacing_mm=1.5)


@pytest.fixture(scope="session")
def surface_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("surface_cache")


@pytest.fixture()
def rng():
    return np.random.default_rng(1234)
