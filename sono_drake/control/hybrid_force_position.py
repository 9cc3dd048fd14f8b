"""Hybrid force/position control law for a torque-controlled arm holding a probe.

Pure numpy, no Drake: the caller supplies the kinematics (probe pose X_WP, its
spatial-velocity Jacobian J_WP, the gravity generalized forces) and the measured
probe wrench, and gets joint torques plus a status vector back.  The Drake wrapper is
``sono_drake.sim.systems.hybrid_controller.HybridForcePositionController``.

The law, per control period dt, with n = z_P (the probe axis, into the body):

- Reference ramp: the commanded reference (p_ref, R_ref) follows the desired probe
  pose through a first-order filter (``reference_time_constant``) whose speed is
  capped (``max_reference_speed``, ``max_reference_angular_speed``), so a step in the
  desired pose becomes a bounded-speed ramp.  The force reference f_ref ramps to the
  desired normal force at ``force_rate``.
- Wrench the robot applies at P (in W), F = [m; f]:
    f = K_t e_t + D_t (v_ref,t - v_t) + n f_n,
    m = K_r e_R - D_r (w - w_ref),
  with e_t the position error p_ref - p_WP minus its component along n, v_t the
  tangential velocity, e_R the rotation vector of R_ref R_WP^T (world frame), and f_n
  by mode:
    APPROACH  f_n = D_n (approach_speed - v_n)          (move into the body)
    CONTACT   f_n = f_ref + k_p (f_ref - f_meas) + I - D_n v_n,
              I += k_i (f_ref - f_meas) dt, |I| <= force_integral_limit
    RETRACT   f_n = D_n (-retract_speed - v_n)          (back out along -n)
    HOLD      f = K_t (p_anchor - p_WP) - D_t v          (all three axes)
  where f_meas = -(f_probe . n) is the measured normal force (the environment
  pushes the probe back along -n) and v_n = n . v.
- Torques: tau = J^T F + N^T (K_q (q_post - q) - D_q v + tau_avoid) + tau_guard
  - tau_g, where N^T = I - J^T (J J^T + lambda^2 I)^-1 J keeps the posture term out
  of the task, tau_avoid pushes each joint within ``limit_avoidance_distance`` of a
  limit back toward the middle of its range (a spring of
  ``limit_avoidance_stiffness``; through N^T it turns only the arm's self-motion),
  tau_guard pushes joints out of the soft zone near their limits, tau_g is the
  gravity generalized force (Drake's CalcGravityGeneralizedForces, so subtracting it
  compensates gravity), and every torque is clipped to the actuator limit.
  Coriolis terms are left out: the probe moves at cm/s.

Modes and safety (always on; events latch in a bitmask and are counted):
- APPROACH -> CONTACT when f_meas >= ``contact_force_threshold``; f_ref restarts at
  the measured force and ramps up, so contact never sees a force step.  If the probe
  passes ``approach_overshoot`` beyond the desired skin point without touching
  anything, drifts ``approach_retreat`` above it (it backs away instead of
  approaching), or has approached for ``approach_time_limit`` without contact (it
  stalled in between): APPROACH_FAILED, HOLD.  Every approach has its own time (a
  re-approach after CONTACT_LOST starts from zero).
- CONTACT -> APPROACH on contact loss: f_meas < ``contact_loss_force`` for
  ``contact_loss_time``: CONTACT_LOST (re-approach).
- APPROACH or CONTACT -> RETRACT when |f_probe| > ``force_limit``: FORCE_LIMIT;
  RETRACT -> HOLD after ``retract_distance`` along -n.  HOLD is final for the
  episode (a new episode starts with a new state).
- an arm link or the probe holder touching the phantom (the ``arm_contact``
  input): ARM_CONTACT, and the same retraction as the force limit.
- joint speed above ``velocity_limit_fraction`` of its limit: VELOCITY_LIMIT, HOLD.
- a joint inside ``joint_limit_margin`` of a limit: JOINT_LIMIT (while inside); the
  commanded torque that would drive it further in fades out and a damped spring
  (per-joint gains) pushes it back out.
- the desired position outside the workspace box is clamped onto it: WORKSPACE; the
  probe itself more than ``workspace_escape`` outside: WORKSPACE, HOLD.
- a torque clipped at its limit: TORQUE_SATURATION (informational).

State: everything the law remembers lives in one flat float vector (``StateLayout``),
so the Drake wrapper keeps it in the Context's discrete state and the law stays a
pure function ``x_next = step(x, inputs)``.
"""

import math
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag

import numpy as np

NUM_JOINTS = 7


class Mode(IntEnum):
    """Controller mode (``status[STATUS_INDEX['mode']]``)."""

    APPROACH = 0
    CONTACT = 1
    RETRACT = 2
    HOLD = 3


# The widest soft zone inside a joint limit (rad) a configuration may ask for.
MAX_LIMIT_ZONE_RAD = 1.0


class SafetyEvent(IntFlag):
    """Bits of the ``safety_flags`` (now) and ``safety_events`` (latched) fields."""

    FORCE_LIMIT = 1
    CONTACT_LOST = 2
    JOINT_LIMIT = 4
    VELOCITY_LIMIT = 8
    WORKSPACE = 16
    TORQUE_SATURATION = 32
    APPROACH_FAILED = 64
    ARM_CONTACT = 128


# The controller_status vector, in order (units: N, m, rad, m/s; flags as integers).
STATUS_FIELDS: tuple[str, ...] = (
    "mode",  # Mode value
    "normal_force_measured",  # N, f_meas = -(f_probe . z_P)
    "normal_force_reference",  # N, the ramped force reference f_ref
    "tangential_error",  # m, |p_desired - p_WP| perpendicular to z_P
    "orientation_error",  # rad, angle between R_desired and R_WP
    "normal_velocity",  # m/s, v . z_P (> 0 into the body)
    "indentation",  # m, (p_WP - p_desired) . z_P: depth beyond the desired skin point
    "safety_flags",  # SafetyEvent bits active this period
    "safety_events",  # SafetyEvent bits ever raised (latched)
    "contact_loss_count",  # number of CONTACT_LOST events
    "force_limit_count",  # number of FORCE_LIMIT events
)
STATUS_INDEX: dict[str, int] = {name: i for i, name in enumerate(STATUS_FIELDS)}


@dataclass
class SafetyConfig:
    """Safety limits of the controller (always active)."""

    # Contact force magnitude (N) above which the probe retracts.
    force_limit: float = 25.0
    # Retraction speed along -z_P (m/s) and distance (m) before holding.
    retract_speed: float = 0.03
    retract_distance: float = 0.03
    # Contact loss: measured normal force below contact_loss_force (N) for
    # contact_loss_time (s) while in CONTACT.
    contact_loss_force: float = 0.5
    contact_loss_time: float = 0.05
    # Soft zone inside each joint limit (rad).  Inside it the commanded torque that
    # would drive the joint further toward its limit fades out (linearly, to zero
    # at the limit), and a damped spring pushes the joint back out: stiffness
    # (N m/rad) and damping (N m s/rad) per joint.  The gains follow the diagonal
    # of the arm's mass matrix (about 4, 4, 0.27, 0.72, 0.031, 0.034 and 6e-4
    # kg m^2 with the probe, at a scanning posture): damping near critical, and
    # the last joint's spring soft enough for its tiny inertia at the 2 ms period
    # (omega dt ~ 0.26; its damping plus rotational_damping below 2 I / dt).  One
    # undamped 100 N m/rad spring for every joint threw the last joint back out
    # at 4 rad/s, past the velocity trip: a HOLD at every brush with its limit.
    joint_limit_margin: float = 0.10
    joint_limit_stiffness: list[float] = field(
        default_factory=lambda: [100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 5.0]
    )
    joint_limit_damping: list[float] = field(
        default_factory=lambda: [20.0, 20.0, 5.0, 10.0, 2.0, 2.0, 0.05]
    )
    # Joint speed (fraction of each joint's limit) that stops the arm (HOLD).
    velocity_limit_fraction: float = 0.9
    # Workspace box for the probe origin in W (m): desired positions are clamped
    # onto it; the probe more than workspace_escape (m) outside it holds.
    workspace_min: list[float] = field(default_factory=lambda: [0.2, -0.6, -0.2])
    workspace_max: list[float] = field(default_factory=lambda: [1.0, 0.6, 0.9])
    workspace_escape: float = 0.02
    # Depth (m) past the desired skin point an approach may go without contact.
    approach_overshoot: float = 0.04
    # Height (m) above the desired skin point an approach may drift to (above the
    # start's hover): a probe that backs away instead (a controller model heavier
    # than the payload, gains too weak to push) fails rather than drifting off.
    approach_retreat: float = 0.12
    # Seconds one approach may last without contact: a probe that stalls between
    # the two bounds above (too weak a push against a gravity-model error) fails
    # instead of hovering to the end of the run.  A 10 cm hover takes at least
    # 3.3 s to cover at the default approach_speed.
    approach_time_limit: float = 20.0

    def __post_init__(self) -> None:
        _positive(self, "force_limit", "retract_speed", "retract_distance")
        _positive(self, "contact_loss_force", "contact_loss_time")
        _positive(self, "joint_limit_margin", "velocity_limit_fraction")
        _positive(self, "workspace_escape", "approach_overshoot", "approach_retreat")
        _positive(self, "approach_time_limit")
        _vector(self, "joint_limit_stiffness", NUM_JOINTS, minimum=0.0)
        _vector(self, "joint_limit_damping", NUM_JOINTS, minimum=0.0)
        if self.velocity_limit_fraction > 1.0:
            raise ValueError(
                "velocity_limit_fraction must be <= 1, got "
                f"{self.velocity_limit_fraction}"
            )
        for name in ("workspace_min", "workspace_max"):
            _vector(self, name, 3)
        if not np.all(np.less(self.workspace_min, self.workspace_max)):
            raise ValueError(
                f"workspace_min {self.workspace_min} must lie below workspace_max "
                f"{self.workspace_max} on every axis"
            )


@dataclass
class HybridForcePositionConfig:
    """Gains and targets of the hybrid force/position law (SI units)."""

    # Desired normal force along the probe axis (N), used when no force command is
    # connected; the scanning range is 2-15 N.
    force_target: float = 6.0
    # Ramp rate of the force reference (N/s).
    force_rate: float = 20.0
    # Force feedback: proportional (N/N) and integral (1/s) gains, integral clamp (N).
    force_kp: float = 0.5
    force_ki: float = 4.0
    force_integral_limit: float = 5.0
    # Damping along the probe axis (N s/m) in every mode.
    normal_damping: float = 60.0
    # Measured normal force (N) that ends the approach.
    contact_force_threshold: float = 1.0
    # Speed (m/s) of the approach into the body along z_P.
    approach_speed: float = 0.03
    # Tangential (and HOLD) translational impedance: N/m, N s/m.
    tangential_stiffness: float = 800.0
    tangential_damping: float = 50.0
    # Rotational impedance: N m/rad, N m s/rad.  Keep the damping below 2 I / dt
    # of the light wrist (I ~ 4e-4 kg m^2: 0.4 at a 2 ms period): explicit damping
    # above it chatters every step.
    rotational_stiffness: float = 12.0
    rotational_damping: float = 0.3
    # Null-space posture impedance per joint: N m/rad, N m s/rad.
    posture_stiffness: list[float] = field(
        default_factory=lambda: [20.0, 20.0, 10.0, 10.0, 4.0, 2.0, 1.0]
    )
    posture_damping: list[float] = field(
        default_factory=lambda: [2.0, 2.0, 1.0, 1.0, 0.3, 0.1, 0.05]
    )
    # Posture target (rad); empty = the configuration at the first control step.
    posture: list[float] = field(default_factory=list)
    # Joint-limit avoidance in the null space (distance 0 = off): within this
    # distance (rad) of a limit a spring (limit_avoidance_stiffness, N m/rad per
    # joint) adds to the posture term, pushing the joint back toward the middle
    # of its range.  Projected like the posture term, it turns only the arm's
    # self-motion (the probe pose is the task's), long before the safety guard's
    # soft zone, whose push does fight the task.  The posture spring alone holds
    # the START posture: over a long scan the wrist (joint 5, or 7) drifts into
    # its soft zone although a posture with 10-25 deg of room reaches the same
    # probe pose.  Joints 1-5 take the guard's 100 N m/rad, joint 6 half of it,
    # joint 7 the guard's 5 (its inertia is tiny); at a fifth of these the
    # posture spring's pull along the self-motion outweighed the push two to one
    # and joint 5 stayed in its zone (docs/station.md, "Joint-limit avoidance").
    limit_avoidance_distance: float = 0.5
    limit_avoidance_stiffness: list[float] = field(
        default_factory=lambda: [100.0, 100.0, 100.0, 100.0, 100.0, 50.0, 5.0]
    )
    # The push fades linearly to zero as the fastest joint nears this fraction of
    # its speed limit, so the self-motion it drives stays slow.
    limit_avoidance_speed_fraction: float = 0.2
    # Largest push on one joint (N m).  Uncapped, joint 5 held 5-9 deg from its
    # limit got 35-40 N m, and the self-motion it started raced joints 1 and 3
    # past their velocity trip (2 of 20 phantom trials); with the cap both
    # reach their goal.
    limit_avoidance_max_torque: float = 10.0
    # Time constant (s) of the push's low-pass filter.  A start posture already
    # inside the distance would otherwise step the torque, and the light last
    # joint, which the projected push reaches too, rang against the rotational
    # stiffness past its velocity trip within 0.5 s (4 of 20 phantom trials,
    # with the push stepping and not fading).
    limit_avoidance_time_constant: float = 0.2
    # While a joint lies within the distance (one with a non-zero stiffness: a
    # joint that is pushed), the posture target follows the arm (it is the
    # current posture), so the posture spring does not pull the arm back toward
    # the limit; once every joint is out, the spring holds the posture there.
    # Without it the start posture's pull along the self-motion (about 10 N m)
    # matched the capped push and joint 5 stayed in its zone (seed-0 trial 13:
    # 51 % of the run; 0 % with it).
    limit_avoidance_posture_follow: bool = True
    # Damping of the null-space pseudo-inverse (J J^T + lambda^2 I).
    nullspace_damping: float = 0.01
    # Reference ramp: time constant (s) and speed caps (m/s, rad/s).
    reference_time_constant: float = 0.05
    max_reference_speed: float = 0.05
    max_reference_angular_speed: float = 0.5
    # Control period (s); in a simulation an exact multiple of the plant step.
    control_period: float = 0.002
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        if not (2.0 <= self.force_target <= 15.0):
            raise ValueError(
                f"force_target must lie in [2, 15] N, got {self.force_target}"
            )
        _positive(self, "force_rate", "normal_damping", "contact_force_threshold")
        _positive(self, "approach_speed", "reference_time_constant")
        _positive(self, "max_reference_speed", "max_reference_angular_speed")
        _positive(self, "control_period", "nullspace_damping")
        _non_negative(self, "force_kp", "force_ki", "force_integral_limit")
        _non_negative(self, "tangential_stiffness", "tangential_damping")
        _non_negative(self, "rotational_stiffness", "rotational_damping")
        _vector(self, "posture_stiffness", NUM_JOINTS, minimum=0.0)
        _vector(self, "posture_damping", NUM_JOINTS, minimum=0.0)
        _non_negative(self, "limit_avoidance_distance")
        # Zones inside each limit: narrower than half the narrowest joint range
        # (the iiwa's +-120 deg joints: 2.09 rad), or they would cross.
        for name, value in (
            ("limit_avoidance_distance", self.limit_avoidance_distance),
            ("safety.joint_limit_margin", self.safety.joint_limit_margin),
        ):
            if value > MAX_LIMIT_ZONE_RAD:
                raise ValueError(
                    f"{name} must be <= {MAX_LIMIT_ZONE_RAD} rad, got {value}"
                )
        _positive(self, "limit_avoidance_speed_fraction")
        _positive(self, "limit_avoidance_time_constant")
        _vector(self, "limit_avoidance_stiffness", NUM_JOINTS, minimum=0.0)
        _positive(self, "limit_avoidance_max_torque")
        if self.posture:
            _vector(self, "posture", NUM_JOINTS)
        if self.control_period > 0.01:
            raise ValueError(
                f"control_period must be <= 0.01 s, got {self.control_period}"
            )
        if not isinstance(self.safety, SafetyConfig):
            raise ValueError("safety must be a SafetyConfig")
        self.safety.__post_init__()
        if self.contact_force_threshold >= self.safety.force_limit:
            raise ValueError(
                "contact_force_threshold must lie below safety.force_limit, got "
                f"{self.contact_force_threshold} >= {self.safety.force_limit}"
            )
        # Contact made below the force it is held at, and lost below that: else
        # a contact is lost as soon as it is made (endless re-approaches).
        if not (
            self.safety.contact_loss_force
            < self.contact_force_threshold
            <= self.force_target
        ):
            raise ValueError(
                "need safety.contact_loss_force < contact_force_threshold <= "
                f"force_target, got {self.safety.contact_loss_force}, "
                f"{self.contact_force_threshold}, {self.force_target}"
            )


@dataclass(frozen=True)
class RobotLimits:
    """Per-joint limits of the arm (rad, rad/s, N m), from the robot model."""

    position_lower: np.ndarray
    position_upper: np.ndarray
    velocity: np.ndarray
    torque: np.ndarray

    def __post_init__(self) -> None:
        for name in ("position_lower", "position_upper", "velocity", "torque"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (NUM_JOINTS,) or not np.all(np.isfinite(value)):
                raise ValueError(f"RobotLimits.{name} must be 7 finite values")
            object.__setattr__(self, name, value)
        if np.any(self.position_lower >= self.position_upper):
            raise ValueError("RobotLimits: position_lower must lie below the upper")
        if np.any(self.velocity <= 0) or np.any(self.torque <= 0):
            raise ValueError("RobotLimits: velocity and torque limits must be > 0")


class StateLayout:
    """Slices of the law's flat state vector."""

    mode = 0
    initialized = 1
    p_ref = slice(2, 5)
    R_ref = slice(5, 14)  # row-major 3x3
    f_ref = 14
    f_int = 15
    loss_timer = 16  # contact-loss time in CONTACT, the approach's time in APPROACH
    anchor = slice(17, 20)  # retraction start / hold position (W)
    events = 20
    contact_loss_count = 21
    force_limit_count = 22
    q_posture = slice(23, 30)
    torque = slice(30, 37)
    avoid_push = slice(37, 44)  # low-passed joint-limit avoidance push (N m)
    status = slice(44, 44 + len(STATUS_FIELDS))
    size = 44 + len(STATUS_FIELDS)


# ---- small rotation helpers (Python floats: cheaper than numpy at this size) -----
def rotation_log(R: np.ndarray) -> tuple[float, float, float]:
    """Rotation vector (axis * angle, angle <= pi) w with exp([w]) = R."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    cos = min(1.0, max(-1.0, 0.5 * (r00 + r11 + r22 - 1.0)))
    angle = math.acos(cos)
    vx, vy, vz = r21 - r12, r02 - r20, r10 - r01
    if angle < 1e-6:
        return 0.5 * vx, 0.5 * vy, 0.5 * vz
    if angle > math.pi - 1e-4:
        # Near pi the antisymmetric part vanishes: the axis is a column of R + I.
        B = 0.5 * (np.asarray(R, dtype=np.float64) + np.eye(3))
        axis = B[:, int(np.argmax(np.diag(B)))]
        axis = axis / np.linalg.norm(axis)
        if vx * axis[0] + vy * axis[1] + vz * axis[2] < 0:
            axis = -axis
        return tuple(float(a) * angle for a in axis)
    scale = angle / (2.0 * math.sin(angle))
    return scale * vx, scale * vy, scale * vz


def rotation_exp(wx: float, wy: float, wz: float) -> np.ndarray:
    """exp([w]) (3x3) by Rodrigues' formula."""
    angle2 = wx * wx + wy * wy + wz * wz
    if angle2 < 1e-18:
        s, c = 1.0, 0.5
    else:
        angle = math.sqrt(angle2)
        s = math.sin(angle) / angle
        c = (1.0 - math.cos(angle)) / angle2
    return np.array(
        [
            [1.0 - c * (wy * wy + wz * wz), c * wx * wy - s * wz, c * wx * wz + s * wy],
            [c * wx * wy + s * wz, 1.0 - c * (wx * wx + wz * wz), c * wy * wz - s * wx],
            [c * wx * wz - s * wy, c * wy * wz + s * wx, 1.0 - c * (wx * wx + wy * wy)],
        ]
    )


class HybridForcePositionLaw:
    """The control law (module docstring).

    Cost matters (it runs every control period, 2 ms by default, inside the
    simulator): no pseudo-inverse (one 6x6 solve for the null-space projector),
    3-vectors as Python floats, the wrench in a preallocated array; about 50 us per
    step here.

    Args:
        config: gains, targets and safety limits.
        limits: joint limits of the arm.
    """

    def __init__(self, config: HybridForcePositionConfig, limits: RobotLimits):
        self.config = config
        self.limits = limits
        safety = config.safety
        self._dt = float(config.control_period)
        self._K_q = [float(k) for k in config.posture_stiffness]
        self._D_q = [float(d) for d in config.posture_damping]
        self._ws_min_list = [float(v) for v in safety.workspace_min]
        self._ws_max_list = [float(v) for v in safety.workspace_max]
        self._guard_k = np.asarray(safety.joint_limit_stiffness, dtype=np.float64)
        self._guard_d = np.asarray(safety.joint_limit_damping, dtype=np.float64)
        self._soft_lower = limits.position_lower + safety.joint_limit_margin
        self._soft_upper = limits.position_upper - safety.joint_limit_margin
        self._speed_trip = (safety.velocity_limit_fraction * limits.velocity).tolist()
        self._torque_limit = limits.torque.tolist()
        self._soft_zones = list(
            zip(self._soft_lower.tolist(), self._soft_upper.tolist(), strict=True)
        )
        self._lambda2_I = (config.nullspace_damping**2) * np.eye(6)
        reach = float(config.limit_avoidance_distance)
        self._avoid = (
            list(
                zip(
                    (limits.position_lower + reach).tolist(),
                    (limits.position_upper - reach).tolist(),
                    [float(k) for k in config.limit_avoidance_stiffness],
                    strict=True,
                )
            )
            if reach > 0
            else None
        )
        self._avoid_cap = float(config.limit_avoidance_max_torque)
        self._avoid_alpha = min(1.0, self._dt / config.limit_avoidance_time_constant)
        self._avoid_speed = (
            config.limit_avoidance_speed_fraction * limits.velocity
        ).tolist()
        self._alpha = min(1.0, self._dt / config.reference_time_constant)
        self._F = np.zeros(6)  # commanded wrench [m; f] at P, in W

    @property
    def state_size(self) -> int:
        return StateLayout.size

    def initial_state(
        self,
        q: np.ndarray,
        p_WP: np.ndarray,
        R_WP: np.ndarray,
        tau_gravity: np.ndarray,
    ) -> np.ndarray:
        """State for an arm at rest at q with the probe at (p_WP, R_WP): APPROACH,
        reference = current pose, torque = gravity compensation."""
        L = StateLayout
        x = np.zeros(L.size)
        x[L.mode] = Mode.APPROACH
        x[L.initialized] = 1.0
        x[L.p_ref] = p_WP
        x[L.R_ref] = np.asarray(R_WP, dtype=np.float64).reshape(-1)
        x[L.anchor] = p_WP
        posture = self.config.posture
        x[L.q_posture] = posture if posture else q
        x[L.torque] = np.clip(-tau_gravity, -self.limits.torque, self.limits.torque)
        x[L.status.start + STATUS_INDEX["mode"]] = Mode.APPROACH
        return x

    def _limit_avoidance(
        self, x: np.ndarray, q_list: list, v_list: list
    ) -> tuple[np.ndarray, bool]:
        """(the joint-limit avoidance's push (7,), low-passed from the state's
        ``avoid_push``; whether some joint within the distance is pushed, i.e. has a
        non-zero stiffness).  Each joint within ``limit_avoidance_distance`` of a limit
        springs back (at most ``limit_avoidance_max_torque``); the whole push
        fades as the fastest joint nears ``limit_avoidance_speed_fraction`` of its
        speed limit; the result is filtered with ``limit_avoidance_time_constant``
        (a start posture already inside the distance would otherwise step the
        torque, and the light last joint, which the projected push also reaches,
        rings at ~140 rad/s against the rotational stiffness past its velocity
        trip)."""
        cap = self._avoid_cap
        push = [
            min(k * (lower - q_i), cap)
            if q_i < lower
            else (max(-k * (q_i - upper), -cap) if q_i > upper else 0.0)
            for q_i, (lower, upper, k) in zip(q_list, self._avoid, strict=True)
        ]
        filtered = x[StateLayout.avoid_push]
        inside = any(push)
        if inside:
            speed = max(
                abs(v_i) / limit
                for v_i, limit in zip(v_list, self._avoid_speed, strict=True)
            )
            scale = max(0.0, 1.0 - speed)
            push = [scale * p for p in push]
        elif not filtered.any():
            return filtered, False
        return filtered + self._avoid_alpha * (np.asarray(push) - filtered), inside

    def step(
        self,
        x: np.ndarray,
        q: np.ndarray,
        v: np.ndarray,
        p_WP: np.ndarray,
        R_WP: np.ndarray,
        J_WP: np.ndarray,
        tau_gravity: np.ndarray,
        wrench_W: np.ndarray,
        p_WP_desired: np.ndarray,
        R_WP_desired: np.ndarray,
        force_desired: float,
        arm_contact: bool = False,
    ) -> np.ndarray:
        """One control period.

        Args:
            x: the law's state (StateLayout.size), not modified.
            q, v: joint positions (rad) and velocities (rad/s), 7 each.
            p_WP, R_WP: measured probe-frame position (m) and rotation in W.
            J_WP: (6, 7) spatial-velocity Jacobian of P's origin, rows [w; v], in W.
            tau_gravity: (7,) gravity generalized forces (Drake's sign: the force
                gravity applies; the law subtracts it).
            wrench_W: (6,) spatial force [torque; force] the environment exerts on
                the probe, about P's origin, in W.
            p_WP_desired, R_WP_desired: desired probe pose in W.
            force_desired: desired normal force (N).
            arm_contact: an arm link or the probe holder touches the phantom.
        Returns:
            The next state; its ``StateLayout.torque`` slice is the joint torque
            command (N m) and ``StateLayout.status`` the status vector.
        """
        # 3-vectors are handled as Python floats: on arrays this small numpy's
        # per-call overhead dominates (the law runs every 2 ms inside a simulator).
        L = StateLayout
        cfg = self.config
        safety = cfg.safety
        dt = self._dt
        if not x[L.initialized]:
            x = self.initial_state(q, p_WP, R_WP, tau_gravity)
        x_next = x.copy()
        s = x.tolist()
        mode = int(s[L.mode])
        flags = 0
        q_list, v_list = q.tolist(), v.tolist()
        px, py, pz = p_WP.tolist()
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_WP.tolist()
        nx, ny, nz = r02, r12, r22  # probe axis z_P, into the body
        wx, wy, wz, vx, vy, vz = (J_WP @ v).tolist()
        v_n = nx * vx + ny * vy + nz * vz
        _, _, _, fx, fy, fz = wrench_W.tolist()
        f_meas = -(fx * nx + fy * ny + fz * nz)
        force_norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        ax, ay, az = s[L.anchor]

        # -- workspace: clamp the desired position; leaving the box stops the arm.
        lo, hi = self._ws_min_list, self._ws_max_list
        dx, dy, dz = p_WP_desired.tolist()
        cx = min(max(dx, lo[0]), hi[0])
        cy = min(max(dy, lo[1]), hi[1])
        cz = min(max(dz, lo[2]), hi[2])
        if cx != dx or cy != dy or cz != dz:
            flags |= SafetyEvent.WORKSPACE
        escape = safety.workspace_escape
        if not (
            lo[0] - escape <= px <= hi[0] + escape
            and lo[1] - escape <= py <= hi[1] + escape
            and lo[2] - escape <= pz <= hi[2] + escape
        ):
            flags |= SafetyEvent.WORKSPACE
            if mode != Mode.HOLD:
                mode = Mode.HOLD
                ax = min(max(px, lo[0]), hi[0])
                ay = min(max(py, lo[1]), hi[1])
                az = min(max(pz, lo[2]), hi[2])

        # -- force limit: retract.
        if force_norm > safety.force_limit:
            flags |= SafetyEvent.FORCE_LIMIT
            if mode == Mode.APPROACH or mode == Mode.CONTACT:
                mode = Mode.RETRACT
                ax, ay, az = px, py, pz
                x_next[L.force_limit_count] += 1

        # -- the arm touching the phantom: retract the same way.
        if arm_contact:
            flags |= SafetyEvent.ARM_CONTACT
            if mode == Mode.APPROACH or mode == Mode.CONTACT:
                mode = Mode.RETRACT
                ax, ay, az = px, py, pz

        # -- joint speed: stop.
        if any(
            abs(v_i) > trip for v_i, trip in zip(v_list, self._speed_trip, strict=True)
        ):
            flags |= SafetyEvent.VELOCITY_LIMIT
            if mode != Mode.HOLD:
                mode = Mode.HOLD
                ax, ay, az = px, py, pz

        # -- mode transitions.
        prx, pry, prz = s[L.p_ref]
        if mode == Mode.APPROACH:
            depth = nx * (px - prx) + ny * (py - pry) + nz * (pz - prz)
            if f_meas >= cfg.contact_force_threshold:
                mode = Mode.CONTACT
                x_next[L.f_ref] = f_meas
                x_next[L.f_int] = 0.0
                x_next[L.loss_timer] = 0.0
            elif depth > safety.approach_overshoot or depth < -safety.approach_retreat:
                flags |= SafetyEvent.APPROACH_FAILED
                mode = Mode.HOLD
                ax, ay, az = px, py, pz
            else:
                timer = s[L.loss_timer] + dt
                if timer >= safety.approach_time_limit - 1e-12:
                    flags |= SafetyEvent.APPROACH_FAILED
                    mode = Mode.HOLD
                    ax, ay, az = px, py, pz
                x_next[L.loss_timer] = timer
        elif mode == Mode.CONTACT:
            if f_meas < safety.contact_loss_force:
                timer = s[L.loss_timer] + dt
                if timer >= safety.contact_loss_time - 1e-12:
                    flags |= SafetyEvent.CONTACT_LOST
                    x_next[L.contact_loss_count] += 1
                    mode = Mode.APPROACH
                    timer = 0.0
                x_next[L.loss_timer] = timer
            else:
                x_next[L.loss_timer] = 0.0
        elif mode == Mode.RETRACT:
            if nx * (ax - px) + ny * (ay - py) + nz * (az - pz) >= (
                safety.retract_distance
            ):
                mode = Mode.HOLD
                ax, ay, az = px, py, pz

        # -- reference ramp (frozen while retracting or holding).
        R_ref = x[L.R_ref].reshape(3, 3)
        vrx = vry = vrz = 0.0
        wrx = wry = wrz = 0.0
        if mode == Mode.APPROACH or mode == Mode.CONTACT:
            alpha = self._alpha
            sx, sy, sz = alpha * (cx - prx), alpha * (cy - pry), alpha * (cz - prz)
            length = math.sqrt(sx * sx + sy * sy + sz * sz)
            cap = cfg.max_reference_speed * dt
            if length > cap:
                scale = cap / length
                sx, sy, sz = sx * scale, sy * scale, sz * scale
            prx, pry, prz = prx + sx, pry + sy, prz + sz
            vrx, vry, vrz = sx / dt, sy / dt, sz / dt
            ex, ey, ez = rotation_log(R_WP_desired @ R_ref.T)
            ex, ey, ez = alpha * ex, alpha * ey, alpha * ez
            angle = math.sqrt(ex * ex + ey * ey + ez * ez)
            cap = cfg.max_reference_angular_speed * dt
            if angle > cap:
                scale = cap / angle
                ex, ey, ez = ex * scale, ey * scale, ez * scale
            R_ref = rotation_exp(ex, ey, ez) @ R_ref
            wrx, wry, wrz = ex / dt, ey / dt, ez / dt
            x_next[L.p_ref] = (prx, pry, prz)
            x_next[L.R_ref] = R_ref.reshape(-1)
            if mode == Mode.CONTACT:
                # Ramp toward the (non-negative) desired force.
                f_ref = x_next[L.f_ref]
                rate = cfg.force_rate * dt
                delta = max(force_desired, 0.0) - f_ref
                x_next[L.f_ref] = f_ref + min(max(delta, -rate), rate)

        # -- commanded wrench at P (applied by the robot), in W.
        k_t, d_t = cfg.tangential_stiffness, cfg.tangential_damping
        if mode == Mode.HOLD:
            fx_c = k_t * (ax - px) - d_t * vx
            fy_c = k_t * (ay - py) - d_t * vy
            fz_c = k_t * (az - pz) - d_t * vz
        else:
            ex, ey, ez = prx - px, pry - py, prz - pz
            e_n = nx * ex + ny * ey + nz * ez
            ux, uy, uz = vrx - vx, vry - vy, vrz - vz
            u_n = nx * ux + ny * uy + nz * uz
            fx_c = k_t * (ex - e_n * nx) + d_t * (ux - u_n * nx)
            fy_c = k_t * (ey - e_n * ny) + d_t * (uy - u_n * ny)
            fz_c = k_t * (ez - e_n * nz) + d_t * (uz - u_n * nz)
            if mode == Mode.APPROACH:
                f_n = cfg.normal_damping * (cfg.approach_speed - v_n)
            elif mode == Mode.CONTACT:
                f_ref = x_next[L.f_ref]
                error = f_ref - f_meas
                limit = cfg.force_integral_limit
                f_int = min(max(s[L.f_int] + cfg.force_ki * error * dt, -limit), limit)
                x_next[L.f_int] = f_int
                f_n = f_ref + cfg.force_kp * error + f_int - cfg.normal_damping * v_n
            else:  # RETRACT
                f_n = cfg.normal_damping * (-safety.retract_speed - v_n)
            fx_c += f_n * nx
            fy_c += f_n * ny
            fz_c += f_n * nz
        k_r, d_r = cfg.rotational_stiffness, cfg.rotational_damping
        ex, ey, ez = rotation_log(R_ref @ R_WP.T)
        F = self._F
        F[0] = k_r * ex + d_r * (wrx - wx)
        F[1] = k_r * ey + d_r * (wry - wy)
        F[2] = k_r * ez + d_r * (wrz - wz)
        F[3], F[4], F[5] = fx_c, fy_c, fz_c

        # -- joint torques (matrix products in numpy, elementwise work on 7 joints
        # in Python floats).
        JT = J_WP.T
        tau_0 = np.array(
            [
                k * (q_posture - q_i) - d * v_i
                for k, q_posture, q_i, d, v_i in zip(
                    self._K_q, s[L.q_posture], q_list, self._D_q, v_list, strict=True
                )
            ]
        )
        A = J_WP @ JT + self._lambda2_I
        tau = JT @ (F - np.linalg.solve(A, J_WP @ tau_0)) + tau_0
        if self._avoid is not None:
            # Through the posture term's projector: only the self-motion turns.
            push, inside = self._limit_avoidance(x, q_list, v_list)
            x_next[L.avoid_push] = push
            if inside and cfg.limit_avoidance_posture_follow:
                x_next[L.q_posture] = q
            if push.any():
                tau += push - JT @ np.linalg.solve(A, J_WP @ push)
        # The guard is zero unless a joint is in a soft zone: test that first.
        if any(
            q_i < lower or q_i > upper
            for q_i, (lower, upper) in zip(q_list, self._soft_zones, strict=True)
        ):
            below = np.maximum(self._soft_lower - q, 0.0)
            above = np.maximum(q - self._soft_upper, 0.0)
            inside = (below > 0) | (above > 0)
            if inside.any():
                flags |= SafetyEvent.JOINT_LIMIT
                # The command that drives a joint further in fades linearly from
                # the zone's edge to the limit (no step: a step chatters at the
                # edge); the damped spring pushes the joint back out.
                fade = np.clip(1.0 - (below + above) / safety.joint_limit_margin, 0, 1)
                inward = ((below > 0) & (tau < 0)) | ((above > 0) & (tau > 0))
                tau = np.where(inward, fade * tau, tau)
                tau += self._guard_k * (below - above) - self._guard_d * inside * v
        tau = [t - g for t, g in zip(tau.tolist(), tau_gravity.tolist(), strict=True)]
        clipped = [
            min(max(t, -limit), limit)
            for t, limit in zip(tau, self._torque_limit, strict=True)
        ]
        if clipped != tau:
            flags |= SafetyEvent.TORQUE_SATURATION

        # -- outputs.
        events = int(s[L.events]) | int(flags)
        x_next[L.mode] = mode
        x_next[L.anchor] = (ax, ay, az)
        x_next[L.events] = events
        x_next[L.torque] = clipped
        ex, ey, ez = dx - px, dy - py, dz - pz
        e_n = nx * ex + ny * ey + nz * ez
        tangential = math.sqrt(max(ex * ex + ey * ey + ez * ez - e_n * e_n, 0.0))
        # Angle between R_desired and R_WP from tr(R_d^T R) = sum of R_d * R.
        cos = 0.5 * (float(np.vdot(R_WP_desired, R_WP)) - 1.0)
        status = L.status.start
        x_next[status : status + len(STATUS_FIELDS)] = (
            mode,
            f_meas,
            x_next[L.f_ref] if mode == Mode.CONTACT else 0.0,
            tangential,
            math.acos(min(1.0, max(-1.0, cos))),
            v_n,
            -e_n,
            int(flags),
            events,
            x_next[L.contact_loss_count],
            x_next[L.force_limit_count],
        )
        if not all(map(math.isfinite, clipped)):
            raise FloatingPointError("control law produced non-finite torques")
        return x_next


# ---- config validation helpers ------------------------------------------------
def _positive(obj, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be > 0, got {value!r}")


def _non_negative(obj, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be >= 0, got {value!r}")


def _vector(obj, name: str, size: int, minimum: float | None = None) -> None:
    value = getattr(obj, name)
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {size} numbers, got {value!r}") from None
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    if minimum is not None and np.any(array < minimum):
        raise ValueError(f"{name} must be >= {minimum} everywhere, got {value!r}")
