"""Configurations of the world model, its loss and its training, and the presets.

``WorldModelConfig`` holds the architecture (from a preset) and the data sizes (from
the graph schema, the relation-slot pruning and the dataset's H / K / M); build it
with :func:`model_config_for` so no size is typed by hand.  Presets:

- ``paper``: the paper's configuration (d = 384, 4 encoder + 4 decoder layers,
  8 heads, feed-forward 1536, dropout 0.1; paper Sec. "Model and Planner
  Configuration").
- ``small``: sized for training on a 2-core CPU (d = 128, 3 + 3 layers, 4 heads,
  feed-forward 512, 1.6 M parameters, a 6.4 MB checkpoint); the shipped-model
  preset.  scripts/bench_world_model.py measured 125-185 training samples/s on one
  thread of the shared 2-core machine, so a ~45 k-sample training split takes about
  4-6 min per epoch: the default 12 epochs stay well under 90 minutes.
- ``tiny``: tests and smoke runs only.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

from sono_drake.graph.schema import GraphSchema


def _check_positive(obj, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if int(value) != value or value < 1:
            raise ValueError(
                f"{type(obj).__name__}.{name} must be an integer >= 1, got {value!r}"
            )


@dataclass(frozen=True)
class WorldModelConfig:
    """Architecture and data sizes of a WorldModel (saved in every checkpoint)."""

    # ---- architecture (preset) ----
    # Token width d of the encoder and decoder.
    d_model: int = 384
    # Transformer encoder layers over history + action + goal tokens.
    encoder_layers: int = 4
    # Transformer decoder layers over the K learned queries.
    decoder_layers: int = 4
    # Attention heads (must divide d_model).
    heads: int = 8
    # Hidden width of each Transformer feed-forward block.
    feedforward: int = 1536
    # Dropout inside the Transformer and the embedding MLPs (training only).
    dropout: float = 0.1
    # Width of one node / one pair embedding inside the SG encoder, before the
    # flattened node + pair embeddings are projected to d_model.
    sg_element_width: int = 48
    # ---- data sizes (schema, relation pruning, dataset) ----
    # Nodes N, attributes per node, unordered pairs P, features per pair.
    num_nodes: int = 7
    num_attributes: int = 8
    num_pairs: int = 21
    num_pair_features: int = 4
    # Relation slots the model sees and predicts: the PRUNED slots (their indices
    # into the full layout are stored with the checkpoint, not here).
    num_relations: int = 105
    # Relation slots of the schema's full layout.
    relation_layout_size: int = 105
    # History length H, future chunk length K (= number of learned queries), goal
    # set size M.
    history: int = 10
    future: int = 10
    goals: int = 3

    def __post_init__(self) -> None:
        _check_positive(
            self,
            (
                "d_model",
                "encoder_layers",
                "decoder_layers",
                "heads",
                "feedforward",
                "sg_element_width",
                "num_nodes",
                "num_attributes",
                "num_pair_features",
                "num_relations",
                "relation_layout_size",
                "history",
                "future",
                "goals",
            ),
        )
        if self.num_pairs != self.num_nodes * (self.num_nodes - 1) // 2:
            raise ValueError(
                f"WorldModelConfig.num_pairs must be N (N - 1) / 2 = "
                f"{self.num_nodes * (self.num_nodes - 1) // 2}, got {self.num_pairs}"
            )
        if self.d_model % self.heads:
            raise ValueError(
                f"WorldModelConfig.heads ({self.heads}) must divide d_model "
                f"({self.d_model})"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"WorldModelConfig.dropout must be in [0, 1), got {self}")
        if self.num_relations > self.relation_layout_size:
            raise ValueError(
                "WorldModelConfig.num_relations cannot exceed relation_layout_size"
            )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> WorldModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown WorldModelConfig fields {unknown}")
        return cls(**data)


@dataclass(frozen=True)
class LossConfig:
    """Weights of the loss terms (paper Eq. (loss): all 1) and their options."""

    # Node presence, BCE on logits.
    presence: float = 1.0
    # Node attributes, SmoothL1 in units of the training std, present nodes only.
    attributes: float = 1.0
    # Pair features, SmoothL1 in training-std units, pairs with both nodes present.
    pair_features: float = 1.0
    # Relations, BCE on logits over slots whose two nodes are present in the target.
    relations: float = 1.0
    # Relative translation, SmoothL1 in training-std units of Delta X translations.
    translation: float = 1.0
    # Geodesic rotation angle (radians).
    rotation: float = 1.0
    # SmoothL1 transition point (in std units).
    smooth_l1_beta: float = 1.0
    # Positive weight of the relation BCE.  None = computed from the training split
    # as (negatives / positives) over the slots the loss sees, clipped to [1, 10]
    # (the synthetic cohort measures about 1.25: nearly balanced once restricted to
    # slots with both nodes present; see losses.py).
    relation_pos_weight: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None and not value >= 0:
                raise ValueError(f"LossConfig.{f.name} must be >= 0, got {value!r}")
        if self.smooth_l1_beta <= 0:
            raise ValueError("LossConfig.smooth_l1_beta must be > 0")

    def weights(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in LOSS_TERMS}


# Loss terms in logging order.
LOSS_TERMS: tuple[str, ...] = (
    "presence",
    "attributes",
    "pair_features",
    "relations",
    "translation",
    "rotation",
)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (saved in the training state and model.json)."""

    # Passes over the training samples.
    epochs: int = 30
    # Global batch size (split evenly over DDP processes).
    batch_size: int = 64
    # Peak AdamW learning rate (linear warm-up, then cosine decay to 5 % of it).
    learning_rate: float = 5e-4
    # AdamW weight decay.
    weight_decay: float = 0.01
    # Warm-up steps (capped at 10 % of all steps).
    warmup_steps: int = 500
    # Gradient norm clip.
    grad_clip: float = 1.0
    # Training patients held out for validation (patient-disjoint; never the test
    # patients).  None = max(1, round(15 % of the training patients)) when there are
    # at least 2 training patients, else 0.
    validation_patients: int | None = None
    # Seed of the validation split, initialisation, sampling and dropout.
    seed: int = 0
    # Validation samples evaluated per epoch at most (a fixed seeded subset).
    max_validation_samples: int = 8192
    # Train on at most this many samples (a fixed seeded subset); None = all.
    # For smoke runs and tests.
    max_train_samples: int | None = None
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        _check_positive(self, ("epochs", "batch_size", "max_validation_samples"))
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(
                f"TrainConfig.learning_rate must be finite and > 0, got "
                f"{self.learning_rate}"
            )
        if self.seed < 0:
            raise ValueError(f"TrainConfig.seed must be >= 0, got {self.seed}")
        if self.warmup_steps < 0 or self.weight_decay < 0 or self.grad_clip <= 0:
            raise ValueError(
                "TrainConfig.warmup_steps / weight_decay must be >= 0, grad_clip > 0"
            )
        if self.max_train_samples is not None and self.max_train_samples < 1:
            raise ValueError("TrainConfig.max_train_samples must be >= 1")
        if self.validation_patients is not None and self.validation_patients < 0:
            raise ValueError("TrainConfig.validation_patients must be >= 0")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        data = dict(data)
        data["loss"] = LossConfig(**data.get("loss", {}))
        return cls(**data)


# Architecture fields of each preset; data sizes come from model_config_for().
PRESETS: dict[str, dict] = {
    "paper": dict(
        d_model=384,
        encoder_layers=4,
        decoder_layers=4,
        heads=8,
        feedforward=1536,
        dropout=0.1,
        sg_element_width=48,
    ),
    "small": dict(
        d_model=128,
        encoder_layers=3,
        decoder_layers=3,
        heads=4,
        feedforward=512,
        dropout=0.1,
        sg_element_width=16,
    ),
    # Tests and smoke runs only (trains in seconds, predicts nothing useful).
    "tiny": dict(
        d_model=32,
        encoder_layers=1,
        decoder_layers=1,
        heads=2,
        feedforward=64,
        dropout=0.0,
        sg_element_width=8,
    ),
}

# Training defaults per preset (overridable on the command line).
TRAIN_PRESETS: dict[str, dict] = {
    "paper": dict(epochs=30, batch_size=64, learning_rate=3e-4),
    "small": dict(epochs=12, batch_size=64, learning_rate=1e-3),
    "tiny": dict(epochs=2, batch_size=16, learning_rate=3e-3, warmup_steps=10),
}


def model_config_for(
    preset: str,
    schema: GraphSchema,
    num_relations: int,
    history: int,
    future: int,
    goals: int,
    **overrides,
) -> WorldModelConfig:
    """The WorldModelConfig of a preset for a schema and dataset sizes.

    Args:
        preset: a key of PRESETS.
        schema: the graph schema (node, attribute, pair and full relation sizes).
        num_relations: number of PRUNED relation slots the model predicts.
        history, future, goals: the dataset's H, K and M.
        overrides: architecture fields to change (tests use tiny models).
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; presets are {sorted(PRESETS)}")
    config = WorldModelConfig(
        **PRESETS[preset],
        num_nodes=schema.num_nodes,
        num_attributes=schema.num_attributes,
        num_pairs=schema.num_pairs,
        num_pair_features=schema.num_pair_features,
        num_relations=num_relations,
        relation_layout_size=schema.num_relations,
        history=history,
        future=future,
        goals=goals,
    )
    return replace(config, **overrides) if overrides else config
