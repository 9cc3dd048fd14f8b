"""Benchmark: world-model training throughput and inference latency, both presets.

Prints, measured in the same run on random batches of the dataset layout (H = K =
10, M = 3, the default schema, all 105 relation slots):
- training samples/s (forward + loss + backward + AdamW step, batch 32) in fp32
  and with bf16 autocast;
- inference ms per chunk (one forward pass, K = 10 predicted SG-pose pairs) at
  batch 8 in fp32, bf16 autocast, and bf16 WEIGHTS converted once
  (``WorldModel.cast_weights_``), with the bf16-weights / fp32 ratio (goal
  <= 0.5 on CPUs with AMX) and the bf16-weights deviation from fp32 (documented
  tolerance, tests/learning/test_world_model.py: presence probability 0.02,
  translation 0.05 training std, rotation 2.5 deg);
- the same forward pass through ``learning.fast_predict.FastPredictor`` (the
  planner's path), fp32 and bf16 weights, with its bf16 deviation from fp32.
Medians over repeats; the machine is shared, so compare ratios within one run.
On a CPU without AMX, bf16 is emulated and slow: the planner keeps fp32 there.

Usage: python scripts/bench_world_model.py [--threads 1] [--presets small paper]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.learning.config import PRESETS, LossConfig, model_config_for
from sono_drake.learning.dataset import model_batch
from sono_drake.learning.fast_predict import FastPredictor
from sono_drake.learning.losses import world_model_loss
from sono_drake.learning.precision import bf16_support
from sono_drake.learning.random_batch import random_batch
from sono_drake.learning.world_model import WorldModel, relative_poses

SLOTS = list(range(DEFAULT_SCHEMA.num_relations))
# Translation statistics of the synthetic cohort's normalization.json (mm).
NORMALIZATION = {
    "future_translation_mm": {"mean": [0.1, -8.8, 0.0], "std": [6.9, 6.3, 1.8]},
}


def make_model(preset: str) -> WorldModel:
    torch.manual_seed(0)
    config = model_config_for(preset, DEFAULT_SCHEMA, len(SLOTS), 10, 10, 3)
    return WorldModel(config, DEFAULT_SCHEMA, SLOTS, NORMALIZATION)


def time_calls(functions: dict, repeats: int, warmup: int) -> dict[str, float]:
    """Median seconds of one call of each function, calls interleaved round-robin
    so that load from other processes hits every variant alike."""
    for _ in range(warmup):
        for function in functions.values():
            function()
    times: dict[str, list[float]] = {name: [] for name in functions}
    for _ in range(repeats):
        for name, function in functions.items():
            start = time.perf_counter()
            function()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def training_rates(preset: str, batch_size: int, repeats: int) -> dict[str, float]:
    """Training samples/s in fp32 and with bf16 autocast."""
    batch = model_batch(random_batch(batch=batch_size, seed=1), SLOTS)
    steps = {}
    for name, bf16 in (("fp32", False), ("bf16_autocast", True)):
        model = make_model(preset).train()
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)

        def step(model=model, optimizer=optimizer, bf16=bf16) -> None:
            with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
                output = model(batch)
            loss, _ = world_model_loss(output, batch, model, LossConfig())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

        steps[name] = step
    seconds = time_calls(steps, repeats, warmup=2)
    return {name: batch_size / value for name, value in seconds.items()}


def deviation(reference: dict, fast: dict, model: WorldModel) -> dict[str, float]:
    p = torch.sigmoid(reference["presence_logits"])
    q = torch.sigmoid(fast["presence_logits"])
    std = model.future_translation_mm_std
    t = (reference["translation_mm"] - fast["translation_mm"]).abs() / std
    E = reference["rotation"].transpose(-1, -2) @ fast["rotation"]
    cos = ((E.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return {
        "presence": float((p - q).abs().max()),
        "translation_std": float(t.max()),
        "rotation_deg": float(torch.rad2deg(torch.arccos(cos)).max()),
    }


def fast_forward(predictor: FastPredictor, batch: dict) -> dict:
    """``WorldModel.forward`` with the encoders and the chunk through predictor."""
    model = predictor.model
    graphs = predictor.encode_graphs(
        batch["history_presence"],
        batch["history_attributes"],
        batch["history_pair_features"],
        batch["history_relations"],
    )
    relative = relative_poses(batch["current_pose"], batch["history_poses"])
    goals = model.encode_goals(
        batch["goal_presence"],
        batch["goal_attributes"],
        batch["goal_pair_features"],
        batch["goal_relations"],
    )
    return predictor.predict(
        predictor.encode_states(graphs, relative),
        batch["history_mask"],
        batch["action"],
        goals,
        batch["goal_mask"],
    )


def inference(preset: str, repeats: int) -> tuple[dict[str, float], dict, dict]:
    """(ms per chunk of each variant, bf16-weights deviation from fp32, the same
    for FastPredictor with bf16 weights)."""
    batch = model_batch(random_batch(batch=8, seed=2), SLOTS)
    model = make_model(preset).eval()
    fast = make_model(preset).eval().cast_weights_(torch.bfloat16)

    def autocast_call():
        with torch.autocast("cpu", torch.bfloat16):
            return model(batch)

    fast_fp32, fast_bf16 = FastPredictor(model), FastPredictor(fast)
    with torch.inference_mode():
        seconds = time_calls(
            {
                "fp32": lambda: model(batch),
                "bf16_autocast": autocast_call,
                "bf16_weights": lambda: fast(batch),
                "fast_fp32": lambda: fast_forward(fast_fp32, batch),
                "fast_bf16": lambda: fast_forward(fast_bf16, batch),
            },
            repeats,
            warmup=3,
        )
        reference = model(batch)
        error = deviation(reference, fast(batch), model)
        fast_error = deviation(reference, fast_forward(fast_bf16, batch), model)
    ms = {name: value * 1e3 for name, value in seconds.items()}
    return ms, error, fast_error


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (default 1)"
    )
    parser.add_argument(
        "--presets",
        nargs="+",
        choices=sorted(PRESETS),
        default=["small", "paper"],
        help="default: small paper",
    )
    parser.add_argument(
        "--train-batch", type=int, default=32, help="training-step batch (default 32)"
    )
    parser.add_argument(
        "--repeats", type=int, default=30, help="timed calls; medians (default 30)"
    )
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.threads < 1 or args.train_batch < 1:
        parser.error("--repeats, --threads and --train-batch must be >= 1")
    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), CPU bf16: "
        f"{bf16_support()} (the planner keeps fp32 without AMX)"
    )
    for preset in args.presets:
        parameters = make_model(preset).num_parameters()
        train_repeats = max(3, args.repeats // (6 if preset == "paper" else 2))
        rates = training_rates(preset, args.train_batch, train_repeats)
        print(
            f"{preset:6s} {parameters / 1e6:5.2f} M parameters | training "
            f"(batch {args.train_batch}): fp32 {rates['fp32']:6.1f} samples/s, "
            f"bf16 autocast {rates['bf16_autocast']:6.1f} samples/s"
        )
        ms, d, fd = inference(preset, args.repeats)
        print(
            f"{preset:6s} inference ms per chunk (batch 8): fp32 {ms['fp32']:.2f}, "
            f"bf16 autocast {ms['bf16_autocast']:.2f}, bf16 weights "
            f"{ms['bf16_weights']:.2f} -> {ms['bf16_weights'] / ms['fp32']:.2f} x fp32 "
            f"(goal <= 0.5); bf16 deviation: presence {d['presence']:.4f}, "
            f"translation {d['translation_std']:.4f} std, rotation "
            f"{d['rotation_deg']:.2f} deg"
        )
        print(
            f"{preset:6s} through FastPredictor: fp32 {ms['fast_fp32']:.2f}, bf16 "
            f"weights {ms['fast_bf16']:.2f} -> {ms['fast_bf16'] / ms['fp32']:.2f} x "
            f"fp32; bf16 deviation: presence {fd['presence']:.4f}, translation "
            f"{fd['translation_std']:.4f} std, rotation {fd['rotation_deg']:.2f} deg"
        )


if __name__ == "__main__":
    main()
