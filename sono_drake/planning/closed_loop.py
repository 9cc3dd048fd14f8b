"""The closed-loop planning core: what the WorldModelPlanner system does per tick.

Pure numpy + torch (no Drake): ``ClosedLoopPlanner.tick(state, t, inputs)`` returns
the next ``LoopState`` (immutable: a new object per tick, never mutated) and
``desired_pose_B(state, t)`` the probe pose the controller should track.  The Drake
system (``sim.systems.world_model_planner``) keeps the LoopState in its Context's
abstract state and calls these from a periodic unrestricted update and its output
ports, so re-running a Simulator from a saved Context gives the same result.

One tick every ``period`` seconds of simulated time:

1. Safety first: a latched controller safety event (force limit, arm contact,
   velocity limit, a failed approach) puts the controller in RETRACT / HOLD ->
   SAFETY_STOP: hold the current target; terminal.  Other events (contact loss,
   which the controller recovers by re-approaching; joint-limit zone; torque
   saturation) are logged as warnings.
2. APPROACHING: the desired pose is the start pose on the skin while the controller
   approaches from above; once the observer reports acoustic contact and the
   controller is in CONTACT for ``settle_ticks`` consecutive ticks the trial starts
   (PLANNING) with that observation as the first history entry.
3. PLANNING / EXECUTING, per tick: the latest coupled observation joins the history
   (graph + measured pose X_CP; the history keeps the latest H with the training
   samples' padding), the last executed action is the measured relative motion
   since the previous entry.  An observed goal match (d_goal <= tau) after at
   least one executed action -> GOAL_REACHED (hold; terminal; a start that
   already shows the goal view is left and found again).  ``budget`` executed
   actions without a match -> NO_GOAL (hold; terminal).  The lowest observed
   d_goal so far and where it was seen are the planner's evidence
   (``PlannerConfig.evidence_tau_scale``).  A tick without acoustic contact adds
   nothing and holds (the controller's force loop restores contact, unless the
   probe's handle carries the force while the face is off the skin: then the
   idle ticks end the trial); it counts as an idle tick.
   The measured pose is first projected onto the skin constraint (the dataset's:
   face centre on the skin, beam within the tilt limit), since the probe origin
   sits a few mm inside the indented phantom.
4. Deterministic latency: a plan computed from the inputs at t_k becomes active at
   t_k + ``latency`` (``latency`` = 0 activates it at once; a whole number of
   periods, since plans are released at ticks), however long the machine took;
   the wall time is recorded separately (``TickRecord``).  A new plan is computed
   every ``execute_steps`` executed actions (the execution horizon h: its inputs
   are read ``latency`` before the followed plan's h-th action is done, so that
   it is released when it is due), and sooner when the followed plan has fewer
   steps left than that (a plan shorter than h, a hold plan with none: it is
   released as the last one is done, instead of leaving the probe idle); ticks
   spent waiting for a plan that will move the probe (the first one, or one with
   steps left) do not count as idle;
   with plan persistence (``PlannerConfig.persist_actions``) a released plan
   replaces the goal plan being followed only as ``keeps_followed_plan`` allows
   (``TickRecord.kept`` marks the plans set aside).
5. Execution: the active plan (the chosen branch, imagined in C) is followed as
   relative steps in the probe frame, one per tick, as the kinematic environment
   executes them: the next target is the previous target composed with the
   plan's next step, projected onto the skin.  Steps are counted from when the
   plan's inputs were read, so a plan released one period late (its latency)
   goes on with its second step.  The desired pose moves linearly (position;
   rotation about a fixed axis) from the previous target to the new one over one
   period; a target more than ``max_step_m`` / ``max_step_rad`` away is cut to
   that, and the array direction's twist from the start pose's about the probe
   axis stays in ``twist_range_rad`` (the wrist's range).
6. NO_GOAL_REACHED plans: ``on_no_goal_plan`` "fallback" executes the fallback
   branch (the lowest-d_goal imagined path, as the kinematic evaluation does),
   "hold" keeps the probe where it is until a plan reaches the goal.  A planner
   exception holds the probe too; ``max_planner_failures`` in a row -> NO_GOAL;
   ``max_idle_ticks`` in a row without a move (every plan already reached) ->
   NO_GOAL.
7. Local search (``PlannerConfig.local_tau_scale``, ``planning.local_search``):
   after the goal and budget checks, each tick first asks the trial's search for
   a move from the measured pose with its observed d_goal; while it gives one,
   that move is executed (one action, within the same step and twist limits) and
   the plans (active and pending) are dropped; when it hands back, planning goes
   on from there.  ``TickRecord.local`` marks its moves.  The search reasons in
   measured poses, but its relative move is applied to the desired pose, as a
   plan's steps are: the measured pose sits a steady few mm off the desired one
   (the probe pressed into the phantom along a tilted beam, the tracking lag),
   and re-anchoring each command at the measured pose would add that offset
   every tick, drifting the probe away from the view being polled.  From
   ``PlannerConfig.local_late_actions`` executed actions on, a search may start
   at the trial's best measured view, travelling there first.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from sono_drake.control.hybrid_force_position import SafetyEvent
from sono_drake.data.samples import encode_actions
from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.distance import batch_goal_distance
from sono_drake.imaging.poses import (
    rotation_matrix_from_vector,
    rotation_vector_from_matrix,
)
from sono_drake.planning.local_search import LocalSearch
from sono_drake.planning.patient_setup import PatientTarget
from sono_drake.planning.planner import (
    Plan,
    PlannerConfig,
    PlanningProblem,
    PlanStatus,
    keeps_followed_plan,
    plan,
)

# A plan's last waypoint closer than this to the probe is reached (m).
ARRIVED_M = 0.001


class PlannerMode(StrEnum):
    APPROACHING = "approaching"
    PLANNING = "planning"
    EXECUTING = "executing"
    GOAL_REACHED = "goal_reached"
    NO_GOAL = "no_goal"
    SAFETY_STOP = "safety_stop"


TERMINAL_MODES = (
    PlannerMode.GOAL_REACHED,
    PlannerMode.NO_GOAL,
    PlannerMode.SAFETY_STOP,
)


# The most the array direction may turn about the probe axis from the start pose's
# (rad): short of half a turn, where ``twist_angle`` wraps.  The dataset's expert
# trajectories turn the probe up to 177 deg from their start (20 % of them beyond
# 100 deg, the earlier bound, at which the phantom trials' failing pancreas trials
# sat; docs/results/phantom_trials_wrist_room_20.md).
MAX_TWIST_RAD = math.radians(175.0)


@dataclass(frozen=True)
class ClosedLoopSettings:
    """Timing and rules of the closed loop (module docstring)."""

    # Planner tick period (s): one executed action per tick.
    period: float = 0.5
    # Sim time (s) from reading the inputs to the plan becoming active: a whole
    # number of periods, at most 10.
    latency: float = 0.5
    # Executed actions allowed (paper protocol: 150).
    budget: int = 150
    # Execution horizon h: executed actions between plans.
    execute_steps: int = 1
    # Consecutive coupled ticks in CONTACT that start the trial.
    settle_ticks: int = 2
    # "fallback" or "hold" (module docstring, 6).
    on_no_goal_plan: str = "fallback"
    # Planner exceptions in a row that end the trial (NO_GOAL).
    max_planner_failures: int = 3
    # Ticks in a row without a move that end the trial (NO_GOAL): the planner
    # keeps imagining nothing better than where the probe is.
    max_idle_ticks: int = 10
    # One tick moves the desired pose at most this far (the dataset's step
    # bounds, 5 mm / 4 deg): a longer step is cut to that (the next step goes on
    # from the cut target; the rest is not made up).
    max_step_m: float = 0.005
    max_step_rad: float = math.radians(4.0)
    # The array direction may turn about the probe axis from the start pose's
    # within [low, high] (rad): the arm's last joint turns with it and its range is
    # finite (a plan that keeps turning the probe winds the wrist into its limit).
    # The navigation diagram sets it from the start posture's last joint, within
    # +-MAX_TWIST_RAD.
    twist_range_rad: tuple[float, float] = (-MAX_TWIST_RAD, MAX_TWIST_RAD)
    # Seeds the planner's candidate noise (with the tick).
    random_seed: int = 0

    @property
    def latency_ticks(self) -> int:
        return round(self.latency / self.period)

    def __post_init__(self) -> None:
        if not self.period > 0:
            raise ValueError(f"period must be > 0 s, got {self.period}")
        if not 0 <= self.latency <= 10 * self.period:
            raise ValueError(
                f"latency must lie in [0, 10 periods], got {self.latency} s"
            )
        ticks = self.latency / self.period
        if abs(ticks - round(ticks)) > 1e-6:
            raise ValueError(
                f"latency ({self.latency} s) must be a whole number of periods "
                f"({self.period} s): plans are released at ticks"
            )
        if self.budget < 1 or self.execute_steps < 1 or self.settle_ticks < 1:
            raise ValueError("budget, execute_steps and settle_ticks must be >= 1")
        if self.on_no_goal_plan not in ("fallback", "hold"):
            raise ValueError(
                f"on_no_goal_plan must be 'fallback' or 'hold', got "
                f"{self.on_no_goal_plan!r}"
            )


@dataclass(frozen=True)
class HistoryEntry:
    graph: GraphBatch  # one graph, full layout
    X_CP: np.ndarray  # (4, 4) measured pose in C


@dataclass(frozen=True)
class LoopPlan:
    """A plan as the loop follows it (poses projected onto the skin, in B)."""

    tick: int
    # Sim times (s): inputs read, plan active.
    plan_time: float
    release_time: float
    status: str  # PlanStatus value
    # Every branch's imagined face-centre path (k, 3) in B, and the chosen one.
    branch_paths_B: tuple
    chosen: int
    # Predicted d_goal at the chosen branch's last state and its path length (m).
    final_d_goal: float
    length_m: float
    # (N,) predicted presence of the chosen branch's last state.
    final_presence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # (n, 4, 4) the plan's relative steps (probe frame), and the executed actions
    # counted when its inputs were read.
    actions: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    actions_at_plan: int = 0
    # How each branch ended: "goal", "limit" or the check an invalid one failed
    # (``planning.planner.INVALID_CHECKS``).
    branch_ends: tuple = ()


@dataclass(frozen=True)
class Segment:
    """Linear motion of the desired pose from X_from to X_to over [t0, t0 + T]."""

    X_from: np.ndarray  # (4, 4) B
    X_to: np.ndarray  # (4, 4) B
    t0: float
    duration: float
    # Rotation vector R_from^T R_to (in X_from's frame), once per segment: pose()
    # runs at every control step.
    rotation: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        R = self.X_from[:3, :3].T @ self.X_to[:3, :3]
        object.__setattr__(self, "rotation", rotation_vector_from_matrix(R))

    def pose(self, t: float) -> np.ndarray:
        s = 1.0 if self.duration <= 0 else min(max((t - self.t0) / self.duration, 0), 1)
        if s >= 1.0:
            return self.X_to
        X = np.eye(4)
        X[:3, 3] = (1 - s) * self.X_from[:3, 3] + s * self.X_to[:3, 3]
        X[:3, :3] = self.X_from[:3, :3] @ rotation_matrix_from_vector(s * self.rotation)
        return X


@dataclass(frozen=True)
class LoopState:
    """Everything the loop remembers (the system's abstract state)."""

    mode: PlannerMode = PlannerMode.APPROACHING
    tick: int = 0
    history: tuple = ()  # HistoryEntry, oldest first, at most H
    last_action: np.ndarray = field(default_factory=lambda: np.zeros(6))
    actions: int = 0
    settled_ticks: int = 0
    failures: int = 0
    active: LoopPlan | None = None
    pending: LoopPlan | None = None
    # Executed actions since the active plan was computed.
    since_plan: int = 0
    segment: Segment | None = None
    d_goal: float | None = None
    # The tick that observed d_goal (-1: none yet).
    d_goal_tick: int = -1
    # The lowest observed d_goal so far and the measured probe pose (B) where it
    # was observed: the planner's evidence (PlanningProblem.evidence_C, its
    # position in C, and evidence_d) and where a late local search starts.
    best_d_goal: float = math.inf
    best_view_X_BP: np.ndarray | None = None
    # Sim time of the terminal mode's start (None while running).
    end_time: float | None = None
    # Ticks at which plans were computed: their count.
    plans: int = 0
    # Controller safety events seen so far (SafetyEvent bits).
    safety_events: int = 0
    # Ticks in a row without a move (no plan, or every plan already reached).
    idle_ticks: int = 0
    # The local search (``planning.local_search.LocalSearch``; None: off).  It is
    # mutable: a tick that consults it copies it first.
    search: object = None

    @property
    def terminal(self) -> bool:
        return self.mode in TERMINAL_MODES

    def __deepcopy__(self, memo):
        # Immutable (replaced, never mutated): Drake clones abstract state on
        # every unrestricted update, and sharing is exact and cheap.
        return self


@dataclass(frozen=True)
class TickInputs:
    """What one tick reads (from the observer and the controller)."""

    coupled: bool
    graph: GraphBatch
    X_BP: np.ndarray  # measured probe pose in B (4, 4)
    in_contact: bool  # the controller is in CONTACT mode
    safety_events: int  # latched SafetyEvent bits of the controller
    # The controller has given up (RETRACT or HOLD mode).
    stopped: bool = False


@dataclass(frozen=True)
class TickRecord:
    """Diagnostics of one tick (wall time is NOT part of the state)."""

    tick: int
    time_s: float
    mode: str
    planned: bool
    compute_ms: float | None
    status: str  # "GOAL_REACHED" | "NO_GOAL_REACHED" | "FAILED" | "NONE"
    plan: LoopPlan | None
    error: str | None = None
    events: tuple = ()  # (level, message) lines for the log
    # A plan released this tick was set aside: the followed plan goes on (plan
    # persistence, PlannerConfig.persist_actions).
    kept: bool = False
    # This tick's move was the local search's (PlannerConfig.local_tau_scale).
    local: bool = False
    # The tick of the plan followed after this tick (its record holds the plan);
    # None: none (before the first release, after a local move, once the trial
    # has ended).
    following: int | None = None


class ClosedLoopPlanner:
    """The loop's rules over one patient and target (module docstring).

    Args:
        patient: the PatientTarget (scene, goals, tau, H).
        imaginer: a ``planning.planner`` imaginer (the world model or the oracle).
        config: the planner's settings; settings: the loop's.
        X_BP_start: the start pose on the skin (4, 4), B.
        plan_function: ``planning.planner.plan`` (a stand-in in tests).
    """

    def __init__(
        self,
        patient: PatientTarget,
        imaginer,
        config: PlannerConfig,
        settings: ClosedLoopSettings,
        X_BP_start: np.ndarray,
        plan_function=plan,
    ):
        self.patient = patient
        self.imaginer = imaginer
        self.config = config
        self.settings = settings
        self.X_BP_start = np.asarray(X_BP_start, float)
        self.plan_function = plan_function

    # ---- the state ----------------------------------------------------------------
    def initial_state(self) -> LoopState:
        X = self.X_BP_start
        rng = np.random.default_rng((self.settings.random_seed, 7_919))
        search = LocalSearch.from_config(self.config, self.patient.tau, rng)
        return LoopState(segment=Segment(X, X, 0.0, 0.0), search=search)

    def desired_pose_B(self, state: LoopState, t: float) -> np.ndarray:
        return state.segment.pose(t)

    # ---- one tick -----------------------------------------------------------------
    def tick(
        self, state: LoopState, t: float, inputs: TickInputs
    ) -> tuple[LoopState, TickRecord]:
        s = self.settings
        tick = state.tick + 1
        events: list = []
        hold = self._hold_segment(state, t)
        mode_before = state.mode

        def record(new: LoopState, **kw) -> tuple[LoopState, TickRecord]:
            if new.mode != mode_before:
                events.append(("info", f"mode {mode_before} -> {new.mode}"))
            defaults = dict(planned=False, compute_ms=None, status="NONE", plan=None)
            defaults.update(kw)
            return new, TickRecord(
                tick=tick,
                time_s=t,
                mode=str(new.mode),
                events=tuple(events),
                # An ended trial follows no plan (its log clears the drawn one).
                following=None
                if new.active is None or new.terminal
                else new.active.tick,
                **defaults,
            )

        if state.terminal:
            return record(replace(state, tick=tick))
        # The measured probe origin is pressed a few mm into the phantom and its
        # beam tilted by the contact: the loop works with its projection onto the
        # skin constraint the dataset's poses obey (face centre on the skin,
        # beam within the tilt limit).
        inputs = replace(inputs, X_BP=self.patient.scene.project(inputs.X_BP)[0])
        new_events = inputs.safety_events & ~state.safety_events
        if new_events:
            names = ", ".join(e.name for e in SafetyEvent if new_events & int(e))
            events.append(("warning", f"controller safety event: {names}"))
            state = replace(state, safety_events=inputs.safety_events)
        if inputs.stopped:
            events.append(("error", "the controller stopped (retract / hold)"))
            return record(
                replace(
                    state,
                    tick=tick,
                    mode=PlannerMode.SAFETY_STOP,
                    segment=hold,
                    end_time=t,
                )
            )
        if state.mode == PlannerMode.APPROACHING:
            settled = (
                state.settled_ticks + 1 if inputs.coupled and inputs.in_contact else 0
            )
            if settled < s.settle_ticks:
                return record(replace(state, tick=tick, settled_ticks=settled))
            entry = self._entry(inputs)
            state = replace(
                state,
                mode=PlannerMode.PLANNING,
                settled_ticks=settled,
                history=(entry,),
                segment=self._hold_segment(state, t, inputs.X_BP),
            )
            return self._observe_and_plan(
                state, t, tick, inputs, events, record, new_entry=False
            )
        if not inputs.coupled:
            idle = state.idle_ticks + 1
            if idle >= s.max_idle_ticks:
                events.append(("warning", f"no acoustic contact for {idle} ticks"))
                return record(
                    replace(
                        state,
                        tick=tick,
                        mode=PlannerMode.NO_GOAL,
                        idle_ticks=idle,
                        segment=hold,
                        end_time=t,
                    )
                )
            events.append(("warning", "no acoustic contact: holding"))
            return record(replace(state, tick=tick, segment=hold, idle_ticks=idle))
        return self._observe_and_plan(
            state, t, tick, inputs, events, record, new_entry=True
        )

    def _observe_and_plan(self, state, t, tick, inputs, events, record, new_entry):
        s = self.settings
        H = self.patient.history
        if new_entry:
            entry = self._entry(inputs)
            previous = state.history[-1].X_CP
            history = (state.history + (entry,))[-H:]
            last_action = encode_actions(np.linalg.inv(previous) @ entry.X_CP)
            state = replace(state, history=history, last_action=last_action)
        d_goal = float(batch_goal_distance(inputs.graph, self.patient.goals)[0])
        state = replace(state, d_goal=d_goal, d_goal_tick=tick)
        if d_goal <= state.best_d_goal:  # the latest of equals, as the evaluation
            state = replace(
                state, best_d_goal=d_goal, best_view_X_BP=np.array(inputs.X_BP, float)
            )
        # A match counts after an executed action (as in the kinematic
        # evaluation): the start's observation, exact or noisy, is no navigation.
        if d_goal <= self.patient.tau and state.actions > 0:
            events.append(("info", f"goal view observed: d_goal {d_goal:.3f}"))
            return record(
                replace(
                    state,
                    tick=tick,
                    mode=PlannerMode.GOAL_REACHED,
                    segment=self._hold_segment(state, t, inputs.X_BP),
                    end_time=t,
                )
            )
        if state.actions >= s.budget:
            events.append(("warning", f"budget of {s.budget} actions used"))
            return record(
                replace(
                    state,
                    tick=tick,
                    mode=PlannerMode.NO_GOAL,
                    segment=self._hold_segment(state, t),
                    end_time=t,
                )
            )
        if state.search is not None:
            search = copy.deepcopy(state.search)
            action = search.next_action(
                inputs.X_BP,
                d_goal,
                state.actions,
                best=(state.best_view_X_BP, state.best_d_goal),
            )
            state = replace(state, search=search)
            if action is not None:
                return record(self._local_move(state, t, tick, action), local=True)
        # Release a pending plan whose time has come.
        active, pending = state.active, state.pending
        since_plan = state.since_plan
        kept = False
        if pending is not None and pending.release_time <= t + 1e-9:
            active, kept = self._release(active, pending, state.actions)
            pending, since_plan = None, 0
        # Plan every execute_steps actions, and whenever nothing is pending and
        # the followed plan is missing or runs out first (a short plan: a
        # fallback cut after its best state, a hold plan): read the inputs
        # latency_ticks actions early, so that the plan is released as the
        # followed one's h-th (or last) action is done.
        planned, compute_ms, status, new_plan, error = False, None, "NONE", None, None
        failures = state.failures
        due = pending is None and (
            active is None
            or since_plan + s.latency_ticks >= s.execute_steps
            or self._steps_left(active, state.actions) <= s.latency_ticks
        )
        if due:
            planned = True
            start = time.perf_counter()
            try:
                result = self.plan_function(
                    [self._problem(state)],
                    self.imaginer,
                    self.patient.tau,
                    self.config,
                    seed=s.random_seed * 1_000_003 + tick,
                )[0]
                compute_ms = 1e3 * (time.perf_counter() - start)
                new_plan = self._loop_plan(result, tick, t, state)
                status = new_plan.status
                failures = 0
            except Exception as exc:  # a planner failure must not stop the robot
                compute_ms = 1e3 * (time.perf_counter() - start)
                status, error = "FAILED", f"{type(exc).__name__}: {exc}"
                failures += 1
                events.append(("error", f"planner failed: {error}"))
            if new_plan is not None:
                if new_plan.release_time > t + 1e-9:
                    pending = new_plan
                else:
                    active, kept = self._release(active, new_plan, state.actions)
                    since_plan = 0
        state = replace(
            state,
            tick=tick,
            active=active,
            pending=pending,
            since_plan=since_plan,
            failures=failures,
            plans=state.plans + int(planned and new_plan is not None),
        )
        planning = dict(
            planned=planned,
            compute_ms=compute_ms,
            status=status,
            plan=new_plan,
            error=error,
            kept=kept,
        )

        def no_goal(**fields):
            end = replace(state, mode=PlannerMode.NO_GOAL, end_time=t, **fields)
            return record(
                replace(end, segment=self._hold_segment(state, t)), **planning
            )

        if failures >= s.max_planner_failures:
            return no_goal()
        step = self._next_step(active, state.actions)
        if step is None and self._will_move(pending, active, state.actions):
            # Waiting for a plan that will move the probe (the first plan, the
            # first after a local search, or the next one when the followed plan
            # ran out): its latency, not idleness.
            state = replace(
                state, mode=PlannerMode.PLANNING, segment=self._hold_segment(state, t)
            )
        elif step is None:
            idle = state.idle_ticks + 1
            if idle >= s.max_idle_ticks:
                events.append(("warning", f"no plan moved the probe for {idle} ticks"))
                return no_goal(idle_ticks=idle)
            state = replace(
                state,
                mode=PlannerMode.PLANNING,
                idle_ticks=idle,
                segment=self._hold_segment(state, t),
            )
        else:
            state = self._execute(state, t, step, since_plan=state.since_plan + 1)
        return record(state, **planning)

    def _local_move(self, state, t, tick, action) -> LoopState:
        """Execute the local search's action (a move from the measured pose)
        from the desired pose (item 7 of the module docstring); the plans (active
        and pending) started elsewhere and are dropped."""
        return self._execute(
            state, t, action, tick=tick, active=None, pending=None, since_plan=0
        )

    def _execute(self, state, t, step: np.ndarray, **changes) -> LoopState:
        """Move the desired pose by the relative ``step`` over one period: its
        target is the previous target composed with the step, projected onto the
        skin, within the step and twist limits (items 5 and 7)."""
        s = self.settings
        start = state.segment.pose(t)
        target = self.patient.scene.project(start @ step)[0]
        target = _limit_step(start, target, s.max_step_m, s.max_step_rad)
        target = _limit_twist(target, self.X_BP_start, *s.twist_range_rad)
        return replace(
            state,
            mode=PlannerMode.EXECUTING,
            segment=Segment(start, target, t, s.period),
            idle_ticks=0,
            actions=state.actions + 1,
            **changes,
        )

    # ---- helpers ------------------------------------------------------------------
    def _entry(self, inputs: TickInputs) -> HistoryEntry:
        return HistoryEntry(inputs.graph, self.patient.scene.X_CB @ inputs.X_BP)

    def _hold_segment(self, state: LoopState, t: float, X_BP=None) -> Segment:
        X = (
            state.segment.pose(t)
            if X_BP is None
            else self.patient.scene.project(X_BP)[0]
        )
        return Segment(X, X, t, 0.0)

    def _problem(self, state: LoopState) -> PlanningProblem:
        # The history holds the latest H entries; while fewer than H were made it
        # is whole, so its first entry is the trial's first observation (the
        # padding).
        return PlanningProblem.from_history(
            [e.graph for e in state.history],
            [e.X_CP for e in state.history],
            self.patient.history,
            goals=self.patient.goals,
            last_action=self._planning_action(state.last_action),
            skin=self.patient.scene.skin_model(),
            goal_key=("closed_loop", self.patient.target),
            scene=self.patient.scene,
            prior_C=self.patient.prior_C,
            evidence_C=(
                None
                if state.best_view_X_BP is None
                else (self.patient.scene.X_CB @ state.best_view_X_BP)[:3, 3]
            ),
            evidence_d=state.best_d_goal,
        )

    def _planning_action(self, last_action: np.ndarray) -> np.ndarray:
        """The last executed action as the planner's candidates continue it.

        The measured motion between two ticks is shorter than a planned step
        whenever the probe lagged or waited for a plan (latency); continuing that
        shortened step would shrink every later plan's steps.  So a translation
        shorter than half the planner's nominal step is rescaled to the nominal
        step (same direction; the rotation kept); a translation of at most 1 um (no
        motion, or a turn on the spot) gives zero, rotation included: the planner
        then spreads its candidates over the tangent plane as at a trial's start,
        instead of continuing a turn with steps of noise alone.
        """
        action = np.asarray(last_action, float).copy()
        length = float(np.linalg.norm(action[:3]))
        nominal = self.config.nominal_step_mm
        if 1e-3 < length < 0.5 * nominal:
            action[:3] *= nominal / length
        elif length <= 1e-3:
            action[:] = 0.0
        return action

    def _loop_plan(
        self, result: Plan, tick: int, t: float, state: LoopState
    ) -> LoopPlan:
        s = self.settings
        scene = self.patient.scene
        X_BC = np.linalg.inv(scene.X_CB)
        origin = X_BC @ state.history[-1].X_CP
        hold = result.status == PlanStatus.NO_GOAL_REACHED and (
            s.on_no_goal_plan == "hold"
        )
        chosen = result.branches[result.chosen] if result.branches else None
        paths = tuple(
            np.concatenate([origin[None, :3, 3], (X_BC @ b.poses)[:, :3, 3]])
            for b in result.branches
        )
        return LoopPlan(
            tick=tick,
            plan_time=t,
            release_time=t + s.latency,
            status=str(result.status),
            branch_paths_B=paths,
            chosen=int(result.chosen),
            final_d_goal=(
                float(chosen.goal_distance[-1])
                if chosen is not None and len(chosen.goal_distance)
                else float("nan")
            ),
            length_m=float(chosen.path_length_m) if chosen is not None else 0.0,
            final_presence=(
                np.asarray(chosen.presence[-1], float)
                if chosen is not None and len(chosen.presence)
                else np.zeros(0)
            ),
            actions=(
                np.zeros((0, 4, 4)) if hold else np.asarray(result.actions, float)
            ),
            actions_at_plan=int(state.actions),
            branch_ends=tuple(b.end_name for b in result.branches),
        )

    def _release(
        self, active: LoopPlan | None, new: LoopPlan, actions: int
    ) -> tuple[LoopPlan, bool]:
        """(the plan to follow, whether ``new`` was set aside): plan persistence
        (``PlannerConfig.persist_actions``) with ``actions`` executed so far.  Both
        plans' steps count from when their inputs were read (latency)."""
        if active is None:
            return new, False
        followed = actions - active.actions_at_plan
        keep = keeps_followed_plan(
            active.status == PlanStatus.GOAL_REACHED,
            len(active.actions) - followed,
            followed,
            new.status == PlanStatus.GOAL_REACHED,
            len(new.actions) - (actions - new.actions_at_plan),
            self.config.persist_actions,
            self.config.persist_fallback_actions,
        )
        return (active, True) if keep else (new, False)

    @classmethod
    def _will_move(
        cls, pending: LoopPlan | None, active: LoopPlan | None, actions: int
    ) -> bool:
        """Whether the pending plan, once released, has a step to execute: the
        first plan always counts (its wait is the latency), a later one when it
        has steps left (a hold plan has none: waiting for it is idleness)."""
        if pending is None:
            return False
        return active is None or cls._steps_left(pending, actions) > 0

    @staticmethod
    def _steps_left(active: LoopPlan, actions: int) -> int:
        """Steps of the active plan not yet executed (counted as ``_next_step``
        counts them)."""
        return max(0, len(active.actions) - (actions - active.actions_at_plan))

    def _next_step(self, active: LoopPlan | None, actions: int) -> np.ndarray | None:
        """The active plan's next relative step, which ``_execute`` applies to the
        previous target (None when there is no plan or it has no step left).  The
        plan's steps are counted from when its inputs were read: steps the probe
        executed while the plan was being made (its latency) used up that many of
        its steps, so a plan released one period late goes on with its second
        step."""
        if active is None:
            return None
        index = actions - active.actions_at_plan
        if index >= len(active.actions):
            return None
        return active.actions[index]


def _limit_step(X_from, X_to, max_m: float, max_rad: float) -> np.ndarray:
    """X_to, or the pose on the way from X_from to X_to that is at most max_m and
    max_rad away (the same fraction of translation and rotation)."""
    distance = float(np.linalg.norm(X_to[:3, 3] - X_from[:3, 3]))
    R = X_from[:3, :3].T @ X_to[:3, :3]
    angle = float(np.linalg.norm(rotation_vector_from_matrix(R)))
    fraction = min(1.0, max_m / max(distance, 1e-12), max_rad / max(angle, 1e-12))
    if fraction >= 1.0:
        return X_to
    return Segment(X_from, X_to, 0.0, 1.0).pose(fraction)


def twist_angle(X: np.ndarray, X_reference: np.ndarray) -> float:
    """Angle (rad) about X's probe axis z from the reference's array direction x
    (projected onto X's face plane) to X's x."""
    z, x = X[:3, 2], X[:3, 0]
    x_ref = X_reference[:3, 0] - np.dot(X_reference[:3, 0], z) * z
    if np.linalg.norm(x_ref) < 1e-9:
        return 0.0
    return float(math.atan2(np.dot(z, np.cross(x_ref, x)), np.dot(x_ref, x)))


def _limit_twist(
    X: np.ndarray, X_reference: np.ndarray, low: float, high: float
) -> np.ndarray:
    """X turned back about its own probe axis so that its twist from the
    reference's array direction lies in [low, high]."""
    angle = twist_angle(X, X_reference)
    if low <= angle <= high:
        return X
    excess = angle - min(max(angle, low), high)
    out = np.array(X, float)
    out[:3, :3] = X[:3, :3] @ rotation_matrix_from_vector(np.array([0, 0, -excess]))
    return out
