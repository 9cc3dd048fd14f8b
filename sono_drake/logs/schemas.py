"""The topics of a sono_drake MCAP log and the schema of each.

Two kinds of channel:

- well-known Foxglove schemas, protobuf-encoded (``PROTOBUF_TOPICS``): Foxglove
  and Rerun both draw these without configuration (Rerun converts only the
  protobuf encoding of them);
- sono_drake's own data, JSON-encoded, each with a JSON Schema (draft 2020-12)
  published in the file under schema encoding "jsonschema" (``JSON_TOPICS``).

Units: SI unless a field's name carries a unit suffix (``_mm``, ``_ms``, ``_n``,
``_nm``, ``_s``); every time is simulation time in seconds.  Frames: "world" (the
Drake world W), "B" (the phantom / body), "P" (the probe) and "image" (the sector
image); docs/logs.md defines them.

Every JSON schema stays within what Foxglove's JSON Schema reader turns into
fields (``foxglove_schema_errors`` checks it, and the tests run it on every topic):
each object lists its ``properties``; a field has ONE type (boolean, string,
number, integer, object or array); an array's items are of one of those types but
never arrays themselves.  A schema outside that subset makes Foxglove drop the
whole topic.  So a value that can be missing (a tick that did not plan has no
compute time) is an OPTIONAL field, left out of the message, not a null; a graph's
nodes are a list of objects with their ``name``, and a relation is an object
``{subject, predicate, object}``.

The anatomy graph of a message is ``graph_message(graph)`` (the layout of
``AnatomyGraph.to_json_dict`` with those two changes; ``graph_from_message``
inverts it exactly).  Its schema takes the node attribute and pair feature names
from ``sono_drake.graph.schema``, so it changes with the graph layout instead of
repeating it.
"""

from __future__ import annotations

from sono_drake.graph.anatomy_graph import AnatomyGraph
from sono_drake.graph.schema import (
    ATTRIBUTE_NAMES,
    KNOWN_PREDICATES,
    PAIR_FEATURE_NAMES,
)

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

# Modes of the navigation loop, in the order of a normal run (the y axis of the mode
# plot).  safety_stop can follow any of the others.
PLANNER_MODES: tuple[str, ...] = (
    "approaching",
    "planning",
    "executing",
    "goal_reached",
    "no_goal",
    "safety_stop",
)

# /planner/timing status: the planner's PlanStatus values, FAILED for a tick whose
# planning raised, NONE for a tick that did not plan.
PLAN_STATUSES: tuple[str, ...] = ("GOAL_REACHED", "NO_GOAL_REACHED", "FAILED", "NONE")

# Log levels of /log, in foxglove.Log's order (its UNKNOWN = 0 is never written).
LOG_LEVELS: tuple[str, ...] = ("debug", "info", "warning", "error", "fatal")

# (topic, Foxglove schema name) of every protobuf channel.
PROTOBUF_TOPICS: tuple[tuple[str, str], ...] = (
    ("/tf", "foxglove.FrameTransforms"),
    ("/probe/pose", "foxglove.PoseInFrame"),
    ("/probe/pose_desired", "foxglove.PoseInFrame"),
    ("/arm/joint_states", "foxglove.JointStates"),
    ("/us/sector", "foxglove.RawImage"),
    ("/scene/phantom", "foxglove.SceneUpdate"),
    ("/scene/plan", "foxglove.SceneUpdate"),
    ("/log", "foxglove.Log"),
)


def _number(description: str) -> dict:
    return {"type": "number", "description": description}


def _vector3(description: str) -> dict:
    return {
        "type": "array",
        "items": {"type": "number"},
        "minItems": 3,
        "maxItems": 3,
        "description": description,
    }


def _object(
    title: str, description: str, properties: dict, optional: tuple[str, ...] = ()
) -> dict:
    """A topic's schema: every property required but the ``optional`` ones."""
    unknown = set(optional) - set(properties)
    if unknown:
        raise ValueError(f"{title}: optional fields {sorted(unknown)} are not fields")
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": [name for name in properties if name not in optional],
    }


def _triplet(description: str) -> dict:
    return {
        "type": "object",
        "description": description,
        "properties": {
            "subject": {"type": "string"},
            "predicate": {"type": "string", "enum": list(KNOWN_PREDICATES)},
            "object": {"type": "string"},
        },
        "required": ["subject", "predicate", "object"],
    }


PROBE_WRENCH_SCHEMA = _object(
    "sono_drake.ProbeWrench",
    "Contact wrench on the probe (face and handle) and force tracking, in P.",
    {
        "force_n": _vector3(
            "true force on the probe (face and handle; the ideal wrench, not the "
            "F/T sensor's reading), in P, N"
        ),
        "torque_nm": _vector3("torque on the probe about P's origin, in P, N m"),
        "normal_force_n": _number(
            "true pressing force along z_P, positive into the body, N"
        ),
        "normal_force_sensed_n": _number(
            "the pressing force the controller's F/T sensor reported at its last "
            "update (noise, bias and low-pass of force_torque_sensor), N"
        ),
        "force_desired_n": _number("desired pressing force along z_P, N"),
        "force_band_n": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 2,
            "maxItems": 2,
            "description": "[low, high] of the accepted pressing force, N",
        },
        "tracking_error_mm": _number(
            "tangential distance between the desired and the measured probe origin, mm"
        ),
        "coupled": {
            "type": "boolean",
            "description": "acoustic contact: the face is coupled to the skin",
        },
        "handle_contact": {
            "type": "boolean",
            "description": "the probe's handle touches the phantom (its force is "
            "in force_n)",
        },
        "handle_force_n": _vector3(
            "the handle's share of force_n (the face's is the rest), in P, N"
        ),
        "handle_normal_force_n": _number("the handle's share of normal_force_n, N"),
        "patch_offset_mm": _number(
            "contact patch centroid's offset from the face centre in the face "
            "plane, mm (absent without contact)"
        ),
    },
    optional=("patch_offset_mm",),
)

PLANNER_TIMING_SCHEMA = _object(
    "sono_drake.PlannerTiming",
    "One planner tick: when its inputs were read, when its plan takes effect, how "
    "long it computed and what it found.",
    {
        "tick": {"type": "integer", "description": "planner tick index, from 1"},
        "plan_time_s": _number("simulation time the planner's inputs were read, s"),
        "release_time_s": _number("simulation time the plan becomes active, s"),
        "compute_ms": _number(
            "wall-clock planning time, ms (absent for a tick that did not plan)"
        ),
        "status": {
            "type": "string",
            "enum": list(PLAN_STATUSES),
            "description": "planning outcome",
        },
        "kept_followed_plan": {
            "type": "boolean",
            "description": "the plan released this tick was set aside for the goal "
            "plan being followed (plan persistence)",
        },
        "followed_plan_tick": {
            "type": "integer",
            "description": "tick whose plan the probe follows after this tick, the "
            "one /scene/plan shows (absent: none, before the first release, after "
            "a local move or once the trial has ended)",
        },
        "local_move": {
            "type": "boolean",
            "description": "this tick's move was the local search's (polling the "
            "neighbours of the best view near an observed near-match)",
        },
        "branches": {"type": "integer", "description": "imagined branches"},
        "branch_ends": {
            "type": "array",
            "items": {"type": "string"},
            "description": "how each branch ended: goal, limit, or the check its "
            "next imagined state failed (non_finite, skin_band, window, tilt, "
            "volume, empty; skin: an unnamed skin check)",
        },
        "reaching": {
            "type": "integer",
            "description": "branches that reached a predicted goal match",
        },
        "chosen_length_mm": _number(
            "translational length of the chosen branch, mm (absent: none chosen)"
        ),
    },
    optional=("compute_ms", "followed_plan_tick", "chosen_length_mm"),
)

PLANNER_STATUS_SCHEMA = _object(
    "sono_drake.PlannerStatus",
    "The navigation loop's mode and progress.",
    {
        "mode": {
            "type": "string",
            "enum": list(PLANNER_MODES),
            "description": "navigation mode",
        },
        "actions": {"type": "integer", "description": "actions executed so far"},
        "d_goal": _number(
            "goal distance of the last observed graph (absent: none observed yet)"
        ),
        "tau": _number("goal-match threshold on d_goal"),
        "target": {"type": "string", "description": "target organ (schema node)"},
    },
    optional=("d_goal",),
)

# The layout of graph_message(graph).
ANATOMY_GRAPH_SCHEMA = {
    "type": "object",
    "description": "an AnatomyGraph as graph_message() writes it",
    "properties": {
        "schema": {
            "type": "object",
            "description": "the graph's GraphSchema",
            "properties": {
                "node_names": {"type": "array", "items": {"type": "string"}},
                "predicates": {
                    "type": "array",
                    "items": {"type": "string", "enum": list(KNOWN_PREDICATES)},
                },
                "triplets": {
                    "type": "array",
                    "items": _triplet("a relation slot"),
                    "description": "the relation slots",
                },
            },
            "required": ["node_names", "predicates", "triplets"],
        },
        "nodes": {
            "type": "array",
            "description": "every node of the schema, in its order: name, presence "
            "and attributes; u, v are image coordinates in [0, 1] (u lateral, v "
            "depth)",
            "items": {
                "type": "object",
                "properties": {
                    "name": {"type": "string"},
                    "present": {"type": "boolean"},
                    # component_count is a count in an extracted graph, a
                    # fraction in a predicted one: a number either way.
                    **{name: {"type": "number"} for name in ATTRIBUTE_NAMES},
                },
                "required": ["name", "present", *ATTRIBUTE_NAMES],
            },
        },
        "pairs": {
            "type": "array",
            "description": "per unordered node pair: its names and features",
            "items": {
                "type": "object",
                "properties": {
                    "nodes": {
                        "type": "array",
                        "items": {"type": "string"},
                        "minItems": 2,
                        "maxItems": 2,
                    },
                    **{name: {"type": "number"} for name in PAIR_FEATURE_NAMES},
                },
                "required": ["nodes", *PAIR_FEATURE_NAMES],
            },
        },
        "relations": {
            "type": "array",
            "description": "the true relations",
            "items": _triplet("a true relation"),
        },
    },
    "required": ["schema", "nodes", "pairs", "relations"],
}


def _triplet_object(triplet) -> dict:
    subject, predicate, obj = triplet
    return {"subject": subject, "predicate": predicate, "object": obj}


def _triplet_list(entry: dict) -> list[str]:
    return [entry["subject"], entry["predicate"], entry["object"]]


def graph_message(graph: AnatomyGraph) -> dict:
    """The ``graph`` field of an /anatomy_graph message: ``graph.to_json_dict()``
    with the nodes as a list of objects carrying their ``name`` and every triplet
    as ``{subject, predicate, object}`` (module docstring: why)."""
    data = graph.to_json_dict()
    schema = data["schema"]
    return {
        "schema": {
            "node_names": schema["node_names"],
            "predicates": schema["predicates"],
            "triplets": [_triplet_object(t) for t in schema["triplets"]],
        },
        "nodes": [{"name": name, **entry} for name, entry in data["nodes"].items()],
        "pairs": data["pairs"],
        "relations": [_triplet_object(t) for t in data["relations"]],
    }


def graph_from_message(data: dict) -> AnatomyGraph:
    """The AnatomyGraph of an /anatomy_graph message's ``graph`` field (the exact
    inverse of ``graph_message``).  Raises ValueError on another layout."""
    try:
        schema = data["schema"]
        as_json = {
            "schema": {
                "node_names": schema["node_names"],
                "predicates": schema["predicates"],
                "triplets": [_triplet_list(t) for t in schema["triplets"]],
            },
            "nodes": {
                entry["name"]: {k: v for k, v in entry.items() if k != "name"}
                for entry in data["nodes"]
            },
            "pairs": data["pairs"],
            "relations": [_triplet_list(t) for t in data["relations"]],
        }
    except (KeyError, TypeError) as error:
        raise ValueError(f"not an anatomy-graph message: {error!r}") from None
    return AnatomyGraph.from_json(as_json)


_GRAPH_COMMON = {
    "coupled": {
        "type": "boolean",
        "description": "acoustic contact when the graph was sensed (an uncoupled "
        "probe sees an empty graph)",
    },
    "graph": ANATOMY_GRAPH_SCHEMA,
    "d_goal": _number(
        "goal distance of this graph (absent: no goal set, or no acoustic contact)"
    ),
}

ANATOMY_GRAPH_OBSERVED_SCHEMA = _object(
    "sono_drake.AnatomyGraphObserved",
    "The anatomy graph extracted from the current sector image.",
    dict(_GRAPH_COMMON),
    optional=("d_goal",),
)

ANATOMY_GRAPH_IMAGINED_SCHEMA = _object(
    "sono_drake.AnatomyGraphImagined",
    "One graph the planner imagined: step `step` of branch `branch` of a plan.",
    {
        **_GRAPH_COMMON,
        "branch": {"type": "integer", "description": "branch index within the plan"},
        "step": {
            "type": "integer",
            "description": "predicted step of the graph, from 1 (0: a plan that "
            "holds the probe)",
        },
    },
    optional=("d_goal",),
)

# topic -> JSON Schema of every JSON channel.
JSON_TOPICS: dict[str, dict] = {
    "/probe/wrench": PROBE_WRENCH_SCHEMA,
    "/planner/timing": PLANNER_TIMING_SCHEMA,
    "/planner/status": PLANNER_STATUS_SCHEMA,
    "/anatomy_graph/observed": ANATOMY_GRAPH_OBSERVED_SCHEMA,
    "/anatomy_graph/imagined": ANATOMY_GRAPH_IMAGINED_SCHEMA,
}


_FOXGLOVE_SCALARS = ("boolean", "string", "number", "integer")


def foxglove_schema_errors(schema: dict, where: str = "") -> list[str]:
    """Where a JSON schema leaves the subset Foxglove's JSON Schema reader turns
    into message fields (module docstring); [] when it stays within it.

    The rules, as that reader applies them: the schema is an object with
    ``properties``; each property is a number enumeration (``oneOf`` of numeric
    ``const`` values), or has a single ``type``: a scalar (a string's
    ``contentEncoding`` may only be base64), an object (the same rules, nested)
    or an array whose ``items`` are a scalar (no ``contentEncoding``) or an
    object.  Anything else (a list of types, "null", arrays of arrays, an object
    with only ``additionalProperties``) is an error there, and the topic is not
    shown.
    """
    name = where or "<root>"
    if schema.get("type") != "object":
        return [f"{name}: type {schema.get('type')!r}, not 'object'"]
    properties = schema.get("properties")
    if not isinstance(properties, dict):
        return [f"{name}: an object without 'properties'"]
    errors = []
    for field, sub in properties.items():
        path = f"{where}.{field}" if where else field
        if "oneOf" in sub:
            options = sub["oneOf"]
            if not all(isinstance(o.get("const"), int | float) for o in options):
                errors.append(f"{path}: oneOf whose options are not numeric consts")
            continue
        kind = sub.get("type")
        if kind in _FOXGLOVE_SCALARS:
            if sub.get("contentEncoding") not in (None, "base64"):
                errors.append(f"{path}: contentEncoding {sub['contentEncoding']!r}")
        elif kind == "object":
            errors += foxglove_schema_errors(sub, path)
        elif kind == "array":
            items = sub.get("items") or {}
            item_kind = items.get("type")
            if item_kind == "object":
                errors += foxglove_schema_errors(items, f"{path}[]")
            elif item_kind not in _FOXGLOVE_SCALARS:
                errors.append(f"{path}: array items of type {item_kind!r}")
            elif "contentEncoding" in items:
                errors.append(f"{path}: array items with a contentEncoding")
        else:
            errors.append(f"{path}: type {kind!r}")
    return errors
