"""GraphSchema sizes and layout derive from the node list."""

from __future__ import annotations

import pytest

from sono_drake.graph.schema import DEFAULT_SCHEMA, GraphSchema


def test_default_schema_sizes():
    schema = DEFAULT_SCHEMA
    assert schema.num_nodes == 7
    assert schema.num_pairs == 21
    # adjacent_to per pair (21) + left_of and superficial_to per ordered pair (42 each)
    assert schema.num_relations == 21 + 42 + 42
    assert schema.flat_size == 7 + 7 * 8 + 21 * 4 + 105


def test_pair_order_and_lookup():
    schema = DEFAULT_SCHEMA
    assert schema.pairs[:3] == ((0, 1), (0, 2), (0, 3))
    assert schema.pairs[6] == (1, 2)
    assert schema.pair_index("gallbladder", "liver") == 0
    assert schema.pair_index("spine", "stomach") == 20


def test_relation_layout_documented_in_schema():
    schema = DEFAULT_SCHEMA
    assert schema.triplets[0] == ("liver", "adjacent_to", "gallbladder")
    assert schema.triplets[21] == ("liver", "left_of", "gallbladder")
    assert schema.triplets[21 + 6] == ("gallbladder", "left_of", "liver")
    assert schema.triplets[63] == ("liver", "superficial_to", "gallbladder")
    # symmetric predicates accept either order
    assert schema.relation_index("gallbladder", "adjacent_to", "liver") == 0


def test_flat_layout_offsets_are_contiguous():
    schema = DEFAULT_SCHEMA
    assert schema.presence_slice == slice(0, 7)
    assert schema.attributes_slice == slice(7, 63)
    assert schema.pair_features_slice == slice(63, 147)
    assert schema.relations_slice == slice(147, 252)


def test_custom_schema_sizes_itself():
    schema = GraphSchema(node_names=("a", "b", "c"), predicates=("left_of",))
    assert (schema.num_pairs, schema.num_relations, schema.flat_size) == (3, 6, 45)
    pruned = GraphSchema(
        node_names=("a", "b", "c"), triplets=(("a", "adjacent_to", "c"),)
    )
    assert pruned.num_relations == 1


def test_round_trip_through_dict():
    schema = GraphSchema(node_names=("a", "b", "c"), predicates=("adjacent_to",))
    assert GraphSchema.from_dict(schema.to_dict()) == schema


@pytest.mark.parametrize(
    "kwargs",
    [
        {"node_names": ("a", "a")},
        {"predicates": ("inside_of",)},
        {"node_names": ("a", "b"), "triplets": (("b", "adjacent_to", "a"),)},
        {"node_names": ("a", "b"), "triplets": (("a", "left_of", "a"),)},
    ],
)
def test_bad_schema_raises(kwargs):
    with pytest.raises(ValueError):
        GraphSchema(**kwargs)
