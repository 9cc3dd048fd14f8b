"""Scene-graph prediction metrics (paper Table I), pure numpy.

Definitions (the paper names the metrics; the exact pooling is pinned here):

- node-visibility F1: micro F1 over all (sample, node) presence decisions;
- relation F1 strict: micro F1 over all (sample, relation slot) of the model's
  pruned slots; a slot is positive only where its relation holds;
- relation F1 co-visible: the same, restricted to slots whose two nodes are
  present in BOTH the predicted and the reference graph (the paper does not say
  which variant it reports);
- bbox mIoU: mean IoU over the (sample, node) pairs with the node present in the
  reference; the IoU is 0 where the prediction says the node is absent.

Each metric is a ratio of sums over samples, value = sum_i a_i / sum_i b_i (F1:
a_i = 2 TP_i, b_i = 2 TP_i + FP_i + FN_i; mIoU: a_i = summed IoU, b_i = reference
nodes).  Its standard error over samples is the ratio estimator's (delta method):
SE = sqrt(sum_i (a_i - value b_i)^2 / (n (n - 1))) / mean_i(b_i), with n the
samples that enter the metric (b_i > 0).  Degenerate cases: an F1 with nothing
positive in the prediction or the reference anywhere is 1 (perfect agreement on
empty graphs); an F1 with no entry that counts (the co-visible one when no slot
has both nodes present anywhere) and a mIoU with no reference node anywhere are
NaN with count 0 (undefined, not perfect).

Values are fractions in [0, 1]; reports multiply by 100.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Metric(NamedTuple):
    """A metric's value, its standard error over samples and the samples counted."""

    value: float
    standard_error: float
    count: int


def ratio_metric(numerators: np.ndarray, denominators: np.ndarray) -> Metric:
    """sum(a) / sum(b) with its delta-method standard error over samples (b > 0)."""
    a = np.asarray(numerators, dtype=np.float64).ravel()
    b = np.asarray(denominators, dtype=np.float64).ravel()
    used = b > 0
    a, b = a[used], b[used]
    n = int(used.sum())
    if n == 0:
        return Metric(float("nan"), float("nan"), 0)
    value = a.sum() / b.sum()
    if n == 1:
        return Metric(float(value), 0.0, 1)
    residual = a - value * b
    se = np.sqrt(np.sum(residual**2) / (n * (n - 1))) / b.mean()
    return Metric(float(value), float(se), n)


def micro_f1(
    predicted: np.ndarray, reference: np.ndarray, valid: np.ndarray | None = None
) -> Metric:
    """Micro F1 over all entries (sample axis first), entries where ``valid``.

    Args:
        predicted, reference: (n, ...) bool decisions.
        valid: (n, ...) bool, entries that count (default all).
    """
    return f1_from_terms(*f1_terms(predicted, reference, valid))


def f1_terms(
    predicted: np.ndarray, reference: np.ndarray, valid: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each sample's share of ``micro_f1``: (2 TP, 2 TP + FP + FN, entries counted),
    each (n,). Terms of several batches, concatenated, give the F1 of all of them
    (``f1_from_terms``), so an evaluation need not keep the graphs themselves."""
    predicted = np.asarray(predicted, dtype=bool)
    reference = np.asarray(reference, dtype=bool)
    if predicted.shape != reference.shape:
        raise ValueError(f"shapes differ: {predicted.shape} vs {reference.shape}")
    if valid is None:
        valid = np.ones(predicted.shape, dtype=bool)
    valid = np.broadcast_to(np.asarray(valid, dtype=bool), predicted.shape)
    shape = (predicted.shape[0], int(np.prod(predicted.shape[1:])))  # n may be 0
    p = (predicted & valid).reshape(shape)
    r = (reference & valid).reshape(shape)
    tp = (p & r).sum(1)
    fp = (p & ~r).sum(1)
    fn = (~p & r).sum(1)
    return 2 * tp, 2 * tp + fp + fn, valid.reshape(shape).sum(1)


def f1_from_terms(
    numerators: np.ndarray, denominators: np.ndarray, counted: np.ndarray
) -> Metric:
    """The micro F1 of per-sample terms (``f1_terms``), with its degenerate cases."""
    n = len(numerators)
    if n == 0 or not np.any(counted):
        # No entry counts (e.g. no pair co-visible anywhere): undefined.
        return Metric(float("nan"), float("nan"), 0)
    if np.sum(denominators) == 0:
        # Entries count, but nothing predicted and nothing present: agreement.
        return Metric(1.0, 0.0, n)
    return ratio_metric(numerators, denominators)


def node_visibility_f1(
    predicted_presence: np.ndarray, reference_presence: np.ndarray
) -> Metric:
    """Micro F1 over (sample, node); presences (n, N) bool."""
    return micro_f1(predicted_presence, reference_presence)


def relation_f1_strict(
    predicted_relations: np.ndarray, reference_relations: np.ndarray
) -> Metric:
    """Micro F1 over (sample, slot) of the model's slots; relations (n, R) bool."""
    return micro_f1(predicted_relations, reference_relations)


def relation_f1_covisible(
    predicted_relations: np.ndarray,
    reference_relations: np.ndarray,
    predicted_presence: np.ndarray,
    reference_presence: np.ndarray,
    slot_nodes: np.ndarray,
) -> Metric:
    """Micro F1 over (sample, slot) with both slot nodes present in both graphs.

    Args:
        predicted_relations, reference_relations: (n, R) bool.
        predicted_presence, reference_presence: (n, N) bool.
        slot_nodes: (R, 2) subject / object node of each slot
            (``relation_slot_nodes``).
    """
    return micro_f1(
        predicted_relations,
        reference_relations,
        covisible_slots(predicted_presence, reference_presence, slot_nodes),
    )


def covisible_slots(
    predicted_presence: np.ndarray, reference_presence: np.ndarray, slot_nodes
) -> np.ndarray:
    """(n, R) bool: the slots whose two nodes are present in both graphs."""
    slot_nodes = np.asarray(slot_nodes, dtype=np.int64).reshape(-1, 2)
    both = np.asarray(predicted_presence, bool) & np.asarray(reference_presence, bool)
    return both[:, slot_nodes[:, 0]] & both[:, slot_nodes[:, 1]]


def relation_slot_nodes(schema, slots) -> np.ndarray:
    """(R, 2) subject / object node index of each slot (indices into the schema)."""
    triplets = np.asarray(schema.triplet_indices, dtype=np.int64).reshape(-1, 3)
    return triplets[np.asarray(slots, dtype=np.int64)][:, [0, 2]]


def box_iou(predicted: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """IoU of boxes (..., 4) as (u, v, w, h) (top-left corner, size) -> (...)."""
    predicted = np.asarray(predicted, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    p_w, p_h = np.maximum(predicted[..., 2], 0), np.maximum(predicted[..., 3], 0)
    r_w, r_h = np.maximum(reference[..., 2], 0), np.maximum(reference[..., 3], 0)
    left = np.maximum(predicted[..., 0], reference[..., 0])
    right = np.minimum(predicted[..., 0] + p_w, reference[..., 0] + r_w)
    top = np.maximum(predicted[..., 1], reference[..., 1])
    bottom = np.minimum(predicted[..., 1] + p_h, reference[..., 1] + r_h)
    intersection = np.maximum(right - left, 0) * np.maximum(bottom - top, 0)
    union = p_w * p_h + r_w * r_h - intersection
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, intersection / np.where(union > 0, union, 1), 0.0)


def bbox_miou(
    predicted_boxes: np.ndarray,
    reference_boxes: np.ndarray,
    predicted_presence: np.ndarray,
    reference_presence: np.ndarray,
) -> Metric:
    """Mean IoU over (sample, node) present in the reference; 0 if predicted absent.

    Args:
        predicted_boxes, reference_boxes: (n, N, 4) (u, v, w, h) in image coords
            (the attributes bbox_u, bbox_v, bbox_w, bbox_h).
        predicted_presence, reference_presence: (n, N) bool.
    """
    return ratio_metric(
        *miou_terms(
            predicted_boxes, reference_boxes, predicted_presence, reference_presence
        )
    )


def miou_terms(
    predicted_boxes: np.ndarray,
    reference_boxes: np.ndarray,
    predicted_presence: np.ndarray,
    reference_presence: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Each sample's share of ``bbox_miou``: (summed IoU, reference nodes), each (n,);
    ``ratio_metric`` of the concatenated terms is the mIoU of all samples."""
    reference_presence = np.asarray(reference_presence, dtype=bool)
    iou = box_iou(predicted_boxes, reference_boxes)  # (n, N)
    iou = np.where(np.asarray(predicted_presence, dtype=bool), iou, 0.0)
    shape = (reference_presence.shape[0], int(np.prod(reference_presence.shape[1:])))
    numerators = np.where(reference_presence, iou, 0.0).reshape(shape).sum(1)
    return numerators, reference_presence.reshape(shape).sum(1)
