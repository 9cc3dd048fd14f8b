"""McapRecorder: writes a navigation trial into an MCAP log while it runs."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from sono_drake.control.hybrid_force_position import STATUS_FIELDS, STATUS_INDEX
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.distance import batch_goal_distance
from sono_drake.imaging.render import label_image_rgb8
from sono_drake.logs.mcap_io import lines_entity, mesh_entity
from sono_drake.logs.schemas import graph_message

JOINT_NAMES = tuple(f"iiwa_joint_{i}" for i in range(1, 8))
CHOSEN_RGBA = (0.95, 0.2, 0.15, 1.0)
BRANCH_RGBA = (0.3, 0.6, 1.0, 0.6)
PHANTOM_RGBA = (0.93, 0.78, 0.68, 0.45)
# The sector image's frame in the probe frame at which it was sliced: +x = +x_P,
# +y = +z_P (depth), +z = -y_P (docs/logs.md, Frames).
X_P_IMAGE = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])


class McapRecorder(LeafSystem):
    """Publishes the trial's signals to an open ``logs.mcap_io.McapLog``.

    Input ports:
      body_poses           abstract vector of RigidTransform (the plant's)
      iiwa_state           [14] q, v
      iiwa_torque          [7] commanded joint torques (N m)
      probe_wrench         [6] true [torque; force] on the probe (face and handle),
                               about P, in W
      handle_wrench        [6] the handle's share of probe_wrench, about P, in W
      handle_contact       [1] > 0 while the probe's handle touches the phantom
      controller_status    [len(STATUS_FIELDS)]
      observation          abstract Observation (AnatomyGraphObserver)
      planner_state        abstract LoopState (WorldModelPlanner)
      probe_pose_desired   abstract RigidTransform X_WP desired
    No outputs.  A periodic publish event every ``period`` (sim time) writes /tf
    (world -> B, world -> P, and B -> image: where the latest frame was sliced),
    the probe poses, joint states and /probe/wrench; a new ultrasound frame adds
    /us/sector and /anatomy_graph/observed (with its d_goal to ``goals``); a new
    planner tick adds
    /planner/status, its /planner/timing, /log lines, for a new plan
    /anatomy_graph/imagined (the chosen branch's last state: presence only, the
    plan keeps no more) and, when the followed plan changes, /scene/plan (the
    followed plan's branches, chosen red, the others blue; cleared when none is
    followed: after a local move, at the trial's end), all stamped with the
    tick's time.
    /scene/phantom (the phantom's skin mesh, frame B) is written once.  What it
    remembers between publishes (the last frame and tick written) is bookkeeping
    of the log file, not simulation state: it never feeds back into the diagram.
    """

    def __init__(
        self,
        log,
        period: float,
        X_WB: RigidTransform,
        probe_body_index,
        X_BodyP: RigidTransform,
        planner,
        schema,
        probe,
        target: str,
        tau: float,
        force_desired: float,
        force_band: float,
        phantom_mesh: tuple[np.ndarray, np.ndarray] | None = None,
        goals: GraphBatch | None = None,
    ):
        super().__init__()
        self._log = log
        self._X_WB = X_WB.GetAsMatrix4()
        self._probe_body_index = probe_body_index
        self._X_BodyP = X_BodyP.GetAsMatrix4()
        self._planner = planner
        self._schema = schema
        self._probe = probe
        self._target = target
        self._tau = float(tau)
        self._force = float(force_desired)
        self._band = float(force_band)
        self._phantom_mesh = phantom_mesh
        self._goals = goals
        self._X_B_image = X_P_IMAGE  # until the first frame
        self._last_frame = -1
        self._last_publish = 0.0
        self._last_tick = 0
        self._wrote_phantom = False
        self._poses = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()])
        )
        self._state = self.DeclareVectorInputPort("iiwa_state", BasicVector(14))
        self._torque = self.DeclareVectorInputPort("iiwa_torque", BasicVector(7))
        self._wrench = self.DeclareVectorInputPort("probe_wrench", BasicVector(6))
        self._handle_wrench = self.DeclareVectorInputPort(
            "handle_wrench", BasicVector(6)
        )
        self._handle = self.DeclareVectorInputPort("handle_contact", BasicVector(1))
        self._status = self.DeclareVectorInputPort(
            "controller_status", BasicVector(len(STATUS_FIELDS))
        )
        self._observation = self.DeclareAbstractInputPort(
            "observation", AbstractValue.Make(object())
        )
        self._planner_state = self.DeclareAbstractInputPort(
            "planner_state", AbstractValue.Make(object())
        )
        self._pose_desired = self.DeclareAbstractInputPort(
            "probe_pose_desired", AbstractValue.Make(RigidTransform())
        )
        self.DeclarePeriodicPublishEvent(period, 0.0, self._publish)

    def _publish(self, context):
        log = self._log
        if log.closed:
            return EventStatus.DidNothing()
        t = float(context.get_time())
        X_WBody = self._poses.Eval(context)[self._probe_body_index].GetAsMatrix4()
        X_WP = X_WBody @ self._X_BodyP
        if not self._wrote_phantom and self._phantom_mesh is not None:
            vertices, faces = self._phantom_mesh
            log.scene_update(
                "/scene/phantom",
                t,
                [mesh_entity("phantom", "B", vertices, faces, PHANTOM_RGBA)],
            )
            self._wrote_phantom = True
        observation = self._observation.Eval(context)
        state = self._planner_state.Eval(context)
        if observation.frame != self._last_frame:
            self._last_frame = observation.frame
            # Stamped when the frame was sliced (up to one publish period before
            # t; never before the previous publish), with its own B -> image
            # transform, so that /tf at an image's time places that image.
            stamp = max(float(observation.time_s), self._last_publish)
            if observation.X_BP_imaging is not None:
                self._X_B_image = observation.X_BP_imaging @ X_P_IMAGE
                log.frame_transforms(stamp, [("B", "image", self._X_B_image)])
            self._write_observation(stamp, observation, state)
        self._last_publish = t
        log.frame_transforms(
            t,
            [
                ("world", "B", self._X_WB),
                ("world", "P", X_WP),
                ("B", "image", self._X_B_image),
            ],
        )
        log.pose("/probe/pose", t, "world", X_WP)
        log.pose(
            "/probe/pose_desired",
            t,
            "world",
            self._pose_desired.Eval(context).GetAsMatrix4(),
        )
        x = self._state.Eval(context)
        log.joint_states(
            t, JOINT_NAMES, x[:7], x[7:], efforts=self._torque.Eval(context)
        )
        status = self._status.Eval(context)
        wrench = self._wrench.Eval(context)
        R_WP = X_WP[:3, :3]
        force_P = R_WP.T @ wrench[3:]
        handle_P = R_WP.T @ self._handle_wrench.Eval(context)[3:]
        log.json(
            "/probe/wrench",
            t,
            {
                "force_n": (force_P + 0.0).tolist(),  # + 0.0: no -0.0
                "torque_nm": (R_WP.T @ wrench[:3] + 0.0).tolist(),
                "normal_force_n": float(-force_P[2]) + 0.0,  # + 0.0: no -0.0
                "normal_force_sensed_n": float(
                    status[STATUS_INDEX["normal_force_measured"]]
                )
                + 0.0,
                "force_desired_n": self._force,
                "force_band_n": [self._force - self._band, self._force + self._band],
                "tracking_error_mm": 1e3
                * float(status[STATUS_INDEX["tangential_error"]]),
                "coupled": bool(observation.coupled),
                "handle_contact": bool(self._handle.Eval(context)[0] > 0),
                "handle_force_n": (handle_P + 0.0).tolist(),
                "handle_normal_force_n": float(-handle_P[2]) + 0.0,  # no -0.0
                "patch_offset_mm": (
                    1e3 * observation.patch_offset_m
                    if np.isfinite(observation.patch_offset_m)
                    else None
                ),
            },
        )
        if state.tick != self._last_tick:
            # A publish at t sees the planner's tick at t only at the next publish
            # (Drake publishes before the updates at the same time), so a tick's
            # messages are stamped with the tick's own time, not the publish's.
            stamp = t
            for tick in range(self._last_tick + 1, state.tick + 1):
                record = self._planner.records.get(tick)
                if record is not None:
                    stamp = float(record.time_s)
                    self._write_tick(stamp, record)
            self._last_tick = state.tick
            log.json(
                "/planner/status",
                stamp,
                {
                    "mode": str(state.mode),
                    "actions": int(state.actions),
                    "d_goal": state.d_goal,
                    "tau": self._tau,
                    "target": self._target,
                },
            )
        return EventStatus.Succeeded()

    def _write_observation(self, t, observation, state) -> None:
        log = self._log
        if observation.image is not None:
            rgb = label_image_rgb8(
                observation.image, self._schema.node_names, self._probe
            )
            log.raw_image("/us/sector", t, "image", rgb)
        log.json(
            "/anatomy_graph/observed",
            t,
            {
                "coupled": bool(observation.coupled),
                "graph": graph_message(observation.graph.graph(0)),
                "d_goal": self._goal_distance(observation),
            },
        )

    def _goal_distance(self, observation) -> float | None:
        """d_goal of a coupled frame's graph to the goal set (None: no goal set,
        or no acoustic contact, hence no graph)."""
        if self._goals is None or not observation.coupled:
            return None
        return float(batch_goal_distance(observation.graph, self._goals)[0])

    def _write_tick(self, t, record) -> None:
        log = self._log
        for level, message in record.events:
            log.log(t, level, "planner", message)
        plan = record.plan
        log.json(
            "/planner/timing",
            t,
            {
                "tick": int(record.tick),
                "plan_time_s": float(record.time_s),
                "release_time_s": float(plan.release_time)
                if plan
                else float(record.time_s),
                "compute_ms": record.compute_ms,
                "status": record.status,
                "kept_followed_plan": bool(record.kept),
                "followed_plan_tick": record.following,
                "local_move": bool(record.local),
                "branches": len(plan.branch_paths_B) if plan else 0,
                "branch_ends": list(plan.branch_ends) if plan else [],
                "reaching": 0 if plan is None else plan.branch_ends.count("goal"),
                "chosen_length_mm": None if plan is None else 1e3 * plan.length_m,
            },
        )
        previous = self._planner.records.get(record.tick - 1)
        if record.following != (None if previous is None else previous.following):
            followed = self._planner.records.get(record.following)
            self._write_followed_plan(t, None if followed is None else followed.plan)
        if plan is None:
            return
        graph = GraphBatch.empty(1, self._schema)
        if len(plan.final_presence) == graph.presence.shape[1]:
            graph.presence[0] = plan.final_presence > 0.5
        log.json(
            "/anatomy_graph/imagined",
            t,
            {
                "coupled": True,
                "graph": graph_message(graph.graph(0)),
                "d_goal": plan.final_d_goal,  # left out when not finite
                "branch": int(plan.chosen),
                "step": int(len(plan.actions)),
            },
        )

    def _write_followed_plan(self, t, plan) -> None:
        """/scene/plan: the branches of the plan followed from t (chosen red, the
        others blue), replacing the drawn one; nothing drawn when none is followed
        (a local move dropped it).  A plan set aside for the followed one (plan
        persistence) is never drawn: the robot does not follow it."""
        entities = []
        if plan is not None and plan.branch_paths_B:
            X_WB = self._X_WB
            paths_W = [p @ X_WB[:3, :3].T + X_WB[:3, 3] for p in plan.branch_paths_B]
            colours = [
                CHOSEN_RGBA if i == plan.chosen else BRANCH_RGBA
                for i in range(len(paths_W))
            ]
            entities = [lines_entity("plan", "world", paths_W, colours, 0.002)]
        self._log.scene_update("/scene/plan", t, entities, deletions_all=True)
