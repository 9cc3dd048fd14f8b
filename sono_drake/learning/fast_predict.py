"""An inference-only ``WorldModel``: the planner's calls in fewer, faster operations.

The planner calls the model once per chunk on a handful of branches (C = 8 per
trial), where ``nn.TransformerDecoder``'s generic multi-head attention and the
module machinery spend about as long in Python and in re-laying-out weights as in
arithmetic.  ``FastPredictor`` runs the model's own parameters through a plain
pre-norm Transformer written with ``F.layer_norm``, ``F.scaled_dot_product_attention``
and one linear-layer helper, and reuses what does not depend on the input:

- the decoder's first self-attention block sees only the learned queries, so its
  output is computed once and broadcast to every batch row;
- the cross-attention keys and values of ALL decoder layers come from the same
  encoder memory, so they are one matrix product (the layers' K/V weights
  stacked), not one per layer;
- no key-padding mask is built when no token is padded (the planner's usual case);
- the five output heads are one matrix product;
- with bf16 weights (``WorldModel.cast_weights_``) on a build with oneDNN, every
  weight matrix is re-laid-out ONCE into oneDNN's blocked format (what AMX tiles
  read) and GELU is fused into the preceding product; plain ``F.linear``
  re-lays the weight out on every call, which costs more than the product at
  these sizes.  fp32 weights use ``F.linear`` (packing gains nothing there).

The same function as ``WorldModel.predict`` / ``encode_graphs`` / ``encode_states``
(fp32: equal to float rounding; bf16: to bf16 rounding), checked in
tests/learning/test_fast_predict.py with padded histories and goal sets.  Eval
mode only (dropout off); the parameters are read when it is built, so build it
after the weights are final (a later ``cast_weights_`` is noticed and re-read).
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

from sono_drake.learning.world_model import ACTION_TYPE, HISTORY_TYPE


def _norm(layer_norm: nn.LayerNorm):
    return (
        layer_norm.normalized_shape,
        layer_norm.weight,
        layer_norm.bias,
        (layer_norm.eps),
    )


@functools.cache
def packing_available() -> bool:
    """True when this torch build has oneDNN's packed linear (bf16 inference)."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        weight = torch.ones(4, 8, dtype=torch.bfloat16)
        packed = torch.ops.mkldnn._reorder_linear_weight(weight, 2)
        out = torch.ops.mkldnn._linear_pointwise(
            torch.ones(2, 8, dtype=torch.bfloat16), packed, None, "none", [], ""
        )
        return bool((out == 8).all())
    except (RuntimeError, AttributeError):
        return False


class _Linear:
    """y = x W^T + b, optionally followed by exact GELU; packed when asked."""

    __slots__ = ("weight", "bias", "packed")

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None, pack: bool):
        self.weight, self.bias = (
            weight.detach(),
            (None if bias is None else bias.detach()),
        )
        self.packed = (
            torch.ops.mkldnn._reorder_linear_weight(self.weight, 128) if pack else None
        )

    def __call__(self, x: torch.Tensor, gelu: bool = False) -> torch.Tensor:
        if self.packed is not None:
            if gelu:
                return torch.ops.mkldnn._linear_pointwise(
                    x, self.packed, self.bias, "gelu", [], "none"
                )
            return torch.ops.mkldnn._linear_pointwise(
                x, self.packed, self.bias, "none", [], ""
            )
        y = F.linear(x, self.weight, self.bias)
        return F.gelu(y) if gelu else y


class FastPredictor:
    """``predict``, ``encode_graphs`` and ``encode_states`` of a ``WorldModel`` in
    eval mode; arguments and outputs as the model's methods of those names.

    Args:
        pack: "auto" (oneDNN packed weights when they are bf16 and the build has
            it), True (bf16 weights required) or False (``F.linear`` throughout).
    """

    def __init__(self, model, pack: bool | str = "auto"):
        if model.training:
            raise ValueError("FastPredictor needs the model in eval mode")
        if pack not in ("auto", True, False):
            raise ValueError(f"pack must be 'auto', True or False: {pack!r}")
        self.model = model
        self.heads = model.config.heads
        self.pack_request = pack
        self._build()

    # ---- parameters ---------------------------------------------------------------
    def _build(self) -> None:
        """Read the model's parameters (again when their dtype has changed)."""
        model = self.model
        self.dtype = model.dtype
        bf16 = self.dtype == torch.bfloat16
        if self.pack_request is True and not (bf16 and packing_available()):
            raise ValueError("packed weights need bf16 weights and oneDNN")
        self.pack = bool(self.pack_request) and bf16 and packing_available()
        self.encoder_layers = [self._encoder_layer(m) for m in model.encoder.layers]
        self.decoder_layers = [self._decoder_layer(m) for m in model.decoder.layers]
        self.encoder_norm = _norm(model.encoder.norm)
        self.decoder_norm = _norm(model.decoder.norm)
        d = model.config.d_model
        # Cross-attention K / V weights of every decoder layer, stacked: one
        # product with the memory gives all layers' keys and values.
        cross = [m.multihead_attn for m in model.decoder.layers]
        self.memory_kv = self._linear(
            torch.cat([a.in_proj_weight[d:] for a in cross]),
            torch.cat([a.in_proj_bias[d:] for a in cross]),
        )
        graph = model.graph_encoder
        self.node_mlp = self._mlp(graph.node_mlp)
        self.pair_mlp = self._mlp(graph.pair_mlp)
        self.graph_project = self._mlp(graph.project)
        self.pose_encoder = self._mlp(model.pose_encoder)
        self.state_fusion = self._mlp(model.state_fusion)
        self.action_encoder = self._mlp(model.action_encoder)
        # The five fp32 output heads as one product (split after it).
        heads = model.output_heads()
        self.heads_linear = self._linear(
            torch.cat([h.weight for h in heads]), torch.cat([h.bias for h in heads])
        )
        self.head_widths = [h.out_features for h in heads]
        self._first_block: torch.Tensor | None = None

    def _linear(self, weight: torch.Tensor, bias: torch.Tensor | None) -> _Linear:
        """Packed when packing is on and the weight is bf16 (the output heads stay
        fp32 under cast_weights_ and use F.linear)."""
        return _Linear(weight, bias, self.pack and weight.dtype == torch.bfloat16)

    def _module(self, module: nn.Linear) -> _Linear:
        return self._linear(module.weight, module.bias)

    def _mlp(self, mlp: nn.Sequential) -> tuple[_Linear, _Linear]:
        """Linear -> GELU -> [dropout] -> Linear (MLP and the SG projection)."""
        first, activation, second = mlp[0], mlp[1], mlp[-1]
        if not isinstance(activation, nn.GELU) or activation.approximate != "none":
            raise ValueError("FastPredictor needs exact-GELU MLPs")
        return self._module(first), self._module(second)

    def _encoder_layer(self, layer: nn.TransformerEncoderLayer) -> dict:
        _check_layer(layer)
        attention, module = layer.self_attn, self._module
        return {
            "norm1": _norm(layer.norm1),
            "qkv": self._linear(attention.in_proj_weight, attention.in_proj_bias),
            "out": module(attention.out_proj),
            "norm2": _norm(layer.norm2),
            "ff1": module(layer.linear1),
            "ff2": module(layer.linear2),
        }

    def _decoder_layer(self, layer: nn.TransformerDecoderLayer) -> dict:
        _check_layer(layer)
        d = layer.self_attn.embed_dim
        attention, cross, module = layer.self_attn, layer.multihead_attn, self._module
        return {
            "norm1": _norm(layer.norm1),
            "qkv": self._linear(attention.in_proj_weight, attention.in_proj_bias),
            "out": module(attention.out_proj),
            "norm2": _norm(layer.norm2),
            "q": self._linear(cross.in_proj_weight[:d], cross.in_proj_bias[:d]),
            "cross_out": module(cross.out_proj),
            "norm3": _norm(layer.norm3),
            "ff1": module(layer.linear1),
            "ff2": module(layer.linear2),
        }

    def _current(self) -> None:
        if self.model.dtype != self.dtype:  # cast_weights_ after construction
            self._build()

    # ---- blocks -------------------------------------------------------------------
    @staticmethod
    def _run_mlp(mlp: tuple[_Linear, _Linear], x: torch.Tensor) -> torch.Tensor:
        return mlp[1](mlp[0](x, gelu=True))

    def _split(self, x: torch.Tensor, parts: int) -> torch.Tensor:
        """(B, T, parts * d) -> (parts, B, heads, T, d / heads)."""
        B, T, width = x.shape
        head = width // (parts * self.heads)
        return x.view(B, T, parts, self.heads, head).permute(2, 0, 3, 1, 4)

    @staticmethod
    def _merge(x: torch.Tensor) -> torch.Tensor:
        """(B, heads, T, head) -> (B, T, heads * head)."""
        B, h, T, head = x.shape
        return x.transpose(1, 2).reshape(B, T, h * head)

    def _self_attention(self, x, layer, mask) -> torch.Tensor:
        q, k, v = self._split(layer["qkv"](x), 3)
        return layer["out"](
            self._merge(F.scaled_dot_product_attention(q, k, v, attn_mask=mask))
        )

    def _first_self_attention(self) -> torch.Tensor:
        """queries + SA(LN(queries)) of decoder layer 1: (K, d), input-independent."""
        if self._first_block is None:
            queries = self.model.queries.detach()[None]
            layer = self.decoder_layers[0]
            self._first_block = (
                queries
                + self._self_attention(
                    F.layer_norm(queries, *layer["norm1"]), layer, None
                )
            )[0]
        return self._first_block

    # ---- the model's inference methods ----------------------------------------------
    @torch.inference_mode()
    def encode_graphs(self, presence, attributes, pair_features, relations):
        """``WorldModel.encode_graphs``: SG embeddings (..., d), physical units in."""
        self._current()
        model = self.model
        node_in, pair_in = model.graph_encoder.inputs(
            *model.normalised_graphs(presence, attributes, pair_features, relations)
        )
        node = self._run_mlp(self.node_mlp, node_in)  # (..., N, e)
        pair = self._run_mlp(self.pair_mlp, pair_in)  # (..., P, e)
        flat = torch.cat([node.flatten(-2), pair.flatten(-2)], -1)
        return self._run_mlp(self.graph_project, flat)  # (..., d)

    @torch.inference_mode()
    def encode_states(self, graph_embeddings, history_poses_relative):
        """``WorldModel.encode_states``: history state tokens (B, H, d)."""
        self._current()
        model = self.model
        pose = self._run_mlp(
            self.pose_encoder, model.pose_features(history_poses_relative)
        )
        state = self._run_mlp(
            self.state_fusion, torch.cat([graph_embeddings, pose], -1)
        )
        return state + model.temporal_embedding + model.type_embedding[HISTORY_TYPE]

    @torch.inference_mode()
    def predict(
        self,
        state_tokens: torch.Tensor,  # (B, H, d)
        history_mask: torch.Tensor,  # (B, H) bool, True = real entry
        action: torch.Tensor,  # (B, 6)
        goal_tokens: torch.Tensor,  # (B, M, d)
        goal_mask: torch.Tensor,  # (B, M) bool, True = real goal
    ) -> dict[str, torch.Tensor]:
        """``WorldModel.predict``: K predicted (SG, Delta pose) pairs."""
        self._current()
        model = self.model
        B = state_tokens.shape[0]
        action_token = self._run_mlp(self.action_encoder, model.action_features(action))
        action_token = (action_token + model.type_embedding[ACTION_TYPE])[:, None]
        x = torch.cat([state_tokens, action_token, goal_tokens], 1)
        keep = torch.cat(
            [history_mask.bool(), torch.ones(B, 1, dtype=torch.bool), goal_mask.bool()],
            1,
        )  # (B, T)
        # SDPA's boolean mask: True = attend; None when nothing is padded.
        mask = None if bool(keep.all()) else keep[:, None, None, :]
        for layer in self.encoder_layers:
            x = x + self._self_attention(F.layer_norm(x, *layer["norm1"]), layer, mask)
            h = F.layer_norm(x, *layer["norm2"])
            x = x + layer["ff2"](layer["ff1"](h, gelu=True))
        memory = F.layer_norm(x, *self.encoder_norm)  # (B, T, d)

        L = len(self.decoder_layers)
        # (2L, B, heads, T, head): layer l's keys at 2l, values at 2l + 1.
        keys_values = self._split(self.memory_kv(memory), 2 * L)
        y = self._first_self_attention().expand(B, -1, -1)
        for index, layer in enumerate(self.decoder_layers):
            if index:
                h = F.layer_norm(y, *layer["norm1"])
                y = y + self._self_attention(h, layer, None)
            q = self._split(layer["q"](F.layer_norm(y, *layer["norm2"])), 1)[0]
            attended = F.scaled_dot_product_attention(
                q, keys_values[2 * index], keys_values[2 * index + 1], attn_mask=mask
            )
            y = y + layer["cross_out"](self._merge(attended))
            h = F.layer_norm(y, *layer["norm3"])
            y = y + layer["ff2"](layer["ff1"](h, gelu=True))
        decoded = F.layer_norm(y, *self.decoder_norm).to(self.heads_linear.weight.dtype)
        raw = self.heads_linear(decoded).split(self.head_widths, -1)
        return model.outputs_from_heads(*raw)


def _check_layer(layer) -> None:
    """The architecture this file re-implements: pre-norm, GELU, batch-first."""
    activation = getattr(layer, "activation", None)
    if not (layer.norm_first and activation in (F.gelu, "gelu")):
        raise ValueError("FastPredictor needs pre-norm GELU Transformer layers")
    if not layer.self_attn.batch_first or layer.self_attn.in_proj_weight is None:
        raise ValueError("FastPredictor needs batch-first packed-projection attention")
