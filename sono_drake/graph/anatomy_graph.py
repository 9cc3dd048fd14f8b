"""AnatomyGraph (one anatomical scene graph) and GraphBatch (many, as arrays).

An AnatomyGraph is the world model's state and the planner's goal language: node
presence, 8 attributes per node, 4 features per node pair and binary relation
triplets, laid out by a GraphSchema (see ``schema.py`` for the meaning of every
entry and the flat tensor layout).

Two serialisations, both exact (float32 values survive bit for bit):
- JSON (``to_json`` / ``from_json``), human-readable: nodes by name with their
  attributes, pairs by node names, relations as [subject, predicate, object] lists.
- Tensors (``to_tensors`` / ``from_tensors``): fixed-size float32 numpy arrays
  presence [N], attributes [N, 8], pair_features [P, 4], relations [R] (or the flat
  vector, ``to_vector``).  numpy, not torch: torch lives under learning/ and turns
  these into tensors with ``torch.from_numpy`` (zero copy).

GraphBatch holds n graphs as float32 arrays presence [n, N], attributes [n, N, 8],
pair_features [n, P, 4], relations [n, R]; the extractor writes it, the dataset
stores it, ``graph.distance`` compares batches without Python loops.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sono_drake.graph.schema import DEFAULT_SCHEMA, GraphSchema

# Presence / relation values at or above this decode as True (exact for 0 / 1; a
# model's probabilities decode by majority).
DECODE_THRESHOLD = 0.5

TENSOR_KEYS: tuple[str, ...] = ("presence", "attributes", "pair_features", "relations")


def _shapes(schema: GraphSchema) -> dict[str, tuple[int, ...]]:
    return {
        "presence": (schema.num_nodes,),
        "attributes": (schema.num_nodes, schema.num_attributes),
        "pair_features": (schema.num_pairs, schema.num_pair_features),
        "relations": (schema.num_relations,),
    }


def _as_float32(value, shape: tuple[int, ...], name: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float32)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} holds NaN or inf")
    return array


@dataclass(frozen=True, eq=False)
class AnatomyGraph:
    """One anatomical scene graph under a schema (arrays are float32 / bool)."""

    # (N,) bool: node visible in the image.
    presence: np.ndarray
    # (N, 8) float32: ATTRIBUTE_NAMES per node (zero for absent nodes).
    attributes: np.ndarray
    # (P, 4) float32: PAIR_FEATURE_NAMES per unordered pair (zero unless both present).
    pair_features: np.ndarray
    # (R,) bool: one slot per schema triplet.
    relations: np.ndarray
    schema: GraphSchema = DEFAULT_SCHEMA

    def __post_init__(self) -> None:
        shapes = _shapes(self.schema)
        presence = np.asarray(self.presence)
        relations = np.asarray(self.relations)
        if presence.shape != shapes["presence"]:
            raise ValueError(
                f"presence must have shape {shapes['presence']}, got {presence.shape}"
            )
        if relations.shape != shapes["relations"]:
            raise ValueError(
                f"relations must have shape {shapes['relations']}, "
                f"got {relations.shape}"
            )
        object.__setattr__(self, "presence", presence >= DECODE_THRESHOLD)
        object.__setattr__(self, "relations", relations >= DECODE_THRESHOLD)
        for name in ("attributes", "pair_features"):
            object.__setattr__(
                self, name, _as_float32(getattr(self, name), shapes[name], name)
            )

    # ---- construction -----------------------------------------------------------
    @classmethod
    def empty(cls, schema: GraphSchema = DEFAULT_SCHEMA) -> AnatomyGraph:
        """The graph of an image that shows no node."""
        shapes = _shapes(schema)
        return cls(
            presence=np.zeros(shapes["presence"], bool),
            attributes=np.zeros(shapes["attributes"], np.float32),
            pair_features=np.zeros(shapes["pair_features"], np.float32),
            relations=np.zeros(shapes["relations"], bool),
            schema=schema,
        )

    # ---- queries ------------------------------------------------------------------
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, AnatomyGraph):
            return NotImplemented
        return self.schema == other.schema and all(
            np.array_equal(getattr(self, k), getattr(other, k)) for k in TENSOR_KEYS
        )

    def present_nodes(self) -> list[str]:
        return [
            n for n, p in zip(self.schema.node_names, self.presence, strict=True) if p
        ]

    def is_present(self, name: str) -> bool:
        return bool(self.presence[self.schema.node_index(name)])

    def node_attributes(self, name: str) -> dict[str, float]:
        """Attributes of one node by name (component_count as a float)."""
        values = self.attributes[self.schema.node_index(name)]
        return {
            k: float(v)
            for k, v in zip(self.schema.attribute_names, values, strict=True)
        }

    def pair(self, a: str, b: str) -> dict[str, float]:
        """Pair features of {a, b}, measured from the earlier node in schema order."""
        values = self.pair_features[self.schema.pair_index(a, b)]
        return {
            k: float(v)
            for k, v in zip(self.schema.pair_feature_names, values, strict=True)
        }

    def has_relation(self, subject: str, predicate: str, obj: str) -> bool:
        return bool(self.relations[self.schema.relation_index(subject, predicate, obj)])

    def relation_triplets(self) -> list[list[str]]:
        """True relations as [subject, predicate, object], in schema order."""
        return [
            list(t)
            for t, on in zip(self.schema.triplets, self.relations, strict=True)
            if on
        ]

    # ---- JSON ---------------------------------------------------------------------
    def to_json_dict(self) -> dict:
        """Human-readable dict: nodes by name, pairs by names, relation triplets."""
        schema = self.schema
        nodes = {}
        for n, name in enumerate(schema.node_names):
            entry: dict = {"present": bool(self.presence[n])}
            for k, attribute in enumerate(schema.attribute_names):
                value = float(self.attributes[n, k])
                if attribute == "component_count" and value == int(value):
                    entry[attribute] = int(value)
                else:
                    entry[attribute] = value
            nodes[name] = entry
        pairs = []
        for p, (i, j) in enumerate(schema.pairs):
            entry = {"nodes": [schema.node_names[i], schema.node_names[j]]}
            for k, feature in enumerate(schema.pair_feature_names):
                entry[feature] = float(self.pair_features[p, k])
            pairs.append(entry)
        return {
            "schema": schema.to_dict(),
            "nodes": nodes,
            "pairs": pairs,
            "relations": self.relation_triplets(),
        }

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_json_dict(), indent=indent)

    @classmethod
    def from_json(
        cls, data: str | dict, schema: GraphSchema | None = None
    ) -> AnatomyGraph:
        """Inverse of ``to_json`` / ``to_json_dict`` (exact).

        The schema comes from ``schema`` or else the JSON's own ``schema`` entry.
        Unknown node / relation names raise ValueError.
        """
        if isinstance(data, str):
            data = json.loads(data)
        if schema is None:
            schema = GraphSchema.from_dict(data["schema"]) if "schema" in data else None
            schema = schema or DEFAULT_SCHEMA
        shapes = _shapes(schema)
        presence = np.zeros(shapes["presence"], bool)
        attributes = np.zeros(shapes["attributes"], np.float32)
        pair_features = np.zeros(shapes["pair_features"], np.float32)
        relations = np.zeros(shapes["relations"], bool)
        try:
            for name, entry in data["nodes"].items():
                n = schema.node_index(name)
                presence[n] = bool(entry["present"])
                for k, attribute in enumerate(schema.attribute_names):
                    attributes[n, k] = entry.get(attribute, 0.0)
            for entry in data.get("pairs", []):
                p = schema.pair_index(*entry["nodes"])
                for k, feature in enumerate(schema.pair_feature_names):
                    pair_features[p, k] = entry.get(feature, 0.0)
            for triplet in data.get("relations", []):
                relations[schema.relation_index(*triplet)] = True
        except (KeyError, TypeError) as error:
            raise ValueError(f"not an AnatomyGraph JSON: {error}") from None
        return cls(presence, attributes, pair_features, relations, schema)

    # ---- tensors ------------------------------------------------------------------
    def to_tensors(self) -> dict[str, np.ndarray]:
        """float32 arrays presence [N], attributes [N, 8], pair_features [P, 4],
        relations [R] (layout: schema.py)."""
        return {
            "presence": self.presence.astype(np.float32),
            "attributes": self.attributes.copy(),
            "pair_features": self.pair_features.copy(),
            "relations": self.relations.astype(np.float32),
        }

    @classmethod
    def from_tensors(
        cls, tensors: dict[str, np.ndarray], schema: GraphSchema = DEFAULT_SCHEMA
    ) -> AnatomyGraph:
        """Inverse of ``to_tensors``; presence / relations decode at >= 0.5."""
        return cls(
            presence=np.asarray(tensors["presence"]),
            attributes=np.asarray(tensors["attributes"]),
            pair_features=np.asarray(tensors["pair_features"]),
            relations=np.asarray(tensors["relations"]),
            schema=schema,
        )

    def to_vector(self) -> np.ndarray:
        """The flat float32 vector (schema.flat_size) of schema.py's layout."""
        return GraphBatch.from_graphs([self]).to_flat()[0]

    @classmethod
    def from_vector(cls, vector: np.ndarray, schema: GraphSchema = DEFAULT_SCHEMA):
        return GraphBatch.from_flat(np.asarray(vector)[None], schema).graph(0)


@dataclass(frozen=True, eq=False)
class GraphBatch:
    """n graphs as float32 arrays (see module docstring); ``len`` and ``graph(i)``."""

    # (n, N) 0 / 1 (or probabilities for predictions)
    presence: np.ndarray
    # (n, N, 8)
    attributes: np.ndarray
    # (n, P, 4)
    pair_features: np.ndarray
    # (n, R) 0 / 1 (or probabilities)
    relations: np.ndarray
    schema: GraphSchema = DEFAULT_SCHEMA

    def __post_init__(self) -> None:
        shapes = _shapes(self.schema)
        n = None
        for key in TENSOR_KEYS:
            array = np.asarray(getattr(self, key), dtype=np.float32)
            if array.ndim != len(shapes[key]) + 1 or array.shape[1:] != shapes[key]:
                raise ValueError(
                    f"GraphBatch.{key} must have shape (n, "
                    f"{', '.join(map(str, shapes[key]))}), got {array.shape}"
                )
            if n is None:
                n = array.shape[0]
            elif array.shape[0] != n:
                raise ValueError("GraphBatch arrays disagree on the number of graphs")
            object.__setattr__(self, key, array)

    def __len__(self) -> int:
        return int(self.presence.shape[0])

    def __getitem__(self, index) -> GraphBatch:
        """A sub-batch (slice, index array or boolean mask; an int keeps 1 graph)."""
        if isinstance(index, (int, np.integer)):
            index = slice(int(index), int(index) + 1 if index != -1 else None)
        return GraphBatch(
            *(getattr(self, key)[index] for key in TENSOR_KEYS), schema=self.schema
        )

    def graph(self, i: int) -> AnatomyGraph:
        return AnatomyGraph(
            presence=self.presence[i],
            attributes=self.attributes[i],
            pair_features=self.pair_features[i],
            relations=self.relations[i],
            schema=self.schema,
        )

    def graphs(self) -> list[AnatomyGraph]:
        return [self.graph(i) for i in range(len(self))]

    # ---- construction -----------------------------------------------------------
    @classmethod
    def empty(cls, n: int, schema: GraphSchema = DEFAULT_SCHEMA) -> GraphBatch:
        shapes = _shapes(schema)
        return cls(
            *(np.zeros((n,) + shapes[key], np.float32) for key in TENSOR_KEYS),
            schema=schema,
        )

    @classmethod
    def from_graphs(
        cls, graphs: Sequence[AnatomyGraph], schema: GraphSchema | None = None
    ) -> GraphBatch:
        graphs = list(graphs)
        if schema is None:
            schema = graphs[0].schema if graphs else DEFAULT_SCHEMA
        if any(g.schema != schema for g in graphs):
            raise ValueError("graphs of different schemas cannot share a batch")
        if not graphs:
            return cls.empty(0, schema)
        return cls(
            *(
                np.stack([getattr(g, key) for g in graphs]).astype(np.float32)
                for key in TENSOR_KEYS
            ),
            schema=schema,
        )

    @classmethod
    def concatenate(cls, batches: Sequence[GraphBatch]) -> GraphBatch:
        batches = list(batches)
        if not batches:
            raise ValueError("nothing to concatenate")
        schema = batches[0].schema
        if any(b.schema != schema for b in batches):
            raise ValueError("batches of different schemas cannot be concatenated")
        return cls(
            *(
                np.concatenate([getattr(b, key) for b in batches])
                for key in TENSOR_KEYS
            ),
            schema=schema,
        )

    # ---- tensors ------------------------------------------------------------------
    def to_tensors(self) -> dict[str, np.ndarray]:
        """The four float32 arrays by name (no copy)."""
        return {key: getattr(self, key) for key in TENSOR_KEYS}

    @classmethod
    def from_tensors(
        cls, tensors: dict[str, np.ndarray], schema: GraphSchema = DEFAULT_SCHEMA
    ) -> GraphBatch:
        return cls(*(np.asarray(tensors[key]) for key in TENSOR_KEYS), schema=schema)

    def to_flat(self) -> np.ndarray:
        """(n, schema.flat_size) float32, layout of schema.py."""
        n = len(self)
        return np.concatenate(
            [getattr(self, key).reshape(n, -1) for key in TENSOR_KEYS], axis=1
        )

    @classmethod
    def from_flat(cls, flat: np.ndarray, schema: GraphSchema = DEFAULT_SCHEMA):
        flat = np.asarray(flat, dtype=np.float32)
        if flat.ndim != 2 or flat.shape[1] != schema.flat_size:
            raise ValueError(
                f"flat graphs must have shape (n, {schema.flat_size}), got {flat.shape}"
            )
        n = len(flat)
        shapes = _shapes(schema)
        return cls(
            presence=flat[:, schema.presence_slice].reshape((n,) + shapes["presence"]),
            attributes=flat[:, schema.attributes_slice].reshape(
                (n,) + shapes["attributes"]
            ),
            pair_features=flat[:, schema.pair_features_slice].reshape(
                (n,) + shapes["pair_features"]
            ),
            relations=flat[:, schema.relations_slice].reshape(
                (n,) + shapes["relations"]
            ),
            schema=schema,
        )
