"""The perception-noise model's rates match its level P."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.planning.observation_noise import JITTERED, corrupt


def _graphs(n: int) -> GraphBatch:
    graphs = GraphBatch.empty(n, DEFAULT_SCHEMA)
    graphs.presence[:] = 1.0  # every node present: every relation slot eligible
    graphs.attributes[:] = 0.5
    graphs.relations[:, ::2] = 1.0
    return graphs


@pytest.mark.parametrize("P", [0.1, 0.2])
def test_drop_flip_and_jitter_rates_match_P(P):
    graphs = _graphs(4000)
    noisy = corrupt(graphs, P, np.random.default_rng(0))
    dropped = 1.0 - noisy.presence.mean()
    assert dropped == pytest.approx(P, abs=0.01)
    # Relations: compare only slots whose two nodes survived.
    triplets = np.asarray(DEFAULT_SCHEMA.triplet_indices).reshape(-1, 3)
    both = (noisy.presence[:, triplets[:, 0]] > 0) & (
        noisy.presence[:, triplets[:, 2]] > 0
    )
    flipped = (noisy.relations != graphs.relations)[both].mean()
    assert flipped == pytest.approx(P / 4, abs=0.005)  # the documented P / 4
    # Jitter of the box and centroid of surviving nodes (0.5 +- a few sd,
    # unclipped): the documented sd 0.2 P on each; the other attributes untouched.
    kept = noisy.presence > 0
    for index, name in enumerate(DEFAULT_SCHEMA.attribute_names):
        values = noisy.attributes[..., index][kept]
        if name in JITTERED:
            assert values.mean() == pytest.approx(0.5, abs=0.005), name
            assert (values - 0.5).std() == pytest.approx(0.2 * P, rel=0.05), name
        else:
            np.testing.assert_array_equal(values, 0.5, err_msg=name)


def test_dropped_nodes_lose_attributes_pairs_and_relations():
    graphs = _graphs(500)
    noisy = corrupt(graphs, 0.3, np.random.default_rng(1))
    absent = noisy.presence == 0
    assert absent.any()
    assert (noisy.attributes[absent] == 0).all()
    triplets = np.asarray(DEFAULT_SCHEMA.triplet_indices).reshape(-1, 3)
    involved = absent[:, triplets[:, 0]] | absent[:, triplets[:, 2]]
    assert (noisy.relations[involved] == 0).all()


def test_jittered_coordinates_stay_in_the_image():
    """Jitter near an edge is clipped to [0, 1] (image-normalised units)."""
    graphs = _graphs(2000)
    graphs.attributes[:] = 0.99
    noisy = corrupt(graphs, 0.5, np.random.default_rng(2))
    columns = [DEFAULT_SCHEMA.attribute_names.index(name) for name in JITTERED]
    values = noisy.attributes[..., columns][noisy.presence > 0]
    assert values.max() == 1.0 and values.min() >= 0.0
    assert (values < 0.99).any()  # it did move them


def test_zero_noise_is_the_identity():
    graphs = _graphs(3)
    assert corrupt(graphs, 0.0, np.random.default_rng(0)) is graphs
