"""The local search's compass polls on a scripted observed goal distance
(planning.local_search)."""

from __future__ import annotations

import numpy as np
import pytest

from sono_drake.planning.local_search import LocalSearch, limited_move, poll_moves
from sono_drake.planning.planner import PlanFollower


def _search(**overrides) -> LocalSearch:
    settings = dict(
        tau=0.1, tau_scale=2.0, step_mm=4.0, turn_deg=6.0, budget=60, seed=0
    )
    settings.update(overrides)
    rng = np.random.default_rng(settings.pop("seed"))
    return LocalSearch(rng=rng, **settings)


def _bowl(target_mm):
    """Observed d_goal: 0.01 per mm from a target position (no rotation term)."""
    target = np.asarray(target_mm, float) * 1e-3

    def d_goal(X):
        return 10.0 * float(np.linalg.norm(X[:3, 3] - target))

    return d_goal


def _run(search, d_goal, X, limit=500):
    """Execute the search's actions from X until it hands back; returns the poses."""
    poses = [X]
    for _ in range(limit):
        action = search.next_action(poses[-1], d_goal(poses[-1]))
        if action is None:
            return poses
        poses.append(poses[-1] @ action)
    raise AssertionError("the search did not hand back")


def test_poll_moves_are_the_ten_compass_moves():
    moves = poll_moves(4.0, 90.0)
    translations = moves[:4, :3, 3] * 1e3
    np.testing.assert_allclose(
        translations, [[4, 0, 0], [-4, 0, 0], [0, 4, 0], [0, -4, 0]], atol=1e-12
    )
    np.testing.assert_allclose(moves[:4, :3, :3], np.repeat(np.eye(3)[None], 4, 0))
    # +90 deg about x maps y to z; about z (twist) maps x to y.
    np.testing.assert_allclose(moves[4, :3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(moves[5, :3, :3] @ [0, 1, 0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(moves[8, :3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(moves[4:, :3, 3], 0.0)


def test_no_search_above_the_start_threshold():
    search = _search()
    assert search.next_action(np.eye(4), 0.21) is None  # > 2 x 0.1
    assert not search.active and search.searches == 0 and search.spent == 0
    assert _search(tau_scale=0.0).next_action(np.eye(4), 0.0) is None  # off


def test_descends_to_the_bowl_minimum_and_ends_at_the_best_view():
    d_goal = _bowl([12.0, -8.0, 0.0])  # 3 steps along +x, 2 along -y
    search = _search(turn_deg=4.0, budget=300)
    poses = _run(search, d_goal, np.eye(4))
    # Rotations do not change this d_goal; the halved sweep's 2-mm polls around
    # the final base found nothing better, so it lies within 2 mm per axis.
    np.testing.assert_allclose(poses[-1][:3, 3], [0.012, -0.008, 0.0], atol=2e-3)
    best = min(d_goal(X) for X in poses)
    assert d_goal(poses[-1]) == pytest.approx(best, abs=1e-12)  # the best view
    assert d_goal(poses[-1]) < 0.25 * d_goal(poses[0])
    assert search.searches == 1 and not search.active
    assert search.spent == len(poses) - 1 < search.budget  # a minimum, not the budget


def _arrivals(search, d_goal, X):
    """The poses the search's uncut actions reached (polled poses and the way
    back), and all poses."""
    poses, arrived = [X], []
    for _ in range(500):
        action = search.next_action(poses[-1], d_goal(poses[-1]))
        if action is None:
            return arrived, poses
        poses.append(poses[-1] @ action)
        if not search.cut:
            arrived.append(poses[-1])
    raise AssertionError("the search did not hand back")


def test_flat_views_poll_each_move_full_then_halved_and_return():
    X0 = np.eye(4)
    X0[:3, 3] = [0.05, 0.0, 0.0]
    search = _search(turn_deg=4.0)
    arrived, poses = _arrivals(search, lambda X: 0.1, X0)
    # Every poll is the BASE moved (not the probe): the 10 full moves, then the
    # 10 halved ones, each once, then back to the base.
    assert len(arrived) == 21
    for sweep, (step, turn) in enumerate([(4.0, 4.0), (2.0, 2.0)]):
        expected = [X0 @ M for M in poll_moves(step, turn)]
        got = arrived[10 * sweep : 10 * sweep + 10]
        for X in expected:
            assert sum(np.allclose(X, Y, atol=1e-12) for Y in got) == 1
    np.testing.assert_allclose(poses[-1], X0, atol=1e-12)
    # Opposite polls are 8 mm apart: some need two actions, none more than 5 mm
    # or 4 deg.
    assert search.spent == len(poses) - 1 > 21
    for a, b in zip(poses[:-1], poses[1:], strict=True):
        step = np.linalg.inv(a) @ b
        assert np.linalg.norm(step[:3, 3]) <= 5e-3 + 1e-12
        cos = np.clip((np.trace(step[:3, :3]) - 1) / 2, -1, 1)
        assert np.degrees(np.arccos(cos)) <= 4.0 + 1e-9


def test_a_view_on_the_way_that_is_better_becomes_the_base():
    search = _search(turn_deg=4.0)
    X = np.eye(4)
    for _ in range(50):  # flat views until an action is cut on its way
        X = X @ search.next_action(X, 0.1)
        if search.cut:
            break
    assert search.cut
    heading = search.polled
    action = search.next_action(X, 0.05)  # this view, on the way, is better
    np.testing.assert_allclose(search.base, X)
    assert search.base_d == 0.05
    # The move that was being polled is polled first around the new base.
    M = poll_moves(4.0, 4.0)[heading]
    np.testing.assert_allclose(X @ action, X @ M, atol=1e-12)


def test_budget_bounds_the_polls_and_the_way_back_adds_at_most_three():
    d_goal = _bowl([200.0, 0.0, 0.0])  # far: the search would walk 50 steps
    search = _search(tau_scale=1e3, budget=9, turn_deg=4.0)
    poses = _run(search, d_goal, np.eye(4))
    assert 9 <= search.spent == len(poses) - 1 <= 12
    # It ends at the best view seen (the base).
    best = min(poses, key=d_goal)
    np.testing.assert_allclose(poses[-1], best, atol=1e-12)
    # No budget left: no new search, however good the view.
    assert search.next_action(poses[-1], 0.0) is None


def test_limited_move_cuts_translation_and_rotation_by_one_fraction():
    X_to = poll_moves(12.0, 0.0)[0]  # 12 mm along x
    action, cut = limited_move(np.eye(4), X_to, 5.0, 4.0)
    assert cut
    np.testing.assert_allclose(action[:3, 3], [0.005, 0, 0], atol=1e-12)
    X_to = poll_moves(2.0, 10.0)[8] @ poll_moves(2.0, 0.0)[0]  # 10 deg, 2 mm
    action, cut = limited_move(np.eye(4), X_to, 5.0, 4.0)
    assert cut  # rotation bound: fraction 0.4
    np.testing.assert_allclose(
        action[:3, :3], poll_moves(0.0, 4.0)[8][:3, :3], atol=1e-12
    )
    np.testing.assert_allclose(action[:3, 3], 0.4 * X_to[:3, 3], atol=1e-12)
    action, cut = limited_move(np.eye(4), poll_moves(3.0, 0.0)[2], 5.0, 4.0)
    assert not cut
    np.testing.assert_allclose(action, poll_moves(3.0, 0.0)[2], atol=1e-12)


def test_a_new_search_starts_only_below_the_earlier_minimum():
    search = _search()
    _run(search, lambda X: 0.15, np.eye(4))
    assert search.resume_below == 0.15
    assert search.next_action(np.eye(4), 0.15) is None
    assert search.next_action(np.eye(4), 0.14) is not None
    assert search.searches == 2


def test_same_seed_same_polls_and_another_seed_other_order():
    def actions(seed):
        search = _search(seed=seed)
        return np.stack(_run(search, lambda X: 0.1, np.eye(4)))

    np.testing.assert_array_equal(actions(3), actions(3))
    assert not np.allclose(actions(3), actions(4))


def test_follower_forgets_its_plan_on_a_local_move():
    follower = PlanFollower(10, 3, search=_search())
    follower.actions, follower.followed, follower.goal = np.eye(4)[None], 2, True
    assert follower.local_action(np.eye(4), 0.5) is None  # above 2 tau: plan
    assert len(follower.actions) == 1 and follower.goal
    assert follower.local_action(np.eye(4), 0.15) is not None
    assert len(follower.actions) == 0 and not follower.goal
    assert PlanFollower(10).local_action(np.eye(4), 0.0) is None  # no search


@pytest.mark.parametrize(
    "field, value",
    [
        ("budget", -1),
        ("tau_scale", -0.5),
        ("step_mm", float("nan")),
        ("late_after", -1),
        ("late_tau_scale", -1.0),
    ],
)
def test_bad_settings_raise(field, value):
    with pytest.raises(ValueError, match=field):
        _search(**{field: value})


def test_the_paper_planner_has_no_local_search_and_bad_settings_raise():
    from sono_drake.planning.planner import PlannerConfig

    assert PlannerConfig.paper().local_tau_scale == 0.0
    rng = np.random.default_rng(0)
    assert LocalSearch.from_config(PlannerConfig.paper(), 0.1, rng) is None
    paper = PlannerConfig.paper()
    assert paper.local_late_actions == 0 and paper.local_late_tau_scale == 0.0
    search = LocalSearch.from_config(
        PlannerConfig(local_actions=7, local_late_actions=20), 0.1, rng
    )
    assert search.budget == 7 and search.tau_scale == PlannerConfig().local_tau_scale
    assert search.late_after == 20
    assert search.late_tau_scale == PlannerConfig().local_late_tau_scale
    for name, value in [
        ("local_actions", -1),
        ("local_turn_deg", -2.0),
        ("local_late_actions", -3),
        ("local_late_tau_scale", float("inf")),
    ]:
        with pytest.raises(ValueError, match=name):
            PlannerConfig(**{name: value})


def test_late_threshold_applies_only_from_late_after_actions():
    search = _search(tau_scale=1.5, late_tau_scale=3.0, late_after=75)
    # 0.25 = 2.5 tau: above the early threshold, below the late one.
    assert search.next_action(np.eye(4), 0.25, executed=74) is None
    assert search.searches == 0
    assert search.next_action(np.eye(4), 0.25, executed=75) is not None
    assert search.searches == 1 and search.active
    # Off without a late threshold, whatever the count.
    off = _search(tau_scale=1.5, late_after=75)
    assert off.next_action(np.eye(4), 0.25, executed=140) is None


def test_late_budget_adds_the_search_budget_once():
    search = _search(budget=10, late_tau_scale=3.0, late_after=50)
    search.spent = 10  # the early searches used theirs
    assert search.next_action(np.eye(4), 0.1, executed=49) is None
    assert search.next_action(np.eye(4), 0.1, executed=50) is not None
    search = _search(budget=10, late_tau_scale=3.0, late_after=50)
    search.spent = 20
    assert search.next_action(np.eye(4), 0.1, executed=60) is None


def test_late_search_travels_to_the_best_view_and_polls_around_it():
    # The best view, 40 mm along +x, was seen earlier; the probe is at the origin
    # with a worse view.  d_goal is a bowl around 44 mm along +x.
    d_goal = _bowl([44.0, 0.0, 0.0])
    best = np.eye(4)
    best[0, 3] = 0.040
    search = _search(
        tau_scale=1.0, late_tau_scale=3.0, late_after=10, budget=100, turn_deg=4.0
    )
    X = np.eye(4)
    assert d_goal(X) > 3.0 * search.tau  # no search here on its own
    poses = [X]
    action = search.next_action(X, d_goal(X), executed=10, best=(best, d_goal(best)))
    assert action is not None and search.searches == 1
    np.testing.assert_allclose(search.base, best)
    for k in range(500):
        poses.append(poses[-1] @ action)
        action = search.next_action(
            poses[-1], d_goal(poses[-1]), executed=11 + k, best=(best, d_goal(best))
        )
        if action is None:
            break
    steps = np.linalg.norm(np.diff([P[:3, 3] for P in poses], axis=0), axis=1)
    assert steps.max() <= 5e-3 + 1e-12  # within the step bound
    # The first 8 actions go straight toward the best view (40 mm in 5-mm steps).
    np.testing.assert_allclose(poses[8][:3, 3], [0.040, 0, 0], atol=1e-9)
    np.testing.assert_allclose([P[1, 3] for P in poses[:9]], 0.0, atol=1e-12)
    # Then it polls and ends within the halved sweep's 2 mm of the bowl's bottom.
    np.testing.assert_allclose(poses[-1][:3, 3], [0.044, 0, 0], atol=2e-3)
    assert search.searches == 1 and not search.active


def test_late_search_does_not_travel_where_no_budget_would_be_left_to_poll():
    """A late search whose way to the best view (40 mm: 8 actions of 5 mm) would
    spend the rest of its budget does not start; with room for a poll it does."""
    best = np.eye(4)
    best[0, 3] = 0.040
    for spent, starts in ((12, False), (11, True)):  # late budget 2 x 10 = 20
        search = _search(tau_scale=1.0, late_tau_scale=3.0, late_after=10, budget=10)
        search.spent = spent
        action = search.next_action(np.eye(4), 0.29, executed=30, best=(best, 0.2))
        assert (action is not None) == starts
        assert search.searches == int(starts) and search.active == starts
        assert search.resume_below == float("inf")  # nothing was searched
    # Where the search stands it needs no travel: it starts with 1 action left.
    search = _search(tau_scale=1.0, late_tau_scale=3.0, late_after=10, budget=10)
    search.spent = 19
    assert search.next_action(np.eye(4), 0.2, executed=30, best=(best, 0.2)) is not None


def test_late_search_does_not_travel_to_a_view_no_better_than_the_current():
    search = _search(tau_scale=1.0, late_tau_scale=3.0, late_after=10)
    far = np.eye(4)
    far[0, 3] = 0.05
    action = search.next_action(np.eye(4), 0.2, executed=20, best=(far, 0.2))
    # Equal d_goal: the search starts here (the latest of equals), not there.
    np.testing.assert_allclose(search.base, np.eye(4))
    assert np.linalg.norm(action[:3, 3]) <= 4.5e-3
