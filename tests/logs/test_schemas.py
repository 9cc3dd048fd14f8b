"""The JSON schemas accept the payloads the project produces (an AnatomyGraph's
message layout included), stay within what Foxglove's JSON Schema reader accepts,
and the Foxglove layout names only logged topics and fields."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sono_drake.graph.anatomy_graph import AnatomyGraph
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.logs.schemas import (
    JSON_TOPICS,
    PLANNER_MODES,
    PROTOBUF_TOPICS,
    foxglove_schema_errors,
    graph_from_message,
    graph_message,
)

from .conftest import WRENCH

LAYOUT = Path(__file__).resolve().parents[2] / "diagrams" / "foxglove_layout.json"

_TYPES = {
    "object": dict,
    "array": list,
    "string": str,
    "boolean": bool,
    "integer": int,
    "number": (int, float),
    "null": type(None),
}


def _errors(value, schema: dict, where: str = "$") -> list[str]:
    """Violations of the JSON Schema keywords the log schemas use."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        ok = any(
            isinstance(value, _TYPES[name])
            and not (name in ("integer", "number") and isinstance(value, bool))
            for name in types
        )
        if not ok:
            return [f"{where}: {value!r} is not {types}"]
    errors = []
    if "enum" in schema and value not in schema["enum"]:
        errors.append(f"{where}: {value!r} not in {schema['enum']}")
    if isinstance(value, dict):
        for key in schema.get("required", []):
            if key not in value:
                errors.append(f"{where}: missing {key}")
        properties = schema.get("properties", {})
        for key, item in value.items():
            sub = properties.get(key, schema.get("additionalProperties"))
            if isinstance(sub, dict):
                errors += _errors(item, sub, f"{where}.{key}")
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0):
            errors.append(f"{where}: fewer than {schema['minItems']} items")
        if len(value) > schema.get("maxItems", len(value)):
            errors.append(f"{where}: more than {schema['maxItems']} items")
        if "items" in schema:
            for k, item in enumerate(value):
                errors += _errors(item, schema["items"], f"{where}[{k}]")
    return errors


def _graph() -> AnatomyGraph:
    """A graph with two present nodes, their pair features and one relation."""
    schema = DEFAULT_SCHEMA
    n, p, r = schema.num_nodes, schema.num_pairs, schema.num_relations
    presence = np.zeros(n, bool)
    presence[[0, 1]] = True
    attributes = np.zeros((n, len(schema.attribute_names)), np.float32)
    attributes[0] = [1, 0.1, 0.2, 0.3, 0.4, 0.25, 0.4, 0.05]
    attributes[1] = [2, 0.5, 0.5, 0.1, 0.1, 0.55, 0.55, 0.01]
    pair_features = np.zeros((p, len(schema.pair_feature_names)), np.float32)
    pair_features[schema.pair_index("liver", "gallbladder")] = [0.3, 0.15, 0.2, 1.0]
    relations = np.zeros(r, bool)
    relations[schema.relation_index("liver", "adjacent_to", "gallbladder")] = True
    return AnatomyGraph(presence, attributes, pair_features, relations, schema)


def test_every_json_schema_is_a_titled_object():
    for topic, schema in JSON_TOPICS.items():
        assert schema["type"] == "object", topic
        assert schema["title"].startswith("sono_drake."), topic
        assert set(schema["required"]) <= set(schema["properties"]), topic


def test_every_json_schema_is_one_foxglove_can_read():
    for topic, schema in JSON_TOPICS.items():
        assert foxglove_schema_errors(schema) == [], topic


@pytest.mark.parametrize(
    "field, error",
    [
        ({"type": ["number", "null"]}, "x: type ['number', 'null']"),
        ({"type": "null"}, "x: type 'null'"),
        (
            {"type": "array", "items": {"type": "array", "items": {"type": "string"}}},
            "x: array items of type 'array'",
        ),
        (
            {"type": "object", "additionalProperties": {"type": "number"}},
            "x: an object without 'properties'",
        ),
        (
            {"type": "array", "items": {"type": "object", "properties": {"y": {}}}},
            "x[].y: type None",
        ),
        ({"oneOf": [{"const": "a"}]}, "x: oneOf whose options are not numeric"),
        ({"type": "string", "contentEncoding": "gzip"}, "x: contentEncoding 'gzip'"),
    ],
)
def test_the_foxglove_check_refuses_what_foxglove_refuses(field, error):
    schema = {"type": "object", "properties": {"ok": {"type": "number"}, "x": field}}
    (found,) = foxglove_schema_errors(schema)
    assert found.startswith(error)
    fine = {"oneOf": [{"const": 0, "title": "A"}, {"const": 1, "title": "B"}]}
    assert foxglove_schema_errors({"type": "object", "properties": {"x": fine}}) == []


def test_graph_message_round_trips_exactly():
    graph = _graph()
    message = json.loads(json.dumps(graph_message(graph)))  # what a reader gets
    assert graph_from_message(message) == graph
    assert [n["name"] for n in message["nodes"]] == list(DEFAULT_SCHEMA.node_names)
    assert message["relations"] == [
        {"subject": "liver", "predicate": "adjacent_to", "object": "gallbladder"}
    ]
    with pytest.raises(ValueError, match="not an anatomy-graph message"):
        graph_from_message(graph.to_json_dict())  # the file layout is not it


def test_json_and_protobuf_topics_are_disjoint():
    assert not set(JSON_TOPICS) & set(dict(PROTOBUF_TOPICS))


def test_wrench_payload_matches_its_schema():
    assert _errors(WRENCH, JSON_TOPICS["/probe/wrench"]) == []
    bad = dict(WRENCH, force_band_n=[1.0])
    assert _errors(bad, JSON_TOPICS["/probe/wrench"]) != []


@pytest.mark.parametrize(
    "topic, extra",
    [
        ("/anatomy_graph/observed", {}),
        ("/anatomy_graph/imagined", {"branch": 2, "step": 1}),
    ],
)
def test_anatomy_graph_payloads_match_their_schema(topic, extra):
    payload = {
        "coupled": True,
        "graph": graph_message(_graph()),
        "d_goal": 0.3,
        **extra,
    }
    payload = json.loads(json.dumps(payload))  # what a reader gets back
    assert _errors(payload, JSON_TOPICS[topic]) == []
    del payload["d_goal"]  # optional: no goal set, or no contact
    assert _errors(payload, JSON_TOPICS[topic]) == []
    payload["graph"]["nodes"][0].pop("bbox_u")
    assert any("bbox_u" in error for error in _errors(payload, JSON_TOPICS[topic]))
    payload["graph"]["relations"] = [["liver", "adjacent_to", "gallbladder"]]
    assert any(
        "relations[0]" in error for error in _errors(payload, JSON_TOPICS[topic])
    )


def test_planner_status_modes_are_the_documented_ones():
    assert JSON_TOPICS["/planner/status"]["properties"]["mode"]["enum"] == list(
        PLANNER_MODES
    )
    payload = {"mode": "no_goal", "actions": 3, "tau": 0.1, "target": "liver"}
    assert _errors(payload, JSON_TOPICS["/planner/status"]) == []
    assert _errors(dict(payload, d_goal=None), JSON_TOPICS["/planner/status"]) != []


def _panel_ids(tree) -> list[str]:
    if isinstance(tree, str):
        return [tree]
    return _panel_ids(tree["first"]) + _panel_ids(tree["second"])


def test_the_foxglove_layout_panels_are_all_configured():
    layout = json.loads(LAYOUT.read_text())
    assert set(_panel_ids(layout["layout"])) == set(layout["configById"])
    kinds = {panel_id.split("!")[0] for panel_id in layout["configById"]}
    assert {"3D", "Image", "Plot", "StateTransitions", "RawMessages", "RosOut"} <= kinds


def test_the_foxglove_layout_names_logged_topics_and_fields():
    config = json.loads(LAYOUT.read_text())["configById"]
    logged = set(JSON_TOPICS) | set(dict(PROTOBUF_TOPICS))
    three_d = config["3D!scene"]
    assert three_d["followTf"] == "world"
    assert {"/tf", "/scene/phantom", "/scene/plan"} <= set(three_d["topics"])
    assert set(three_d["topics"]) <= logged
    assert config["Image!sector"]["imageMode"]["imageTopic"] == "/us/sector"
    assert config["RosOut!log"]["topicToRender"] == "/log"
    assert config["RawMessages!status"]["topicPath"] == "/planner/status"
    paths = [
        entry["value"]
        for key in ("Plot!force", "StateTransitions!mode")
        for entry in config[key]["paths"]
    ]
    assert paths == [
        "/probe/wrench.normal_force_n",
        "/probe/wrench.normal_force_sensed_n",
        "/probe/wrench.force_desired_n",
        "/probe/wrench.handle_normal_force_n",
        "/planner/status.mode",
        "/probe/wrench.coupled",
        "/probe/wrench.handle_contact",
    ]
    for path in paths:
        topic, field = path.split(".")
        assert field in JSON_TOPICS[topic]["properties"]
