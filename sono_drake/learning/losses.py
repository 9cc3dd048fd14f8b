"""The training loss of the world model (paper Eq. (loss)), one value per term.

L = w_pres L_pres + w_attr L_attr + w_pair L_pair + w_rel L_rel + w_trans L_trans
    + w_rot L_rot, every term averaged over the entries it is defined on, and only
over REAL futures (``future_mask``; padded futures past a trajectory's end count
nowhere):

- presence: BCE on the presence logits, every node;
- attributes: SmoothL1 in units of the training std per attribute (so the
  component count, up to ~10, and the [0, 1] box coordinates weigh alike), nodes
  present in the target;
- pair_features: SmoothL1 in training-std units, pairs whose two nodes are present
  in the target;
- relations: BCE over the model's (pruned) slots whose two nodes are present in the
  target: elsewhere a relation cannot hold by definition and the presence term
  already decides.  Imbalance: over all slots only ~11 % are on, but over the slots
  the loss sees ~44 % are (synthetic cohort, 3 patients, 3.3 k waypoints), so a
  plain BCE is used with ``pos_weight`` = negatives / positives of the training
  split, clipped to [1, 10] (about 1.25 there; 1.0 for the shipped model) unless
  LossConfig.relation_pos_weight fixes it;
- translation: SmoothL1 on Delta X_{t->t+k} translations in training-std units;
- rotation: the geodesic angle arccos((tr(R_hat^T R) - 1) / 2) in radians,
  evaluated as atan2(sin, cos) with sin from the antisymmetric part, which is exact
  near 0 and pi and has finite gradients everywhere (``geodesic_angle``).

Distributed training: each term is a (sum, count) pair; ``global_counts`` lets DDP
divide by the counts of the WHOLE global batch, so the averaged gradient equals the
single-process gradient of the same global batch exactly (not a mean of per-rank
means).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from sono_drake.learning.config import LOSS_TERMS, LossConfig

# Keeps sqrt() differentiable at 0 (the angle's sine term); value shift < 1e-12 rad.
_SINE_EPS = 1e-8


def geodesic_angle(R_hat: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Rotation angle of R_hat^T R, in [0, pi], for (..., 3, 3) -> (...).

    Equals arccos((tr(R_hat^T R) - 1) / 2) but computed as atan2(sin, cos), with
    sin = |vee(E - E^T)| / 2, E = R_hat^T R: accurate for tiny angles (where arccos
    loses half the digits) and with finite gradients at 0 and pi (arccos' gradient
    is infinite at +-1).
    """
    E = R_hat.transpose(-1, -2) @ R
    cos = (E[..., 0, 0] + E[..., 1, 1] + E[..., 2, 2] - 1.0) / 2.0
    vee = torch.stack(
        [
            E[..., 2, 1] - E[..., 1, 2],
            E[..., 0, 2] - E[..., 2, 0],
            E[..., 1, 0] - E[..., 0, 1],
        ],
        -1,
    )
    sin = torch.sqrt((vee * vee).sum(-1) / 4.0 + _SINE_EPS**2) - _SINE_EPS
    return torch.atan2(sin, cos)


def loss_scales(model) -> dict[str, torch.Tensor]:
    """The training stds a WorldModel normalises with (loss units)."""
    return {
        "attributes": model.attributes_std,
        "pair_features": model.pair_features_std,
        "translation_mm": model.future_translation_mm_std,
    }


def loss_sums(
    output: dict[str, torch.Tensor],
    target: dict[str, torch.Tensor],
    scales: dict[str, torch.Tensor],
    pair_nodes: torch.Tensor,
    relation_nodes: torch.Tensor,
    config: LossConfig,
    relation_pos_weight: float,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Per-term sums and counts over real futures (see module docstring).

    Args:
        output: WorldModel.forward outputs.
        target: the batch (future_* graphs in the model's relation layout,
            future_delta, future_mask).
        scales: loss_scales(model).
        pair_nodes: (P, 2) node indices of each pair.
        relation_nodes: (R, 2) subject / object node of each model relation slot.
        config: the loss configuration.
        relation_pos_weight: positive weight of the relation BCE.
    Returns:
        ({term: sum}, counts (len(LOSS_TERMS),) float in LOSS_TERMS order).
    """
    valid = target["future_mask"].bool()  # (B, K)
    valid_f = valid.float()
    presence = target["future_presence"].float()  # (B, K, N)
    present = presence * valid_f[..., None]  # (B, K, N)
    both = present[..., pair_nodes[:, 0]] * present[..., pair_nodes[:, 1]]  # (B, K, P)
    visible = (
        present[..., relation_nodes[:, 0]] * present[..., relation_nodes[:, 1]]
    )  # (B, K, R)
    beta = config.smooth_l1_beta

    def smooth_l1(prediction, reference, scale):
        return F.smooth_l1_loss(
            prediction / scale, reference / scale, reduction="none", beta=beta
        )

    presence_bce = F.binary_cross_entropy_with_logits(
        output["presence_logits"], presence, reduction="none"
    )  # (B, K, N)
    attributes = smooth_l1(
        output["attributes"], target["future_attributes"], scales["attributes"]
    ).sum(-1)  # (B, K, N)
    pairs = smooth_l1(
        output["pair_features"], target["future_pair_features"], scales["pair_features"]
    ).sum(-1)  # (B, K, P)
    pos_weight = torch.tensor(relation_pos_weight, device=valid.device)
    relations = F.binary_cross_entropy_with_logits(
        output["relation_logits"],
        target["future_relations"].float(),
        reduction="none",
        pos_weight=pos_weight,
    )  # (B, K, R)
    delta = target["future_delta"].float()
    translation = smooth_l1(
        output["translation_mm"], delta[..., :3, 3] * 1e3, scales["translation_mm"]
    ).sum(-1)  # (B, K)
    rotation = geodesic_angle(output["rotation"], delta[..., :3, :3])  # (B, K)

    sums = {
        "presence": (presence_bce * valid_f[..., None]).sum(),
        "attributes": (attributes * present).sum(),
        "pair_features": (pairs * both).sum(),
        "relations": (relations * visible).sum(),
        "translation": (translation * valid_f).sum(),
        "rotation": (rotation * valid_f).sum(),
    }
    n_valid = valid_f.sum()
    counts = torch.stack(
        [
            n_valid * presence.shape[-1],
            present.sum() * output["attributes"].shape[-1],
            both.sum() * output["pair_features"].shape[-1],
            visible.sum(),
            n_valid * 3,
            n_valid,
        ]
    ).detach()
    return sums, counts


def world_model_loss(
    output: dict[str, torch.Tensor],
    target: dict[str, torch.Tensor],
    model,
    config: LossConfig,
    relation_pos_weight: float = 1.0,
    global_counts: Callable[[torch.Tensor], tuple[torch.Tensor, float]] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted total loss and each term (means over their entries).

    ``global_counts(counts) -> (global counts, world size)`` is given under DDP (an
    all-reduce of the counts); each term is then sum * world / global count, so
    DDP's gradient averaging yields the global-batch gradient.
    """
    sums, counts = loss_sums(
        output,
        target,
        loss_scales(model),
        model.graph_encoder.pair_nodes,
        model.relation_nodes,
        config,
        relation_pos_weight,
    )
    factor = 1.0
    if global_counts is not None:
        counts, factor = global_counts(counts)
    counts = counts.clamp(min=1.0)
    weights = config.weights()
    terms = {name: sums[name] * factor / counts[i] for i, name in enumerate(LOSS_TERMS)}
    total = sum(weights[name] * terms[name] for name in LOSS_TERMS)
    return total, terms


def relation_pos_weight_for(config: LossConfig, positive_rate: float) -> float:
    """LossConfig.relation_pos_weight, or negatives / positives clipped to [1, 10]."""
    if config.relation_pos_weight is not None:
        return float(config.relation_pos_weight)
    if positive_rate <= 0:
        return 1.0
    return float(min(max((1.0 - positive_rate) / positive_rate, 1.0), 10.0))
