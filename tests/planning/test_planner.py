"""The recursive-imagination planner on a scripted imaginer (tests/planning)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from sono_drake.planning.planner import (
    BranchEnd,
    Plan,
    PlanFollower,
    PlannerConfig,
    PlanStatus,
    WorldModelImaginer,
    best_observed_view,
    keeps_followed_plan,
    plan,
)
from tests.planning.scripted import FlatSkin, ScriptedImaginer, start_problem

# The paper's planner without noise: candidate c moves 4.5 mm per step at angle
# 2 pi c / 8 in the x-y plane.
EXACT = PlannerConfig.paper(
    sigma_translation_mm=0.0, sigma_rotation_deg=0.0, nominal_step_mm=4.5
)
TAU = 0.05


@pytest.fixture(autouse=True)
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.mark.parametrize("future", [1, 3])
def test_picks_the_shortest_goal_reaching_branch(future):
    # Goal where x >= 20 mm or y <= -12 mm: the +x branch (0) needs 5 steps
    # (22.5 mm), the -y branch (6) 3 steps (13.5 mm), the diagonals more.
    imaginer = ScriptedImaginer(
        future=future, goal=lambda p: p[0] >= 0.02 or p[1] <= -0.012
    )
    (result,) = plan([start_problem()], imaginer, TAU, EXACT)
    assert result.status == PlanStatus.GOAL_REACHED
    assert result.chosen == 6
    chosen = result.branches[6]
    assert chosen.end == BranchEnd.GOAL and len(chosen.poses) == 3
    assert chosen.path_length_m == pytest.approx(3 * 0.0045)
    assert len(result.branches[0].poses) == 5
    np.testing.assert_allclose(result.poses[-1][:3, 3], [0, -0.0135, 0], atol=1e-12)
    # The plan's relative actions rebuild its poses from the current pose.
    X = np.eye(4)
    for A in result.actions:
        X = X @ A
    np.testing.assert_allclose(X, result.poses[-1], atol=1e-12)


def test_no_goal_reached_falls_back_to_the_lowest_goal_distance():
    # d_goal falls toward the attractor at +x: the +x branch gets closest.
    config = replace(EXACT, max_states=12)
    imaginer = ScriptedImaginer(attractor=(0.03, 0.0))
    (result,) = plan([start_problem()], imaginer, TAU, config)
    assert result.status == PlanStatus.NO_GOAL_REACHED
    assert all(b.end == BranchEnd.LIMIT for b in result.branches)
    assert all(len(b.poses) == 12 for b in result.branches)  # n_max, K = 3 chunks
    assert result.chosen == 0
    best = int(np.argmin(result.branches[0].goal_distance))
    # Closest approach to x = 30 mm at 7 steps (31.5 mm); the plan stops there.
    assert best == 6 and len(result.poses) == 7


def test_an_invalid_state_past_the_limit_does_not_end_a_branch_invalid():
    # K = 3 chunks, n_max = 2: the +y branch keeps y = 4.5, 9 mm; its third state
    # (13.5 mm, behind the wall at 12 mm) lies past n_max and is never imagined.
    problem = start_problem(skin=FlatSkin(wall_y=0.012))
    config = replace(EXACT, candidates=4, max_states=2)
    (result,) = plan([problem], ScriptedImaginer(future=3), TAU, config)
    assert [len(b.poses) for b in result.branches] == [2, 2, 2, 2]
    assert all(b.end == BranchEnd.LIMIT for b in result.branches)
    assert all(b.invalid_check is None for b in result.branches)
    # One state further the wall is reached within the limit: invalid there.
    (result,) = plan(
        [problem], ScriptedImaginer(future=3), TAU, replace(config, max_states=3)
    )
    assert result.branches[1].end == BranchEnd.INVALID
    assert len(result.branches[1].poses) == 2


def test_invalid_states_end_branches_just_before_them():
    # Wall at y = 10 mm: the +y branch (2) keeps y = 4.5, 9 mm; the -x branch (4)
    # sees nothing present from x = -10 mm on: keeps x = -4.5, -9 mm.
    imaginer = ScriptedImaginer(empty=lambda p: p[0] <= -0.01)
    problem = start_problem(skin=FlatSkin(wall_y=0.01))
    (result,) = plan([problem], imaginer, TAU, replace(EXACT, max_states=30))
    for j in (2, 4):
        assert result.branches[j].end == BranchEnd.INVALID
        assert len(result.branches[j].poses) == 2
    assert result.branches[0].end == BranchEnd.LIMIT
    # Why: the wall is the skin's (a skin model that does not name its checks),
    # nothing present is "empty"; branches that did not end invalid have none.
    assert result.branches[2].invalid_check == "skin"
    assert result.branches[4].invalid_check == "empty"
    assert result.branches[0].invalid_check is None
    # A trial's follower tallies every plan's branch ends: +x and the two -y
    # diagonal / -y branches run to the limit (0, 6, 7), the three toward +y meet
    # the wall (1, 2, 3: the -x +y diagonal meets it at the same step as the
    # empty region), the -x ones find nothing present (4, 5).
    follower = PlanFollower(10)
    follower.choose(result)
    follower.choose(result)
    assert follower.branch_ends == {"limit": 6, "skin": 6, "empty": 4}


class _PlaneSurface:
    """The skin z = 0 of B, outward normal +z; (theta, height) = (x, y)."""

    def closest_points(self, p):
        closest = p * np.array([1.0, 1.0, 0.0])
        normals = np.repeat([[0.0, 0.0, 1.0]], len(p), 0)
        return closest, normals, np.abs(p[:, 2])

    def point_to_param(self, points):
        return points[:, 0], points[:, 1]


def test_skin_model_names_the_check_a_pose_fails():
    from sono_drake.imaging.poses import rotation_matrix_from_vector
    from sono_drake.planning.planner import SkinModel

    skin = SkinModel(
        X_CB=np.eye(4),
        surface=_PlaneSurface(),
        region={"theta": (-0.1, 0.1), "height": (-0.1, 0.1)},
        max_tilt_rad=np.deg2rad(30.0),
        volume_bounds_B=np.array([[-0.05, -0.05, -0.2], [0.05, 0.05, 0.2]]),
    )

    def pose(x=0.0, y=0.0, z=0.0, tilt_deg=0.0):
        X = np.eye(4)  # beam z_P along -z: into the body
        X[:3, :3] = rotation_matrix_from_vector(
            [np.deg2rad(tilt_deg), 0.0, 0.0]
        ) @ np.diag([1.0, -1.0, -1.0])
        X[:3, 3] = [x, y, z]
        return X

    cases = {
        None: pose(),
        "skin_band": pose(z=0.02),  # 20 mm off the skin, band 10 mm
        "window": pose(x=0.2),
        "tilt": pose(tilt_deg=40.0),  # limit 30 + tolerance 5
        "volume": pose(x=0.08),  # inside the window, outside the label map
        "non_finite": np.full((4, 4), np.nan),
    }
    band, tolerance = 0.01, np.deg2rad(5.0)
    for expected, X in cases.items():
        assert skin.failed_check(X, band, tolerance) == expected
    valid = skin.valid_poses(np.stack(list(cases.values())), band, tolerance)
    np.testing.assert_array_equal(valid, [True] + [False] * 5)
    # Checks come in order: a pose off the band AND outside the window is
    # reported off the band; within the tilt tolerance it is valid.
    assert skin.failed_check(pose(x=0.2, z=0.02), band, tolerance) == "skin_band"
    assert skin.failed_check(pose(tilt_deg=33.0), band, tolerance) is None


def test_finished_branches_leave_the_batch():
    # Two trials planned together (16 branches), a wall at y = 10 mm and nothing
    # present below y = -10 mm: the +-y branches (2, 6) end in the first chunk
    # (3 steps of 4.5 mm reach 13.5 mm), the four diagonals (|y| = 3.2 mm per
    # step) in the second, the +-x branches (0, 4) run to the limit.
    imaginer = ScriptedImaginer(empty=lambda p: p[1] <= -0.01)
    problems = [start_problem(skin=FlatSkin(wall_y=0.01)) for _ in range(2)]
    plan(problems, imaginer, TAU, replace(EXACT, max_states=9))
    assert imaginer.batch_sizes == [16, 12, 4]


def test_imagination_limit_cuts_the_last_chunk():
    imaginer = ScriptedImaginer()
    (result,) = plan([start_problem()], imaginer, TAU, replace(EXACT, max_states=7))
    assert [len(b.poses) for b in result.branches] == [7] * 8
    assert imaginer.batch_sizes == [8, 8, 8]


def test_same_seed_same_plan_and_noise_follows_the_last_action():
    config = PlannerConfig.paper(max_states=9)
    last = np.array([4.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    problem = start_problem(last_action=last)
    a = plan([problem], ScriptedImaginer(), TAU, config, seed=3)[0]
    b = plan([problem], ScriptedImaginer(), TAU, config, seed=3)[0]
    c = plan([problem], ScriptedImaginer(), TAU, config, seed=4)[0]
    first = np.stack([br.first_action for br in a.branches])
    np.testing.assert_array_equal(first, [br.first_action for br in b.branches])
    np.testing.assert_array_equal(a.poses, b.poses)
    assert not np.allclose(first, [br.first_action for br in c.branches])
    # Candidates scatter around the last action with the configured sigma: their
    # mean lies within 3 standard errors (sigma / sqrt(8)) of it, 1.6 mm, where
    # candidates centred on zero would be 4 mm off.
    standard_error = config.sigma_translation_mm / np.sqrt(len(first))
    assert np.abs(first.mean(0)[:3] - last[:3]).max() < 3 * standard_error


def test_candidate_noise_has_the_configured_sigma_per_component():
    """Many candidates at once: each translation component's sd is
    sigma_translation_mm, each rotation component's sigma_rotation_deg in rad (the
    action's units: mm and rad), around the last action."""
    from sono_drake.planning.planner import candidate_actions

    config = PlannerConfig.paper(
        candidates=20_000, sigma_translation_mm=0.7, sigma_rotation_deg=2.0
    )
    last = np.array([4.0, -1.0, 0.5, 0.02, 0.0, -0.01])
    actions = candidate_actions(
        start_problem(last_action=last), config, np.random.default_rng(0)
    )
    assert actions.shape == (20_000, 6)
    noise = actions - last
    np.testing.assert_allclose(noise.mean(0), 0.0, atol=0.03)
    sd = noise.std(0, ddof=1)
    np.testing.assert_allclose(sd[:3], 0.7, rtol=0.03)
    np.testing.assert_allclose(sd[3:], np.deg2rad(2.0), rtol=0.03)


def test_a_noise_key_gives_a_trial_candidates_of_its_own():
    config = PlannerConfig.paper(max_states=6)
    last = np.array([4.0, 0.0, 0.0, 0.0, 0.0, 0.0])

    def first_actions(problems):
        plans = plan(problems, ScriptedImaginer(), TAU, config, seed=3)
        return [np.stack([b.first_action for b in p.branches]) for p in plans]

    keyed = [replace(start_problem(last_action=last), noise_key=k) for k in (5, 9)]
    alone = first_actions([keyed[1]])[0]
    # With a key: the same candidates alone or after another trial.
    np.testing.assert_array_equal(first_actions(keyed)[1], alone)
    # A different key, different noise; without keys the second trial of a call
    # draws after the first, so its candidates depend on what else is planned.
    assert not np.allclose(first_actions(keyed)[0], alone)
    shared = [start_problem(last_action=last)] * 2
    assert not np.allclose(first_actions(shared)[1], first_actions(shared[:1])[0])


def test_a_trials_imagination_does_not_depend_on_the_trials_beside_it():
    # With its noise key a trial gets the same plan alone and beside others, up
    # to float rounding: a batch of another size may round the model's products
    # differently (here by < 1e-6 m), where other candidates would move a branch
    # by millimetres.
    from sono_drake.graph.schema import DEFAULT_SCHEMA
    from sono_drake.learning.config import model_config_for
    from sono_drake.learning.world_model import WorldModel

    torch.manual_seed(0)
    config = model_config_for("tiny", DEFAULT_SCHEMA, 10, history=3, future=3, goals=1)
    model = WorldModel(config, DEFAULT_SCHEMA, list(range(10)))
    settings = replace(PlannerConfig(max_states=9), skin_band_mm=1e9)
    last = np.array([4.0, 1.0, 0.0, 0.0, 0.0, 0.02])
    problems = [
        replace(start_problem(last_action=last * (k + 1)), noise_key=k)
        for k in range(5)
    ]
    together = plan(problems, WorldModelImaginer(model), -1.0, settings, seed=2)
    for k in (0, 3):
        (alone,) = plan(
            [problems[k]], WorldModelImaginer(model), -1.0, settings, seed=2
        )
        for x, y in zip(together[k].branches, alone.branches, strict=True):
            np.testing.assert_allclose(x.poses, y.poses, rtol=0, atol=1e-5)
            np.testing.assert_allclose(x.goal_distance, y.goal_distance, atol=1e-5)


def test_world_model_imaginer_runs_one_batched_call_per_chunk():
    from sono_drake.graph.schema import DEFAULT_SCHEMA
    from sono_drake.learning.config import model_config_for
    from sono_drake.learning.world_model import WorldModel

    torch.manual_seed(0)
    config = model_config_for("tiny", DEFAULT_SCHEMA, 10, history=3, future=3, goals=1)
    model = WorldModel(config, DEFAULT_SCHEMA, list(range(10)))
    imaginer = WorldModelImaginer(model)
    problems = [start_problem(), start_problem()]
    settings = replace(PlannerConfig(max_states=9), skin_band_mm=1e9)
    first = plan(problems, imaginer, -1.0, settings, seed=1)
    assert imaginer.batch_sizes[0] == 16 and len(imaginer.batch_sizes) <= 3
    again = plan(problems, WorldModelImaginer(model), -1.0, settings, seed=1)
    for x, y in zip(first, again, strict=True):
        np.testing.assert_array_equal(x.poses, y.poses)


def test_spread_candidates_let_a_plan_turn_around():
    # Last action: 4.5 mm along +x; the goal lies behind (x <= -12 mm).  Following
    # the last action never gets there; with 4 spread candidates (4..7 at 0, 90,
    # 180, 270 deg) the -x one (6) reaches it in 3 steps of 4.5 mm.
    last = np.array([4.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    problem = start_problem(last_action=last)
    imaginer = ScriptedImaginer(goal=lambda p: p[0] <= -0.012)
    config = replace(EXACT, max_states=12)
    (straight,) = plan([problem], imaginer, TAU, config)
    assert straight.status == PlanStatus.NO_GOAL_REACHED
    (turning,) = plan([problem], imaginer, TAU, replace(config, spread_candidates=4))
    assert turning.status == PlanStatus.GOAL_REACHED and turning.chosen == 6
    first = np.stack([b.first_action for b in turning.branches])
    np.testing.assert_allclose(first[:4], np.repeat(last[None], 4, 0))
    np.testing.assert_allclose(
        first[4:, :2], [[4.5, 0], [0, 4.5], [-4.5, 0], [0, -4.5]], atol=1e-12
    )
    np.testing.assert_allclose(turning.poses[-1][:3, 3], [-0.0135, 0, 0], atol=1e-12)


def test_turn_candidates_turn_the_last_action_about_the_probe_axes():
    # Last action: 4.5 mm along +x.  With 2 spread and 4 turn candidates, 0..1
    # follow it, 2..5 are it turned by +10, -10 deg about z and +10, -10 deg
    # about x (a rotation after the step: the translation stays), 6..7 spread.
    last = np.array([4.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    config = replace(EXACT, spread_candidates=2, turn_candidates=4, turn_deg=10.0)
    (result,) = plan([start_problem(last_action=last)], ScriptedImaginer(), TAU, config)
    first = np.stack([b.first_action for b in result.branches])
    np.testing.assert_allclose(first[:2], np.repeat(last[None], 2, 0))
    np.testing.assert_allclose(first[2:6, :3], np.repeat(last[None, :3], 4, 0))
    a = np.deg2rad(10.0)
    np.testing.assert_allclose(
        first[2:6, 3:], [[0, 0, a], [0, 0, -a], [a, 0, 0], [-a, 0, 0]], atol=1e-12
    )
    np.testing.assert_allclose(first[6:, :2], [[4.5, 0], [-4.5, 0]], atol=1e-12)
    # At a trial's start (no last action) every candidate is spread, none turned.
    (start,) = plan([start_problem()], ScriptedImaginer(), TAU, config)
    first = np.stack([b.first_action for b in start.branches])
    np.testing.assert_allclose(first[:, 3:], 0.0, atol=1e-12)


def test_imagined_tau_scale_loosens_the_imagined_goal_test():
    # Every scripted "far" state has 0 < d_goal; with tau scaled up past it, each
    # branch matches at its first predicted state.
    imaginer = ScriptedImaginer()
    config = replace(EXACT, max_states=6)
    (strict,) = plan([start_problem()], imaginer, TAU, config)
    assert strict.status == PlanStatus.NO_GOAL_REACHED
    loose = replace(config, imagined_tau_scale=1e6)
    (result,) = plan([start_problem()], imaginer, TAU, loose)
    assert result.status == PlanStatus.GOAL_REACHED
    assert [len(b.poses) for b in result.branches] == [1] * 8


@pytest.mark.parametrize(
    "field, value",
    [
        ("spread_candidates", 9),
        ("spread_candidates", -1),
        ("imagined_tau_scale", 0),
        ("turn_candidates", 5),
        ("turn_deg", -1.0),
    ],
)
def test_bad_planner_settings_raise(field, value):
    with pytest.raises(ValueError, match=field):
        replace(PlannerConfig(), **{field: value})


def test_the_paper_settings_switch_both_extensions_off():
    paper = PlannerConfig.paper(max_states=40)
    assert (paper.spread_candidates, paper.imagined_tau_scale) == (0, 1.0)
    assert paper.project_imagined is False
    # Every extension the default switches on is off, and overrides still apply.
    assert PlannerConfig.paper(prior_radius_mm=30.0).prior_radius_mm == 30.0
    default = PlannerConfig()
    for name in (
        "prior_radius_mm",
        "prior_goal_radius_mm",
        "evidence_tau_scale",
        "persist_actions",
        "persist_fallback_actions",
        "local_tau_scale",
        "local_late_actions",
    ):
        assert getattr(PlannerConfig.paper(), name) == 0, name
        # The default's extension is on (the evidence rule is off in both).
        assert (getattr(default, name) != 0) == (name != "evidence_tau_scale"), name
    assert paper.max_states == 40 and paper.candidates == PlannerConfig().candidates


class TiltedWallSkin(FlatSkin):
    """Valid only within 1 mm of z = 0; ``project`` puts a pose back on z = 0."""

    def valid_poses(self, X_CP, skin_band_m, tilt_tolerance_rad):
        return np.abs(np.asarray(X_CP)[:, 2, 3]) <= 0.001

    def project(self, X_CP):
        X = np.array(X_CP, float)
        X[:, 2, 3] = 0.0
        return X


def test_projected_imagination_keeps_drifting_branches_on_the_skin():
    # Every candidate climbs 2 mm out of the skin plane per step: unprojected,
    # each branch ends before its first state; projected, each goes on to the
    # imagination limit, on the skin.
    climbing = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    problem = start_problem(skin=TiltedWallSkin(), last_action=climbing)
    drift = replace(EXACT, max_states=6)

    class Climbing(ScriptedImaginer):
        def predict(self, state, actions):
            out = super().predict(state, actions)
            out.poses = out.poses.copy()
            steps = np.arange(1, out.poses.shape[1] + 1)
            out.poses[:, :, 2, 3] += 0.002 * steps
            return out

    (free,) = plan([problem], Climbing(), TAU, replace(drift, project_imagined=False))
    assert all(b.end == BranchEnd.INVALID and len(b.poses) == 0 for b in free.branches)
    (held,) = plan([problem], Climbing(), TAU, replace(drift, project_imagined=True))
    assert all(b.end == BranchEnd.LIMIT for b in held.branches)
    assert all(np.abs(b.poses[:, 2, 3]).max() == 0.0 for b in held.branches)
    assert all(len(b.poses) == 6 for b in held.branches)


def test_fallback_tau_scale_takes_the_shortest_path_to_a_near_goal_state():
    # No branch reaches the goal; d_goal falls toward the attractor at +x, so the
    # +x branch (0) gets closest (step 7) and the default fallback stops there.
    config = replace(EXACT, max_states=12)
    imaginer = ScriptedImaginer(attractor=(0.03, 0.0))
    (default,) = plan([start_problem()], imaginer, TAU, config)
    d = default.branches[0].goal_distance
    assert default.chosen == 0 and len(default.poses) == 7
    # A near-goal threshold that branch 0 first meets at its 3rd state: the
    # fallback now stops there (the shortest path to a near-goal state).
    near = d[2] * (1 + 1e-9)
    assert d[1] > near and all(b.goal_distance.min() > TAU for b in default.branches)
    scaled = replace(config, fallback_tau_scale=near / TAU)
    (result,) = plan([start_problem()], imaginer, TAU, scaled)
    assert result.status == PlanStatus.NO_GOAL_REACHED
    assert result.chosen == 0 and len(result.poses) == 3
    np.testing.assert_allclose(result.poses[-1][:3, 3], [0.0135, 0, 0], atol=1e-12)
    # The branches themselves are the same: only the choice differs.
    for a, b in zip(default.branches, result.branches, strict=True):
        np.testing.assert_array_equal(a.poses, b.poses)
    with pytest.raises(ValueError, match="fallback_tau_scale"):
        PlannerConfig(fallback_tau_scale=-1.0)


def test_atlas_prior_steers_the_fallback_until_the_probe_is_near_it():
    # d_goal falls toward +x (the default fallback follows branch 0), but the
    # prior lies at -y: 20 mm away, so the fallback takes the -y branch (6) up
    # to its state nearest the prior (4 steps = 18 mm, then 2 mm short).
    config = replace(EXACT, max_states=12, prior_radius_mm=10.0)
    imaginer = ScriptedImaginer(attractor=(0.03, 0.0))
    prior = np.array([0.0, -0.02, 0.0])
    problem = replace(start_problem(), prior_C=prior)
    (result,) = plan([problem], imaginer, TAU, config)
    assert result.status == PlanStatus.NO_GOAL_REACHED
    assert result.chosen == 6 and len(result.poses) == 4
    np.testing.assert_allclose(result.poses[-1][:3, 3], [0, -0.018, 0], atol=1e-12)
    # Within the radius of the prior (or without a prior, or switched off) the
    # lowest-d_goal rule is back: branch 0 up to its 7th state.
    near = replace(problem, prior_C=np.array([0.0, -0.008, 0.0]))
    for case, settings in [
        (near, config),
        (start_problem(), config),
        (problem, replace(config, prior_radius_mm=0.0)),
    ]:
        (other,) = plan([case], imaginer, TAU, settings)
        assert other.chosen == 0 and len(other.poses) == 7
    # A goal-reaching branch still wins over the prior.
    reaching = ScriptedImaginer(goal=lambda p: p[0] >= 0.02)
    (goal,) = plan([problem], reaching, TAU, config)
    assert goal.status == PlanStatus.GOAL_REACHED and goal.chosen == 0
    with pytest.raises(ValueError, match="prior_radius_mm"):
        PlannerConfig(prior_radius_mm=-1.0)


def test_atlas_prior_gives_way_where_imagination_predicts_progress():
    # The same scene as above, now with the current view observed (the scripted
    # graph at the origin).  Branch 0's best imagined state improves on the
    # observed d_goal by `progress`; the gate follows it when the gate's margin
    # is below that progress and the prior when above.
    from sono_drake.graph.distance import batch_goal_distance

    imaginer = ScriptedImaginer(attractor=(0.03, 0.0))
    here = imaginer._graph(np.zeros(3))
    problem = replace(
        start_problem(),
        history_presence=np.repeat(here.presence, 3, 0),
        history_attributes=np.repeat(here.attributes, 3, 0),
        prior_C=np.array([0.0, -0.02, 0.0]),
    )
    best = imaginer._graph(np.array([0.0315, 0.0, 0.0]))  # branch 0, 7th state
    progress = float(
        batch_goal_distance(here, problem.goals)[0]
        - batch_goal_distance(best, problem.goals)[0]
    )
    assert progress > 0
    config = replace(EXACT, max_states=12, prior_radius_mm=10.0)
    for margin, chosen, length in [
        (0.0, 6, 4),  # gate off: the prior rule as before
        (0.5 * progress / TAU, 0, 7),
        (2.0 * progress / TAU, 6, 4),
    ]:
        settings = replace(config, prior_progress_tau_scale=margin)
        (result,) = plan([problem], imaginer, TAU, settings)
        assert result.status == PlanStatus.NO_GOAL_REACHED
        assert (result.chosen, len(result.poses)) == (chosen, length)
    with pytest.raises(ValueError, match="prior_progress_tau_scale"):
        PlannerConfig(prior_progress_tau_scale=-0.1)


def test_imagined_goals_far_from_the_prior_are_implausible():
    # A goal where x >= 20 mm: branch 0 matches first (its 5th state, (22.5, 0)
    # mm, 30.1 mm from a prior at (0, -20) mm).
    goal = ScriptedImaginer(goal=lambda p: p[0] >= 0.02)
    problem = replace(start_problem(), prior_C=np.array([0.0, -0.02, 0.0]))
    config = replace(EXACT, max_states=12, prior_radius_mm=10.0)
    (plain,) = plan([problem], goal, TAU, config)
    assert plain.status == PlanStatus.GOAL_REACHED and plain.chosen == 0
    (wide,) = plan([problem], goal, TAU, replace(config, prior_goal_radius_mm=31.0))
    assert wide.status == PlanStatus.GOAL_REACHED and wide.chosen == 0
    # At 29 mm the -45 deg diagonal (7) wins: its match at 7 steps, (22.3, -22.3)
    # mm, lies 22.4 mm from the prior; at 20 mm no imagined goal is believed.
    (longer,) = plan([problem], goal, TAU, replace(config, prior_goal_radius_mm=29.0))
    assert longer.status == PlanStatus.GOAL_REACHED and longer.chosen == 7
    assert len(longer.poses) == 7
    (tight,) = plan([problem], goal, TAU, replace(config, prior_goal_radius_mm=20.0))
    assert tight.status == PlanStatus.NO_GOAL_REACHED
    assert tight.branches[0].end == BranchEnd.GOAL  # imagined, but not believed
    assert tight.chosen == 6  # the probe is 20 mm from the prior: the prior rule
    # Near the prior (8 mm), the lowest-d_goal fallback sees only states within
    # 20 mm of it: branch 0 toward the attractor at +30 mm stops at x = 18 mm
    # (4 steps; (22.5, 0) lies 23.9 mm from the prior) instead of 31.5 mm.
    toward = ScriptedImaginer(attractor=(0.03, 0.0))
    near = replace(problem, prior_C=np.array([0.0, -0.008, 0.0]))
    (free,) = plan([near], toward, TAU, config)
    assert (free.chosen, len(free.poses)) == (0, 7)
    (held,) = plan([near], toward, TAU, replace(config, prior_goal_radius_mm=20.0))
    assert (held.chosen, len(held.poses)) == (0, 4)
    with pytest.raises(ValueError, match="prior_goal_radius_mm"):
        PlannerConfig(prior_goal_radius_mm=-1.0)


def test_a_nearly_matching_observed_view_recentres_the_prior_rules():
    # The goal radius scene above: a goal where x >= 20 mm, a prior at (0, -20)
    # mm and a 20-mm goal radius, which believes no imagined goal.  An observed
    # view at (22, 0) mm that nearly matched the goal (d_goal 1.2 tau) is
    # evidence that the target lies there: the radius centres on it, and branch
    # 0's match at (22.5, 0) mm counts again.
    goal = ScriptedImaginer(goal=lambda p: p[0] >= 0.02)
    seen = np.array([0.022, 0.0, 0.0])
    problem = replace(start_problem(), prior_C=np.array([0.0, -0.02, 0.0]))
    config = replace(
        EXACT, max_states=12, prior_radius_mm=10.0, prior_goal_radius_mm=20.0
    )
    with_evidence = replace(problem, evidence_C=seen, evidence_d=1.2 * TAU)
    for settings, evidence, status in [
        (config, with_evidence, PlanStatus.NO_GOAL_REACHED),  # scale 0: off
        (
            replace(config, evidence_tau_scale=1.5),
            with_evidence,
            PlanStatus.GOAL_REACHED,
        ),
        (
            replace(config, evidence_tau_scale=1.0),
            with_evidence,
            PlanStatus.NO_GOAL_REACHED,
        ),
        (replace(config, evidence_tau_scale=1.5), problem, PlanStatus.NO_GOAL_REACHED),
    ]:
        (result,) = plan([evidence], goal, TAU, settings)
        assert result.status == status
    (recentred,) = plan(
        [with_evidence], goal, TAU, replace(config, evidence_tau_scale=1.5)
    )
    assert recentred.chosen == 0 and len(recentred.poses) == 5
    # The fallback's pull goes to the evidence too: no goal anywhere, the probe
    # 22 mm from the evidence (> prior_radius 10 mm): the branch nearest it, +x,
    # cut after its nearest state (5 steps of 4.5 mm: 22.5 mm).
    nowhere = ScriptedImaginer(attractor=(-0.05, 0.0))
    (pulled,) = plan(
        [with_evidence], nowhere, TAU, replace(config, evidence_tau_scale=1.5)
    )
    assert pulled.status == PlanStatus.NO_GOAL_REACHED
    assert (pulled.chosen, len(pulled.poses)) == (0, 5)
    # Without an atlas prior no prior rule acts, evidence or not (the paper's).
    free = replace(with_evidence, prior_C=None)
    (unpulled,) = plan([free], nowhere, TAU, replace(config, evidence_tau_scale=1.5))
    assert unpulled.chosen == 4  # -x, toward the attractor: the lowest-d_goal rule
    with pytest.raises(ValueError, match="evidence_tau_scale"):
        PlannerConfig(evidence_tau_scale=-1.0)


def test_best_observed_view_is_the_latest_lowest_d_goal():
    poses = np.repeat(np.eye(4)[None], 4, 0)
    poses[:, 0, 3] = [0.0, 0.01, 0.02, 0.03]
    position, d = best_observed_view([0.9, 0.4, 0.7, 0.4], poses)
    np.testing.assert_array_equal(position, [0.03, 0.0, 0.0])
    assert d == 0.4
    assert best_observed_view([], []) == (None, float("inf"))


def test_a_followed_goal_plan_gives_way_only_to_a_shorter_goal_plan():
    # (followed reached a goal, left, followed, new reaches a goal, new left, limit)
    assert keeps_followed_plan(True, 5, 1, True, 5, 10)  # not shorter: keep
    assert keeps_followed_plan(True, 5, 1, False, 3, 10)  # no goal: keep
    assert not keeps_followed_plan(True, 5, 1, True, 4, 10)  # shorter: switch
    assert not keeps_followed_plan(False, 5, 1, False, 9, 10)  # a fallback plan
    assert not keeps_followed_plan(True, 0, 5, True, 9, 10)  # run out
    assert not keeps_followed_plan(True, 5, 10, True, 9, 10)  # followed long enough
    assert not keeps_followed_plan(True, 5, 1, True, 9, 0)  # persistence off
    with pytest.raises(ValueError, match="persist_actions"):
        PlannerConfig(persist_actions=-1)
    assert PlannerConfig.paper().persist_actions == 0


def test_a_followed_fallback_plan_gives_way_to_any_goal_plan():
    # (followed reached a goal, left, followed, new reaches a goal, new left,
    # limit, fallback limit)
    assert keeps_followed_plan(False, 5, 1, False, 9, 10, 3)  # no goal: keep
    assert not keeps_followed_plan(False, 5, 1, True, 9, 10, 3)  # a goal: switch
    assert not keeps_followed_plan(False, 5, 3, False, 9, 10, 3)  # long enough
    assert not keeps_followed_plan(False, 0, 1, False, 9, 10, 3)  # run out
    assert not keeps_followed_plan(False, 5, 1, False, 9, 10, 0)  # off
    # The goal-plan rule is the fallback limit's own business.
    assert not keeps_followed_plan(True, 5, 10, False, 9, 10, 20)
    follower = PlanFollower(limit=10, fallback_limit=2)
    none, goal = PlanStatus.NO_GOAL_REACHED, PlanStatus.GOAL_REACHED
    # Three fallback plans in a row: the first is followed for 2 actions, then the
    # third takes over; a goal plan takes over from a fallback at once.
    sequence = [(none, 100, 100), (none, 200, 101), (none, 300, 300), (goal, 400, 400)]
    for status, mark, executed in sequence:
        assert follower.choose(_marked_plan(status, mark, 5))[0, 0, 3] == executed
        follower.executed(1)
    assert follower.kept == 1
    with pytest.raises(ValueError, match="persist_fallback_actions"):
        PlannerConfig(persist_fallback_actions=-1)
    assert PlannerConfig.paper(persist_actions=10).persist_fallback_actions == 0


def _marked_plan(status: PlanStatus, mark: int, n: int) -> Plan:
    """A plan of n relative actions whose x translations are mark, mark + 1, ..."""
    actions = np.repeat(np.eye(4)[None], n, 0)
    actions[:, 0, 3] = mark + np.arange(n)
    return Plan(status=status, chosen=0, branches=[], poses=actions, actions=actions)


def test_the_plan_follower_executes_what_is_left_of_the_followed_plan():
    goal, none = PlanStatus.GOAL_REACHED, PlanStatus.NO_GOAL_REACHED
    follower = PlanFollower(limit=4)
    first = follower.choose(_marked_plan(goal, 100, 6))
    assert first[0, 0, 3] == 100
    follower.executed(1)
    # A goal plan as long as what is left, and a plan without a goal: set aside.
    assert follower.choose(_marked_plan(goal, 200, 5))[0, 0, 3] == 101
    follower.executed(1)
    assert follower.choose(_marked_plan(none, 300, 2))[0, 0, 3] == 102
    follower.executed(1)
    assert follower.kept == 2
    # A shorter goal plan (2 < 3 left) takes over and is followed in turn.
    assert follower.choose(_marked_plan(goal, 400, 2))[0, 0, 3] == 400
    follower.executed(1)
    assert follower.choose(_marked_plan(goal, 500, 8))[0, 0, 3] == 401
    follower.executed(1)
    # Run out: the next plan, whatever it is.
    assert follower.choose(_marked_plan(none, 600, 3))[0, 0, 3] == 600
    follower.executed(1)
    # A fallback plan is not followed past the next plan.
    assert follower.choose(_marked_plan(goal, 700, 9))[0, 0, 3] == 700
    # Followed for the limit (4 actions): the next plan takes over.
    for k in range(1, 4):
        follower.executed(1)
        assert follower.choose(_marked_plan(goal, 800, 9))[0, 0, 3] == 700 + k
    follower.executed(1)
    assert follower.choose(_marked_plan(goal, 900, 9))[0, 0, 3] == 900
