"""GraphSchema: the fixed layout of an anatomical scene graph (AnatomyGraph).

The schema is data: node names, relation predicates and the relation triplets.
Every array of a graph sizes itself from it (N nodes, P = N (N - 1) / 2 pairs,
R triplets); nothing downstream hard-codes 7 / 21 / 105.

Per node (N): presence and ``ATTRIBUTE_NAMES`` (8):
  0 component_count      connected components (8-connectivity) of the node's pixels
  1 bbox_u, 2 bbox_v     top-left corner of the pixel bbox, image coords in [0, 1]
  3 bbox_w, 4 bbox_h     bbox width / height, image coords (pixel edges included)
  5 centroid_u,          mean pixel centre, image coords
  6 centroid_v
  7 visible_area_ratio   node pixels / sector pixels
  (u lateral, 0 at the image's -x_P edge; v depth, 0 at the face; see imaging.probe)

Per unordered pair (i < j, ``pairs`` order (0,1), (0,2), ..., (N-2,N-1)), the
``PAIR_FEATURE_NAMES`` (4), all zero unless both nodes are present:
  0 horizontal_displacement  centroid_u[j] - centroid_u[i]
  1 relative_depth           centroid_v[j] - centroid_v[i]
  2 normalized_distance      centroid distance in mm / sector bbox diagonal in mm
  3 adjacency_score          clip(1 - boundary distance / adjacency range, 0, 1)

Relations: binary, one slot per triplet (subject, predicate, object).  Default
triplets, in this order:
  adjacent_to     (symmetric)  one per pair i < j               -> P   slots
  left_of         (directed)   every ordered pair i != j        -> N(N-1) slots
  superficial_to  (directed)   every ordered pair i != j        -> N(N-1) slots
With 7 nodes: 21 + 42 + 42 = 105 slots (the paper reports 51 triplets after
pruning; a pruned schema simply lists fewer ``triplets``).  Within a predicate,
directed triplets run subject-major: (0,1), (0,2), ..., (0,N-1), (1,0), (1,2), ...

Flat tensor layout (``flat_size`` = N + 8 N + 4 P + R; 252 by default), float32:
  [ presence (N) | attributes (N x 8, node-major) | pair features (P x 4,
    pair-major) | relations (R) ]
``presence_slice`` etc. give the offsets.  Presence and relations hold 0 / 1 (model
outputs may be probabilities).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from sono_drake.anatomy.label_maps import DEFAULT_NODE_NAMES

ATTRIBUTE_NAMES: tuple[str, ...] = (
    "component_count",
    "bbox_u",
    "bbox_v",
    "bbox_w",
    "bbox_h",
    "centroid_u",
    "centroid_v",
    "visible_area_ratio",
)
PAIR_FEATURE_NAMES: tuple[str, ...] = (
    "horizontal_displacement",
    "relative_depth",
    "normalized_distance",
    "adjacency_score",
)
# Predicates the extractor knows how to compute, and which of them are symmetric.
KNOWN_PREDICATES: tuple[str, ...] = ("adjacent_to", "left_of", "superficial_to")
SYMMETRIC_PREDICATES: frozenset[str] = frozenset({"adjacent_to"})


def _default_triplets(
    node_names: tuple[str, ...], predicates: tuple[str, ...]
) -> tuple[tuple[str, str, str], ...]:
    n = len(node_names)
    triplets = []
    for predicate in predicates:
        for i in range(n):
            for j in range(n):
                if i == j or (predicate in SYMMETRIC_PREDICATES and j < i):
                    continue
                triplets.append((node_names[i], predicate, node_names[j]))
    return tuple(triplets)


@dataclass(frozen=True)
class GraphSchema:
    """Node identities, relation predicates and triplets of an AnatomyGraph."""

    # Node names in label order (label n + 1 of a LabelVolume = node n).
    node_names: tuple[str, ...] = DEFAULT_NODE_NAMES
    # Relation predicates (a subset of KNOWN_PREDICATES).
    predicates: tuple[str, ...] = KNOWN_PREDICATES
    # Relation triplets (subject, predicate, object) by name; None = all of them
    # (see module docstring).  Symmetric predicates list subject before object in
    # node order.
    triplets: tuple[tuple[str, str, str], ...] | None = None

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.node_names)
        if len(names) < 1 or len(set(names)) != len(names):
            raise ValueError(f"GraphSchema.node_names must be unique, got {names}")
        if len(names) > 255:
            raise ValueError("GraphSchema supports at most 255 nodes (uint8 labels)")
        predicates = tuple(str(p) for p in self.predicates)
        unknown = [p for p in predicates if p not in KNOWN_PREDICATES]
        if unknown or len(set(predicates)) != len(predicates):
            raise ValueError(
                f"GraphSchema.predicates must be distinct names from "
                f"{KNOWN_PREDICATES}, got {predicates}"
            )
        if self.triplets is None:
            triplets = _default_triplets(names, predicates)
        else:
            triplets = tuple(tuple(str(x) for x in t) for t in self.triplets)
        index = {name: n for n, name in enumerate(names)}
        for triplet in triplets:
            if len(triplet) != 3:
                raise ValueError(f"relation triplet {triplet} is not (s, p, o)")
            subject, predicate, obj = triplet
            if subject not in index or obj not in index or predicate not in predicates:
                raise ValueError(f"relation triplet {triplet} uses unknown names")
            if subject == obj:
                raise ValueError(f"relation triplet {triplet} relates a node to itself")
            if predicate in SYMMETRIC_PREDICATES and index[subject] > index[obj]:
                raise ValueError(
                    f"symmetric triplet {triplet}: list the subject first in node order"
                )
        if len(set(triplets)) != len(triplets):
            raise ValueError("GraphSchema.triplets holds duplicates")
        object.__setattr__(self, "node_names", names)
        object.__setattr__(self, "predicates", predicates)
        object.__setattr__(self, "triplets", triplets)

    # ---- sizes ----------------------------------------------------------------
    @property
    def num_nodes(self) -> int:
        return len(self.node_names)

    @property
    def num_attributes(self) -> int:
        return len(ATTRIBUTE_NAMES)

    @property
    def num_pairs(self) -> int:
        return self.num_nodes * (self.num_nodes - 1) // 2

    @property
    def num_pair_features(self) -> int:
        return len(PAIR_FEATURE_NAMES)

    @property
    def num_relations(self) -> int:
        return len(self.triplets)

    @property
    def attribute_names(self) -> tuple[str, ...]:
        return ATTRIBUTE_NAMES

    @property
    def pair_feature_names(self) -> tuple[str, ...]:
        return PAIR_FEATURE_NAMES

    # ---- indices ----------------------------------------------------------------
    def node_index(self, name: str) -> int:
        try:
            return self.node_names.index(name)
        except ValueError:
            raise KeyError(
                f"unknown node {name!r}; nodes are {', '.join(self.node_names)}"
            ) from None

    @cached_property
    def pairs(self) -> tuple[tuple[int, int], ...]:
        """Unordered node pairs (i, j), i < j, in pair-feature order."""
        n = self.num_nodes
        return tuple((i, j) for i in range(n) for j in range(i + 1, n))

    @cached_property
    def _pair_lookup(self) -> dict[tuple[int, int], int]:
        return {pair: k for k, pair in enumerate(self.pairs)}

    def pair_index(self, a: str | int, b: str | int) -> int:
        """Index of the unordered pair {a, b} (names or node indices)."""
        i = self.node_index(a) if isinstance(a, str) else int(a)
        j = self.node_index(b) if isinstance(b, str) else int(b)
        if i == j:
            raise ValueError("a pair needs two different nodes")
        return self._pair_lookup[(min(i, j), max(i, j))]

    @cached_property
    def triplet_indices(self) -> tuple[tuple[int, int, int], ...]:
        """Triplets as (subject node, predicate index in KNOWN_PREDICATES, object)."""
        return tuple(
            (
                self.node_index(s),
                KNOWN_PREDICATES.index(p),
                self.node_index(o),
            )
            for s, p, o in self.triplets
        )

    @cached_property
    def _relation_lookup(self) -> dict[tuple[str, str, str], int]:
        return {triplet: k for k, triplet in enumerate(self.triplets)}

    def relation_index(self, subject: str, predicate: str, obj: str) -> int:
        """Slot of a triplet; symmetric predicates accept either order."""
        key = (subject, predicate, obj)
        if predicate in SYMMETRIC_PREDICATES and key not in self._relation_lookup:
            key = (obj, predicate, subject)
        try:
            return self._relation_lookup[key]
        except KeyError:
            raise KeyError(f"relation {list(key)} is not in the schema") from None

    # ---- flat layout ----------------------------------------------------------
    @property
    def presence_slice(self) -> slice:
        return slice(0, self.num_nodes)

    @property
    def attributes_slice(self) -> slice:
        start = self.num_nodes
        return slice(start, start + self.num_nodes * self.num_attributes)

    @property
    def pair_features_slice(self) -> slice:
        start = self.attributes_slice.stop
        return slice(start, start + self.num_pairs * self.num_pair_features)

    @property
    def relations_slice(self) -> slice:
        start = self.pair_features_slice.stop
        return slice(start, start + self.num_relations)

    @property
    def flat_size(self) -> int:
        return self.relations_slice.stop

    # ---- serialisation ----------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "node_names": list(self.node_names),
            "predicates": list(self.predicates),
            "triplets": [list(t) for t in self.triplets],
        }

    @classmethod
    def from_dict(cls, data: dict) -> GraphSchema:
        return cls(
            node_names=tuple(data["node_names"]),
            predicates=tuple(data.get("predicates", KNOWN_PREDICATES)),
            triplets=(
                tuple(tuple(t) for t in data["triplets"])
                if "triplets" in data
                else None
            ),
        )


DEFAULT_SCHEMA = GraphSchema()
