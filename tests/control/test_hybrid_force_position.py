"""The hybrid force/position law alone (numpy), against hand-derived answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sono_drake.control.hybrid_force_position import (
    STATUS_FIELDS,
    STATUS_INDEX,
    HybridForcePositionConfig,
    HybridForcePositionLaw,
    Mode,
    RobotLimits,
    SafetyConfig,
    SafetyEvent,
    StateLayout,
    rotation_exp,
    rotation_log,
)

L = StateLayout
TORQUE_LIMITS = np.array([176.0, 176.0, 110.0, 110.0, 110.0, 40.0, 40.0])
LIMITS = RobotLimits(
    position_lower=-np.radians([170, 120, 170, 120, 170, 120, 175]),
    position_upper=np.radians([170, 120, 170, 120, 170, 120, 175]),
    velocity=np.radians([98, 98, 100, 130, 140, 180, 180]),
    torque=TORQUE_LIMITS,
)


def _rx(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


class Setup:
    """A fixed arm state with synthetic kinematics (any full-rank J will do)."""

    def __init__(self, config: HybridForcePositionConfig | None = None, seed: int = 7):
        rng = np.random.default_rng(seed)
        self.config = config or HybridForcePositionConfig()
        self.law = HybridForcePositionLaw(self.config, LIMITS)
        self.q = np.array([0.1, 0.5, -0.2, -1.4, 0.3, 1.0, 0.2])
        self.v = np.zeros(7)
        self.J = rng.normal(size=(6, 7))
        self.tau_g = rng.normal(size=7) * 5
        # Probe pointing down (z_P = -z_W), x_P = +x_W.
        self.R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
        self.p = np.array([0.55, 0.0, 0.2])
        self.n = self.R[:, 2]
        self.x = self.law.initial_state(self.q, self.p, self.R, self.tau_g)

    def wrench(self, f_meas: float) -> np.ndarray:
        # The environment pushes the probe back along -n with f_meas.
        return np.concatenate([np.zeros(3), -f_meas * self.n])

    def step(self, f_meas=0.0, p_d=None, R_d=None, force=6.0, x=None, **kw):
        return self.law.step(
            self.x if x is None else x,
            kw.get("q", self.q),
            kw.get("v", self.v),
            kw.get("p", self.p),
            self.R,
            self.J,
            self.tau_g,
            self.wrench(f_meas),
            self.p if p_d is None else p_d,
            self.R if R_d is None else R_d,
            force,
        )


def _status(x, name):
    return x[L.status.start + STATUS_INDEX[name]]


def test_contact_torque_is_JT_of_the_hybrid_wrench_minus_gravity():
    s = Setup()
    cfg = s.config
    # In contact at 6 N; the reference sits 2 mm to the side (plus 3 mm along the
    # axis, which force control must ignore) and 0.01 rad about x_P.
    offset = 0.002 * s.R[:, 0] + 0.003 * s.n
    R_ref = s.R @ _rx(0.01)
    s.x[L.mode] = Mode.CONTACT
    s.x[L.f_ref] = 6.0
    s.x[L.p_ref] = s.p + offset
    s.x[L.R_ref] = R_ref.reshape(-1)
    x = s.step(f_meas=5.0, p_d=s.p + offset, R_d=R_ref)
    # Hand-derived wrench: force error 1 N through P and I (one period), the
    # tangential spring, the rotational spring about x_P (in W: R x).
    f_int = cfg.force_ki * 1.0 * cfg.control_period
    f_n = 6.0 + cfg.force_kp * 1.0 + f_int
    force = cfg.tangential_stiffness * 0.002 * s.R[:, 0] + f_n * s.n
    moment = cfg.rotational_stiffness * 0.01 * s.R[:, 0]
    expected = s.J.T @ np.concatenate([moment, force]) - s.tau_g
    np.testing.assert_allclose(x[L.torque], expected, rtol=1e-9, atol=1e-9)
    assert Mode(int(x[L.mode])) == Mode.CONTACT
    assert x[L.f_int] == pytest.approx(f_int)


def test_posture_torque_exerts_no_task_wrench():
    s = Setup()
    s.x[L.mode] = Mode.CONTACT
    s.x[L.f_ref] = 6.0
    s.x[L.q_posture] = s.q + 0.2  # posture pulls every joint
    x = s.step(f_meas=6.0)
    task = s.J.T @ np.concatenate([np.zeros(3), 6.0 * s.n]) - s.tau_g
    remainder = x[L.torque] - task
    assert np.linalg.norm(remainder) > 0.5
    # The wrench at P whose J^T best explains the remainder is ~0.
    wrench = np.linalg.lstsq(s.J.T, remainder, rcond=None)[0]
    assert np.linalg.norm(s.J.T @ wrench) < 1e-3 * np.linalg.norm(remainder)


def test_approach_moves_into_the_body_until_contact():
    s = Setup()
    cfg = s.config
    x = s.step(f_meas=0.0)
    # At rest: the normal wrench is the approach damper D_n (v_approach - 0).
    force = cfg.normal_damping * cfg.approach_speed * s.n
    expected = s.J.T @ np.concatenate([np.zeros(3), force]) - s.tau_g
    np.testing.assert_allclose(x[L.torque], expected, atol=1e-9)
    assert Mode(int(x[L.mode])) == Mode.APPROACH
    x = s.step(f_meas=1.5, x=x)
    assert Mode(int(x[L.mode])) == Mode.CONTACT
    # The force reference restarts at the measured force, then ramps (no step).
    assert x[L.f_ref] == pytest.approx(1.5 + cfg.force_rate * cfg.control_period)


def test_force_above_the_limit_retracts_then_holds():
    s = Setup()
    safety = s.config.safety
    s.x[L.mode] = Mode.CONTACT
    s.x[L.f_ref] = 6.0
    x = s.step(f_meas=safety.force_limit + 1.0)
    assert Mode(int(x[L.mode])) == Mode.RETRACT
    assert int(x[L.events]) & SafetyEvent.FORCE_LIMIT
    assert _status(x, "force_limit_count") == 1
    # Retracting at rest: D_n (-v_retract) along n, i.e. pulling back out.
    force = -s.config.normal_damping * safety.retract_speed * s.n
    expected = s.J.T @ np.concatenate([np.zeros(3), force]) - s.tau_g
    np.testing.assert_allclose(x[L.torque], expected, atol=1e-9)
    # Still retracting short of the distance; holding once past it.
    x = s.step(f_meas=0.0, x=x, p=s.p - 0.5 * safety.retract_distance * s.n)
    assert Mode(int(x[L.mode])) == Mode.RETRACT
    x = s.step(f_meas=0.0, x=x, p=s.p - 1.01 * safety.retract_distance * s.n)
    assert Mode(int(x[L.mode])) == Mode.HOLD
    x = s.step(f_meas=8.0, x=x)  # holding is final
    assert Mode(int(x[L.mode])) == Mode.HOLD


def test_contact_loss_is_detected_after_its_time_and_reapproaches():
    s = Setup()
    safety = s.config.safety
    s.x[L.mode] = Mode.CONTACT
    s.x[L.f_ref] = 6.0
    x = s.x
    periods = round(safety.contact_loss_time / s.config.control_period)
    for _ in range(periods - 1):
        x = s.step(f_meas=0.0, x=x)
        assert Mode(int(x[L.mode])) == Mode.CONTACT
    x = s.step(f_meas=0.0, x=x)
    assert Mode(int(x[L.mode])) == Mode.APPROACH
    assert int(x[L.events]) & SafetyEvent.CONTACT_LOST
    assert _status(x, "contact_loss_count") == 1


def test_reference_ramps_at_bounded_speed():
    s = Setup()
    cfg = s.config
    target = s.p + np.array([0.1, 0.0, 0.0])
    R_target = s.R @ _rx(1.0)
    x = s.x
    for _ in range(10):
        x = s.step(p_d=target, R_d=R_target, x=x)
    moved = np.linalg.norm(x[L.p_ref] - s.p)
    assert moved == pytest.approx(10 * cfg.max_reference_speed * cfg.control_period)
    turned = np.linalg.norm(rotation_log(x[L.R_ref].reshape(3, 3) @ s.R.T))
    assert turned == pytest.approx(
        10 * cfg.max_reference_angular_speed * cfg.control_period
    )


def test_torques_are_clipped_at_the_actuator_limits():
    s = Setup(HybridForcePositionConfig(tangential_stiffness=1e7))
    x = s.step(p_d=s.p + np.array([0.0, 0.05, 0.0]), x=s.x)
    x = s.step(p_d=s.p + np.array([0.0, 0.05, 0.0]), x=x)
    assert np.all(np.abs(x[L.torque]) <= TORQUE_LIMITS + 1e-12)
    assert np.any(np.isclose(np.abs(x[L.torque]), TORQUE_LIMITS))
    assert int(_status(x, "safety_flags")) & SafetyEvent.TORQUE_SATURATION


def test_joint_in_the_soft_limit_zone_is_pushed_out():
    # The guard alone: the null-space limit avoidance (tested below) off.
    config = HybridForcePositionConfig(limit_avoidance_distance=0.0)
    free = Setup(config)
    x_free = free.step()
    guarded = Setup(config)
    depth = 0.03
    guarded.q = free.q.copy()
    guarded.q[3] = LIMITS.position_lower[3] + free.config.safety.joint_limit_margin
    guarded.q[3] -= depth
    # Same kinematics and a posture equal to q: only the guard differs.
    guarded.x = guarded.law.initial_state(guarded.q, guarded.p, guarded.R, free.tau_g)
    x = guarded.step()
    assert int(_status(x, "safety_flags")) & SafetyEvent.JOINT_LIMIT
    assert not int(_status(x_free, "safety_flags")) & SafetyEvent.JOINT_LIMIT
    expected = np.zeros(7)
    expected[3] = free.config.safety.joint_limit_stiffness[3] * depth
    np.testing.assert_allclose(x[L.torque] - x_free[L.torque], expected, atol=1e-9)


def _inside_lower_zone(joint: int, depth: float, **safety) -> tuple[Setup, Setup]:
    """(free, guarded): the same arm with joint ``joint`` at ``depth`` inside its
    lower soft zone; the free law's zone is too thin to contain it.  The guard
    alone: the null-space limit avoidance is off in both."""
    off = {"limit_avoidance_distance": 0.0}
    guarded = Setup(HybridForcePositionConfig(safety=SafetyConfig(**safety), **off))
    margin = guarded.config.safety.joint_limit_margin
    guarded.q[joint] = LIMITS.position_lower[joint] + margin - depth
    thin = SafetyConfig(**{**safety, "joint_limit_margin": 1e-9})
    free = Setup(HybridForcePositionConfig(safety=thin, **off))
    free.q = guarded.q.copy()
    for s in (free, guarded):
        s.tau_g = np.zeros(7)  # no gravity: torques stay far from their limits
        s.x = s.law.initial_state(s.q, s.p, s.R, s.tau_g)
    return free, guarded


def test_a_command_into_the_limit_fades_out_inside_the_soft_zone():
    depth = 0.06
    free, guarded = _inside_lower_zone(
        4, depth, joint_limit_stiffness=[0.0] * 7, joint_limit_damping=[0.0] * 7
    )
    # A desired pose far off: the task commands torque on every joint.
    p_d = free.p + np.array([0.05, -0.04, 0.03])
    commanded = free.step(p_d=p_d)[L.torque] + free.tau_g  # task + posture
    # Pick the pose error whose command on joint 4 points into its lower limit.
    if commanded[4] > 0:
        p_d = free.p - (p_d - free.p)
        commanded = free.step(p_d=p_d)[L.torque] + free.tau_g
    assert commanded[4] < -0.1
    tau = guarded.step(p_d=p_d)[L.torque] + guarded.tau_g
    fade = 1.0 - depth / guarded.config.safety.joint_limit_margin  # 0.4
    expected = commanded.copy()
    expected[4] *= fade
    np.testing.assert_allclose(tau, expected, atol=1e-9)


def test_a_command_out_of_the_limit_is_kept_and_the_spring_and_damper_add():
    depth, speed = 0.02, -0.3  # moving further into the lower limit
    k, d = [0.0] * 7, [0.0] * 7
    k[2], d[2] = 50.0, 2.0
    free, guarded = _inside_lower_zone(
        2, depth, joint_limit_stiffness=k, joint_limit_damping=d
    )
    v = np.zeros(7)
    v[2] = speed
    p_d = free.p + np.array([0.01, -0.008, 0.006])  # no torque at its limit
    commanded = free.step(p_d=p_d, v=v)[L.torque]
    if commanded[2] < 0:
        p_d = free.p - (p_d - free.p)
        commanded = free.step(p_d=p_d, v=v)[L.torque]
    assert commanded[2] > 0.1  # out of the limit: not faded
    tau = guarded.step(p_d=p_d, v=v)[L.torque]
    expected = commanded.copy()
    expected[2] += 50.0 * depth - 2.0 * speed
    np.testing.assert_allclose(tau, expected, atol=1e-9)


def test_the_guard_gains_are_one_per_joint():
    with pytest.raises(ValueError, match="joint_limit_stiffness"):
        SafetyConfig(joint_limit_stiffness=[1.0] * 6)
    with pytest.raises(ValueError, match="joint_limit_damping"):
        SafetyConfig(joint_limit_damping=[1.0] * 6 + [-1.0])


def _near_limit(joint: int, room: float, **config) -> Setup:
    """In contact at the force target, posture = q, with joint ``joint`` at
    ``room`` (rad) below its upper limit.  The avoidance's low-pass filter is one
    control period and the push uncapped unless the config says otherwise."""
    config.setdefault("limit_avoidance_time_constant", 0.002)
    config.setdefault("limit_avoidance_max_torque", 1e3)  # uncapped unless asked
    s = Setup(HybridForcePositionConfig(**config))
    s.q[joint] = LIMITS.position_upper[joint] - room
    s.x = s.law.initial_state(s.q, s.p, s.R, s.tau_g)
    s.x[L.mode] = Mode.CONTACT
    s.x[L.f_ref] = 6.0
    return s


def _avoidance_torque(joint: int, room: float, steps: int = 1, **config) -> np.ndarray:
    """Torque of the law with avoidance minus without, after ``steps`` periods."""
    on = _near_limit(joint, room, **config)
    off = _near_limit(joint, room, **{**config, "limit_avoidance_distance": 0.0})
    x_on, x_off = on.x, off.x
    for _ in range(steps):
        x_on, x_off = on.step(f_meas=6.0, x=x_on), off.step(f_meas=6.0, x=x_off)
    return x_on[L.torque] - x_off[L.torque]


def test_limit_avoidance_pushes_a_joint_from_its_limit_in_the_null_space_only():
    joint, room = 4, 0.2
    s = _near_limit(joint, room)
    cfg = s.config
    delta = _avoidance_torque(joint, room)
    # Hand-derived: the spring on that joint alone, through N^T = I - J^T (J J^T +
    # lambda^2 I)^-1 J (the posture term's projection).
    spring = np.zeros(7)
    spring[joint] = -cfg.limit_avoidance_stiffness[joint] * (
        cfg.limit_avoidance_distance - room
    )
    A = s.J @ s.J.T + cfg.nullspace_damping**2 * np.eye(6)
    expected = spring - s.J.T @ np.linalg.solve(A, s.J @ spring)
    np.testing.assert_allclose(delta, expected, rtol=1e-9, atol=1e-12)
    assert delta[joint] < -0.5  # away from the upper limit
    # No task wrench: the J^T-explained part of the difference is ~0.
    wrench = np.linalg.lstsq(s.J.T, delta, rcond=None)[0]
    assert np.linalg.norm(s.J.T @ wrench) < 1e-3 * np.linalg.norm(delta)
    # It acts before the guard: no JOINT_LIMIT event at this distance.
    flags = int(_status(s.step(f_meas=6.0), "safety_flags"))
    assert not flags & SafetyEvent.JOINT_LIMIT


def test_limit_avoidance_is_zero_beyond_its_distance_and_grows_inside_it():
    far = HybridForcePositionConfig().limit_avoidance_distance + 0.05
    for joint in range(7):
        np.testing.assert_array_equal(_avoidance_torque(joint, far), np.zeros(7))
    pushes = [_avoidance_torque(5, room)[5] for room in (0.4, 0.3, 0.2)]
    # Linear in the depth inside the distance: 0.1, 0.2, 0.3 rad deep.
    np.testing.assert_allclose(np.array(pushes) / pushes[0], [1.0, 2.0, 3.0], rtol=1e-9)


def test_limit_avoidance_rises_through_its_low_pass_filter():
    # A posture already inside the distance: the push rises as 1 - (1 - a)^n,
    # a = dt / time constant, instead of stepping (the last joint rings if it
    # steps).
    tau_f = 0.02
    full = _avoidance_torque(4, 0.2)
    alpha = HybridForcePositionConfig().control_period / tau_f
    for steps in (1, 5, 40):
        part = _avoidance_torque(4, 0.2, steps, limit_avoidance_time_constant=tau_f)
        np.testing.assert_allclose(part, (1 - (1 - alpha) ** steps) * full, rtol=1e-9)


def test_limit_avoidance_fades_with_the_fastest_joints_speed():
    s = _near_limit(4, 0.2)
    fraction = s.config.limit_avoidance_speed_fraction
    full = _avoidance_torque(4, 0.2)
    off = _near_limit(4, 0.2, limit_avoidance_distance=0.0)
    # The arm moving along its self-motion (J v = 0: no task damping), its
    # fastest joint at `share` of the fade's speed.
    n = np.linalg.svd(s.J)[2][-1]
    n = n / np.max(np.abs(n) / (fraction * LIMITS.velocity))
    for share, scale in ((0.5, 0.5), (0.75, 0.25), (1.2, 0.0)):
        v = share * n
        delta = s.step(f_meas=6.0, v=v)[L.torque] - off.step(f_meas=6.0, v=v)[L.torque]
        np.testing.assert_allclose(delta, scale * full, rtol=1e-9, atol=1e-12)


def test_limit_avoidance_push_is_capped_per_joint():
    cfg = HybridForcePositionConfig()
    k = cfg.limit_avoidance_stiffness[4]
    # 0.05 rad deep: below the cap; 0.35 rad deep (still outside the guard's
    # zone): k x depth beyond it.
    assert k * 0.05 < cfg.limit_avoidance_max_torque < k * 0.35
    cap = {"limit_avoidance_max_torque": cfg.limit_avoidance_max_torque}
    shallow = _avoidance_torque(4, cfg.limit_avoidance_distance - 0.05, **cap)
    deep = _avoidance_torque(4, cfg.limit_avoidance_distance - 0.35, **cap)
    np.testing.assert_allclose(
        deep / shallow, cfg.limit_avoidance_max_torque / (k * 0.05), rtol=1e-9
    )


def test_the_posture_target_follows_the_arm_only_within_the_distance():
    cfg = HybridForcePositionConfig()
    inside = _near_limit(4, cfg.limit_avoidance_distance - 0.1)
    outside = _near_limit(4, cfg.limit_avoidance_distance + 0.1)
    for s in (inside, outside):
        s.x[L.q_posture] = s.q - 0.05  # a posture target elsewhere
    moved = inside.q + 0.01
    x = inside.step(f_meas=6.0, q=moved)
    np.testing.assert_array_equal(x[L.q_posture], moved)  # now the posture
    x = outside.step(f_meas=6.0, q=outside.q + 0.01)
    np.testing.assert_array_equal(x[L.q_posture], outside.q - 0.05)  # kept
    fixed = _near_limit(
        4, cfg.limit_avoidance_distance - 0.1, limit_avoidance_posture_follow=False
    )
    fixed.x[L.q_posture] = fixed.q - 0.05
    x = fixed.step(f_meas=6.0, q=fixed.q + 0.01)
    np.testing.assert_array_equal(x[L.q_posture], fixed.q - 0.05)


def test_joint_speed_above_its_limit_holds():
    """The trip lies at velocity_limit_fraction of the joint's limit: just below
    it the approach goes on, just above it the arm holds."""
    s = Setup()
    trip = s.config.safety.velocity_limit_fraction * LIMITS.velocity[5]
    assert trip < LIMITS.velocity[5]  # the fraction is below 1 by default
    v = np.zeros(7)
    v[5] = trip * (1 - 1e-3)
    x = s.step(v=v)
    assert Mode(int(x[L.mode])) == Mode.APPROACH
    assert not int(x[L.events]) & SafetyEvent.VELOCITY_LIMIT
    v[5] = -trip * (1 + 1e-6)  # either direction
    x = Setup().step(v=v)
    assert Mode(int(x[L.mode])) == Mode.HOLD
    assert int(x[L.events]) & SafetyEvent.VELOCITY_LIMIT


def test_desired_position_outside_the_workspace_is_clamped():
    s = Setup()
    safety = s.config.safety
    bound = safety.workspace_max[0]
    outside = np.array([5.0, 0.0, 0.2])
    # Long enough for the speed-capped ramp to cover the distance to the bound
    # twice over: without the clamp the reference would run past it toward 5 m.
    distance = bound - s.p[0]
    steps = int(2 * distance / (s.config.max_reference_speed * s.config.control_period))
    x = s.x
    for _ in range(steps):
        x = s.step(p_d=outside, x=x)
        assert x[L.p_ref][0] <= bound + 1e-12
        assert int(_status(x, "safety_flags")) & SafetyEvent.WORKSPACE
    # The reference settled on the clamped point (the box's face), in x only.
    np.testing.assert_allclose(x[L.p_ref], [bound, s.p[1], s.p[2]], atol=1e-6)


def test_arm_contact_retracts_like_the_force_limit():
    s = Setup()
    x = s.step(f_meas=3.0)
    assert Mode(int(x[L.mode])) == Mode.CONTACT
    x = s.law.step(
        x, s.q, s.v, s.p, s.R, s.J, s.tau_g, s.wrench(3.0), s.p, s.R, 6.0, True
    )
    assert Mode(int(x[L.mode])) == Mode.RETRACT
    assert int(_status(x, "safety_flags")) & SafetyEvent.ARM_CONTACT
    assert int(x[L.events]) & SafetyEvent.ARM_CONTACT
    # Not a force-limit event, and the retraction starts where the probe is.
    assert not int(x[L.events]) & SafetyEvent.FORCE_LIMIT
    np.testing.assert_allclose(x[L.anchor], s.p)


def test_approach_without_contact_past_the_overshoot_fails_safe():
    """Past the skin point by less than approach_overshoot: still approaching; by
    more without touching anything: APPROACH_FAILED, HOLD."""
    s = Setup()
    shallow = s.p + (s.config.safety.approach_overshoot - 0.001) * s.n
    x = s.step(p=shallow)
    assert Mode(int(x[L.mode])) == Mode.APPROACH
    assert not int(x[L.events]) & SafetyEvent.APPROACH_FAILED
    s = Setup()
    deep = s.p + (s.config.safety.approach_overshoot + 0.001) * s.n
    x = s.step(p=deep)
    assert Mode(int(x[L.mode])) == Mode.HOLD
    assert int(x[L.events]) & SafetyEvent.APPROACH_FAILED


def test_an_approach_that_backs_away_fails_safe():
    """Above the skin point by less than approach_retreat: still approaching; by
    more (the probe drifted away instead of approaching): APPROACH_FAILED, HOLD."""
    s = Setup()
    retreat = s.config.safety.approach_retreat
    x = s.step(p=s.p - (retreat - 0.001) * s.n)
    assert Mode(int(x[L.mode])) == Mode.APPROACH
    assert not int(x[L.events]) & SafetyEvent.APPROACH_FAILED
    x = s.step(p=s.p - (retreat + 0.001) * s.n)
    assert Mode(int(x[L.mode])) == Mode.HOLD
    assert int(x[L.events]) & SafetyEvent.APPROACH_FAILED


def test_an_approach_that_stalls_fails_safe_at_its_time_limit():
    """A probe that hovers between the overshoot and retreat bounds (it stalled:
    too weak a push against a gravity-model error) used to approach until the run
    ended.  At the skin point, touching nothing: APPROACH for limit / dt - 1
    periods, then APPROACH_FAILED and HOLD where the probe is."""
    from dataclasses import replace

    base = HybridForcePositionConfig()
    limit = 0.02  # 10 periods of 2 ms
    config = replace(base, safety=replace(base.safety, approach_time_limit=limit))
    s = Setup(config)
    periods = round(limit / config.control_period)
    x = s.x
    for _ in range(periods - 1):
        x = s.step(x=x)
        assert Mode(int(x[L.mode])) == Mode.APPROACH
    assert not int(x[L.events]) & SafetyEvent.APPROACH_FAILED
    x = s.step(x=x)
    assert Mode(int(x[L.mode])) == Mode.HOLD
    assert int(x[L.events]) & SafetyEvent.APPROACH_FAILED
    np.testing.assert_allclose(x[L.anchor], s.p)


def test_a_re_approach_after_contact_loss_has_its_own_time():
    from dataclasses import replace

    base = HybridForcePositionConfig()
    safety = replace(base.safety, approach_time_limit=0.02)
    s = Setup(replace(base, safety=safety))
    x = s.x
    for _ in range(9):  # 18 ms of the 20 ms approaching
        x = s.step(x=x)
    x = s.step(x=x, f_meas=6.0)  # contact
    assert Mode(int(x[L.mode])) == Mode.CONTACT
    # Contact lost: the 0.05 s of low force in CONTACT, then a fresh approach.
    for _ in range(round(safety.contact_loss_time / base.control_period)):
        x = s.step(x=x)
    assert Mode(int(x[L.mode])) == Mode.APPROACH
    assert int(x[L.events]) & SafetyEvent.CONTACT_LOST
    for _ in range(9):  # another 18 ms: within its own 20 ms
        x = s.step(x=x)
    assert Mode(int(x[L.mode])) == Mode.APPROACH
    assert not int(x[L.events]) & SafetyEvent.APPROACH_FAILED
    x = s.step(x=x)
    assert Mode(int(x[L.mode])) == Mode.HOLD
    assert int(x[L.events]) & SafetyEvent.APPROACH_FAILED


def test_uninitialized_state_starts_from_the_measured_pose():
    s = Setup()
    x = s.step(x=np.zeros(L.size))
    assert x[L.initialized] == 1.0
    np.testing.assert_allclose(x[L.p_ref], s.p)
    np.testing.assert_allclose(x[L.q_posture], s.q)


def test_status_reports_errors_against_the_desired_pose():
    s = Setup()
    p_d = s.p + np.array([0.003, 0.004, 0.002])  # z_W is along the probe axis
    x = s.step(p_d=p_d, R_d=s.R @ _rx(0.2))
    assert len(x[L.status]) == len(STATUS_FIELDS)
    assert _status(x, "tangential_error") == pytest.approx(0.005)
    assert _status(x, "indentation") == pytest.approx(0.002)
    assert _status(x, "orientation_error") == pytest.approx(0.2)


@pytest.mark.parametrize("angle", [0.0, 1e-8, 0.3, 2.0, math.pi - 1e-6])
def test_rotation_log_inverts_exp(angle):
    axis = np.array([0.3, -0.5, 0.8])
    w = angle * axis / np.linalg.norm(axis)
    R = rotation_exp(*w)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rotation_log(R), w, atol=1e-6)


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="force_target"):
        HybridForcePositionConfig(force_target=1.0)
    with pytest.raises(ValueError, match="posture_stiffness"):
        HybridForcePositionConfig(posture_stiffness=[1.0, 2.0])
    with pytest.raises(ValueError, match="limit_avoidance_stiffness"):
        HybridForcePositionConfig(limit_avoidance_stiffness=[1.0] * 6 + [-1.0])
    with pytest.raises(ValueError, match="limit_avoidance_distance"):
        HybridForcePositionConfig(limit_avoidance_distance=-0.1)
    # Zones wider than half a joint's range would cross: refused.
    with pytest.raises(ValueError, match="limit_avoidance_distance must be <= 1.0"):
        HybridForcePositionConfig(limit_avoidance_distance=2.5)
    with pytest.raises(ValueError, match="joint_limit_margin must be <= 1.0"):
        HybridForcePositionConfig(safety=SafetyConfig(joint_limit_margin=2.2))
    with pytest.raises(ValueError, match="contact_loss_force < contact_force"):
        HybridForcePositionConfig(safety=SafetyConfig(contact_loss_force=1.5))
    with pytest.raises(ValueError, match="limit_avoidance_time_constant"):
        HybridForcePositionConfig(limit_avoidance_time_constant=0.0)
    with pytest.raises(ValueError, match="limit_avoidance_max_torque"):
        HybridForcePositionConfig(limit_avoidance_max_torque=0.0)
    with pytest.raises(ValueError, match="workspace_min"):
        SafetyConfig(workspace_min=[1.0, 0.0, 0.0], workspace_max=[0.5, 1.0, 1.0])
    with pytest.raises(ValueError, match="force_limit"):
        SafetyConfig(force_limit=0.0)
