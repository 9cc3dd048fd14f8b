"""Prediction metrics on hand-made predictions with hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sono_drake.evaluation.metrics import (
    bbox_miou,
    box_iou,
    covisible_slots,
    f1_from_terms,
    f1_terms,
    micro_f1,
    miou_terms,
    node_visibility_f1,
    ratio_metric,
    relation_f1_covisible,
    relation_f1_strict,
    relation_slot_nodes,
)
from sono_drake.graph.schema import DEFAULT_SCHEMA


def test_node_f1_counts_every_sample_node_decision():
    predicted = np.array([[1, 0, 1], [0, 1, 0]], bool)
    reference = np.array([[1, 1, 0], [0, 1, 0]], bool)
    # TP = 2, FP = 1, FN = 1 -> F1 = 4 / 6.
    metric = node_visibility_f1(predicted, reference)
    assert metric.value == pytest.approx(4 / 6)
    assert metric.count == 2


def test_f1_of_empty_graphs_everywhere_is_perfect():
    empty = np.zeros((3, 7), bool)
    metric = node_visibility_f1(empty, empty)
    assert (metric.value, metric.standard_error, metric.count) == (1.0, 0.0, 3)


def test_all_absent_prediction_scores_zero_f1():
    reference = np.zeros((2, 7), bool)
    reference[:, 1] = True
    metric = node_visibility_f1(np.zeros((2, 7), bool), reference)
    assert metric.value == 0.0


def test_samples_without_positives_do_not_dilute_micro_f1():
    predicted = np.array([[1, 0], [0, 0]], bool)
    reference = np.array([[1, 0], [0, 0]], bool)
    metric = node_visibility_f1(predicted, reference)
    assert metric.value == 1.0 and metric.count == 1


def test_relation_f1_strict_counts_every_slot():
    predicted = np.array([[1, 1, 0, 0]], bool)
    reference = np.array([[1, 0, 1, 0]], bool)
    assert relation_f1_strict(predicted, reference).value == pytest.approx(0.5)


def test_relation_f1_covisible_keeps_slots_with_both_nodes_in_both_graphs():
    # Three nodes; slots (0,1), (0,2), (1,2).
    slot_nodes = np.array([[0, 1], [0, 2], [1, 2]])
    predicted_presence = np.array([[1, 1, 1]], bool)
    reference_presence = np.array([[1, 1, 0]], bool)  # node 2 absent in the reference
    predicted = np.array([[1, 1, 1]], bool)
    reference = np.array([[1, 0, 0]], bool)
    # Only slot (0,1) is co-visible: TP = 1 -> F1 = 1.
    metric = relation_f1_covisible(
        predicted, reference, predicted_presence, reference_presence, slot_nodes
    )
    assert metric.value == 1.0
    # Strict counts the two extra predicted slots as false positives: 2 / 4.
    assert relation_f1_strict(predicted, reference).value == pytest.approx(0.5)


def test_relation_f1_covisible_with_no_covisible_slot_is_undefined():
    """No slot counts: NaN with count 0, as a mIoU without reference nodes.  It
    was 1.0, so that a model predicting no node present scored 100 %."""
    slot_nodes = np.array([[0, 1]])
    metric = relation_f1_covisible(
        np.array([[1], [0]], bool),
        np.array([[1], [1]], bool),
        np.array([[1, 0], [0, 0]], bool),  # nothing predicted in the second
        np.array([[1, 1], [1, 1]], bool),
        slot_nodes,
    )
    assert np.isnan(metric.value) and metric.count == 0
    # One co-visible slot, with no relation either way: agreement.
    metric = relation_f1_covisible(
        np.array([[0]], bool),
        np.array([[0]], bool),
        np.array([[1, 1]], bool),
        np.array([[1, 1]], bool),
        slot_nodes,
    )
    assert metric.value == 1.0 and metric.count == 1


def test_relation_slot_nodes_follow_the_schema():
    slots = [0, DEFAULT_SCHEMA.relation_index("gallbladder", "left_of", "liver")]
    nodes = relation_slot_nodes(DEFAULT_SCHEMA, slots)
    liver, gallbladder = (
        DEFAULT_SCHEMA.node_index(n) for n in ("liver", "gallbladder")
    )
    assert nodes.tolist() == [[0, 1], [gallbladder, liver]]


def test_box_iou_of_hand_made_boxes():
    a = np.array([0.0, 0.0, 0.5, 0.5])
    b = np.array([0.25, 0.25, 0.5, 0.5])
    assert box_iou(a, b) == pytest.approx(0.0625 / 0.4375)
    assert box_iou(a, a) == pytest.approx(1.0)
    assert box_iou(a, np.array([0.6, 0.6, 0.2, 0.2])) == 0.0
    assert box_iou(np.zeros(4), np.zeros(4)) == 0.0


def test_bbox_miou_scores_absent_predictions_zero_and_skips_reference_absent():
    boxes = np.zeros((1, 3, 4))
    boxes[0, :] = [0.0, 0.0, 0.5, 0.5]
    predicted_boxes = boxes.copy()
    predicted_boxes[0, 1] = [0.25, 0.25, 0.5, 0.5]
    predicted_presence = np.array([[1, 1, 0]], bool)
    reference_presence = np.array([[1, 1, 1]], bool)
    # Node 0 IoU 1, node 1 IoU 1/7, node 2 predicted absent -> 0.
    metric = bbox_miou(predicted_boxes, boxes, predicted_presence, reference_presence)
    assert metric.value == pytest.approx((1 + 1 / 7 + 0) / 3)
    # A node absent in the reference does not count, whatever is predicted.
    reference_presence = np.array([[1, 0, 0]], bool)
    metric = bbox_miou(predicted_boxes, boxes, predicted_presence, reference_presence)
    assert metric.value == pytest.approx(1.0)


def test_bbox_miou_with_no_reference_node_is_undefined():
    metric = bbox_miou(
        np.zeros((2, 3, 4)),
        np.zeros((2, 3, 4)),
        np.ones((2, 3), bool),
        np.zeros((2, 3), bool),
    )
    assert math.isnan(metric.value) and metric.count == 0


def test_metrics_of_no_samples_are_undefined_not_an_error():
    f1 = micro_f1(np.zeros((0, 7), bool), np.zeros((0, 7), bool))
    assert math.isnan(f1.value) and f1.count == 0
    miou = bbox_miou(
        np.zeros((0, 7, 4)),
        np.zeros((0, 7, 4)),
        np.zeros((0, 7), bool),
        np.zeros((0, 7), bool),
    )
    assert math.isnan(miou.value) and miou.count == 0


def test_standard_error_reduces_to_the_mean_standard_error_for_equal_denominators():
    rng = np.random.default_rng(0)
    a = rng.random(50) * 4
    b = np.full(50, 4.0)
    metric = ratio_metric(a, b)
    x = a / b
    assert metric.value == pytest.approx(x.mean())
    assert metric.standard_error == pytest.approx(x.std(ddof=1) / np.sqrt(len(x)))


def test_standard_error_of_a_ratio_with_unequal_denominators_by_hand():
    """The delta method for sum(a)/sum(b): value R = 3/4; residuals a - R b =
    0.25, -1.5, 1.25 (squares sum to 3.875); SE = sqrt(3.875 / (3 * 2)) / mean(b)
    = 0.803638 / (4/3) = 0.602728.  The naive SE of the per-sample ratios (1, 0, 2)
    would be 0.57735."""
    metric = ratio_metric([1.0, 0.0, 2.0], [1.0, 2.0, 1.0])
    assert metric.value == pytest.approx(0.75)
    assert metric.standard_error == pytest.approx(0.602728, abs=1e-6)
    assert metric.count == 3


def test_f1_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="shapes"):
        micro_f1(np.zeros((2, 3), bool), np.zeros((2, 4), bool))


def test_terms_of_batches_concatenated_give_the_metrics_of_the_whole():
    # The evaluation keeps only each batch's per-sample terms; the metrics of the
    # concatenated terms must be those computed on all samples at once.
    rng = np.random.default_rng(3)
    n, nodes = 23, 6
    pp, rp = rng.random((n, nodes)) < 0.5, rng.random((n, nodes)) < 0.5
    boxes_p, boxes_r = rng.random((n, nodes, 4)), rng.random((n, nodes, 4))
    slot_nodes = np.array([[0, 1], [2, 3], [4, 5]])
    pr, rr = rng.random((n, 3)) < 0.5, rng.random((n, 3)) < 0.5
    cuts = [0, 7, 8, 23]  # batches of 7, 1 and 15
    parts = [slice(a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]

    def joined(terms_of):
        pieces = [terms_of(part) for part in parts]
        return [np.concatenate([p[i] for p in pieces]) for i in range(len(pieces[0]))]

    assert f1_from_terms(*joined(lambda s: f1_terms(pp[s], rp[s]))) == micro_f1(pp, rp)
    covisible = joined(
        lambda s: f1_terms(pr[s], rr[s], covisible_slots(pp[s], rp[s], slot_nodes))
    )
    assert f1_from_terms(*covisible) == relation_f1_covisible(
        pr, rr, pp, rp, slot_nodes
    )
    miou = joined(lambda s: miou_terms(boxes_p[s], boxes_r[s], pp[s], rp[s]))
    assert ratio_metric(*miou) == bbox_miou(boxes_p, boxes_r, pp, rp)


def test_terms_of_no_samples_are_empty_and_keep_the_degenerate_cases():
    a, b, counted = f1_terms(np.zeros((0, 4), bool), np.zeros((0, 4), bool))
    assert a.shape == b.shape == counted.shape == (0,)
    assert math.isnan(f1_from_terms(a, b, counted).value)
    # Entries counted but nothing positive anywhere: perfect agreement.
    empty = f1_terms(np.zeros((2, 3), bool), np.zeros((2, 3), bool))
    assert f1_from_terms(*empty) == (1.0, 0.0, 2)
    assert math.isnan(
        ratio_metric(
            *miou_terms(
                np.zeros((0, 2, 4)),
                np.zeros((0, 2, 4)),
                np.zeros((0, 2), bool),
                np.zeros((0, 2), bool),
            )
        ).value
    )
