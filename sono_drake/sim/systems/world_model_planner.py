"""WorldModelPlanner: the receding-horizon planner as a Drake system."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, LeafSystem

from sono_drake.control.hybrid_force_position import STATUS_FIELDS, STATUS_INDEX, Mode
from sono_drake.graph.distance import batch_goal_distance
from sono_drake.planning.closed_loop import (
    ClosedLoopPlanner,
    LoopState,
    PlannerMode,
    TickInputs,
    TickRecord,
)

PLANNER_STATUS_FIELDS = ("mode", "actions", "d_goal", "plans")
MODE_ORDER = tuple(PlannerMode)


class WorldModelPlanner(LeafSystem):
    """Plans by imagination and feeds the controller a ramped desired probe pose.

    Input ports:
      observation          abstract Observation (AnatomyGraphObserver)
      controller_status    [len(STATUS_FIELDS)] the controller's status vector
    Output ports:
      probe_pose_desired   abstract RigidTransform X_WP: the ramped target on the
                           skin (reads time and state only)
      probe_force_desired  [1] the desired pressing force (N), constant
      planner_state        abstract LoopState (mode, history, plans; state only)
      planner_status       [4] PLANNER_STATUS_FIELDS: mode index (PlannerMode order),
                           executed actions, observed d_goal (NaN before the
                           first), plans made (state only; for loggers)

    A periodic unrestricted update every ``loop.settings.period`` runs one tick of
    ``planning.closed_loop.ClosedLoopPlanner`` (its module docstring has the rules);
    the whole LoopState lives in the Context's abstract state and is replaced, never
    mutated, so re-running a Simulator from a saved Context repeats the run.  The
    model weights, the patient and its goal set are constructor parameters, never
    state.  Plan latency is simulated (a plan is active ``latency`` after its inputs
    were read); the planning call runs synchronously inside the update and its wall
    time goes to ``records`` (tick -> TickRecord), diagnostics outside the state
    (``sim.navigation.simulate_navigation`` clears them before each run; a run of
    one's own should too, or a repeated tick overwrites its earlier record).
    ``observe`` optionally corrupts each observed graph (seeded per tick, so it adds
    no hidden state).
    """

    def __init__(
        self,
        loop: ClosedLoopPlanner,
        X_WB: RigidTransform,
        force_desired: float,
        observe=None,
        noise_seed: int = 0,
    ):
        super().__init__()
        self._loop = loop
        self._X_WB = X_WB.GetAsMatrix4()
        self._force = float(force_desired)
        self._observe = observe
        self._noise_seed = int(noise_seed)
        self.records: dict[int, TickRecord] = {}
        # With an observation model: tick -> d_goal of the EXACT graph the tick's
        # noisy one came from (whether a match was the anatomy's or the noise's),
        # for the ticks that observed (LoopState.d_goal_tick).
        self.exact_d_goals: dict[int, float] = {}
        self._observation_port = self.DeclareAbstractInputPort(
            "observation", AbstractValue.Make(object())
        )
        self._status_port = self.DeclareVectorInputPort(
            "controller_status", BasicVector(len(STATUS_FIELDS))
        )
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make(loop.initial_state())
        )
        self.DeclarePeriodicUnrestrictedUpdateEvent(
            loop.settings.period, 0.0, self._update_loop_state
        )
        state_ticket = self.abstract_state_ticket(self._state_index)
        self.DeclareAbstractOutputPort(
            "probe_pose_desired",
            lambda: AbstractValue.Make(RigidTransform()),
            self._calc_probe_pose_desired,
            prerequisites_of_calc={self.time_ticket(), state_ticket},
        )
        self.DeclareVectorOutputPort(
            "probe_force_desired",
            BasicVector(1),
            self._calc_probe_force_desired,
            prerequisites_of_calc={self.nothing_ticket()},
        )
        self.DeclareStateOutputPort("planner_state", self._state_index)
        self.DeclareVectorOutputPort(
            "planner_status",
            BasicVector(len(PLANNER_STATUS_FIELDS)),
            self._calc_planner_status,
            prerequisites_of_calc={state_ticket},
        )

    @property
    def loop(self) -> ClosedLoopPlanner:
        return self._loop

    def loop_state(self, context) -> LoopState:
        return context.get_abstract_state(self._state_index).get_value()

    def _calc_probe_pose_desired(self, context, output) -> None:
        X_BP = self._loop.desired_pose_B(self.loop_state(context), context.get_time())
        output.set_value(RigidTransform(self._X_WB @ X_BP))

    def _calc_planner_status(self, context, output) -> None:
        state = self.loop_state(context)
        d_goal = np.nan if state.d_goal is None else state.d_goal
        output.SetFromVector(
            [MODE_ORDER.index(state.mode), state.actions, d_goal, state.plans]
        )

    def _calc_probe_force_desired(self, context, output) -> None:
        output.SetAtIndex(0, self._force)

    def _update_loop_state(self, context, state) -> None:
        current = self.loop_state(context)
        observation = self._observation_port.Eval(context)
        status = self._status_port.Eval(context)
        graph = observation.graph
        noisy = self._observe is not None and observation.coupled
        if noisy:
            rng = np.random.default_rng((self._noise_seed, current.tick + 1))
            graph = self._observe(graph, rng)
        inputs = TickInputs(
            coupled=bool(observation.coupled),
            graph=graph,
            X_BP=observation.X_BP,
            in_contact=int(status[STATUS_INDEX["mode"]]) == int(Mode.CONTACT),
            safety_events=int(status[STATUS_INDEX["safety_events"]]),
            stopped=int(status[STATUS_INDEX["mode"]])
            in (int(Mode.RETRACT), int(Mode.HOLD)),
        )
        new_state, record = self._loop.tick(current, float(context.get_time()), inputs)
        self.records[record.tick] = record
        if noisy and new_state.d_goal_tick == record.tick:
            # Only a tick whose observation the loop took (its d_goal): not the
            # approach's, a stopped or an ended trial's.
            goals = self._loop.patient.goals
            exact = batch_goal_distance(observation.graph, goals)[0]
            self.exact_d_goals[record.tick] = float(exact)
        state.get_mutable_abstract_state(self._state_index).set_value(new_state)
