"""Graph distance d(S, G), goal distance d_goal(S) and the match threshold tau.

Distance between two graphs S and G of one schema (presence p in [0, 1]; a node is
"present" when p >= 0.5, so predicted probabilities work as well as 0 / 1):

    d(S, G) = w_presence   * mean_n |p_S(n) - p_G(n)|
            + w_attributes * mean over nodes present in both of
                             mean_k s_k |a_S(n, k) - a_G(n, k)|
            + w_pairs      * mean over pairs whose nodes are present in both of
                             mean_k t_k |f_S(q, k) - f_G(q, k)|
            + w_relations  * sum_r |r_S(r) - r_G(r)| / max(1, sum_r max(r_S, r_G))

Each term lies in [0, 1] for attributes / features in [0, 1] (component counts and
signed displacements can exceed that slightly); the relation term is the weighted
Jaccard (Ruzicka) distance of the relation sets, so a handful of relations is not
diluted by the ~100 slots that are off in both.  Empty averages are 0.  d is
symmetric, d(S, S) = 0, and it grows linearly with any one attribute's difference.
The attribute scales s_k default to 1 except component_count (0.25: one extra
component weighs like a quarter-image bbox shift).

d_goal(S) = min over the goal set of d(S, G_m); S matches when d_goal(S) <= tau.

Calibration rule for tau (``calibrate_tau``), on training cases only: for each case
(one patient x one target organ, with its goal set), *positives* are the views at
poses within a small neighbourhood of the case's target-view poses (the caller
defines it, e.g. <= 5 mm and <= 5 deg) and *negatives* the views at poses of the same
patient away from every target-view pose.  tau is the ``positive_percentile``
(default 90) of the positives' d_goal, lowered when necessary so that at most
``max_false_match_rate`` (default 5 %) of the negatives would match:

    tau = min(percentile(d_goal(positives), 90),
              largest t with mean(d_goal(negatives) <= t) <= 0.05).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from sono_drake.graph.anatomy_graph import DECODE_THRESHOLD, AnatomyGraph, GraphBatch

# Elements of the (n, m, ...) difference tensors per chunk (bounds temporary memory
# to ~64 MB of float32).
_CHUNK_ELEMENTS = 1 << 24


@dataclass(frozen=True)
class DistanceWeights:
    """Weights of the four terms of d(S, G) and per-entry scales (module docstring)."""

    presence: float = 1.0
    attributes: float = 1.0
    pair_features: float = 1.0
    relations: float = 1.0
    # Per-attribute scale s_k, in ATTRIBUTE_NAMES order.
    attribute_scales: tuple[float, ...] = (0.25, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    # Per-pair-feature scale t_k, in PAIR_FEATURE_NAMES order.
    pair_feature_scales: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("presence", "attributes", "pair_features", "relations"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"DistanceWeights.{name} must be >= 0, got {value}")
        for name in ("attribute_scales", "pair_feature_scales"):
            values = tuple(float(v) for v in getattr(self, name))
            if not all(np.isfinite(v) and v >= 0 for v in values):
                raise ValueError(f"DistanceWeights.{name} must be >= 0, got {values}")
            object.__setattr__(self, name, values)

    def to_dict(self) -> dict:
        return asdict(self)


DEFAULT_WEIGHTS = DistanceWeights()


def _as_batch(graphs) -> GraphBatch:
    if isinstance(graphs, GraphBatch):
        return graphs
    if isinstance(graphs, AnatomyGraph):
        return GraphBatch.from_graphs([graphs])
    if isinstance(graphs, Sequence):
        return GraphBatch.from_graphs(list(graphs))
    raise TypeError(f"expected AnatomyGraph, GraphBatch or a list, got {type(graphs)}")


def _check_scales(batch: GraphBatch, weights: DistanceWeights):
    schema = batch.schema
    if (
        len(weights.attribute_scales) != schema.num_attributes
        or len(weights.pair_feature_scales) != schema.num_pair_features
    ):
        raise ValueError("DistanceWeights scales do not match the schema's sizes")
    attribute_scales = np.asarray(weights.attribute_scales, np.float32)
    pair_scales = np.asarray(weights.pair_feature_scales, np.float32)
    return attribute_scales / schema.num_attributes, pair_scales / len(pair_scales)


def _distance_terms(a: GraphBatch, b: GraphBatch, weights: DistanceWeights):
    """Broadcast d over leading axes: a's arrays (..., N) etc. against b's."""
    attribute_scales, pair_scales = _check_scales(a, weights)
    schema = a.schema
    pa, pb = a.presence, b.presence
    presence_term = np.abs(pa - pb).mean(axis=-1)

    present_a = pa >= DECODE_THRESHOLD
    present_b = pb >= DECODE_THRESHOLD
    both = present_a & present_b  # (..., N)
    attribute_gap = np.abs(a.attributes - b.attributes) @ attribute_scales  # (..., N)
    n_both = both.sum(axis=-1)
    attribute_term = np.where(both, attribute_gap, 0.0).sum(axis=-1) / np.maximum(
        n_both, 1
    )

    pairs = np.asarray(schema.pairs, dtype=np.int64).reshape(-1, 2)
    pair_both = both[..., pairs[:, 0]] & both[..., pairs[:, 1]]  # (..., P)
    pair_gap = np.abs(a.pair_features - b.pair_features) @ pair_scales  # (..., P)
    pair_term = np.where(pair_both, pair_gap, 0.0).sum(axis=-1) / np.maximum(
        pair_both.sum(axis=-1), 1
    )

    ra, rb = a.relations, b.relations
    relation_term = np.abs(ra - rb).sum(axis=-1) / np.maximum(
        np.maximum(ra, rb).sum(axis=-1), 1.0
    )
    return (
        weights.presence * presence_term
        + weights.attributes * attribute_term
        + weights.pair_features * pair_term
        + weights.relations * relation_term
    )


class _Broadcast:
    """GraphBatch-like view with arbitrary leading axes (for broadcasting)."""

    def __init__(self, batch: GraphBatch, index) -> None:
        self.schema = batch.schema
        self.presence = batch.presence[index]
        self.attributes = batch.attributes[index]
        self.pair_features = batch.pair_features[index]
        self.relations = batch.relations[index]


def pairwise_graph_distance(
    a: GraphBatch | AnatomyGraph | Sequence[AnatomyGraph],
    b: GraphBatch | AnatomyGraph | Sequence[AnatomyGraph],
    weights: DistanceWeights | None = None,
) -> np.ndarray:
    """(n, m) float64 matrix d(a[i], b[j]), vectorised (chunked over a)."""
    weights = DEFAULT_WEIGHTS if weights is None else weights
    a, b = _as_batch(a), _as_batch(b)
    if a.schema != b.schema:
        raise ValueError("graphs of different schemas cannot be compared")
    n, m = len(a), len(b)
    out = np.empty((n, m), dtype=np.float64)
    if n == 0 or m == 0:
        return out
    per_row = m * a.schema.flat_size
    chunk = max(1, _CHUNK_ELEMENTS // per_row)
    right = _Broadcast(b, (None, slice(None)))
    for start in range(0, n, chunk):
        left = _Broadcast(a, (slice(start, start + chunk), None))
        out[start : start + chunk] = _distance_terms(left, right, weights)
    return out


def graph_distance(
    a: GraphBatch | AnatomyGraph,
    b: GraphBatch | AnatomyGraph,
    weights: DistanceWeights | None = None,
) -> float | np.ndarray:
    """d(a, b) (module docstring).

    Two AnatomyGraphs -> float.  Batches (or a graph and a batch) -> (n,) distances
    of corresponding graphs, a batch of one broadcasting against the other.
    """
    weights = DEFAULT_WEIGHTS if weights is None else weights
    scalar = isinstance(a, AnatomyGraph) and isinstance(b, AnatomyGraph)
    a, b = _as_batch(a), _as_batch(b)
    if a.schema != b.schema:
        raise ValueError("graphs of different schemas cannot be compared")
    if len(a) != len(b) and 1 not in (len(a), len(b)):
        raise ValueError(f"cannot pair {len(a)} graphs with {len(b)}")
    d = np.asarray(_distance_terms(a, b, weights), dtype=np.float64)
    return float(d[0]) if scalar else d


def batch_goal_distance(
    states: GraphBatch,
    goals: GraphBatch,
    weights: DistanceWeights | None = None,
    return_index: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """d_goal for many states: (n,) min over the m goals of d(state, goal).

    With ``return_index`` also the (n,) index of the nearest goal.
    """
    goals = _as_batch(goals)
    if len(goals) == 0:
        raise ValueError("the goal set is empty")
    d = pairwise_graph_distance(states, goals, weights)
    if return_index:
        return d.min(axis=1), d.argmin(axis=1)
    return d.min(axis=1)


def goal_distance(
    state: AnatomyGraph | GraphBatch,
    goal_set: GraphBatch | Sequence[AnatomyGraph],
    weights: DistanceWeights | None = None,
) -> float | np.ndarray:
    """d_goal(S) = min over goal_set of d(S, G): a float for one graph, (n,) for a
    batch."""
    d = batch_goal_distance(_as_batch(state), _as_batch(goal_set), weights)
    return float(d[0]) if isinstance(state, AnatomyGraph) else d


def is_goal_match(
    state: AnatomyGraph | GraphBatch,
    goal_set: GraphBatch | Sequence[AnatomyGraph],
    tau: float,
    weights: DistanceWeights | None = None,
) -> bool | np.ndarray:
    """d_goal(S) <= tau."""
    d = goal_distance(state, goal_set, weights)
    return bool(d <= tau) if np.ndim(d) == 0 else d <= tau


@dataclass(frozen=True)
class TauCalibration:
    """Result of :func:`calibrate_tau` (all distances are d_goal values)."""

    tau: float
    # The positive percentile and the negative bound before taking their minimum.
    positive_percentile_value: float
    negative_bound: float
    # Fractions of positives / negatives with d_goal <= tau.
    true_match_rate: float
    false_match_rate: float
    num_positives: int
    num_negatives: int
    rule: str
    positive_distances: np.ndarray = field(repr=False)
    negative_distances: np.ndarray = field(repr=False)

    def to_dict(self) -> dict:
        data = asdict(self)
        data.pop("positive_distances")
        data.pop("negative_distances")
        return data


def calibrate_tau_from_distances(
    positive_distances: np.ndarray,
    negative_distances: np.ndarray,
    positive_percentile: float = 90.0,
    max_false_match_rate: float = 0.05,
) -> TauCalibration:
    """tau from d_goal of positives and negatives by the module docstring's rule.

    The negative bound is the largest t with mean(negatives <= t) <= the allowed
    rate: the float just below the (floor(rate * n) + 1)-th smallest negative
    distance (+inf with no negatives).
    """
    positives = np.sort(np.asarray(positive_distances, dtype=np.float64).ravel())
    negatives = np.sort(np.asarray(negative_distances, dtype=np.float64).ravel())
    if len(positives) == 0:
        raise ValueError("calibrate_tau needs at least one positive (near-target) view")
    if not (0.0 < positive_percentile <= 100.0):
        raise ValueError(
            f"positive_percentile must lie in (0, 100], got {positive_percentile}"
        )
    if not (0.0 <= max_false_match_rate < 1.0):
        raise ValueError(
            f"max_false_match_rate must lie in [0, 1), got {max_false_match_rate}"
        )
    if not (np.all(np.isfinite(positives)) and np.all(np.isfinite(negatives))):
        raise ValueError("distances must be finite")
    positive_value = float(np.percentile(positives, positive_percentile))
    # At most `allowed` negatives may match, so tau must stay below the
    # (allowed + 1)-th smallest negative distance.
    allowed = int(np.floor(max_false_match_rate * len(negatives)))
    if allowed >= len(negatives):
        negative_bound = np.inf
    else:
        negative_bound = float(np.nextafter(negatives[allowed], -np.inf))
    tau = float(min(positive_value, negative_bound))
    rule = (
        f"min(P{positive_percentile:g} of positive d_goal, bound keeping <= "
        f"{100 * max_false_match_rate:g}% of negatives matched)"
    )
    return TauCalibration(
        tau=tau,
        positive_percentile_value=positive_value,
        negative_bound=float(negative_bound),
        true_match_rate=float(np.mean(positives <= tau)),
        false_match_rate=float(np.mean(negatives <= tau)) if len(negatives) else 0.0,
        num_positives=len(positives),
        num_negatives=len(negatives),
        rule=rule,
        positive_distances=positives,
        negative_distances=negatives,
    )


def calibrate_tau(
    goal_sets: Sequence[GraphBatch],
    near_views: Sequence[GraphBatch],
    far_views: Sequence[GraphBatch],
    weights: DistanceWeights | None = None,
    positive_percentile: float = 90.0,
    max_false_match_rate: float = 0.05,
) -> TauCalibration:
    """Pick the goal-match threshold tau from training cases (module docstring).

    Args:
        goal_sets: per case (patient x target organ) its goal set (M graphs).
        near_views: per case the graphs at poses within a small neighbourhood of
            the case's target-view poses (positives).
        far_views: per case graphs at poses of the same patient away from every
            target-view pose (negatives; may be empty batches).
        weights: distance weights (the planner must use the same).
    """
    if not (len(goal_sets) == len(near_views) == len(far_views)):
        raise ValueError("goal_sets, near_views and far_views need one entry per case")
    positives, negatives = [], []
    for goals, near, far in zip(goal_sets, near_views, far_views, strict=True):
        if len(near):
            positives.append(batch_goal_distance(near, goals, weights))
        if len(far):
            negatives.append(batch_goal_distance(far, goals, weights))
    return calibrate_tau_from_distances(
        np.concatenate(positives) if positives else np.zeros(0),
        np.concatenate(negatives) if negatives else np.zeros(0),
        positive_percentile,
        max_false_match_rate,
    )
