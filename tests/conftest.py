"""Shared fixtures: small label maps built in the test, a session-wide synthetic
patient (generated once, 1.5 mm, the cohort's default)."""

from __future__ import annotations

import os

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
def unwritable(monkeypatch):
    """``unwritable(path)`` makes ``os.access`` answer for ``path`` as it would for
    a folder this user cannot write into (root may write anywhere, so permission
    checks are exercised this way)."""
    denied: set[str] = set()
    real_access = os.access
    monkeypatch.setattr(
        os,
        "access",
        lambda path, mode: False if str(path) in denied else real_access(path, mode),
    )
    return lambda path: denied.add(str(path))


@pytest.fixture()
def rng():
    return np.random.default_rng(1234)
