"""The scene-graph world model F(history, action, goal set) -> K x (SG, pose).

Paper Sec. "Ultrasound Scene-Graph World Model Architecture", in one file:

- A shared SG encoder turns one anatomical scene graph (presence [N], attributes
  [N, A], pair features [P, F], relations [R] over the model's PRUNED relation
  slots) into a d-dimensional embedding: a small MLP per node (presence +
  normalised attributes, zero for absent nodes) and per pair (normalised pair
  features + the pair's relation slots), flattened in schema order and projected
  to d, so node and pair identities are kept by position.
- Poses are encoded from 9-D features: translation (mm, normalised with training
  statistics) + the continuous 6-D rotation (the first two columns of R; Zhou et
  al., CVPR 2019).  Only RELATIVE poses reach the network: history poses as
  X_t^-1 X_{t-j}, so nothing depends on where the body frame B has its origin.
- An MLP fuses each (SG, pose) embedding pair into a state token.
- The Transformer encoder sees H history state tokens (+ learned temporal
  embeddings; padded history entries are masked out), 1 action token (the 6-D
  action, normalised) and M goal tokens (the shared SG encoder on the goal graphs;
  type embeddings only, no positional encoding, so the goal set is unordered;
  padded goals are masked out).
- The Transformer decoder runs K learned queries against the encoder memory; each
  decoded token goes to an SG head (presence logits, attributes, pair features,
  relation logits) and a pose head (relative translation + 6-D rotation ->
  Delta X_{t->t+k} in SE(3)); future poses are X_{t+k} = X_t Delta X_{t->t+k}, all
  K relative to the same current pose.

For a planner, the forward pass is split so work can be reused: ``encode_goals``
once per goal set (goal tokens do not change during a rollout), ``encode_graphs``
per graph (an SG embedding does not depend on the pose), ``encode_states`` to fuse
embeddings with poses relative to the chunk's current pose, and ``predict`` for
one chunk of the live branches only.

Precision: pose algebra (relative poses, 6-D -> rotation, composition) always runs
in float32; only the network runs in the weights' dtype, so ``cast_weights_(torch.
bfloat16)`` gives a bf16 network (fast on CPUs with AMX) with fp32 poses.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from sono_drake.graph.schema import KNOWN_PREDICATES, SYMMETRIC_PREDICATES, GraphSchema
from sono_drake.learning.config import WorldModelConfig

# Normalisation statistics the model applies (name -> width from the config).
NORMALIZATION_KEYS: tuple[str, ...] = (
    "action",  # 6-D action [translation mm, rotation vector rad]
    "history_translation_mm",  # translations of X_t^-1 X_{t-j}, valid history
    "future_translation_mm",  # translations of Delta X_{t->t+k}, valid futures
    "attributes",  # node attributes of present nodes
    "pair_features",  # pair features of pairs with both nodes present
)


def normalization_widths(config: WorldModelConfig) -> dict[str, int]:
    return {
        "action": 6,
        "history_translation_mm": 3,
        "future_translation_mm": 3,
        "attributes": config.num_attributes,
        "pair_features": config.num_pair_features,
    }


# ---- pose helpers (float32, any batch shape) -------------------------------------


def invert_rigid(X: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4)."""
    R_T = X[..., :3, :3].transpose(-1, -2)
    inverse = torch.zeros_like(X)
    inverse[..., :3, :3] = R_T
    inverse[..., :3, 3] = -(R_T @ X[..., :3, 3:4])[..., 0]
    inverse[..., 3, 3] = 1.0
    return inverse


def relative_poses(current_pose: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
    """X_t^-1 X_i for current (B, 4, 4) and poses (B, T, 4, 4) -> (B, T, 4, 4)."""
    return invert_rigid(current_pose)[:, None] @ poses


def rotation_from_6d(six: torch.Tensor) -> torch.Tensor:
    """Continuous 6-D rotation (..., 6) = two columns -> (..., 3, 3) by Gram-Schmidt."""
    a1, a2 = six[..., 0:3], six[..., 3:6]
    b1 = F.normalize(a1, dim=-1, eps=1e-6)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-6)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)  # columns


def rotation_to_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns, column-major."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def pose_from_parts(
    translation_m: torch.Tensor, rotation: torch.Tensor
) -> torch.Tensor:
    """Translation (..., 3) metres + rotation (..., 3, 3) -> (..., 4, 4)."""
    X = torch.zeros(rotation.shape[:-2] + (4, 4), dtype=rotation.dtype)
    X = X.to(rotation.device)
    X[..., :3, :3] = rotation
    X[..., :3, 3] = translation_m
    X[..., 3, 3] = 1.0
    return X


# ---- building blocks -------------------------------------------------------------


class MLP(nn.Sequential):
    """Linear -> GELU -> dropout -> Linear."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, dropout: float):
        super().__init__(
            nn.Linear(d_in, d_hidden),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(d_hidden, d_out),
        )


def pair_relation_table(
    schema: GraphSchema, relation_slots: list[int]
) -> tuple[torch.Tensor, int]:
    """For each unordered pair, which model relation slot fills each relation kind.

    A kind is (predicate, direction): one for a symmetric predicate, two (i -> j and
    j -> i) for a directed one.  Returns (table (P, kinds) long, kinds); entries
    of slots the pruning removed point at index len(relation_slots) (a zero pad).
    """
    kinds = []
    for predicate in schema.predicates:
        directions = (0,) if predicate in SYMMETRIC_PREDICATES else (0, 1)
        kinds += [(KNOWN_PREDICATES.index(predicate), d) for d in directions]
    kind_index = {kind: k for k, kind in enumerate(kinds)}
    table = torch.full((schema.num_pairs, len(kinds)), len(relation_slots))
    for model_slot, full_slot in enumerate(relation_slots):
        subject, predicate, obj = schema.triplet_indices[full_slot]
        direction = 0 if subject < obj else 1
        pair = schema.pair_index(subject, obj)
        table[pair, kind_index[(predicate, direction)]] = model_slot
    return table, len(kinds)


class SceneGraphEncoder(nn.Module):
    """One AnatomyGraph (node + pair features incl. relations) -> (..., d)."""

    def __init__(
        self, config: WorldModelConfig, schema: GraphSchema, relation_slots: list[int]
    ):
        super().__init__()
        e, d = config.sg_element_width, config.d_model
        table, kinds = pair_relation_table(schema, relation_slots)
        self.register_buffer("pair_relation_index", table, persistent=False)
        pairs = torch.tensor(schema.pairs, dtype=torch.long)  # (P, 2)
        self.register_buffer("pair_nodes", pairs, persistent=False)
        self.node_mlp = MLP(1 + config.num_attributes, e, e, config.dropout)
        self.pair_mlp = MLP(config.num_pair_features + kinds, e, e, config.dropout)
        width = (config.num_nodes + config.num_pairs) * e
        self.project = nn.Sequential(nn.Linear(width, d), nn.GELU(), nn.Linear(d, d))

    def inputs(
        self,
        presence: torch.Tensor,  # (..., N) 0 / 1
        attributes: torch.Tensor,  # (..., N, A) normalised
        pair_features: torch.Tensor,  # (..., P, F) normalised
        relations: torch.Tensor,  # (..., R) 0 / 1 (or probabilities)
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The node MLP's (..., N, 1 + A) and the pair MLP's (..., P, F + kinds)
        inputs: absent nodes' attributes and their pairs' features zeroed."""
        both = (
            presence[..., self.pair_nodes[:, 0]] * presence[..., self.pair_nodes[:, 1]]
        )
        node_in = torch.cat([presence[..., None], attributes * presence[..., None]], -1)
        padded = torch.cat([relations, torch.zeros_like(relations[..., :1])], -1)
        pair_relations = padded[..., self.pair_relation_index]  # (..., P, kinds)
        pair_in = torch.cat([pair_features * both[..., None], pair_relations], -1)
        return node_in, pair_in

    def forward(self, presence, attributes, pair_features, relations) -> torch.Tensor:
        """Arguments as ``inputs``; (..., d)."""
        node_in, pair_in = self.inputs(presence, attributes, pair_features, relations)
        node = self.node_mlp(node_in)  # (..., N, e)
        pair = self.pair_mlp(pair_in)  # (..., P, e)
        flat = torch.cat([node.flatten(-2), pair.flatten(-2)], -1)  # (..., (N+P) e)
        return self.project(flat)  # (..., d)


# ---- the model -------------------------------------------------------------------

# Token types of the encoder input.
HISTORY_TYPE, ACTION_TYPE, GOAL_TYPE = 0, 1, 2


class WorldModel(nn.Module):
    """F(history H x (SG, pose), action, goal set M x SG) -> K x (SG, Delta pose).

    Args:
        config: architecture and sizes (config.model_config_for).
        schema: the graph schema the data uses.
        relation_slots: the model's relation slots as indices into the schema's full
            relation layout (the pruning; len == config.num_relations).
        normalization: {key: {"mean": [...], "std": [...]}} for NORMALIZATION_KEYS
            (training statistics; missing keys mean 0 / std 1).
    """

    def __init__(
        self,
        config: WorldModelConfig,
        schema: GraphSchema,
        relation_slots: list[int],
        normalization: dict | None = None,
    ):
        super().__init__()
        relation_slots = [int(s) for s in relation_slots]
        if len(relation_slots) != config.num_relations:
            raise ValueError(
                f"{len(relation_slots)} relation slots for a config with "
                f"num_relations={config.num_relations}"
            )
        if schema.num_relations != config.relation_layout_size or (
            schema.num_nodes != config.num_nodes
        ):
            raise ValueError("the schema does not match the model config's sizes")
        if relation_slots and not 0 <= min(relation_slots) <= max(relation_slots) < (
            schema.num_relations
        ):
            raise ValueError("relation slots must index the schema's relation layout")
        self.config = config
        self.schema = schema
        self.relation_slots = relation_slots
        d, c = config.d_model, config
        for key, width in normalization_widths(config).items():
            stats = (normalization or {}).get(key, {})
            mean = torch.tensor(stats.get("mean", [0.0] * width), dtype=torch.float32)
            std = torch.tensor(stats.get("std", [1.0] * width), dtype=torch.float32)
            if mean.shape != (width,) or std.shape != (width,) or (std <= 0).any():
                raise ValueError(
                    f"normalization {key!r} needs {width} means / stds > 0"
                )
            self.register_buffer(f"{key}_mean", mean, persistent=False)
            self.register_buffer(f"{key}_std", std, persistent=False)

        triplets = [schema.triplet_indices[s] for s in relation_slots]
        self.register_buffer(
            "relation_nodes",
            torch.tensor([(s, o) for s, _, o in triplets], dtype=torch.long),
            persistent=False,
        )  # (R, 2) subject / object node of each model relation slot
        self.graph_encoder = SceneGraphEncoder(config, schema, relation_slots)
        self.pose_encoder = MLP(9, d, d, c.dropout)
        self.state_fusion = MLP(2 * d, d, d, c.dropout)
        self.action_encoder = MLP(6, d, d, c.dropout)
        self.goal_projection = nn.Linear(d, d)
        self.temporal_embedding = nn.Parameter(torch.zeros(c.history, d))
        self.type_embedding = nn.Parameter(torch.zeros(3, d))
        self.queries = nn.Parameter(torch.zeros(c.future, d))
        for p in (self.temporal_embedding, self.type_embedding, self.queries):
            nn.init.normal_(p, std=0.02)
        self.encoder = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(
                d,
                c.heads,
                c.feedforward,
                c.dropout,
                activation="gelu",
                batch_first=True,
                norm_first=True,
            ),
            c.encoder_layers,
            norm=nn.LayerNorm(d),
            enable_nested_tensor=False,
        )
        self.decoder = nn.TransformerDecoder(
            nn.TransformerDecoderLayer(
                d,
                c.heads,
                c.feedforward,
                c.dropout,
                activation="gelu",
                batch_first=True,
                norm_first=True,
            ),
            c.decoder_layers,
            norm=nn.LayerNorm(d),
        )
        self.presence_head = nn.Linear(d, c.num_nodes)
        self.attribute_head = nn.Linear(d, c.num_nodes * c.num_attributes)
        self.pair_head = nn.Linear(d, c.num_pairs * c.num_pair_features)
        self.relation_head = nn.Linear(d, c.num_relations)
        self.pose_head = nn.Linear(d, 9)  # translation (normalised) + 6-D rotation
        # The 6-D rotation starts at the identity's two columns.
        self.register_buffer(
            "identity_6d",
            torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]),
            persistent=False,
        )

    # ---- utilities ----------------------------------------------------------------
    @property
    def dtype(self) -> torch.dtype:
        """The network's dtype (the output heads may be float32 regardless)."""
        return self.queries.dtype

    def cast_weights_(self, dtype: torch.dtype) -> WorldModel:
        """Convert the network's parameters to ``dtype`` in place.

        bf16 weights converted once run much faster on AMX CPUs than fp32 or
        autocast (which re-casts every weight on every call).  The output heads
        (a few small matrices) and the fp32 statistics stay float32: the heads'
        rounding would otherwise dominate the pose error.
        """
        heads = {id(p) for m in self.output_heads() for p in m.parameters()}
        for parameter in self.parameters():
            if id(parameter) not in heads:
                parameter.data = parameter.data.to(dtype)
        return self

    def output_heads(self) -> tuple[nn.Module, ...]:
        """The five output heads (presence, attributes, pairs, relations, pose)."""
        return (
            self.presence_head,
            self.attribute_head,
            self.pair_head,
            self.relation_head,
            self.pose_head,
        )

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def model_relations(self, relations_full: torch.Tensor) -> torch.Tensor:
        """Full relation layout (..., R_full) -> the model's pruned slots (..., R)."""
        if relations_full.shape[-1] != self.config.relation_layout_size:
            raise ValueError(
                f"relations have {relations_full.shape[-1]} slots; the model's full "
                f"layout has {self.config.relation_layout_size}"
            )
        index = torch.as_tensor(self.relation_slots, device=relations_full.device)
        return relations_full[..., index]

    # ---- encoders -----------------------------------------------------------------
    def encode_graphs(
        self,
        presence: torch.Tensor,  # (..., N)
        attributes: torch.Tensor,  # (..., N, A) physical units
        pair_features: torch.Tensor,  # (..., P, F)
        relations: torch.Tensor,  # (..., R) pruned slots
    ) -> torch.Tensor:
        """SG embeddings (..., d) of graphs in physical units."""
        return self.graph_encoder(
            *self.normalised_graphs(presence, attributes, pair_features, relations)
        )

    def normalised_graphs(self, presence, attributes, pair_features, relations):
        """Graphs in physical units -> the SG encoder's arguments (network dtype)."""
        dtype = self.dtype
        attributes = (attributes - self.attributes_mean) / self.attributes_std
        pair_features = (pair_features - self.pair_features_mean) / (
            self.pair_features_std
        )
        return (
            presence.to(dtype),
            attributes.to(dtype),
            pair_features.to(dtype),
            relations.to(dtype),
        )

    def encode_goals(
        self,
        presence: torch.Tensor,  # (B, M, N)
        attributes: torch.Tensor,  # (B, M, N, A)
        pair_features: torch.Tensor,  # (B, M, P, F)
        relations: torch.Tensor,  # (B, M, R) pruned slots
    ) -> torch.Tensor:
        """Goal tokens (B, M, d); constant over a rollout, so a planner caches them."""
        goals = self.encode_graphs(presence, attributes, pair_features, relations)
        return self.goal_projection(goals) + self.type_embedding[GOAL_TYPE]

    def encode_states(
        self,
        graph_embeddings: torch.Tensor,  # (B, H, d) from encode_graphs
        history_poses_relative: torch.Tensor,  # (B, H, 4, 4) X_t^-1 X_{t-j}
    ) -> torch.Tensor:
        """History state tokens (B, H, d): fused SG + pose, with temporal embeddings."""
        pose = self.pose_encoder(self.pose_features(history_poses_relative))
        state = self.state_fusion(torch.cat([graph_embeddings, pose], -1))  # (B, H, d)
        return state + self.temporal_embedding + self.type_embedding[HISTORY_TYPE]

    def pose_features(self, history_poses_relative: torch.Tensor) -> torch.Tensor:
        """(B, H, 4, 4) relative poses -> the pose encoder's (B, H, 9) input:
        normalised translation (mm) + 6-D rotation, in the network dtype."""
        translation_mm = history_poses_relative[..., :3, 3] * 1e3
        translation = (
            translation_mm - self.history_translation_mm_mean
        ) / self.history_translation_mm_std
        features = torch.cat(
            [translation, rotation_to_6d(history_poses_relative[..., :3, :3])], -1
        )
        return features.to(self.dtype)

    def encode_action(self, action: torch.Tensor) -> torch.Tensor:
        """6-D action (B, 6) [mm, rad] -> action token (B, 1, d)."""
        token = self.action_encoder(self.action_features(action))
        return (token + self.type_embedding[ACTION_TYPE])[:, None]

    def action_features(self, action: torch.Tensor) -> torch.Tensor:
        """(B, 6) action [mm, rad] -> the action encoder's normalised input."""
        return ((action - self.action_mean) / self.action_std).to(self.dtype)

    # ---- one chunk ----------------------------------------------------------------
    def predict(
        self,
        state_tokens: torch.Tensor,  # (B, H, d)
        history_mask: torch.Tensor,  # (B, H) bool, True = real entry
        action: torch.Tensor,  # (B, 6)
        goal_tokens: torch.Tensor,  # (B, M, d)
        goal_mask: torch.Tensor,  # (B, M) bool, True = real goal
    ) -> dict[str, torch.Tensor]:
        """K predicted (SG, Delta pose) pairs; see ``forward`` for the outputs."""
        B = state_tokens.shape[0]
        tokens = torch.cat(
            [state_tokens, self.encode_action(action), goal_tokens], 1
        )  # (B, H + 1 + M, d)
        keep = torch.cat(
            [
                history_mask.bool(),
                torch.ones(B, 1, dtype=torch.bool, device=tokens.device),
                goal_mask.bool(),
            ],
            1,
        )  # (B, H + 1 + M)
        padding = ~keep
        memory = self.encoder(tokens, src_key_padding_mask=padding)  # (B, T, d)
        queries = self.queries.expand(B, -1, -1)  # (B, K, d)
        decoded = self.decoder(
            queries, memory, memory_key_padding_mask=padding
        )  # (B, K, d)
        return self._heads(decoded)

    def _heads(self, decoded: torch.Tensor) -> dict[str, torch.Tensor]:
        decoded = decoded.to(self.pose_head.weight.dtype)  # heads stay fp32
        # Under bf16 autocast too (training): their products would round to bf16.
        with torch.autocast(decoded.device.type, enabled=False):
            return self.outputs_from_heads(
                *(head(decoded) for head in self.output_heads())
            )

    def outputs_from_heads(
        self,
        presence: torch.Tensor,  # (B, K, N) logits
        attributes: torch.Tensor,  # (B, K, N * A) normalised
        pairs: torch.Tensor,  # (B, K, P * F) normalised
        relations: torch.Tensor,  # (B, K, R) logits
        pose: torch.Tensor,  # (B, K, 9) normalised translation + 6-D rotation
    ) -> dict[str, torch.Tensor]:
        """The output heads' raw values (``output_heads`` order) -> predictions."""
        c = self.config
        B, K, _ = pose.shape
        attributes = attributes.float().view(B, K, c.num_nodes, -1)
        pairs = pairs.float().view(B, K, c.num_pairs, -1)
        pose = pose.float()
        translation_mm = (
            pose[..., :3] * self.future_translation_mm_std
            + self.future_translation_mm_mean
        )  # (B, K, 3)
        rotation = rotation_from_6d(pose[..., 3:] + self.identity_6d)  # (B, K, 3, 3)
        return {
            "presence_logits": presence.float(),  # (B, K, N)
            "attributes": attributes * self.attributes_std + self.attributes_mean,
            "pair_features": pairs * self.pair_features_std + self.pair_features_mean,
            "relation_logits": relations.float(),  # (B, K, R)
            "translation_mm": translation_mm,
            "rotation": rotation,
            "delta": pose_from_parts(translation_mm * 1e-3, rotation),  # (B, K, 4, 4)
        }

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Predict one chunk from a batch of samples (data.torch_dataset layout).

        The batch's relations (history_relations, goal_relations) must already be in
        the model's pruned layout (``model_relations``; learning.dataset does it).

        Returns, per sample and future step k = 1..K (physical units, float32):
            presence_logits (B, K, N), attributes (B, K, N, A), pair_features
            (B, K, P, F), relation_logits (B, K, R), translation_mm (B, K, 3),
            rotation (B, K, 3, 3), delta (B, K, 4, 4) = Delta X_{t->t+k} (metres).
        Future poses in C (X_CP, as the batch's) are
        ``batch["current_pose"][:, None] @ delta``.
        """
        graphs = self.encode_graphs(
            batch["history_presence"],
            batch["history_attributes"],
            batch["history_pair_features"],
            batch["history_relations"],
        )  # (B, H, d)
        current = batch["current_pose"].float()
        # The pose algebra in float32, under bf16 autocast too (as at inference).
        with torch.autocast(current.device.type, enabled=False):
            relative = relative_poses(
                current, batch["history_poses"].float()
            )  # (B, H, 4, 4)
        states = self.encode_states(graphs, relative)
        goals = self.encode_goals(
            batch["goal_presence"],
            batch["goal_attributes"],
            batch["goal_pair_features"],
            batch["goal_relations"],
        )  # (B, M, d)
        return self.predict(
            states, batch["history_mask"], batch["action"], goals, batch["goal_mask"]
        )
