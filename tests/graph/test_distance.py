"""Graph distance, goal distance and tau calibration against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.graph.anatomy_graph import AnatomyGraph, GraphBatch
from sono_drake.graph.distance import (
    DistanceWeights,
    batch_goal_distance,
    calibrate_tau,
    calibrate_tau_from_distances,
    goal_distance,
    graph_distance,
    is_goal_match,
    pairwise_graph_distance,
)
from sono_drake.graph.extract import GraphExtractor
from sono_drake.graph.schema import DEFAULT_SCHEMA

LIVER, GALLBLADDER, KIDNEY = 0, 1, 3


@pytest.fixture(scope="module")
def extractor():
    return GraphExtractor()


def _discs(extractor, specs) -> AnatomyGraph:
    image = np.zeros((256, 256), np.uint8)
    r, c = np.ogrid[:256, :256]
    for label, row, col, radius in specs:
        image[(r - row) ** 2 + (c - col) ** 2 <= radius**2] = label
    return extractor.extract(image)


def _graph(presence, relations=(), attributes=None) -> AnatomyGraph:
    schema = DEFAULT_SCHEMA
    p = np.zeros(7)
    p[list(presence)] = 1
    rel = np.zeros(105)
    for triplet in relations:
        rel[schema.relation_index(*triplet)] = 1
    a = np.zeros((7, 8)) if attributes is None else attributes
    return AnatomyGraph(p, a, np.zeros((21, 4)), rel)


def test_hand_computed_distance():
    attributes = np.zeros((7, 8))
    attributes[LIVER] = [1, 0.2, 0.1, 0.3, 0.3, 0.35, 0.25, 0.1]
    S = _graph(
        [LIVER, GALLBLADDER], [("liver", "adjacent_to", "gallbladder")], attributes
    )
    G_attributes = attributes.copy()
    G_attributes[LIVER, 1] += 0.08  # bbox_u
    G = _graph([LIVER], [], G_attributes)
    # presence: 1 of 7 nodes differs; attributes: liver only, (0.08 / 8) / 1;
    # pairs: none with both nodes in both graphs; relations: 1 of 1 (Jaccard).
    expected = 1 / 7 + 0.08 / 8 + 0.0 + 1.0
    assert graph_distance(S, G) == pytest.approx(expected, rel=1e-6)


def test_weights_scale_their_terms():
    S = _graph([LIVER, GALLBLADDER], [("liver", "adjacent_to", "gallbladder")])
    G = _graph([LIVER])
    weights = DistanceWeights(presence=2.0, relations=0.5)
    assert graph_distance(S, G, weights) == pytest.approx(2 / 7 + 0.5)


def test_distance_to_itself_is_zero(extractor):
    S = _discs(extractor, [(1, 120, 100, 10), (2, 120, 125, 10), (4, 170, 150, 12)])
    assert graph_distance(S, S) == 0.0


def test_distance_is_symmetric(extractor):
    graphs = [
        _discs(extractor, [(1, 120, 100, 10), (2, 120, 125, 10)]),
        _discs(extractor, [(1, 110, 90, 14), (4, 160, 150, 12)]),
        _discs(extractor, [(2, 100, 128, 9), (4, 150, 128, 9), (7, 200, 100, 20)]),
    ]
    d = pairwise_graph_distance(graphs, graphs)
    np.testing.assert_allclose(d, d.T, rtol=0, atol=1e-12)
    assert np.all(np.diag(d) == 0)
    assert np.all(d[~np.eye(3, dtype=bool)] > 0)


def test_distance_grows_linearly_with_a_bbox_shift(extractor):
    S = _discs(extractor, [(1, 120, 100, 10), (2, 120, 125, 10)])
    shifts = np.linspace(0.0, 0.3, 7)
    goals = []
    for shift in shifts:
        attributes = S.attributes.copy()
        attributes[GALLBLADDER, 1] += shift
        goals.append(AnatomyGraph(S.presence, attributes, S.pair_features, S.relations))
    d = graph_distance(S, GraphBatch.from_graphs(goals))
    # Two nodes present in both: shift / 8 attributes / 2 nodes.
    np.testing.assert_allclose(d, shifts / 16, rtol=1e-5, atol=1e-7)


def test_distance_grows_as_an_organ_moves_away_in_the_image(extractor):
    start = _discs(extractor, [(1, 120, 80, 10), (2, 120, 101, 10)])
    moved = [
        _discs(extractor, [(1, 120, 80, 10), (2, 120, 101 + step, 10)])
        for step in range(0, 60, 6)
    ]
    d = graph_distance(start, GraphBatch.from_graphs(moved))
    assert d[0] == 0.0
    assert np.all(np.diff(d) > 0)


def test_batch_goal_distance_is_the_minimum_over_goals(extractor):
    goals = GraphBatch.from_graphs(
        [
            _discs(extractor, [(1, 120, 100, 10), (2, 120, 125, 10)]),
            _discs(extractor, [(4, 150, 128, 20)]),
        ]
    )
    states = GraphBatch.from_graphs(
        [
            _discs(extractor, [(1, 121, 101, 10), (2, 120, 125, 10)]),
            _discs(extractor, [(4, 152, 126, 19)]),
            AnatomyGraph.empty(),
        ]
    )
    d, index = batch_goal_distance(states, goals, return_index=True)
    expected = [
        min(graph_distance(states.graph(i), goals.graph(m)) for m in range(2))
        for i in range(3)
    ]
    np.testing.assert_allclose(d, expected, rtol=1e-6)
    assert list(index[:2]) == [0, 1]
    # The empty state: presence differs in 1 of 7 nodes against goal 1 (kidney
    # only, no relation) -> 1/7; against goal 0: 2/7 + 1 (its relations) -> larger.
    assert d[2] == pytest.approx(1 / 7)
    assert goal_distance(states.graph(2), goals) == pytest.approx(1 / 7)
    assert list(is_goal_match(states, goals, tau=0.15)) == [True, True, True]
    assert is_goal_match(states.graph(2), goals, tau=0.1) is False


def test_tau_is_the_positive_percentile_when_negatives_are_far():
    calibration = calibrate_tau_from_distances(
        np.linspace(0.0, 1.0, 101), np.full(40, 2.0)
    )
    assert calibration.tau == pytest.approx(0.9)
    assert calibration.true_match_rate == pytest.approx(91 / 101)
    assert calibration.false_match_rate == 0.0


def test_tau_is_lowered_to_keep_false_matches_rare():
    negatives = np.linspace(0.5, 1.5, 20)
    calibration = calibrate_tau_from_distances(np.linspace(0.0, 1.0, 101), negatives)
    # 5 % of 20 negatives = 1 may match: tau stays below the second smallest.
    assert calibration.tau < negatives[1]
    assert calibration.tau == pytest.approx(negatives[1])
    assert calibration.false_match_rate == pytest.approx(1 / 20)


def test_calibrate_tau_from_graph_views(extractor):
    goal = _discs(extractor, [(1, 120, 100, 10), (2, 120, 125, 10)])
    shifts = np.linspace(0.0, 0.09, 10)  # near views: bbox_u of the liver shifted
    near = []
    for shift in shifts:
        attributes = goal.attributes.copy()
        attributes[LIVER, 1] += shift
        near.append(
            AnatomyGraph(goal.presence, attributes, goal.pair_features, goal.relations)
        )
    far = [AnatomyGraph.empty(), _discs(extractor, [(4, 150, 128, 20)])]
    calibration = calibrate_tau(
        [GraphBatch.from_graphs([goal])],
        [GraphBatch.from_graphs(near)],
        [GraphBatch.from_graphs(far)],
    )
    # Positive distances are shift / 16; their 90th percentile by linear
    # interpolation is 0.081 / 16.  Negatives are >= 2/7 away.
    assert calibration.tau == pytest.approx(0.081 / 16, rel=1e-5)
    assert calibration.false_match_rate == 0.0
    assert calibration.num_positives == 10 and calibration.num_negatives == 2


def test_calibration_needs_positives():
    with pytest.raises(ValueError, match="positive"):
        calibrate_tau_from_distances([], [1.0])
