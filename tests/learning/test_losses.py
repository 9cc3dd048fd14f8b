"""World-model loss: geodesic rotation term, masks, DDP normalisation, overfitting."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sono_drake.imaging.poses import rotation_matrix_from_vector
from sono_drake.learning.config import LOSS_TERMS, LossConfig
from sono_drake.learning.losses import (
    geodesic_angle,
    relation_pos_weight_for,
    world_model_loss,
)

from .test_world_model import batch_for, make_model


def rotations(vectors) -> torch.Tensor:
    return torch.from_numpy(rotation_matrix_from_vector(np.asarray(vectors))).float()


def test_rotation_loss_is_zero_for_identical_rotations():
    R = rotations(np.random.default_rng(0).normal(size=(16, 3)))
    assert torch.all(geodesic_angle(R, R).abs() < 1e-6)


def test_rotation_loss_is_pi_for_opposite_rotations():
    # R_hat = R Rx(pi): the two differ by a half turn about a fixed axis.
    rng = np.random.default_rng(1)
    R = rotations(rng.normal(size=(16, 3)))
    axes = rng.normal(size=(16, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    flipped = R @ rotations(axes * np.pi)
    assert torch.allclose(
        geodesic_angle(flipped, R), torch.full((16,), math.pi), atol=1e-4
    )


def test_rotation_loss_equals_the_arccos_formula():
    rng = np.random.default_rng(2)
    A = rotation_matrix_from_vector(rng.normal(size=(64, 3)))
    B = rotation_matrix_from_vector(rng.normal(size=(64, 3)))
    E = np.swapaxes(A, 1, 2) @ B
    expected = np.arccos(np.clip((np.trace(E, axis1=1, axis2=2) - 1) / 2, -1, 1))
    got = geodesic_angle(torch.from_numpy(A), torch.from_numpy(B)).numpy()
    assert np.allclose(got, expected, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-7, 1e-3, math.pi - 1e-3, math.pi])
def test_rotation_loss_gradient_is_finite_near_zero_and_pi(angle):
    R = rotations([[0.3, -0.2, 0.9]])
    target = R @ rotations([[angle, 0.0, 0.0]])
    six = torch.cat([R[..., :, 0], R[..., :, 1]], -1).requires_grad_(True)
    from sono_drake.learning.world_model import rotation_from_6d

    loss = geodesic_angle(rotation_from_6d(six), target).sum()
    loss.backward()
    assert torch.isfinite(six.grad).all()
    assert abs(float(loss.detach()) - angle) < 1e-3


def test_every_term_by_hand_on_a_constructed_prediction():
    """A prediction built off the target by known amounts, with every logit 0:
    presence BCE = ln 2 per node; relation BCE with pos_weight w = w ln 2 on an
    on slot, ln 2 on an off one (averaged over the slots with both nodes
    present: (w p + n) ln 2 / (p + n)); attributes, pair features and
    translation 2 std off (SmoothL1 with beta 1: 2 - 1/2 = 1.5), or 0.5 std off
    (0.5 * 0.5^2 = 0.125); the rotation a 0.3 rad turn about x.  The weighted
    total is the weights' sum over those terms."""
    model = make_model("tiny")
    batch = batch_for(batch=3, seed=20)
    batch["future_mask"][:] = torch.arange(10) < 6  # padding counts nowhere
    scales = {
        "attributes": model.attributes_std,
        "pair_features": model.pair_features_std,
        "translation_mm": model.future_translation_mm_std,
    }
    delta = batch["future_delta"].float()
    turn = rotations([[0.3, 0.0, 0.0]])[0]
    output = {
        "presence_logits": torch.zeros_like(batch["future_presence"].float()),
        "attributes": batch["future_attributes"] + 2.0 * scales["attributes"],
        "pair_features": batch["future_pair_features"] - 0.5 * scales["pair_features"],
        "relation_logits": torch.zeros_like(batch["future_relations"].float()),
        "translation_mm": delta[..., :3, 3] * 1e3 + 2.0 * scales["translation_mm"],
        "rotation": delta[..., :3, :3] @ turn,
    }
    slots = model.relation_nodes
    valid = batch["future_mask"].bool()
    present = batch["future_presence"].bool() & valid[..., None]
    visible = present[..., slots[:, 0]] & present[..., slots[:, 1]]
    on = batch["future_relations"].bool()
    positives, negatives = int((visible & on).sum()), int((visible & ~on).sum())
    assert positives > 0 and negatives > 0  # the fixture has both kinds
    w = 2.5
    weights = LossConfig(presence=1.0, attributes=2.0, rotation=3.0)
    total, terms = world_model_loss(output, batch, model, weights, w)
    ln2 = math.log(2.0)
    expected = {
        "presence": ln2,
        "attributes": 1.5,
        "pair_features": 0.125,
        "relations": (w * positives + negatives) * ln2 / (positives + negatives),
        "translation": 1.5,
        "rotation": 0.3,
    }
    for name in LOSS_TERMS:
        assert float(terms[name]) == pytest.approx(expected[name], rel=1e-5), name
    by_hand = sum(getattr(weights, name) * expected[name] for name in LOSS_TERMS)
    assert float(total) == pytest.approx(by_hand, rel=1e-5)


def test_padded_futures_do_not_count():
    model = make_model("tiny")
    batch = batch_for(batch=4, seed=10)
    batch["future_mask"][:] = torch.arange(10) < 4
    changed = {k: v.clone() for k, v in batch.items()}
    other = batch_for(batch=4, seed=11)
    for key in batch:
        if key.startswith("future_") and key != "future_mask":
            changed[key][:, 4:] = other[key][:, 4:]
    with torch.no_grad():
        output = model(batch)
        _, terms = world_model_loss(output, batch, model, LossConfig())
        _, again = world_model_loss(output, changed, model, LossConfig())
        # The same change made to a REAL future moves every term.
        real = {k: v.clone() for k, v in batch.items()}
        for key in batch:
            if key.startswith("future_") and key != "future_mask":
                real[key][:, :1] = other[key][:, :1]
        _, moved = world_model_loss(output, real, model, LossConfig())
    for name in LOSS_TERMS:
        assert torch.equal(terms[name], again[name]), name
        assert not torch.equal(terms[name], moved[name]), name


def test_attribute_and_relation_terms_ignore_absent_nodes():
    # Targets of absent nodes (and slots/pairs touching them) change nothing.
    model = make_model("tiny")
    batch = batch_for(batch=4, seed=12)
    absent = batch["future_presence"] == 0  # (B, K, N)
    changed = {k: v.clone() for k, v in batch.items()}
    changed["future_attributes"][absent] = 5.0
    pairs = model.graph_encoder.pair_nodes
    pair_absent = absent[..., pairs[:, 0]] | absent[..., pairs[:, 1]]
    changed["future_pair_features"][pair_absent] = -3.0
    slots = model.relation_nodes
    slot_absent = absent[..., slots[:, 0]] | absent[..., slots[:, 1]]
    changed["future_relations"][slot_absent] = 1.0
    with torch.no_grad():
        output = model(batch)
        _, terms = world_model_loss(output, batch, model, LossConfig())
        _, again = world_model_loss(output, changed, model, LossConfig())
        # Targets of PRESENT nodes (and their pairs and slots) do count.
        counted = {k: v.clone() for k, v in batch.items()}
        counted["future_attributes"][~absent] = 5.0
        both = ~pair_absent
        counted["future_pair_features"][both] = -3.0
        counted["future_relations"][~slot_absent] = (
            1.0 - counted["future_relations"][~slot_absent]
        )
        _, moved = world_model_loss(output, counted, model, LossConfig())
    for name in ("attributes", "pair_features", "relations"):
        assert torch.equal(terms[name], again[name]), name
        assert not torch.equal(terms[name], moved[name]), name


def test_global_counts_make_two_halves_sum_to_the_full_batch_gradient():
    # What DDP does: each half divides by the WHOLE batch's counts (times the
    # world size); the average of the two halves' gradients is the full gradient.
    model = make_model("tiny", seed=3)
    batch = batch_for(batch=6, seed=13)
    halves = [
        {k: v[:3] for k, v in batch.items()},
        {k: v[3:] for k, v in batch.items()},
    ]

    def gradient(loss):
        model.zero_grad()
        loss.backward()
        return torch.cat([p.grad.flatten() for p in model.parameters()])

    full, _ = world_model_loss(model(batch), batch, model, LossConfig())
    expected = gradient(full)
    from sono_drake.learning.losses import loss_scales, loss_sums

    counts = []
    for half in halves:
        _, c = loss_sums(
            model(half),
            half,
            loss_scales(model),
            model.graph_encoder.pair_nodes,
            model.relation_nodes,
            LossConfig(),
            1.0,
        )
        counts.append(c)
    total_counts = counts[0] + counts[1]
    grads = []
    for half in halves:
        loss, _ = world_model_loss(
            model(half),
            half,
            model,
            LossConfig(),
            global_counts=lambda c: (total_counts, 2.0),
        )
        grads.append(gradient(loss))
    assert torch.allclose((grads[0] + grads[1]) / 2, expected, atol=1e-5, rtol=1e-4)


def test_relation_pos_weight_rule():
    assert relation_pos_weight_for(LossConfig(), 0.44) == pytest.approx(0.56 / 0.44)
    assert relation_pos_weight_for(LossConfig(), 0.7) == 1.0
    assert relation_pos_weight_for(LossConfig(), 0.01) == 10.0
    assert relation_pos_weight_for(LossConfig(relation_pos_weight=2.0), 0.3) == 2.0


def test_a_small_model_overfits_one_batch():
    batch = batch_for(batch=8, seed=14)
    translations = (batch["future_delta"][..., :3, 3] * 1e3).reshape(-1, 3)
    statistics = {
        "future_translation_mm": {
            "mean": translations.mean(0).tolist(),
            "std": translations.std(0).tolist(),
        }
    }
    model = make_model("tiny", seed=4, normalization=statistics).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(300):
        loss, _ = world_model_loss(model(batch), batch, model, LossConfig())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.1 * losses[0], (losses[0], losses[-1])
