"""Benchmark: McapLog write time for one simulated minute of a navigation run.

Prints the median wall time over ``--runs`` of writing ``--minutes`` simulated
minutes with this message mix per minute (2,070 messages, about the rate a run
logs):

  5 Hz   /tf (world -> B, world -> P, P -> image), /probe/pose, /probe/pose_desired,
         /probe/wrench, /arm/joint_states (7 joints)                  1,500
  2 Hz   /us/sector (256 x 256 rgb8), /anatomy_graph/observed            240
  0.5 Hz /planner/timing, /planner/status, /scene/plan (8 branches of
         10 points), 7 /anatomy_graph/imagined per tick, /log            330

plus the phantom mesh (10,000 vertices, 20,000 triangles) once.  The inputs are
built before the clock starts, so the figure is the logging cost alone.

Usage: python scripts/bench_log.py [--minutes 1] [--runs 3]
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def write_minutes(path: Path, minutes: float, inputs: dict) -> int:
    from sono_drake.logs.mcap_io import McapLog, lines_entity, mesh_entity

    steps = int(round(minutes * 60 * 5))  # 5 Hz base rate
    with McapLog(path, {"bench": {"minutes": str(minutes)}}) as log:
        log.scene_update(
            "/scene/phantom",
            0.0,
            [mesh_entity("phantom", "B", *inputs["mesh"], (1.0, 0.8, 0.7, 0.6))],
        )
        for k in range(steps):
            t = 0.2 * k
            X = inputs["poses"][k % len(inputs["poses"])]
            log.frame_transforms(
                t, [("world", "B", X), ("world", "P", X), ("P", "image", X)]
            )
            log.pose("/probe/pose", t, "world", X)
            log.pose("/probe/pose_desired", t, "world", X)
            log.json("/probe/wrench", t, inputs["wrench"])
            log.joint_states(t, inputs["joints"], inputs["q"], inputs["q"], inputs["q"])
            if k % 5 in (0, 2):  # 2 Hz
                log.raw_image("/us/sector", t, "image", inputs["sector"])
                log.json("/anatomy_graph/observed", t, inputs["observed"])
            if k % 10 == 0:  # 0.5 Hz
                log.json("/planner/timing", t, inputs["timing"])
                log.json("/planner/status", t, inputs["status"])
                log.scene_update(
                    "/scene/plan",
                    t,
                    [lines_entity("plan", "world", *inputs["plan"], 0.002)],
                    deletions_all=True,
                )
                for step in range(1, 8):
                    log.json(
                        "/anatomy_graph/imagined",
                        t,
                        dict(inputs["observed"], branch=0, step=step),
                    )
                log.log(t, "info", "planner", "plan released")
    return steps


def make_inputs() -> dict:
    from sono_drake.graph.anatomy_graph import AnatomyGraph
    from sono_drake.logs.schemas import graph_message

    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (50, 1, 1))
    poses[:, :3, 3] = rng.normal(size=(50, 3))
    graph = graph_message(AnatomyGraph.empty())
    return {
        "mesh": (rng.random((10_000, 3)), rng.integers(0, 10_000, (20_000, 3))),
        "poses": poses,
        "wrench": {
            "force_n": [0.1, 0.2, 6.0],
            "torque_nm": [0.0, 0.0, 0.0],
            "normal_force_n": 6.0,
            "normal_force_sensed_n": 6.1,
            "force_desired_n": 6.0,
            "force_band_n": [5.0, 7.0],
            "tracking_error_mm": 1.2,
            "coupled": True,
            "handle_contact": False,
            "handle_force_n": [0.0, 0.0, 0.0],
            "handle_normal_force_n": 0.0,
            "patch_offset_mm": 2.5,
        },
        "joints": [f"iiwa_joint_{j}" for j in range(1, 8)],
        "q": rng.normal(size=7),
        "sector": rng.integers(0, 255, (256, 256, 3), np.uint8),
        "observed": {"coupled": True, "graph": graph, "d_goal": 0.4},
        "timing": {
            "tick": 0,
            "plan_time_s": 0.0,
            "release_time_s": 0.2,
            "compute_ms": 150.0,
            "status": "GOAL_REACHED",
            "branches": 8,
            "reaching": 2,
            "chosen_length_mm": 42.0,
        },
        "status": {
            "mode": "executing",
            "actions": 3,
            "d_goal": 0.4,
            "tau": 0.1,
            "target": "gallbladder",
        },
        "plan": (
            [rng.normal(size=(10, 3)) for _ in range(8)],
            [(0.0, 1.0, 0.0, 1.0)] * 8,
        ),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--minutes",
        type=float,
        default=1.0,
        help="simulated minutes logged (default 1)",
    )
    parser.add_argument(
        "--runs", type=int, default=3, help="runs; the median is printed (default 3)"
    )
    args = parser.parse_args(argv)
    if not args.minutes > 0 or args.runs < 1:
        parser.error("--minutes must be > 0 and --runs >= 1")
    inputs = make_inputs()
    seconds = []
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "bench.mcap"
        for _ in range(args.runs):
            start = time.perf_counter()
            write_minutes(path, args.minutes, inputs)
            seconds.append(time.perf_counter() - start)
        size_mb = path.stat().st_size / 1e6
    print(
        f"machine: {platform.processor() or platform.machine()}, "
        f"{args.runs} runs, {size_mb:.1f} MB per log"
    )
    median_ms = 1e3 * float(np.median(seconds)) / args.minutes
    print(f"{median_ms:.0f} ms wall per simulated minute")


if __name__ == "__main__":
    main()
