"""The closed-loop core (planning/closed_loop.py) with a scripted planner, no Drake."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from sono_drake.graph.anatomy_graph import GraphBatch
from sono_drake.graph.schema import DEFAULT_SCHEMA
from sono_drake.planning.closed_loop import (
    ClosedLoopPlanner,
    ClosedLoopSettings,
    PlannerMode,
    TickInputs,
)
from sono_drake.planning.patient_setup import PatientTarget
from sono_drake.planning.planner import Branch, BranchEnd, Plan, PlannerConfig

from .scripted import FlatSkin, goal_graphs

STEP = 0.005  # m per predicted state of the scripted plans


class IdentityScene:
    """A scene whose frames coincide (C = B) and whose skin projection is exact."""

    X_CB = np.eye(4)

    def project(self, X):
        return np.asarray(X, float).reshape(-1, 4, 4)

    def skin_model(self):
        return FlatSkin()


def far_graph() -> GraphBatch:
    g = GraphBatch.empty(1, DEFAULT_SCHEMA)
    g.presence[0, 3] = 1.0
    return g


@dataclass
class ScriptedPlanner:
    """Plans a straight line of ``states`` poses along +x from the current pose."""

    status: str = "GOAL_REACHED"
    states: int = 6
    fail: bool = False
    calls: int = 0
    problems: list | None = None  # the last call's

    def __call__(self, problems, imaginer, tau, config, seed=0):
        self.calls += 1
        self.problems = problems
        if self.fail:
            raise RuntimeError("scripted planner failure")
        X0 = problems[0].current_pose
        poses = np.repeat(X0[None], self.states, 0)
        poses[:, 0, 3] += STEP * np.arange(1, self.states + 1)
        branch = Branch(
            first_action=np.zeros(6),
            poses=poses,
            goal_distance=np.linspace(1.0, 0.0, self.states),
            presence=np.ones((self.states, 7)),
            end=BranchEnd.GOAL if self.status == "GOAL_REACHED" else BranchEnd.LIMIT,
            path_length_m=STEP * self.states,
        )
        previous = np.concatenate([X0[None], poses[:-1]])
        actions = np.linalg.inv(previous) @ poses
        return [
            Plan(
                status=self.status,
                chosen=0,
                branches=[branch],
                poses=poses,
                actions=actions,
            )
        ]


def make_loop(planner, prior_C=None, config=None, **settings) -> ClosedLoopPlanner:
    """Without plan persistence unless ``config`` says otherwise: most tests here
    follow each new plan as it comes."""
    patient = PatientTarget(
        scene=IdentityScene(),
        target="gallbladder",
        goals=goal_graphs(),
        views_B=np.eye(4)[None],
        tau=0.05,
        history=3,
        prior_C=prior_C,
    )
    defaults = dict(period=0.5, latency=0.5, settle_ticks=1)
    defaults.update(settings)
    return ClosedLoopPlanner(
        patient,
        imaginer=None,
        config=PlannerConfig(persist_actions=0) if config is None else config,
        settings=ClosedLoopSettings(**defaults),
        X_BP_start=np.eye(4),
        plan_function=planner,
    )


def inputs_at(x: float, graph=None, **kw) -> TickInputs:
    X = np.eye(4)
    X[0, 3] = x
    values = dict(
        coupled=True,
        graph=far_graph() if graph is None else graph,
        X_BP=X,
        in_contact=True,
        safety_events=0,
    )
    values.update(kw)
    return TickInputs(**values)


def run_ticks(loop, n, position=lambda state, t: state.segment.pose(t)[0, 3], **kw):
    """n ticks, the probe always where the desired pose was at the tick."""
    state = loop.initial_state()
    records = []
    for k in range(1, n + 1):
        t = k * loop.settings.period
        state, record = loop.tick(state, t, inputs_at(position(state, t), **kw))
        records.append(record)
    return state, records


def test_approach_waits_for_coupled_contact():
    loop = make_loop(ScriptedPlanner(), settle_ticks=2)
    state = loop.initial_state()
    state, _ = loop.tick(state, 0.5, inputs_at(0.0, coupled=False))
    assert state.mode == PlannerMode.APPROACHING and state.settled_ticks == 0
    state, _ = loop.tick(state, 1.0, inputs_at(0.0))
    assert state.mode == PlannerMode.APPROACHING
    state, _ = loop.tick(state, 1.5, inputs_at(0.0))
    assert state.mode == PlannerMode.PLANNING and len(state.history) == 1


def test_a_plan_becomes_active_one_latency_after_its_inputs():
    planner = ScriptedPlanner()
    loop = make_loop(planner, latency=0.5)
    state = loop.initial_state()
    state, first = loop.tick(state, 0.5, inputs_at(0.0))  # trial starts, plans
    assert first.planned and state.pending is not None and state.active is None
    # Until its release the desired pose holds the start.
    assert state.segment.pose(0.9)[0, 3] == pytest.approx(0.0)
    state, _ = loop.tick(state, 1.0, inputs_at(0.0))
    assert state.active is not None and state.active.plan_time == pytest.approx(0.5)
    assert state.mode == PlannerMode.EXECUTING
    # The target is the released plan's first waypoint, reached one period later.
    assert state.segment.pose(1.5)[0, 3] == pytest.approx(STEP)
    assert state.segment.pose(1.25)[0, 3] == pytest.approx(STEP / 2)


def test_zero_latency_executes_at_once():
    loop = make_loop(ScriptedPlanner(), latency=0.0)
    state, _ = loop.tick(loop.initial_state(), 0.5, inputs_at(0.0))
    assert state.mode == PlannerMode.EXECUTING and state.pending is None
    assert state.segment.pose(1.0)[0, 3] == pytest.approx(STEP)


def test_a_late_plan_goes_on_with_the_step_its_latency_used_up():
    loop = make_loop(ScriptedPlanner(states=10), latency=0.5)
    state, _ = run_ticks(loop, 4)
    # Every tick executes one step; each plan was read one tick (one executed
    # action) before its release, so the loop follows its second step: the
    # desired pose still advances one STEP per tick along +x.
    assert state.actions == 3
    assert state.segment.X_to[0, 3] == pytest.approx(3 * STEP)
    assert state.active.actions_at_plan == state.actions - 2


@pytest.mark.parametrize("latency_periods", [0, 1, 2])
def test_a_new_plan_comes_every_execute_steps_actions_whatever_the_latency(
    latency_periods,
):
    """h = 5: with any latency a plan is followed for 5 actions, then the next
    (read latency before, so that it is released as the 5th action ends)."""
    loop = make_loop(
        ScriptedPlanner(states=20), latency=0.5 * latency_periods, execute_steps=5
    )
    state, records = run_ticks(loop, 40)
    planned = [r.tick for r in records if r.planned]
    released = [r.tick + latency_periods for r in records if r.planned]
    assert len(planned) >= 6
    assert set(np.diff(planned)) == {5}
    # Every action after the first release comes from a plan followed for at most
    # 5 actions: the releases are 5 ticks apart, and each tick executed one.
    assert set(np.diff(released)) == {5}
    assert state.actions == 40 - latency_periods


@pytest.mark.parametrize("latency_periods", [0, 1])
def test_a_plan_shorter_than_the_horizon_is_followed_by_the_next_at_once(
    latency_periods,
):
    """h = 5 with 3-step plans: the next plan is read latency before the last
    step is done and released as it ends.  It used to wait for the 5th action,
    which never came: the planner was not called again and the trial ended idle
    after 2 actions."""
    loop = make_loop(
        ScriptedPlanner(states=3), latency=0.5 * latency_periods, execute_steps=5
    )
    state, records = run_ticks(loop, 30)
    assert not state.terminal
    # Every tick after the first plan's latency executes one action.
    assert state.actions == 30 - latency_periods
    planned = [r.tick for r in records if r.planned]
    assert len(planned) >= 9 and max(np.diff(planned)) <= 3
    assert state.idle_ticks == 0


def test_a_hold_plan_is_replanned_until_a_plan_reaches_the_goal():
    """Zero latency, "hold": each tick plans again (the hold plan has no step),
    and the probe moves once a plan reaches the goal.  It used to plan once and
    never again, so that no later plan could move it."""
    planner = ScriptedPlanner(status="NO_GOAL_REACHED")
    loop = make_loop(planner, on_no_goal_plan="hold", latency=0.0)
    state, _ = run_ticks(loop, 4)
    assert planner.calls == 4 and state.actions == 0
    planner.status = "GOAL_REACHED"
    state, _ = loop.tick(state, 2.5, inputs_at(0.0))
    assert planner.calls == 5 and state.actions == 1
    assert state.segment.X_to[0, 3] == pytest.approx(STEP)


@pytest.mark.parametrize("latency", [0.3, 0.75, 1.2])
def test_a_latency_between_ticks_is_refused(latency):
    """Plans are released at ticks: 0.3 s at 0.5 s ticks used to act as 0.5 s
    while the log said 0.3 s."""
    with pytest.raises(ValueError, match="whole number of periods"):
        make_loop(ScriptedPlanner(), latency=latency)


def test_waiting_for_the_first_plan_is_not_idleness():
    """The longest latency allowed (10 periods) used to end every trial as
    no_goal before its first plan came: the wait counted as idle ticks."""
    loop = make_loop(ScriptedPlanner(states=30), latency=5.0, max_idle_ticks=10)
    state, _ = run_ticks(loop, 16)
    assert state.mode == PlannerMode.EXECUTING and state.end_time is None
    assert state.actions == 16 - 10
    assert state.idle_ticks == 0


@pytest.mark.parametrize(("latency", "states"), [(3.0, 2), (5.0, 8)])
def test_waiting_for_a_later_plan_with_steps_is_not_idleness(latency, states):
    """A long latency with plans shorter than it: once the followed plan ran out,
    the wait for the next one counted as idle ticks, and the trial ended no_goal
    after its first plan (2 and 8 actions) although every pending plan would move
    the probe.  A plan whose steps the latency used up still counts as idle."""
    loop = make_loop(ScriptedPlanner(states=states), latency=latency, max_idle_ticks=10)
    state, idle = loop.initial_state(), []
    for k in range(1, 81):
        t = k * loop.settings.period
        state, _ = loop.tick(state, t, inputs_at(state.segment.pose(t)[0, 3]))
        idle.append(state.idle_ticks)
    assert not state.terminal and state.mode != PlannerMode.NO_GOAL
    assert state.actions > 3 * states
    assert max(idle) < 10


def test_every_mode_change_is_logged_with_the_mode_it_left():
    loop = make_loop(ScriptedPlanner(), settle_ticks=1)
    state, records = run_ticks(loop, 3)
    changes = [m for r in records for level, m in r.events if m.startswith("mode ")]
    assert changes == ["mode approaching -> planning", "mode planning -> executing"]


def test_observed_goal_match_ends_the_trial_and_holds():
    loop = make_loop(ScriptedPlanner())
    state, _ = run_ticks(loop, 4)
    assert state.mode == PlannerMode.EXECUTING
    t = 2.5
    state, record = loop.tick(state, t, inputs_at(0.01, graph=goal_graphs()))
    assert state.mode == PlannerMode.GOAL_REACHED and state.end_time == t
    assert state.d_goal == pytest.approx(0.0)
    # The probe followed a plan until now; the ended trial follows none.
    assert state.active is not None and record.following is None
    held = state.segment.pose(t + 10.0)
    assert held[0, 3] == pytest.approx(0.01)
    # Later ticks change nothing but the counter.
    later, record = loop.tick(state, t + 0.5, inputs_at(0.02))
    assert later.mode == PlannerMode.GOAL_REACHED and later.actions == state.actions
    assert record.following is None


def test_a_start_that_shows_the_goal_view_is_no_success_before_an_action():
    loop = make_loop(ScriptedPlanner())
    state = loop.initial_state()
    goal = goal_graphs()
    seen = []
    for k in range(1, 12):  # every observation shows the goal view
        t = 0.5 * k
        x = state.segment.pose(t)[0, 3] if k > 1 else 0.0
        state, _ = loop.tick(state, t, inputs_at(x, graph=goal))
        seen.append((state.mode, state.actions))
        if state.mode == PlannerMode.GOAL_REACHED:
            break
    # Reached at the first observation after the first executed action.
    assert (PlannerMode.GOAL_REACHED, 0) not in seen
    assert state.mode == PlannerMode.GOAL_REACHED and state.actions == 1


def test_the_followed_plan_is_recorded_per_tick():
    loop = make_loop(ScriptedPlanner())
    _, records = run_ticks(loop, 8)
    planned = [r.tick for r in records if r.plan is not None]
    following = [r.following for r in records]
    # Latency one period: each plan is followed from the tick after its own.
    assert following[planned[0]] == planned[0]
    assert set(f for f in following if f is not None) <= set(planned)
    assert all(
        b is None or a is None or b >= a
        for a, b in zip(following, following[1:], strict=False)
    )


def test_the_best_observed_view_is_the_planners_evidence():
    from sono_drake.graph.distance import batch_goal_distance

    near = goal_graphs()
    near.presence[0, 2] = 1.0  # the goal's organs and one more: near, no match
    d_near, d_far = (
        float(batch_goal_distance(g, goal_graphs())[0]) for g in (near, far_graph())
    )
    assert 0.05 < d_near < d_far  # tau 0.05 < near < far
    planner = ScriptedPlanner(states=20)
    loop = make_loop(planner, latency=0.0)
    state = loop.initial_state()
    for k, (x, graph) in enumerate([(0.0, None), (0.004, near), (0.009, None)]):
        state, _ = loop.tick(state, 0.5 * (k + 1), inputs_at(x, graph=graph))
    assert state.best_d_goal == pytest.approx(d_near)
    (problem,) = planner.problems  # planned at the third tick
    assert problem.evidence_d == pytest.approx(d_near)
    np.testing.assert_allclose(problem.evidence_C, [0.004, 0.0, 0.0])


def test_budget_ends_in_no_goal():
    loop = make_loop(ScriptedPlanner(states=500), budget=3)
    state, _ = run_ticks(loop, 8)
    assert state.mode == PlannerMode.NO_GOAL
    assert state.actions == 3


def test_no_goal_plan_with_hold_keeps_the_probe_in_place():
    loop = make_loop(ScriptedPlanner(status="NO_GOAL_REACHED"), on_no_goal_plan="hold")
    state, _ = run_ticks(loop, 6)
    assert state.mode == PlannerMode.PLANNING and state.actions == 0
    assert state.segment.pose(100.0)[0, 3] == pytest.approx(0.0)


def test_no_goal_plan_with_fallback_follows_it():
    loop = make_loop(ScriptedPlanner(status="NO_GOAL_REACHED"))
    state, _ = run_ticks(loop, 6)
    assert state.mode == PlannerMode.EXECUTING and state.actions > 0


def test_planner_failures_hold_then_end_the_trial():
    planner = ScriptedPlanner(fail=True)
    loop = make_loop(planner, max_planner_failures=3)
    state = loop.initial_state()
    statuses = []
    for k in range(1, 6):
        state, record = loop.tick(state, 0.5 * k, inputs_at(0.0))
        statuses.append(record.status)
        assert state.segment.pose(0.5 * k + 0.4)[0, 3] == pytest.approx(0.0)
    assert statuses[:3] == ["FAILED"] * 3
    assert state.mode == PlannerMode.NO_GOAL and planner.calls == 3


def test_a_stopped_controller_is_a_safety_stop():
    loop = make_loop(ScriptedPlanner())
    state, _ = run_ticks(loop, 3)
    state, record = loop.tick(state, 2.0, inputs_at(0.0, stopped=True, safety_events=1))
    assert state.mode == PlannerMode.SAFETY_STOP
    assert any(level == "error" for level, _ in record.events)


def test_warning_events_do_not_stop_the_trial():
    loop = make_loop(ScriptedPlanner())
    state, _ = run_ticks(loop, 3)
    state, record = loop.tick(state, 2.0, inputs_at(0.0, safety_events=4))
    assert state.mode == PlannerMode.EXECUTING
    assert any("JOINT_LIMIT" in message for _, message in record.events)


def test_uncoupled_ticks_hold_and_add_no_history():
    loop = make_loop(ScriptedPlanner())
    state, _ = run_ticks(loop, 3)
    before = len(state.history)
    state, _ = loop.tick(state, 2.0, inputs_at(0.0, coupled=False))
    assert len(state.history) == before
    assert state.segment.duration == 0.0


def test_history_keeps_the_latest_h_and_pads_with_the_first():
    loop = make_loop(ScriptedPlanner())
    state, _ = run_ticks(loop, 2)
    problem = loop._problem(state)
    assert problem.history_mask.tolist() == [False, True, True]
    np.testing.assert_array_equal(problem.history_poses[0], problem.history_poses[1])
    state, _ = run_ticks(loop, 7)
    assert len(state.history) == 3 and loop._problem(state).history_mask.all()


def test_the_patient_atlas_prior_reaches_the_planner():
    prior = np.array([0.01, 0.02, 0.03])
    state, _ = run_ticks(make_loop(ScriptedPlanner(), prior_C=prior), 2)
    problem = make_loop(ScriptedPlanner(), prior_C=prior)._problem(state)
    np.testing.assert_array_equal(problem.prior_C, prior)
    assert make_loop(ScriptedPlanner())._problem(state).prior_C is None


def test_ticks_are_deterministic_and_never_mutate_the_state():
    loop = make_loop(ScriptedPlanner())
    a, _ = run_ticks(loop, 6)
    b, _ = run_ticks(loop, 6)
    np.testing.assert_array_equal(a.segment.X_to, b.segment.X_to)
    assert a.actions == b.actions and a.mode == b.mode
    frozen = loop.initial_state()
    snapshot = frozen.segment.X_to.copy()
    loop.tick(frozen, 0.5, inputs_at(0.003))
    np.testing.assert_array_equal(frozen.segment.X_to, snapshot)
    assert frozen.mode == PlannerMode.APPROACHING and frozen.tick == 0


def test_segment_rotation_interpolates_about_a_fixed_axis():
    from sono_drake.planning.closed_loop import Segment

    angle = np.deg2rad(40.0)
    R = np.array(
        [
            [np.cos(angle), -np.sin(angle), 0],
            [np.sin(angle), np.cos(angle), 0],
            [0, 0, 1],
        ]
    )
    X_to = np.eye(4)
    X_to[:3, :3] = R
    half = Segment(np.eye(4), X_to, 0.0, 1.0).pose(0.5)
    expected = np.deg2rad(20.0)
    assert np.arctan2(half[1, 0], half[0, 0]) == pytest.approx(expected)


def test_plans_that_never_move_the_probe_end_the_trial():
    loop = make_loop(
        ScriptedPlanner(status="NO_GOAL_REACHED"),
        on_no_goal_plan="hold",
        max_idle_ticks=4,
    )
    state, _ = run_ticks(loop, 6)
    assert state.mode == PlannerMode.NO_GOAL and state.actions == 0


def test_one_tick_moves_the_desired_pose_at_most_one_dataset_step():
    loop = make_loop(ScriptedPlanner(states=10), max_step_m=0.004, latency=0.0)
    state, _ = loop.tick(loop.initial_state(), 0.5, inputs_at(0.0))
    # The plan's 5 mm step is cut to the 4 mm bound.
    assert state.segment.X_to[0, 3] == pytest.approx(0.004)


def test_the_array_direction_stays_within_the_twist_range_of_the_start():
    from sono_drake.imaging.poses import rotation_matrix_from_vector as _rotation_exp
    from sono_drake.planning.closed_loop import Segment, _limit_twist, twist_angle

    X = np.eye(4)
    X[:3, :3] = _rotation_exp(np.array([0.0, 0.0, np.deg2rad(130.0)]))
    limited = _limit_twist(X, np.eye(4), -np.deg2rad(100.0), np.deg2rad(100.0))
    assert twist_angle(limited, np.eye(4)) == pytest.approx(np.deg2rad(100.0))
    np.testing.assert_allclose(limited[:3, 2], X[:3, 2], atol=1e-12)  # axis kept
    inside = Segment(np.eye(4), X, 0.0, 1.0).pose(0.5)  # 65 deg: unchanged
    np.testing.assert_array_equal(
        _limit_twist(inside, np.eye(4), -np.deg2rad(100), np.deg2rad(100)), inside
    )
    # An asymmetric range: at most 30 deg one way.
    one_way = _limit_twist(inside, np.eye(4), -np.deg2rad(100), np.deg2rad(30))
    assert twist_angle(one_way, np.eye(4)) == pytest.approx(np.deg2rad(30.0))


def test_plan_persistence_follows_a_goal_plan_until_a_shorter_one_comes():
    planner = ScriptedPlanner(states=10)
    loop = make_loop(planner, latency=0.0, config=PlannerConfig(persist_actions=3))
    state, records = run_ticks(loop, 4)
    # Plans at ticks 2 and 3 (9 and 8 actions left of the first, 10 new) were set
    # aside; after 3 executed actions the plan of tick 4 took over.
    assert [r.planned for r in records] == [True] * 4
    assert [r.kept for r in records] == [False, True, True, False]
    assert state.active.tick == 4 and state.active.actions_at_plan == 3
    planner.states = 2  # shorter than the 9 left: taken at once
    state, record = loop.tick(state, 2.5, inputs_at(state.segment.pose(2.5)[0, 3]))
    assert not record.kept and state.active.tick == 5
    # Without persistence every plan takes over.
    plain = make_loop(ScriptedPlanner(states=10), latency=0.0)
    state, records = run_ticks(plain, 4)
    assert not any(r.kept for r in records) and state.active.tick == 4


def test_plan_persistence_with_latency_compares_what_both_plans_have_left():
    planner = ScriptedPlanner(states=10)
    loop = make_loop(planner, latency=0.5, config=PlannerConfig(persist_actions=5))
    state, records = run_ticks(loop, 4)
    # Tick 1 plans (released at tick 2); the plans of ticks 2 and 3, released one
    # tick later, have 9 left against the followed one's 9 and 8: set aside.
    assert [r.kept for r in records] == [False, False, True, True]
    assert state.active.tick == 1
    assert state.segment.X_to[0, 3] == pytest.approx(3 * STEP)


def _very_far_graph() -> GraphBatch:
    g = GraphBatch.empty(1, DEFAULT_SCHEMA)
    g.presence[0, 2:] = 1.0  # d_goal 1.0 against goal_graphs (far_graph: 0.43)
    return g


def _local_loop(planner):
    # tau = 0.05: a search starts at an observed d_goal <= 0.5.
    config = PlannerConfig(persist_actions=0, local_tau_scale=10.0)
    return make_loop(planner, config=config, latency=0.0)


def _tick_at_desired(loop, state, t, graph, offset=None):
    """One tick with the probe exactly at the desired pose (full pose), or at
    ``offset`` @ the desired pose."""
    X = state.segment.pose(t)
    inputs = TickInputs(
        coupled=True,
        graph=graph,
        X_BP=X if offset is None else offset @ X,
        in_contact=True,
        safety_events=0,
    )
    return loop.tick(state, t, inputs)


def test_local_search_moves_poll_the_best_view_and_drop_the_plans():
    from sono_drake.planning.local_search import poll_moves

    planner = ScriptedPlanner(states=10)
    loop = _local_loop(planner)
    state = loop.initial_state()
    for k in range(1, 4):  # far from the goal: plans are followed
        state, record = _tick_at_desired(loop, state, 0.5 * k, _very_far_graph())
        assert not record.local
    assert state.active is not None and planner.calls == 3
    base = state.segment.pose(2.0)
    state, record = _tick_at_desired(loop, state, 2.0, far_graph())
    assert record.local and not record.planned
    assert state.active is None and state.pending is None
    assert state.mode == PlannerMode.EXECUTING and state.actions == 4
    moves = poll_moves(4.5, 4.0)  # PlannerConfig's local_step_mm / local_turn_deg
    assert any(np.allclose(state.segment.X_to, base @ M, atol=1e-12) for M in moves)
    # The same view everywhere: 10 full and 10 halved polls find nothing better,
    # the probe returns to the base, and the planner plans again from there.
    local_moves = 1
    for k in range(5, 80):
        state, record = _tick_at_desired(loop, state, 0.5 * k, far_graph())
        if not record.local:
            break
        local_moves += 1
    assert record.planned and planner.calls == 4
    assert 21 <= local_moves <= 60
    np.testing.assert_allclose(planner.problems[0].current_pose, base, atol=1e-12)
    assert state.search.searches == 1 and not state.search.active


def test_a_tick_with_a_local_search_leaves_its_input_state_unchanged():
    loop = _local_loop(ScriptedPlanner())
    state, _ = _tick_at_desired(loop, loop.initial_state(), 0.5, far_graph())
    a, _ = _tick_at_desired(loop, state, 1.0, far_graph())
    b, _ = _tick_at_desired(loop, state, 1.0, far_graph())  # the same state again
    np.testing.assert_array_equal(a.segment.X_to, b.segment.X_to)
    assert a.search.spent == b.search.spent == state.search.spent + 1


def test_local_search_with_a_steady_tracking_offset_returns_to_the_measured_base():
    # The measured probe sits a steady 3 mm off the desired pose (pressed into the
    # phantom along a tilted beam).  The search's moves are made in measured poses
    # and applied to the desired one, so the offset does not add up: the probe
    # ends where it observed the base view, and the planner plans from there.
    offset = np.eye(4)
    offset[:3, 3] = [0.003, -0.001, 0.0]

    planner = ScriptedPlanner(states=10)
    loop = _local_loop(planner)
    state = loop.initial_state()
    for k in range(1, 4):
        state, record = _tick_at_desired(
            loop, state, 0.5 * k, _very_far_graph(), offset
        )
    base_measured = offset @ state.segment.pose(2.0)
    state, record = _tick_at_desired(loop, state, 2.0, far_graph(), offset)
    assert record.local
    local_moves = 1
    drift = []
    for k in range(5, 80):
        state, record = _tick_at_desired(loop, state, 0.5 * k, far_graph(), offset)
        if not record.local:
            break
        local_moves += 1
        measured = offset @ state.segment.pose(0.5 * k)
        drift.append(np.linalg.norm(measured[:3, 3] - base_measured[:3, 3]))
    assert record.planned and 21 <= local_moves <= 60
    # Every polled pose lies within one poll move (4.5 mm, plus the rotation's
    # lever) of the base, never a tick's offset further per move.
    assert max(drift) < 0.0055
    np.testing.assert_allclose(
        planner.problems[0].current_pose, base_measured, atol=1e-9
    )


def test_late_local_search_travels_back_to_the_best_measured_view():
    # tau = 0.05: no early search (1 tau) at far_graph's 0.43; from 6 executed
    # actions on a search may start at the best view within 10 tau.
    config = PlannerConfig(
        persist_actions=0,
        local_tau_scale=1.0,
        local_late_actions=6,
        local_late_tau_scale=10.0,
    )
    planner = ScriptedPlanner(states=10)
    loop = make_loop(planner, config=config, latency=0.0)
    state = loop.initial_state()
    state, record = _tick_at_desired(loop, state, 0.5, far_graph())
    assert record.planned and not record.local
    best = state.segment.pose(0.5)  # where the best view so far was measured
    np.testing.assert_allclose(state.best_view_X_BP, best)
    k = 1
    while state.actions < 6:  # the plans lead along +x, to worse views
        k += 1
        state, record = _tick_at_desired(loop, state, 0.5 * k, _very_far_graph())
        assert not record.local
    # Now late: the search's first moves go back toward the best view, 5 mm
    # (STEP) per action, then it polls around it.
    x_far = state.segment.X_to[0, 3]  # where the next tick measures the probe
    assert x_far - best[0, 3] == pytest.approx(6 * STEP)
    xs = []
    for _ in range(6):
        k += 1
        state, record = _tick_at_desired(loop, state, 0.5 * k, _very_far_graph())
        assert record.local and not record.planned
        xs.append(state.segment.X_to[0, 3])
    np.testing.assert_allclose(xs, x_far - STEP * np.arange(1, 7), atol=1e-12)
    np.testing.assert_allclose(state.segment.X_to, best, atol=1e-12)
    assert state.search.searches == 1 and state.search.active
