"""Scenarios: typed dataclasses loaded from named entries of diagrams/*.yaml.

(No ``from __future__ import annotations`` here, nor in the config modules this
nests: yaml_load_typed reads the dataclass field types at run time.)

A scenario file maps names to scenarios::

    scan:
      simulation_duration: 9.0
      plant_config: {time_step: 0.002}
      scan_path: {waypoints: [[0.0, -0.025], [0.0, 0.025]], speed: 0.01}

Every field has a default, so an entry only lists what differs.  Drake's own config
structs are nested as they are (``MultibodyPlantConfig``, ``SimulatorConfig``), and
the controller's gains are the control law's own ``HybridForcePositionConfig``.

``load_scenario(file, name)`` parses with pydrake's ``yaml_load_typed``, then checks
every field: unknown keys and bad values raise ValueError naming the scenario and the
field path (``scan.controller: force_target must lie in [2, 15] N, got 30``).
"""

import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path

from pydrake.common.yaml import yaml_dump, yaml_dump_typed, yaml_load, yaml_load_typed
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.analysis import GetIntegrationSchemes, SimulatorConfig

from sono_drake.control.hybrid_force_position import HybridForcePositionConfig
from sono_drake.planning.prior_bank import PRIORS
from sono_drake.sim.phantom_mesh import PhantomMeshConfig

# The folders holding the shipped scenario files and models: the repository's
# top-level diagrams/ and models/ (the package is installed editable from its
# checkout, as the README says); SONO_DRAKE_MODELS / SONO_DRAKE_DIAGRAMS point
# elsewhere, e.g. for a copy of those folders next to a wheel install.
REPO_ROOT = Path(__file__).resolve().parents[2]
DIAGRAMS_DIR = Path(os.environ.get("SONO_DRAKE_DIAGRAMS", REPO_ROOT / "diagrams"))
MODELS_DIR = Path(os.environ.get("SONO_DRAKE_MODELS", REPO_ROOT / "models"))


# ---- the plant ------------------------------------------------------------------
def default_plant_config() -> MultibodyPlantConfig:
    """The station's plant: lagged, 2 ms, unsampled output ports, strict
    hydroelastic."""
    return MultibodyPlantConfig(
        time_step=0.002,
        discrete_contact_approximation="lagged",
        use_sampled_output_ports=False,
        contact_model="hydroelastic",
    )


def legacy_tamsi_plant_config() -> MultibodyPlantConfig:
    """The first station's plant (TAMSI at 1 ms, sampled output ports), kept only
    to compare against; needs ``allow_legacy_tamsi``."""
    return MultibodyPlantConfig(
        time_step=0.001,
        discrete_contact_approximation="tamsi",
        use_sampled_output_ports=True,
        contact_model="hydroelastic",
    )


# Contact approximations accepted without the legacy flag (all supported by
# Drake's SAP-family solvers; 'lagged' is the default).
CONTACT_APPROXIMATIONS = ("lagged", "sap", "similar")
# The longest run, given (simulation_duration, --duration) or implied by a
# navigation budget: memory grows with a run's length (docs/station.md).
MAX_SIMULATION_S = 3600.0


def check_plant_config(
    plant: MultibodyPlantConfig, control_period: float, allow_legacy_tamsi: bool
) -> None:
    """Raise ValueError unless ``plant`` is a discrete, strictly hydroelastic plant
    whose step divides the controller's period exactly."""
    if not (_finite(plant.time_step) and 0.0 < plant.time_step <= 0.01):
        raise ValueError(
            "plant_config.time_step must lie in (0, 0.01] s (a discrete plant), "
            f"got {plant.time_step}"
        )
    if plant.contact_model != "hydroelastic":
        # Point contact would collide with the phantom mesh's convex hull, and a
        # silent fallback hides geometry that lacks hydroelastic properties.
        raise ValueError(
            "plant_config.contact_model must be 'hydroelastic' (strict), got "
            f"{plant.contact_model!r}"
        )
    approximation = plant.discrete_contact_approximation
    if approximation == "tamsi":
        if not allow_legacy_tamsi:
            raise ValueError(
                "plant_config.discrete_contact_approximation 'tamsi' is deprecated "
                "in Drake and removed in later releases; use 'lagged' (the "
                "default), or set allow_legacy_tamsi: true for a comparison run"
            )
    elif approximation not in CONTACT_APPROXIMATIONS:
        raise ValueError(
            "plant_config.discrete_contact_approximation must be one of "
            f"{CONTACT_APPROXIMATIONS}, got {approximation!r}"
        )
    # Drake refuses these only while building the plant (or aborts the process).
    for name in ("penetration_allowance", "stiction_tolerance"):
        value = getattr(plant, name)
        if not (_finite(value) and value > 0):
            raise ValueError(f"plant_config.{name} must be > 0, got {value}")
    if not (
        _finite(plant.sap_near_rigid_threshold) and plant.sap_near_rigid_threshold >= 0
    ):
        raise ValueError(
            "plant_config.sap_near_rigid_threshold must be >= 0, got "
            f"{plant.sap_near_rigid_threshold}"
        )
    if plant.contact_surface_representation not in ("triangle", "polygon"):
        raise ValueError(
            "plant_config.contact_surface_representation must be 'triangle' or "
            f"'polygon', got {plant.contact_surface_representation!r}"
        )
    ratio = control_period / plant.time_step
    steps = round(ratio)
    if steps < 1 or abs(ratio - steps) > 1e-6:
        raise ValueError(
            f"controller.control_period ({control_period} s) must be an exact "
            f"integer multiple of plant_config.time_step ({plant.time_step} s), "
            f"got {ratio:.6g} steps"
        )


# The largest navigation.start_index: each index draws 3 (n + 1) + 8 free starts
# and may try every one of them for the arm's reach.
MAX_START_INDEX = 999
# navigation.start_posture rules (sim/diagram.py, _reachable_start).
START_POSTURES = ("twist_prior", "roomiest", "first")


def _check_simulator_config(config) -> None:
    """A usable SimulatorConfig, checked at load: an unknown integration scheme
    otherwise raises a RuntimeError only once the simulator is built, after the
    phantom has been meshed; a step size or accuracy <= 0 means nothing."""
    schemes = GetIntegrationSchemes()
    if config.integration_scheme not in schemes:
        raise ValueError(
            f"simulator_config.integration_scheme must be one of {', '.join(schemes)}"
            f", got {config.integration_scheme!r}"
        )
    if not (config.max_step_size > 0 and math.isfinite(config.max_step_size)):
        raise ValueError(
            f"simulator_config.max_step_size must be > 0, got {config.max_step_size}"
        )
    if not config.accuracy > 0:
        raise ValueError(
            f"simulator_config.accuracy must be > 0, got {config.accuracy}"
        )
    if not config.target_realtime_rate >= 0:
        raise ValueError(
            "simulator_config.target_realtime_rate must be >= 0, got "
            f"{config.target_realtime_rate}"
        )


@dataclass
class PatientConfig:
    """Which label map the phantom is made from."""

    # A NIfTI label map (file or per-class folder); empty = the synthetic patient
    # below.  Relative paths are taken from the scenario file's folder (from the
    # current folder when given in --scenario_text).
    label_file: str = ""
    # Label-map name for label_file's ids ('auto', 'cads', 'totalsegmentator', or a
    # YAML path).
    label_map: str = "auto"
    # Synthetic cohort patient: cohort seed, patient index, voxel size (mm).
    seed: int = 0
    index: int = 0
    spacing_mm: float = 1.5

    def __post_init__(self) -> None:
        if self.index < 0 or self.seed < 0:
            raise ValueError(
                f"seed and index must be >= 0, got seed {self.seed}, index {self.index}"
            )
        if not (0.75 <= self.spacing_mm <= 5.0):
            raise ValueError(f"spacing_mm must lie in [0.75, 5], got {self.spacing_mm}")


@dataclass
class PhantomConfig:
    """The soft phantom: tet mesh, hydroelastic material, placement in W."""

    # Tet mesh from the body mask (voxel size, smoothing; see sim/phantom_mesh.py).
    mesh: PhantomMeshConfig = field(default_factory=PhantomMeshConfig)
    # Hydroelastic modulus (Pa): the phantom's stiffness.  Drake's pressure is
    # modulus * (depth / deepest depth of the mesh), so for a torso (deepest point
    # ~11 cm) 4e5 Pa gives about 7 mm indentation at 6 N under the curved face and
    # 1e5 Pa about 15 mm, like abdominal tissue (calibration: docs/station.md,
    # scripts/calibrate_phantom.py).
    hydroelastic_modulus: float = 4.0e5
    # Hunt-Crossley dissipation (s/m), used by the tamsi/lagged contact solvers.
    hunt_crossley_dissipation: float = 5.0
    # Linear relaxation time (s), used by the SAP solver instead.
    relaxation_time: float = 0.05
    # Coulomb friction between probe and skin (gel): static = dynamic.
    friction: float = 0.2
    # World (x, y) of the centre of the body's extent in x_B (left-right) and z_B
    # (cranio-caudal) (m).  The patient lies supine: anterior (+y_B) up (+z_W),
    # superior (+z_B) along +y_W, patient right (+x_B) toward the robot (-x_W).
    body_center_xy: list[float] = field(default_factory=lambda: [0.55, 0.0])
    # Roll (deg) of the patient about its cranio-caudal axis: 0 = supine; positive
    # rolls it onto its left side, right flank up toward the robot (the left
    # lateral decubitus position of gallbladder and liver scans).
    roll_deg: float = 0.0
    # Yaw (deg) of the table about the vertical: 0 = the patient's right side
    # toward the robot; -90 = the robot at the patient's feet (head along +x_W).
    yaw_deg: float = 0.0
    # Height of the table top in W (m); the body's posterior-most point rests on it.
    table_top_z: float = -0.02

    def __post_init__(self) -> None:
        for name in ("hydroelastic_modulus", "relaxation_time"):
            _check_positive(self, name)
        _check_range(self, "hunt_crossley_dissipation", 0.0, 100.0)
        _check_range(self, "friction", 0.0, 2.0)
        _check_list(self, "body_center_xy", 2)
        _check_range(self, "roll_deg", -90.0, 90.0)
        _check_range(self, "yaw_deg", -180.0, 180.0)
        _check_range(self, "table_top_z", -2.0, 2.0)
        if not isinstance(self.mesh, PhantomMeshConfig):
            raise ValueError("mesh must be a PhantomMeshConfig")


@dataclass
class ProbeConfig:
    """The probe tool (models/probe/convex_probe.sdf + the generated curved face)."""

    # Target edge length (m) around the generated face's elevation profile
    # (sim/probe_face.py): finer is closer to the true curved face (indentation
    # bias 0.91 mm at 5 mm, 0.41 mm at 4 mm, 0.15 mm at 2 mm) and slower (contact
    # cost grows with the face triangles inside the patch; 4 mm runs about 1.4x
    # slower than 5 mm).  At most probe_face.MAX_TRIANGLES triangles.
    resolution_hint: float = 0.005

    def __post_init__(self) -> None:
        # From 1 mm: finer faces exceed probe_face.MAX_TRIANGLES (0.8 mm: 4,512).
        _check_range(self, "resolution_hint", 0.001, 0.02)


@dataclass
class ForceTorqueSensorConfig:
    """The F/T sensor between the probe wrench and the controller (defaults: ideal,
    no sensor model in the diagram).  Frame: the probe frame P; seeded by
    Scenario.random_seed."""

    # White Gaussian noise, standard deviation per axis: force (N), torque (N m).
    force_noise_std: float = 0.0
    torque_noise_std: float = 0.0
    # Constant bias in P: force (N) and torque (N m), [x, y, z].
    force_bias: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    torque_bias: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # Time constant (s) of the first-order low-pass on the reading; 0 = none.
    lowpass_time_constant: float = 0.0

    @property
    def is_ideal(self) -> bool:
        return (
            self.force_noise_std == 0.0
            and self.torque_noise_std == 0.0
            and not any(self.force_bias)
            and not any(self.torque_bias)
            and self.lowpass_time_constant == 0.0
        )

    def __post_init__(self) -> None:
        _check_range(self, "force_noise_std", 0.0, 10.0)
        _check_range(self, "torque_noise_std", 0.0, 1.0)
        _check_list(self, "force_bias", 3)
        _check_list(self, "torque_bias", 3)
        _check_range(self, "lowpass_time_constant", 0.0, 1.0)


@dataclass
class RobotConfig:
    """The arm: start-pose IK seed; the controller model's payload mismatch."""

    # Joint angles (rad) the start-pose IK begins from (elbow up, wrist down).
    posture_seed: list[float] = field(
        default_factory=lambda: [0.0, 0.5, 0.0, -1.5, 0.0, 1.1, 0.0]
    )
    # Payload-mass mismatch (kg): the controller's model of the probe + holder is
    # this much heavier than the simulated one (negative: lighter), so its gravity
    # compensation is off by payload_mass_error * g at the probe's centre of mass.
    payload_mass_error: float = 0.0

    def __post_init__(self) -> None:
        _check_list(self, "posture_seed", 7)
        _check_range(self, "payload_mass_error", -0.4, 2.0)


@dataclass
class ScanPathConfig:
    """The desired probe path over the anterior skin."""

    # Waypoints (x_B, z_B) in metres, as offsets from the centre of the body's
    # extent (patient right, superior); each is projected onto the anterior skin
    # along -y_B.  One waypoint = stay in place.
    waypoints: list[list[float]] = field(
        default_factory=lambda: [[0.0, -0.025], [0.0, 0.025]]
    )
    # Speed along the path (m/s) and the time (s) to reach it (smooth ramp).
    speed: float = 0.01
    accel_time: float = 0.5
    # Time (s) at the first waypoint before moving (approach and settling) and
    # at the last one after arriving.
    start_dwell: float = 2.0
    end_dwell: float = 1.0
    # The probe starts this far (m) above the first skin point, along its normal.
    hover_height: float = 0.01
    # x_P (array axis) reference direction in B, projected onto the skin's tangent
    # plane: [1, 0, 0] = transverse view (array across the body).
    array_direction: list[float] = field(default_factory=lambda: [1.0, 0.0, 0.0])
    # Tilt (deg) of the probe axis z_P away from the inward skin normal, about x_P
    # (the probe leans in elevation).  0 = normal to the skin; tilts near 80 deg
    # lay the probe down until its holder meets the skin (wrist_contact scenario).
    tilt_deg: float = 0.0
    # Radius (m) of the disc over which skin normals are averaged (probe footprint).
    normal_smoothing_radius: float = 0.015
    # Desired normal force over time as [[t (s), force (N)], ...], linearly
    # interpolated; empty = controller.force_target throughout.  Values above
    # controller.safety.force_limit make the safety retraction trip.
    force_profile: list[list[float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.waypoints:
            raise ValueError("waypoints must hold at least one [x_B, z_B] pair")
        for i, point in enumerate(self.waypoints):
            if len(point) != 2 or not all(_finite(v) for v in point):
                raise ValueError(f"waypoints[{i}] must be [x_B, z_B], got {point!r}")
        _check_positive(self, "speed", "accel_time")
        _check_range(self, "speed", 1e-4, 0.1)
        _check_range(self, "start_dwell", 0.0, 600.0)
        _check_range(self, "end_dwell", 0.0, 600.0)
        _check_range(self, "hover_height", 0.0, 0.1)
        _check_list(self, "array_direction", 3)
        if not any(self.array_direction):
            raise ValueError("array_direction must not be zero, got [0, 0, 0]")
        _check_range(self, "tilt_deg", -85.0, 85.0)
        _check_range(self, "normal_smoothing_radius", 0.0, 0.05)
        last_t = -math.inf
        for i, entry in enumerate(self.force_profile):
            if len(entry) != 2 or not all(_finite(v) for v in entry):
                raise ValueError(
                    f"force_profile[{i}] must be [t, force], got {entry!r}"
                )
            t, force = entry
            if t < last_t:
                raise ValueError(f"force_profile times must increase, at [{i}]: {t}")
            if not (0.0 <= force <= 50.0):
                raise ValueError(
                    f"force_profile[{i}] force must lie in [0, 50] N, got {force}"
                )
            last_t = t


@dataclass
class NavigationConfig:
    """A closed-loop navigation trial (the navigation family, diagrams/navigation.yaml):
    the observer and the world-model planner drive the controller instead of the
    scan path.  An empty ``target`` makes the scenario a plain scan."""

    # Target organ (a schema node name, e.g. gallbladder); "" = a scan scenario.
    target: str = ""
    # World-model checkpoint folder; "" = the shipped checkpoint.  Relative paths
    # are taken from the scenario file's folder (from the current folder when
    # given in --scenario_text).
    checkpoint: str = ""
    # Start pose: skin parameters [theta (rad), height (m), psi (rad), tilt_a,
    # tilt_b (rad)] of trajectories.skin_poses; empty = a random free start drawn
    # with the dataset's start-region rule from start_seed, the start_index-th.
    start_q: list[float] = field(default_factory=list)
    start_seed: int = 0
    start_index: int = 0
    # The arm's start posture (sim/diagram.py, _reachable_start).  A drawn start
    # needs a posture (of the IK's, its flipped wrist and elbow variants) that
    # turns the probe at least start_twist_room_deg about its axis either way.
    # "roomiest": the trial starts in the posture with the most room either way;
    # "twist_prior": in that one too, unless it leaves less than
    # start_twist_room_deg around the twist the target view will likely need
    # (from the checkpoint's array prior, the training views' mean array
    # direction); then in the posture with the most room around it
    # (docs/station.md);
    # "first": the IK's first posture, no room required (the earliest rule:
    # 12 of the 13 failing seed-0 phantom trials spent most of their scanning
    # time at the end of a twist range of 7-38 deg;
    # docs/results/phantom_trials_wrist_room_20.md).
    start_posture: str = "twist_prior"
    start_twist_room_deg: float = 45.0
    # Imaging rate (Hz) of the observer: its period must be an exact multiple of the
    # plant step (20 Hz = 25 steps of 2 ms).
    imaging_rate_hz: float = 20.0
    # Planner tick (s): one executed action per tick, the paper's step (~4.5 mm)
    # in one period.
    planner_period: float = 0.5
    # Sim time (s) from reading the inputs to a plan becoming active: a whole
    # number of planner periods (0..10); < 0 = one planner period.
    latency: float = -1.0
    # Executed actions allowed (paper: 150) and the execution horizon h.
    budget: int = 150
    execute_steps: int = 1
    # Acoustic contact: pressing force (N) and contact-patch offset from the face
    # centre (mm) (sim/systems/anatomy_observer.py).  A convex face of radius R
    # rocked by theta against the skin moves its patch R sin(theta) off centre; the
    # dataset's trajectories tilt up to 30 deg from the skin normal
    # (paths.max_tilt_deg) and its sensing images them, so the rule admits
    # 46 mm x sin 30 deg = 23 mm (the face's chord ends at 26.4 mm).  At 12 mm
    # (15 deg) the loop's own plans decoupled the probe in 7 of 20 phantom trials.
    coupling_force_n: float = 1.0
    coupling_offset_mm: float = 23.0
    # Observation noise P (planning.observation_noise): a present node dropped with
    # probability P, bbox/centroid jitter, relations flipped; 0 = exact graphs.
    observation_noise: float = 0.0
    # What a NO_GOAL_REACHED plan does: "fallback" (follow the lowest-d_goal
    # branch) or "hold".
    on_no_goal_plan: str = "fallback"
    # What the planner imagines with: "world_model" (the checkpoint) or "oracle"
    # (the true label map: a perfect world model, the bound of what better
    # imagination can give; planning/baselines.py).
    imaginer: str = "world_model"
    # Planner overrides (0 = PlannerConfig's default): candidates C, imagined
    # states n_max.
    candidates: int = 0
    max_states: int = 0
    # Plan persistence (PlannerConfig.persist_actions): -1 = its default, 0 = off.
    persist_actions: int = -1
    # Fallback persistence (PlannerConfig.persist_fallback_actions): -1 = its
    # default, 0 = off.
    persist_fallback_actions: int = -1
    # Observed evidence re-centring the prior (PlannerConfig.evidence_tau_scale):
    # -1 = its default, 0 = off.
    evidence_tau_scale: float = -1.0
    # Local search near an observed near-match (PlannerConfig.local_tau_scale):
    # -1 = its default, 0 = off.
    local_tau_scale: float = -1.0
    # The late local search (PlannerConfig.local_late_actions: executed actions
    # from which a search may start at the trial's best view): -1 = its default,
    # 0 = off.
    local_late_actions: int = -1
    # The target prior of the planner's prior rules: "atlas" (the checkpoint's
    # mean target-view position of the training patients), "retrieval" (where
    # training views that look like the goal graphs were seen: the checkpoint's
    # prior_bank.npz) or "auto": the atlas prior unless the retrieved one lies
    # beyond the default goal radius from it (planning/prior_bank.py).
    prior: str = "atlas"
    # Torch threads of the planner (1: deterministic and one core).
    torch_threads: int = 1
    # Simulated seconds the trial goes on after it ends (goal, no goal, safety).
    hold_after_end: float = 1.0

    @property
    def enabled(self) -> bool:
        return bool(self.target)

    def __post_init__(self) -> None:
        if self.start_q and (
            len(self.start_q) != 5 or not all(_finite(v) for v in self.start_q)
        ):
            raise ValueError(
                f"start_q must be 5 finite numbers or empty, got {self.start_q}"
            )
        if not 0 <= self.start_index <= MAX_START_INDEX:
            raise ValueError(
                f"start_index must lie in 0..{MAX_START_INDEX}, got {self.start_index}"
            )
        if self.start_seed < 0:
            raise ValueError(f"start_seed must be >= 0, got {self.start_seed}")
        if self.start_posture not in START_POSTURES:
            raise ValueError(
                "start_posture must be 'twist_prior', 'roomiest' or 'first', got "
                f"{self.start_posture!r}"
            )
        _check_range(self, "start_twist_room_deg", 0.0, 100.0)
        _check_range(self, "imaging_rate_hz", 1.0, 100.0)
        _check_range(self, "planner_period", 0.05, 10.0)
        # A planner tick's period is a whole number of imaging periods (20 Hz and
        # 0.5 s: 10 frames a tick), and at least 2: a tick reads the frame sliced
        # one imaging period before it (docs/closed_loop.md), which with one frame
        # a tick would be from before the last action moved the probe.
        frames = self.planner_period * self.imaging_rate_hz
        if abs(frames - round(frames)) > 1e-6:
            raise ValueError(
                f"planner_period ({self.planner_period} s) must be a whole number of "
                f"imaging periods (1 / imaging_rate_hz = "
                f"{1 / self.imaging_rate_hz:.6g} s)"
            )
        if round(frames) < 2:
            raise ValueError(
                f"planner_period ({self.planner_period} s) must be at least 2 imaging "
                f"periods (2 / imaging_rate_hz = {2 / self.imaging_rate_hz:.6g} s): a "
                "tick reads the frame sliced one period before it, which must come "
                "after the last action"
            )
        # The loop itself allows a plan to come at most 10 ticks late, and
        # releases plans at ticks: a whole number of planner periods.
        _check_range(self, "latency", -1.0, 10.0 * self.planner_period)
        periods = self.latency / self.planner_period
        if self.latency >= 0 and abs(periods - round(periods)) > 1e-6:
            raise ValueError(
                f"latency ({self.latency} s) must be a whole number of planner "
                f"periods ({self.planner_period} s), or < 0 for one period: plans "
                "are released at planner ticks"
            )
        if self.budget < 1 or self.execute_steps < 1:
            raise ValueError("budget and execute_steps must be >= 1")
        _check_range(self, "coupling_force_n", 0.0, 50.0)
        _check_range(self, "coupling_offset_mm", 0.0, 100.0)
        _check_range(self, "observation_noise", 0.0, 1.0)
        if self.on_no_goal_plan not in ("fallback", "hold"):
            raise ValueError(
                "on_no_goal_plan must be 'fallback' or 'hold', got "
                f"{self.on_no_goal_plan!r}"
            )
        if self.imaginer not in ("world_model", "oracle"):
            raise ValueError(
                f"imaginer must be 'world_model' or 'oracle', got {self.imaginer!r}"
            )
        if self.candidates < 0 or self.max_states < 0 or self.torch_threads < 0:
            raise ValueError("candidates, max_states, torch_threads must be >= 0")
        for name in (
            "persist_actions",
            "persist_fallback_actions",
            "local_late_actions",
        ):
            if getattr(self, name) < -1:
                raise ValueError(
                    f"{name} must be >= 0, or -1 for the planner's default, "
                    f"got {getattr(self, name)}"
                )
        if not (
            self.evidence_tau_scale == -1.0 or 0.0 <= self.evidence_tau_scale <= 10.0
        ):
            raise ValueError(
                "evidence_tau_scale must lie in [0, 10], or be -1 for the planner's "
                f"default, got {self.evidence_tau_scale}"
            )
        if not (self.local_tau_scale == -1.0 or 0.0 <= self.local_tau_scale <= 10.0):
            raise ValueError(
                "local_tau_scale must lie in [0, 10], or be -1 for the planner's "
                f"default, got {self.local_tau_scale}"
            )
        if self.prior not in PRIORS:
            raise ValueError(f"prior must be one of {PRIORS}, got {self.prior!r}")
        _check_range(self, "hold_after_end", 0.0, 60.0)

    @property
    def latency_s(self) -> float:
        return self.planner_period if self.latency < 0 else self.latency


@dataclass
class Scenario:
    """One simulated scan: station, phantom, controller, path, run settings."""

    # Seed of Drake's RandomGenerator for everything random in a run (sensor
    # noise); the same seed gives identical traces.
    random_seed: int = 0
    # Simulated time (s); 0 = the scan path's own length (dwell + path + dwell),
    # or for navigation enough for the budget (sim.navigation.default_duration).
    simulation_duration: float = 0.0
    # Period (s) of the logged traces (status, torques, wrench, state); logging
    # every 1 ms step costs ~7 % of the real-time rate.
    log_period: float = 0.005
    # Write replay.html (a Meshcat animation of the run that any browser opens
    # offline, docs/replay.md) next to the summary; `sono-drake run --no-replay`
    # skips it too.
    write_replay: bool = True
    # The plant (docs/station.md, "Plant and contact solver"): lagged discrete
    # contact at a 2 ms step, live (unsampled) output ports (the controller's
    # outputs read only its state, so there is no algebraic loop) and strict
    # hydroelastic contact (a pair without hydroelastic properties raises instead
    # of falling back to point contact).
    plant_config: MultibodyPlantConfig = field(default_factory=default_plant_config)
    # Allow Drake's deprecated 'tamsi' solver (removed in later Drake releases);
    # only for comparisons with the first station (scripts/bench_station.py
    # --legacy-tamsi, the scan_legacy_tamsi scenario).
    allow_legacy_tamsi: bool = False
    simulator_config: SimulatorConfig = field(
        default_factory=lambda: SimulatorConfig(
            target_realtime_rate=0.0, publish_every_time_step=False
        )
    )
    patient: PatientConfig = field(default_factory=PatientConfig)
    phantom: PhantomConfig = field(default_factory=PhantomConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    force_torque_sensor: ForceTorqueSensorConfig = field(
        default_factory=ForceTorqueSensorConfig
    )
    robot: RobotConfig = field(default_factory=RobotConfig)
    controller: HybridForcePositionConfig = field(
        default_factory=HybridForcePositionConfig
    )
    scan_path: ScanPathConfig = field(default_factory=ScanPathConfig)
    # Closed-loop navigation (empty target: a scan driven by scan_path).
    navigation: NavigationConfig = field(default_factory=NavigationConfig)

    def __post_init__(self) -> None:
        _check_range(self, "simulation_duration", 0.0, MAX_SIMULATION_S)
        _check_range(self, "log_period", 1e-4, 1.0)
        if self.random_seed < 0:
            raise ValueError(f"random_seed must be >= 0, got {self.random_seed}")
        _check_simulator_config(self.simulator_config)
        check_plant_config(
            self.plant_config, self.controller.control_period, self.allow_legacy_tamsi
        )
        # What the controller can follow: a force profile above the force at which
        # contact counts as lost, a path no faster than its reference speed cap.
        loss = self.controller.safety.contact_loss_force
        for i, (_, force) in enumerate(self.scan_path.force_profile):
            if force <= loss:
                raise ValueError(
                    f"scan_path.force_profile[{i}]: {force} N is at or below "
                    f"controller.safety.contact_loss_force ({loss} N): the contact "
                    "would count as lost"
                )
        # A controller model heavier than the payload lifts the probe by error x g;
        # the approach pushes with normal_damping x approach_speed only, so a
        # larger lift stalls the approach in free space (docs/station.md).
        push = self.controller.normal_damping * self.controller.approach_speed
        lift = self.robot.payload_mass_error * 9.81
        if lift >= push:
            raise ValueError(
                f"robot.payload_mass_error ({self.robot.payload_mass_error} kg) lifts "
                f"the probe by {lift:.2f} N, at or above the approach's push "
                f"(controller.normal_damping x approach_speed = {push:.2f} N): the "
                "approach would stall in free space"
            )
        retreat = self.controller.safety.approach_retreat
        if self.scan_path.hover_height >= retreat:
            raise ValueError(
                f"scan_path.hover_height ({self.scan_path.hover_height} m) must lie "
                f"below controller.safety.approach_retreat ({retreat} m): the "
                "approach would fail where it starts"
            )
        # The approach's terminal speed: its push less the lift, over the damping.
        speed = (push - lift) / self.controller.normal_damping
        shortest = self.scan_path.hover_height / speed
        limit = self.controller.safety.approach_time_limit
        if shortest >= limit:
            raise ValueError(
                f"controller.safety.approach_time_limit ({limit} s) must exceed the "
                f"{shortest:.2f} s the approach takes from scan_path.hover_height "
                f"({self.scan_path.hover_height} m) at {speed:.4g} m/s "
                "(controller.approach_speed less the lift of "
                "robot.payload_mass_error)"
            )
        if self.scan_path.speed > self.controller.max_reference_speed:
            raise ValueError(
                f"scan_path.speed ({self.scan_path.speed} m/s) exceeds "
                "controller.max_reference_speed "
                f"({self.controller.max_reference_speed} m/s): the reference would "
                "fall ever further behind the path"
            )
        if self.navigation.enabled:
            step = self.plant_config.time_step
            nav = self.navigation
            for name, period in (
                ("navigation.imaging_rate_hz", 1.0 / nav.imaging_rate_hz),
                ("navigation.planner_period", nav.planner_period),
            ):
                ratio = period / step
                if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6:
                    raise ValueError(
                        f"{name} gives a period of {period:.6g} s, which must be an "
                        f"exact multiple of plant_config.time_step ({step} s)"
                    )


# ---- loading ----------------------------------------------------------------------
def scenario_names(filename: str | Path) -> list[str]:
    """The named scenarios in a scenario file."""
    data = _load_raw(Path(filename))
    return list(data)


def load_scenario(
    filename: str | Path, name: str, scenario_text: str | None = None
) -> Scenario:
    """Load and validate scenario ``name`` from ``filename``.

    ``scenario_text`` (YAML, like Drake's hardware_sim ``--scenario_text``) is
    merged over the named entry, mapping by mapping: ``{navigation: {target:
    pancreas}}`` changes one field and keeps the rest.

    Raises:
        FileNotFoundError: no such file.
        ValueError: unknown scenario, unknown field, or a bad value (the message
            names the scenario and the field path).
    """
    filename = Path(filename)
    data = _load_raw(filename)
    if name not in data:
        names = ", ".join(data) or "none"
        raise ValueError(f"{filename}: no scenario named {name!r}; it has {names}")
    entry = data[name]
    if entry is None:
        entry = {}
    if not isinstance(entry, dict):
        raise ValueError(f"{filename}: scenario {name!r} must be a mapping")
    overrides = None
    if scenario_text:
        try:
            overrides = yaml_load(data=scenario_text)
        except Exception as error:  # the YAML parser's own error types
            raise ValueError(f"--scenario_text is not valid YAML: {error}") from None
        if overrides is not None and not isinstance(overrides, dict):
            raise ValueError("--scenario_text must be a YAML mapping of fields")
        entry = merge_mappings(entry, overrides or {})
    _check_known_fields(entry, Scenario, name)
    try:
        if scenario_text:
            scenario = yaml_load_typed(
                schema=Scenario, data=yaml_dump({name: entry}), child_name=name
            )
        else:
            scenario = yaml_load_typed(
                schema=Scenario, filename=str(filename), child_name=name
            )
    except Exception as error:  # yaml_load_typed raises several types
        detail = str(error) or type(error).__name__
        raise ValueError(f"{filename}: scenario {name!r}: {detail}") from None
    validate(scenario, name)
    # Relative paths: from the scenario file's folder, or from the current folder
    # when --scenario_text gave them (as any path typed on a command line).
    for section, key in (
        ("patient", "label_file"),
        ("patient", "label_map"),  # when a YAML file, not a shipped map's name
        ("navigation", "checkpoint"),
    ):
        config = getattr(scenario, section)
        value = getattr(config, key)
        if not value or Path(value).is_absolute():
            continue
        if key == "label_map" and Path(value).suffix.lower() not in (".yaml", ".yml"):
            continue
        typed = isinstance(overrides, dict) and isinstance(overrides.get(section), dict)
        base = Path.cwd() if typed and key in overrides[section] else filename.parent
        setattr(config, key, str((base / value).resolve()))
    return scenario


def validate(scenario: Scenario, name: str = "scenario") -> None:
    """Re-run every nested dataclass's checks (yaml_load_typed sets fields after
    construction, so ``__post_init__`` alone never sees the loaded values)."""
    _validate_tree(scenario, name)


def dump_scenario(scenario: Scenario, name: str) -> str:
    """The resolved scenario as YAML (``{name: {...}}``), loadable again."""
    return yaml_dump_typed({name: scenario}, schema=dict[str, Scenario])


def scenario_from_yaml(text: str, name: str) -> Scenario:
    """A scenario from ``dump_scenario``'s text (how scenarios travel to worker
    processes: Drake's config structs do not pickle)."""
    scenario = yaml_load_typed(schema=Scenario, data=text, child_name=name)
    validate(scenario, name)
    return scenario


def merge_mappings(base: dict, overrides: dict) -> dict:
    """``overrides`` over ``base``, recursing into mappings present in both (how
    ``--scenario_text`` applies to a scenario entry)."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_mappings(merged[key], value)
        else:
            merged[key] = value
    return merged


def _load_raw(filename: Path) -> dict:
    if not filename.is_file():
        shipped = sorted(p.name for p in DIAGRAMS_DIR.glob("*.yaml"))
        raise FileNotFoundError(
            f"scenario file not found: {filename}"
            + (
                f" (the shipped scenarios: {', '.join(shipped)} in {DIAGRAMS_DIR})"
                if shipped
                else ""
            )
        )
    try:
        data = yaml_load(filename=str(filename))
    except Exception as error:  # the YAML parser's own error types
        raise ValueError(f"{filename}: not valid YAML: {error}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"{filename}: must map scenario names to scenarios")
    return data


def _validate_tree(obj, path: str) -> None:
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _validate_tree(value, f"{path}.{f.name}")
    try:
        post_init = getattr(obj, "__post_init__", None)
        if post_init is not None:
            post_init()
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: {error}") from None


def _check_known_fields(data: dict, schema, path: str) -> None:
    if dataclasses.is_dataclass(schema):
        hints = typing.get_type_hints(schema)
        known = {f.name: hints[f.name] for f in dataclasses.fields(schema)}
    elif hasattr(schema, "__fields__"):  # Drake config structs bound in pybind11
        known = {f.name: f.type for f in schema.__fields__}
    else:
        return
    for key, value in data.items():
        if key not in known:
            raise ValueError(
                f"{path}: unknown field {key!r}; known fields: {', '.join(known)}"
            )
        sub = known[key]
        if isinstance(value, dict) and (
            dataclasses.is_dataclass(sub) or hasattr(sub, "__fields__")
        ):
            _check_known_fields(value, sub, f"{path}.{key}")


# ---- value checks (ValueError naming the field) ----------------------------------
def _finite(value) -> bool:
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and (math.isfinite(value))
    )


def _check_positive(obj, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not _finite(value) or value <= 0:
            raise ValueError(f"{name} must be > 0, got {value!r}")


def _check_range(obj, name: str, lower: float, upper: float) -> None:
    value = getattr(obj, name)
    if not _finite(value) or not (lower <= value <= upper):
        raise ValueError(f"{name} must lie in [{lower}, {upper}], got {value!r}")


def _check_list(obj, name: str, size: int) -> None:
    value = getattr(obj, name)
    if len(value) != size or not all(_finite(v) for v in value):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
