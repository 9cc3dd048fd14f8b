"""A perception-noise model for OBSERVED scene graphs (robustness beyond the paper).

``corrupt(graphs, P, rng)`` stands in for an imperfect SG estimator.  Per graph,
with one noise level P in [0, 1]:

1. Missed detections: each present node is dropped with probability P (presence,
   attributes, the pair features of its pairs and every relation it takes part in
   become 0).
2. Localisation error: the bbox (u, v, w, h) and centroid (u, v) of every remaining
   present node get independent Gaussian jitter with sd ``0.2 P`` (image-normalised
   units: P = 0.1 moves a box by about 2 % of the image), clipped to [0, 1].  Pair
   features are left as extracted (they summarise the masks, not the boxes).
3. Relation errors: each relation slot whose two nodes are both (still) present is
   flipped with probability ``P / 4`` (on -> off or off -> on); slots involving an
   absent node stay off, as the extractor guarantees.

P = 0 returns the graphs unchanged.  The environment applies it to every observed
graph, so the planner's history and the success check both see noisy graphs.
"""

from __future__ import annotations

import numpy as np

from sono_drake.graph.anatomy_graph import GraphBatch

# Attributes that get localisation jitter.
JITTERED = ("bbox_u", "bbox_v", "bbox_w", "bbox_h", "centroid_u", "centroid_v")
# Jitter sd and relation-flip probability per unit of P.
JITTER_PER_P = 0.2
FLIP_PER_P = 0.25


def corrupt(graphs: GraphBatch, P: float, rng: np.random.Generator) -> GraphBatch:
    """Noisy copies of ``graphs`` (module docstring)."""
    if not 0.0 <= P <= 1.0:
        raise ValueError(f"observation noise P must lie in [0, 1], got {P}")
    if P == 0.0:
        return graphs
    schema = graphs.schema
    presence = graphs.presence.copy() >= 0.5  # (n, N)
    attributes = graphs.attributes.copy()
    pair_features = graphs.pair_features.copy()
    relations = graphs.relations.copy() >= 0.5  # (n, R)

    dropped = presence & (rng.random(presence.shape) < P)
    presence &= ~dropped
    attributes[~presence] = 0.0

    columns = [schema.attribute_names.index(name) for name in JITTERED]
    jitter = rng.normal(0.0, JITTER_PER_P * P, presence.shape + (len(columns),))
    moved = np.clip(attributes[..., columns] + jitter, 0.0, 1.0)
    attributes[..., columns] = np.where(presence[..., None], moved, 0.0)

    pairs = np.asarray(schema.pairs, dtype=np.int64).reshape(-1, 2)
    both_pairs = presence[:, pairs[:, 0]] & presence[:, pairs[:, 1]]
    pair_features[~both_pairs] = 0.0

    triplets = np.asarray(schema.triplet_indices, dtype=np.int64).reshape(-1, 3)
    both = presence[:, triplets[:, 0]] & presence[:, triplets[:, 2]]  # (n, R)
    flips = both & (rng.random(relations.shape) < FLIP_PER_P * P)
    relations = (relations ^ flips) & both
    return GraphBatch(
        presence.astype(np.float32),
        attributes,
        pair_features,
        relations.astype(np.float32),
        schema=schema,
    )


def observation_model(P: float):
    """The environment's ``observe`` callable for noise level P (None for P = 0)."""
    if P == 0.0:
        return None

    def observe(graphs: GraphBatch, rng: np.random.Generator) -> GraphBatch:
        return corrupt(graphs, P, rng)

    return observe
