"""AnatomyGraph / GraphBatch serialisation: JSON and tensor round trips are exact."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sono_drake.graph.anatomy_graph import AnatomyGraph, GraphBatch
from sono_drake.graph.extract import GraphExtractor
from sono_drake.graph.schema import DEFAULT_SCHEMA, GraphSchema


def _example_graph() -> AnatomyGraph:
    image = np.zeros((256, 256), np.uint8)
    r, c = np.ogrid[:256, :256]
    image[(r - 120) ** 2 + (c - 100) ** 2 <= 100] = 1  # liver
    image[(r - 121) ** 2 + (c - 123) ** 2 <= 81] = 2  # gallbladder
    image[150:170, 60:90] = 4  # kidney
    image[150:170, 95:99] = 4  # kidney, second component
    return GraphExtractor().extract(image)


def test_json_lists_nodes_by_name_and_relations_as_triplets():
    graph = _example_graph()
    data = json.loads(graph.to_json())
    assert data["nodes"]["kidney"]["present"] is True
    assert data["nodes"]["kidney"]["component_count"] == 2
    assert data["nodes"]["spine"]["present"] is False
    assert ["liver", "adjacent_to", "gallbladder"] in data["relations"]
    assert data["pairs"][0]["nodes"] == ["liver", "gallbladder"]


def test_json_round_trip_is_exact():
    graph = _example_graph()
    back = AnatomyGraph.from_json(graph.to_json())
    assert back == graph
    assert back.attributes.dtype == np.float32
    np.testing.assert_array_equal(
        back.attributes.view(np.int32), graph.attributes.view(np.int32)
    )


def test_tensor_round_trip_is_exact():
    graph = _example_graph()
    tensors = graph.to_tensors()
    assert tensors["presence"].shape == (7,) and tensors["relations"].shape == (105,)
    assert {t.dtype for t in tensors.values()} == {np.dtype(np.float32)}
    assert AnatomyGraph.from_tensors(tensors) == graph
    assert AnatomyGraph.from_vector(graph.to_vector()) == graph


def test_flat_vector_follows_the_documented_layout():
    graph = _example_graph()
    vector = graph.to_vector()
    assert vector.shape == (252,)
    schema = DEFAULT_SCHEMA
    np.testing.assert_array_equal(vector[0:7], graph.presence)
    kidney_count = vector[schema.attributes_slice][3 * 8]  # node 3, attribute 0
    assert kidney_count == 2.0
    rel = vector[schema.relations_slice]
    assert rel[0] == 1.0  # liver adjacent_to gallbladder is slot 0


def test_batch_round_trips_and_indexing():
    graph = _example_graph()
    empty = AnatomyGraph.empty()
    batch = GraphBatch.from_graphs([graph, empty, graph])
    assert len(batch) == 3
    assert batch.graph(0) == graph and batch.graph(1) == empty
    assert GraphBatch.from_flat(batch.to_flat()).graph(2) == graph
    assert len(batch[1:]) == 2 and batch[1].graph(0) == empty
    assert len(GraphBatch.concatenate([batch, batch[:1]])) == 4


def test_custom_schema_round_trip():
    schema = GraphSchema(node_names=("a", "b", "c"), predicates=("left_of",))
    graph = AnatomyGraph(
        presence=[1, 0, 1],
        attributes=np.arange(24, dtype=np.float32).reshape(3, 8) / 7,
        pair_features=np.zeros((3, 4)),
        relations=[0, 1, 0, 0, 0, 0],
        schema=schema,
    )
    assert graph.relation_triplets() == [["a", "left_of", "c"]]
    assert AnatomyGraph.from_json(graph.to_json()) == graph


def test_wrong_shapes_raise():
    with pytest.raises(ValueError, match="presence"):
        AnatomyGraph(
            presence=np.zeros(6),
            attributes=np.zeros((7, 8)),
            pair_features=np.zeros((21, 4)),
            relations=np.zeros(105),
        )
    with pytest.raises(ValueError, match="relations"):
        GraphBatch(
            np.zeros((2, 7)),
            np.zeros((2, 7, 8)),
            np.zeros((2, 21, 4)),
            np.zeros((2, 5)),
        )


def test_unknown_names_in_json_raise():
    data = json.loads(_example_graph().to_json())
    data["relations"].append(["liver", "inside_of", "kidney"])
    with pytest.raises(ValueError, match="inside_of"):
        AnatomyGraph.from_json(data)
