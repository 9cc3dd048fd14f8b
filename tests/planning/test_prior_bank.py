"""The retrieval prior: its bank's waypoints, its nearest-graph median, its file."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.planning.prior_bank import (
    BANK_FILE,
    PRIOR_SWITCH_MM,
    PriorBank,
    PriorBankConfig,
    PriorBankError,
    build_prior_bank,
    choose_prior,
)


def _graphs(kinds) -> GraphBatch:
    """One graph per kind: "goal" (nodes 0 and 1 present), "other" (node 5 only)."""
    graphs = GraphBatch.empty(len(kinds), DEFAULT_SCHEMA)
    for i, kind in enumerate(kinds):
        nodes = [0, 1] if kind == "goal" else [5]
        graphs.presence[i, nodes] = 1.0
        graphs.attributes[i, nodes] = 0.3
    return graphs


def _split(kinds, positions, d_goal, patients):
    """A training split of one-waypoint trajectories (the store's columns)."""
    graphs = _graphs(kinds)
    n = len(kinds)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = positions
    trajectories = np.zeros((n, 7), np.int64)
    trajectories[:, 0] = np.arange(n)
    trajectories[:, 1] = 1
    trajectories[:, 2] = patients
    return SimpleNamespace(
        presence=graphs.presence,
        attributes=graphs.attributes,
        pair_features=graphs.pair_features,
        relations=graphs.relations,
        poses=poses,
        goal_distance=np.asarray(d_goal, float),
        trajectories=trajectories,
    )


def _bank(kinds, positions, neighbours):
    return PriorBank(
        _graphs(kinds),
        np.asarray(positions, float),
        PriorBankConfig(neighbours=neighbours),
    )


def test_the_prior_is_the_median_of_the_graphs_nearest_the_goal():
    kinds = ["other", "goal", "goal", "other", "goal"]
    positions = [[1, 1, 1], [0, 0, 0], [0.01, 0.02, 0], [1, 1, 1], [0.1, 0.03, 0]]
    goals = _graphs(["goal"])
    # The three goal-like waypoints, per-axis median.
    np.testing.assert_allclose(_bank(kinds, positions, 3).prior(goals), [0.01, 0.02, 0])
    # One neighbour among three equals: the earliest.
    np.testing.assert_allclose(_bank(kinds, positions, 1).prior(goals), [0, 0, 0])
    # A goal like the "other" graphs retrieves their position.
    np.testing.assert_allclose(
        _bank(kinds, positions, 2).prior(_graphs(["other"])), [1, 1, 1]
    )


def test_the_bank_takes_waypoints_near_their_own_goal_and_leaves_a_patient_out():
    kinds = ["goal"] * 6
    positions = np.arange(18, dtype=float).reshape(6, 3)
    d_goal = [0.1, 0.5, 0.2, 0.9, 0.15, 0.3]
    split = _split(kinds, positions, d_goal, patients=[0, 0, 1, 1, 2, 2])
    bank = build_prior_bank(split, 0.1, DEFAULT_SCHEMA, PriorBankConfig(tau_scale=2.0))
    # d_goal <= 0.2: waypoints 0, 2, 4, in dataset order.
    np.testing.assert_array_equal(bank.positions_C, positions[[0, 2, 4]])
    left = build_prior_bank(
        split, 0.1, DEFAULT_SCHEMA, PriorBankConfig(tau_scale=2.0), leave_out=1
    )
    np.testing.assert_array_equal(left.positions_C, positions[[0, 4]])
    with pytest.raises(PriorBankError, match="no training waypoint"):
        build_prior_bank(split, 0.01, DEFAULT_SCHEMA)


def test_a_large_bank_is_drawn_by_its_seed_in_dataset_order():
    n = 50
    split = _split(
        ["goal"] * n,
        np.arange(3 * n, dtype=float).reshape(n, 3),
        np.zeros(n),
        np.zeros(n, int),
    )
    config = PriorBankConfig(size=10, seed=3)
    one = build_prior_bank(split, 0.1, DEFAULT_SCHEMA, config)
    two = build_prior_bank(split, 0.1, DEFAULT_SCHEMA, config)
    other = build_prior_bank(split, 0.1, DEFAULT_SCHEMA, replace(config, seed=4))
    assert len(one) == 10
    np.testing.assert_array_equal(one.positions_C, two.positions_C)
    assert not np.array_equal(one.positions_C, other.positions_C)
    assert np.all(np.diff(one.positions_C[:, 0]) > 0)


def test_a_built_bank_and_its_file_are_the_same_numbers(tmp_path):
    split = _split(["goal", "other"], [[0, 0, 0], [1, 1, 1]], [0, 0], [0, 0])
    split.attributes = split.attributes + 0.1  # not a float16 number
    bank = build_prior_bank(split, 0.1, DEFAULT_SCHEMA)
    # Stored as float16: the built bank already holds the rounded values.
    assert bank.graphs.attributes[0, 0, 0] == np.float32(np.float16(0.4))
    path = bank.save(tmp_path / BANK_FILE)
    back = PriorBank.load(path, DEFAULT_SCHEMA)
    for key in ("presence", "attributes", "pair_features", "relations"):
        np.testing.assert_array_equal(
            getattr(back.graphs, key), getattr(bank.graphs, key)
        )
    np.testing.assert_array_equal(back.positions_C, bank.positions_C)
    assert back.config == bank.config
    goals = _graphs(["goal"])
    np.testing.assert_array_equal(back.prior(goals), bank.prior(goals))


def test_a_missing_foreign_or_broken_bank_is_refused(tmp_path):
    with pytest.raises(PriorBankError, match="no prior bank"):
        PriorBank.load(tmp_path / BANK_FILE, DEFAULT_SCHEMA)
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not a zip")
    with pytest.raises(PriorBankError, match="not a prior bank"):
        PriorBank.load(broken, DEFAULT_SCHEMA)
    bank = _bank(["goal"], [[0, 0, 0]], 1)
    path = bank.save(tmp_path / BANK_FILE)
    foreign = SimpleNamespace(node_names=("liver",))
    with pytest.raises(PriorBankError, match="nodes"):
        PriorBank.load(path, foreign)


def test_bank_settings_are_checked():
    with pytest.raises(ValueError):
        PriorBankConfig(tau_scale=0)
    with pytest.raises(ValueError):
        PriorBankConfig(neighbours=0)
    with pytest.raises(PriorBankError, match="positions"):
        PriorBank(_graphs(["goal"]), np.zeros((2, 3)))


def test_the_evaluation_leaves_a_training_patients_own_waypoints_out():
    from sono_drake.evaluation.navigation import NavigationConfig, _prior_banks

    positions = np.arange(12, dtype=float).reshape(4, 3)
    split = _split(["goal"] * 4, positions, np.zeros(4), patients=[0, 0, 1, 1])
    manifest = {"tau": {"tau": 0.1}}
    sensing = SimpleNamespace(schema=DEFAULT_SCHEMA)
    test = _prior_banks(["a", "b"], "test", split, manifest, sensing)
    assert test["a"] is test["b"] and len(test["a"]) == 4
    train = _prior_banks(["p0", "p1"], "train", split, manifest, sensing)
    np.testing.assert_array_equal(train["p0"].positions_C, positions[2:])
    np.testing.assert_array_equal(train["p1"].positions_C, positions[:2])
    with pytest.raises(ValueError, match="prior"):
        NavigationConfig(prior="nearest")


def test_auto_keeps_the_atlas_prior_unless_the_goal_graphs_point_beyond_the_radius():
    place = np.array([0.2, 0.1, 0.0])
    bank = _bank(["goal", "other"], [place, [1, 1, 1]], 1)
    goals = _graphs(["goal"])
    near = place + [1e-3 * (PRIOR_SWITCH_MM - 5), 0, 0]
    far = place + [1e-3 * (PRIOR_SWITCH_MM + 5), 0, 0]
    prior, source = choose_prior("auto", near, bank, goals)
    assert source == "atlas" and np.array_equal(prior, near)
    prior, source = choose_prior("auto", far, bank, goals)
    assert source == "retrieval" and np.array_equal(prior, place)
    # The fixed modes, and what is missing.
    assert choose_prior("atlas", far, bank, goals)[1] == "atlas"
    assert choose_prior("retrieval", near, bank, goals)[1] == "retrieval"
    assert choose_prior("auto", None, bank, goals)[1] == "retrieval"
    assert choose_prior("auto", near, None, goals)[1] == "atlas"
    assert choose_prior("atlas", None, bank, goals) == (None, "none")
    with pytest.raises(ValueError, match="bank"):
        choose_prior("retrieval", near, None, goals)
    with pytest.raises(ValueError, match="prior"):
        choose_prior("nearest", near, bank, goals)
