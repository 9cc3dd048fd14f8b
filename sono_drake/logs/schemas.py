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

The anatomy-graph schema follows ``AnatomyGraph.to_json_dict`` and takes its node
attribute and pair feature names from ``sono_drake.graph.schema``, so it changes
with the graph layout instead of repeating it.
"""

from __future__ import annotations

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


def _nullable_number(description: str) -> dict:
    return {"type": ["number", "null"], "description": description}


def _vector3(description: str) -> dict:
    return {
        "type": "array",
        "items": {"type": "number"},
        "minItems": 3,
        "maxItems": 3,
        "description": description,
    }


def _object(title: str, description: str, properties: dict) -> dict:
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


PROBE_WRENCH_SCHEMA = _object(
    "sono_drake.ProbeWrench",
    "Contact wrench on the probe face and force tracking, expressed in P.",
    {
        "force_n": _vector3("force on the probe face, in P, N"),
        "torque_nm": _vector3("torque on the probe about P's origin, in P, N m"),
        "normal_force_n": _number(
            "pressing force along z_P, positive into the body, N"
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
        "patch_offset_mm": _nullable_number(
            "contact patch centroid's offset from the face centre in the face "
            "plane, mm (null without contact)"
        ),
    },
)

PLANNER_TIMING_SCHEMA = _object(
    "sono_drake.PlannerTiming",
    "One planner tick: when its inputs were read, when its plan takes effect, how "
    "long it computed and what it found.",
    {
        "tick": {"type": "integer", "description": "planner tick index, from 1"},
        "plan_time_s": _number("simulation time the planner's inputs were read, s"),
        "release_time_s": _number("simulation time the plan becomes active, s"),
        "compute_ms": _nullable_number(
            "wall-clock planning time, ms (null for a tick that did not plan)"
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
            "type": ["integer", "null"],
            "description": "tick whose plan the probe follows after this tick, the "
            "one /scene/plan shows (null: none, before the first release, after "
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
        "chosen_length_mm": _nullable_number(
            "translational length of the chosen branch, mm (null: none chosen)"
        ),
    },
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
        "d_goal": _nullable_number(
            "goal distance of the last observed graph (null: none observed yet)"
        ),
        "tau": _number("goal-match threshold on d_goal"),
        "target": {"type": "string", "description": "target organ (schema node)"},
    },
)

# The layout of AnatomyGraph.to_json_dict().
ANATOMY_GRAPH_SCHEMA = {
    "type": "object",
    "description": "an AnatomyGraph as AnatomyGraph.to_json_dict() writes it",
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
                    "items": {
                        "type": "array",
                        "items": {"type": "string"},
                        "minItems": 3,
                        "maxItems": 3,
                    },
                    "description": "relation slots [subject, predicate, object]",
                },
            },
            "required": ["node_names", "predicates", "triplets"],
        },
        "nodes": {
            "type": "object",
            "description": "per node name: presence and attributes; u, v are image "
            "coordinates in [0, 1] (u lateral, v depth)",
            "additionalProperties": {
                "type": "object",
                "properties": {
                    "present": {"type": "boolean"},
                    # component_count is a count in an extracted graph, a
                    # fraction in a predicted one: a number either way.
                    **{name: {"type": "number"} for name in ATTRIBUTE_NAMES},
                },
                "required": ["present", *ATTRIBUTE_NAMES],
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
            "description": "true relations as [subject, predicate, object]",
            "items": {
                "type": "array",
                "items": {"type": "string"},
                "minItems": 3,
                "maxItems": 3,
            },
        },
    },
    "required": ["schema", "nodes", "pairs", "relations"],
}

_GRAPH_COMMON = {
    "coupled": {
        "type": "boolean",
        "description": "acoustic contact when the graph was sensed (an uncoupled "
        "probe sees an empty graph)",
    },
    "graph": ANATOMY_GRAPH_SCHEMA,
    "d_goal": _nullable_number("goal distance of this graph (null: no goal set)"),
}

ANATOMY_GRAPH_OBSERVED_SCHEMA = _object(
    "sono_drake.AnatomyGraphObserved",
    "The anatomy graph extracted from the current sector image.",
    dict(_GRAPH_COMMON),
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
)

# topic -> JSON Schema of every JSON channel.
JSON_TOPICS: dict[str, dict] = {
    "/probe/wrench": PROBE_WRENCH_SCHEMA,
    "/planner/timing": PLANNER_TIMING_SCHEMA,
    "/planner/status": PLANNER_STATUS_SCHEMA,
    "/anatomy_graph/observed": ANATOMY_GRAPH_OBSERVED_SCHEMA,
    "/anatomy_graph/imagined": ANATOMY_GRAPH_IMAGINED_SCHEMA,
}
