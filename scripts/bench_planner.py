"""Time one worst-case planning iteration on ONE CPU thread.

Worst case (paper configuration): C = 8 branches, none ends early, 300 states =
30 chunks of K = 10.  The model has random weights (timing only) with its presence
bias raised so that no predicted state is empty, the skin accepts every pose and
tau = -1, so every branch runs to the imagination limit.

Printed, as medians over repeats measured in the same run:
- paper preset (d = 384, 4 + 4 layers): the planner (``planning.planner.plan`` with
  ``WorldModelImaginer``: goal tokens once, SG embeddings of predicted states once,
  weights converted to bf16 once, the model run through
  ``learning.fast_predict.FastPredictor``) against a naive fp32 loop that calls the
  full model forward on every chunk (re-encoding history and goals each time); the
  ratio and the planner's time per iteration (goals: <= 0.4x, <= 500 ms), and the
  same planner through the model's own modules (``fast=False``) for comparison;
- small preset: the planner's ms per iteration, fp32 and bf16 (goal <= 100 ms),
  and the same layers at width 8: the cost of the calls alone, with next to no
  arithmetic.

Each planner keeps one imaginer over the repeats (as the evaluation and the closed
loop do), so its goal tokens and packed weights are made once, outside the timing;
each repeat runs every variant once, in turn.

The bf16 goals assume a CPU with AMX (bf16 tile products); the first line says
whether this one has it.  Without AMX or AVX512-BF16, bf16 is emulated and slower
than fp32; with AVX512-BF16 alone (native bf16 dot products) bf16 weights measured
0.41-0.44x the fp32 planner's time (paper preset).  The fp32 planner is about as
fast as the naive loop: with H = K every chunk's history is all new predictions,
so there is little to reuse but the goal tokens.

  OMP_NUM_THREADS=1 python scripts/bench_planner.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch

from sono_drake.data.samples import encode_actions
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.learning.config import model_config_for
from sono_drake.learning.precision import bf16_support
from sono_drake.learning.world_model import WorldModel
from sono_drake.planning.planner import (
    PlannerConfig,
    PlanningProblem,
    WorldModelImaginer,
    plan,
)

H = K = 10
M = 3
C = 8
CHUNKS = 30


def shipped_relations() -> int:
    """The pruned relation slots of the shipped checkpoint (its dataset's): the
    model timed has the shipped model's output shape."""
    from sono_drake.learning.checkpoint import (
        read_checkpoint_info,
        shipped_checkpoint_dir,
    )

    return len(
        read_checkpoint_info(shipped_checkpoint_dir())["relation_slots"]["pruned"]
    )


RELATIONS = shipped_relations()


class AnySkin:
    """Every pose valid; start candidates along the probe's x-y plane."""

    def valid_poses(self, X_CP, skin_band_m, tilt_tolerance_rad):
        return np.ones(len(X_CP), bool)

    def tangent_directions(self, X_CP, count):
        angles = 2 * np.pi * np.arange(count) / count
        return np.stack([np.cos(angles), np.sin(angles), np.zeros(count)], 1)


def make_model(preset: str, **overrides) -> WorldModel:
    torch.manual_seed(0)
    config = model_config_for(preset, DEFAULT_SCHEMA, RELATIONS, H, K, M, **overrides)
    model = WorldModel(config, DEFAULT_SCHEMA, list(range(RELATIONS))).eval()
    with torch.no_grad():
        model.presence_head.bias.fill_(5.0)  # every node present: no early end
    return model


def make_problem(rng: np.random.Generator) -> PlanningProblem:
    schema = DEFAULT_SCHEMA
    history = GraphBatch.empty(H, schema)
    history.presence[:] = 1.0
    history.attributes[:] = rng.uniform(0, 1, history.attributes.shape)
    goals = GraphBatch.empty(M, schema)
    goals.presence[:] = 1.0
    poses = np.repeat(np.eye(4)[None], H, 0)
    poses[:, 0, 3] = np.arange(H) * 0.004
    return PlanningProblem(
        history_presence=history.presence,
        history_attributes=history.attributes,
        history_pair_features=history.pair_features,
        history_relations=history.relations,
        history_poses=poses,
        history_mask=np.ones(H, bool),
        goals=goals,
        last_action=np.array([4.0, 0, 0, 0, 0, 0]),
        skin=AnySkin(),
        goal_key="bench",
    )


def planner_iteration(imaginer: WorldModelImaginer, problem) -> float:
    """One planning iteration with an imaginer that persists across iterations, as
    in use (the evaluation and the closed loop keep one per model)."""
    imaginer.batch_sizes = []
    start = time.perf_counter()
    (result,) = plan([problem], imaginer, tau=-1.0, config=PlannerConfig(), seed=0)
    seconds = time.perf_counter() - start
    assert len(imaginer.batch_sizes) == CHUNKS and min(imaginer.batch_sizes) == C
    assert all(len(b.poses) == CHUNKS * K for b in result.branches)
    return seconds


@torch.no_grad()
def naive_iteration(model, problem) -> float:
    """fp32, full forward per chunk, nothing cached (the baseline)."""
    slots = torch.as_tensor(model.relation_slots)

    def rep(a):
        return torch.from_numpy(np.asarray(a, np.float32))[None].repeat(
            (C,) + (1,) * np.asarray(a).ndim
        )

    goals = problem.goals
    batch = {
        "history_presence": rep(problem.history_presence),
        "history_attributes": rep(problem.history_attributes),
        "history_pair_features": rep(problem.history_pair_features),
        "history_relations": rep(problem.history_relations)[..., slots],
        "history_poses": rep(problem.history_poses),
        "history_mask": torch.ones(C, H, dtype=torch.bool),
        "current_pose": rep(problem.current_pose),
        "action": rep(problem.last_action),
        "goal_presence": rep(goals.presence),
        "goal_attributes": rep(goals.attributes),
        "goal_pair_features": rep(goals.pair_features),
        "goal_relations": rep(goals.relations)[..., slots],
        "goal_mask": torch.ones(C, M, dtype=torch.bool),
    }
    start = time.perf_counter()
    for _ in range(CHUNKS):
        out = model(batch)
        presence = (out["presence_logits"] > 0).float()
        poses = batch["current_pose"][:, None].double() @ out["delta"].double()
        batch["history_presence"] = presence
        batch["history_attributes"] = out["attributes"] * presence[..., None]
        batch["history_pair_features"] = out["pair_features"]
        batch["history_relations"] = (out["relation_logits"] > 0).float()
        batch["history_poses"] = poses.float()
        batch["current_pose"] = poses[:, -1].float()
        A = torch.linalg.inv(poses[:, -2]) @ poses[:, -1]
        batch["action"] = torch.from_numpy(encode_actions(A.numpy())).float()
    return time.perf_counter() - start


def interleaved_medians(functions: dict, repeats: int) -> dict:
    """{name: median seconds}: each repeat runs every function once, in turn, so
    they all see the same machine state (a shared CPU's speed drifts)."""
    for function in functions.values():
        function()  # warm-up
    times: dict = {name: [] for name in functions}
    for _ in range(repeats):
        for name, function in functions.items():
            times[name].append(function())
    return {name: float(np.median(t)) for name, t in times.items()}


def planners(models: dict, problem) -> dict:
    """{name: timed iteration} with one persistent imaginer per planner."""
    out = {}
    for name, (model, fast) in models.items():
        imaginer = WorldModelImaginer(model, fast=fast)
        out[name] = lambda imaginer=imaginer: planner_iteration(imaginer, problem)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="interleaved repeats; medians are printed (default 5; one torch "
        "thread, so run with OMP_NUM_THREADS=1)",
    )
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    torch.set_num_threads(1)
    problem = make_problem(np.random.default_rng(0))
    # bf16 pays only where the CPU multiplies bf16 natively (AMX, AVX512-BF16);
    # elsewhere it is emulated and several times slower than fp32.
    print(f"CPU: {torch.backends.cpu.get_cpu_capability()}, bf16: {bf16_support()}")

    paper = make_model("paper")
    paper_bf16 = copy.deepcopy(paper).cast_weights_(torch.bfloat16)
    timed = planners(
        {
            "fp32": (paper, True),
            "bf16": (paper_bf16, True),
            "modules": (paper_bf16, False),
        },
        problem,
    )
    timed["naive"] = lambda: naive_iteration(paper, problem)
    t = interleaved_medians(timed, args.repeats)
    naive = t["naive"]
    print(
        f"paper preset, C={C}, {CHUNKS} chunks x K={K}, 1 thread, median of "
        f"{args.repeats} (interleaved):"
    )
    print(f"  naive fp32 per-chunk loop     {1e3 * naive:8.1f} ms per iteration")
    print(
        f"  planner fp32                  {1e3 * t['fp32']:8.1f} ms "
        f"({t['fp32'] / naive:.2f}x)"
    )
    print(
        f"  planner bf16 weights          {1e3 * t['bf16']:8.1f} ms "
        f"({t['bf16'] / naive:.2f}x)   goal <= 0.40x and <= 500 ms"
    )
    print(
        f"  (bf16 through the modules     {1e3 * t['modules']:8.1f} ms "
        f"({t['modules'] / naive:.2f}x): without FastPredictor)"
    )

    small = make_model("small")
    small_bf16 = copy.deepcopy(small).cast_weights_(torch.bfloat16)
    # The small preset's layers at width 8: its operations with next to no
    # arithmetic, i.e. the per-call floor of this structure in eager PyTorch.
    skeleton = make_model("small", d_model=8, feedforward=8, sg_element_width=2)
    timed = planners(
        {
            "fp32": (small, True),
            "bf16": (small_bf16, True),
            "modules": (small_bf16, False),
            "skeleton": (skeleton, True),
        },
        problem,
    )
    t = interleaved_medians(timed, args.repeats)
    print(
        f"small preset: planner fp32 {1e3 * t['fp32']:.1f} ms, bf16 weights "
        f"{1e3 * t['bf16']:.1f} ms per worst-case iteration (goal <= 100 ms; bf16 "
        f"through the modules {1e3 * t['modules']:.1f} ms)"
    )
    print(
        f"  the same layers at width 8 (per-call floor): {1e3 * t['skeleton']:.1f} ms"
    )


if __name__ == "__main__":
    main()
