"""One closed-loop navigation trial in Drake: setup, simulation, summary, outputs.

``run_navigation(scenario, out_dir, name)`` is the pipeline behind ``sono-drake
run`` for a navigation scenario:

1. setup (``prepare_navigation``): the patient's label map, the checkpoint (its
   sensing config and the dataset's navigation settings), the target's goal set
   rebuilt from the label map (planning.patient_setup), the start pose;
2. build the diagram (sim.diagram.build_navigation_diagram: station + controller +
   observer + planner + loggers + the MCAP recorder), seed it, put the arm above
   the start pose;
3. simulate until the trial ends (goal reached, no goal, safety stop) plus
   ``navigation.hold_after_end``, or the duration limit, timing the wall clock and
   the planner's own compute separately;
4. write scenario.yaml, log.mcap (finalized also when the run aborts), traces.png
   (redrawn from log.mcap), replay.html and, last, summary.json.

summary.json: outcome (goal_reached | no_goal | safety_stop | unfinished), success,
executed actions, the last observed d_goal (``final_d_goal``; under observation noise
beside it the exact graph's, ``final_exact_d_goal``, which tells a match of the anatomy
from one of the noise), final position error (mm, from the probe's pose on the skin at
the tick that ended the trial to the nearest target-view position; ``final_pose_B``;
``final_region_error_mm``: to the triangle the view positions span), contact force
mean/max and the fraction of scanning time in the force band (target +- FORCE_BAND_N
while the planner runs), planner wall latency median / max, the real-time factor with
and without the planner's compute, safety events, and how near the arm came to its joint
limits (``joints``: the share of the run with a joint in the controller's soft zone,
which joints, each joint's least room; ``joint_room``).
"""

from __future__ import annotations

import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from sono_drake.errors import SonoDrakeError

# Force band (N) around the target counted as "in the band" while scanning.
FORCE_BAND_N = 2.0


class NavigationError(SonoDrakeError):
    """A navigation scenario that cannot run (one line for the user)."""


class NotPosedError(NavigationError):
    """A trial its patient cannot pose: the target missing from the label map, no
    view of it that qualifies, no free start pose (in the arm's reach).  A matter
    of the anatomy, not of the settings: phantom trials report it as NOT RUN,
    where any other NavigationError (planner settings, checkpoint, prior bank) is
    the user's to fix."""


@dataclass
class NavigationSetup:
    """What a navigation diagram is built from (large read-only data)."""

    volume: object  # LabelVolume
    patient: object  # planning.patient_setup.PatientTarget
    checkpoint_dir: Path
    checkpoint_info: dict
    checkpoint_sha256: str
    settings: dict  # the checkpoint's navigation record
    imaginer: object
    planner_config: object  # PlannerConfig
    # Start poses X_BP (n, 4, 4) in order of preference; the diagram starts from
    # the navigation.start_index-th the arm reaches (NavigationDiagram.X_BP_start).
    start_candidates: np.ndarray
    # Where the planner's prior came from (``trial_prior``).
    prior_source: str = "atlas"


_MODEL_CACHE: dict = {}


def load_model(checkpoint_dir: Path):
    """(WorldModel, model.json), cached per process (read-only weights)."""
    from sono_drake.learning.checkpoint import load_checkpoint

    key = model_key(checkpoint_dir)
    if key not in _MODEL_CACHE:
        _MODEL_CACHE.clear()
        _MODEL_CACHE[key] = load_checkpoint(checkpoint_dir)
    return _MODEL_CACHE[key]


def model_key(checkpoint_dir) -> str:
    """The checkpoint folder as ``load_model`` caches it (absolute)."""
    return str(Path(checkpoint_dir).resolve())


def install_model(key: str, loaded) -> None:
    """Make ``load_model`` of the folder ``key`` (``model_key``) return ``loaded`` in
    this process (a model the driver loaded and shipped to a Ray worker)."""
    _MODEL_CACHE.clear()
    _MODEL_CACHE[key] = loaded


def checkpoint_directory(scenario) -> Path:
    from sono_drake.learning.checkpoint import shipped_checkpoint_dir

    path = scenario.navigation.checkpoint
    return Path(path) if path else shipped_checkpoint_dir()


def prepare_navigation(
    scenario, cache_dir=None, volume=None, X_BP_start: np.ndarray | None = None
) -> NavigationSetup:
    """Everything but the diagram (module docstring, 1).

    Raises:
        NavigationError: a checkpoint, patient or start that cannot be used.
    """
    import torch

    from sono_drake.graph.sensing import SensingConfig
    from sono_drake.learning.checkpoint import CheckpointError
    from sono_drake.planning.baselines import OracleImaginer
    from sono_drake.planning.patient_setup import (
        PatientSetupError,
        navigation_settings,
        prepare_patient_target,
    )
    from sono_drake.planning.planner import WorldModelImaginer
    from sono_drake.sim.station import load_patient_volume

    nav = scenario.navigation
    if not nav.enabled:
        raise NavigationError("the scenario has no navigation.target")
    config = checked_planner_config(scenario)  # before the minutes of setup
    if nav.torch_threads:
        torch.set_num_threads(nav.torch_threads)
    folder = checkpoint_directory(scenario)
    try:
        model, info = load_model(folder)
        settings = navigation_settings(info)
    except (CheckpointError, PatientSetupError) as error:
        raise NavigationError(f"checkpoint {folder}: {error}") from None
    sensing = SensingConfig.from_dict(info["sensing"])
    volume = volume if volume is not None else load_patient_volume(scenario.patient)
    try:
        patient = prepare_patient_target(
            volume, sensing, settings, nav.target, cache_dir=cache_dir
        )
    except PatientSetupError as error:
        raise NotPosedError(str(error)) from None
    prior_C, prior_source = trial_prior(nav.prior, folder, sensing, patient)
    patient = replace(patient, prior_C=prior_C)
    candidates = (
        start_candidates(scenario, patient, settings)
        if X_BP_start is None
        else np.asarray(X_BP_start, float)[None]
    )
    weights = folder / info.get("weights", "model.safetensors")
    return NavigationSetup(
        volume=volume,
        patient=patient,
        checkpoint_dir=folder,
        checkpoint_info=info,
        checkpoint_sha256=str(info.get("weights_sha256") or _sha256(weights)),
        settings=settings,
        imaginer=(
            WorldModelImaginer(model)
            if nav.imaginer == "world_model"
            else OracleImaginer(model.config.future)
        ),
        planner_config=config,
        start_candidates=candidates,
        prior_source=prior_source,
    )


def trial_prior(mode: str, folder: Path, sensing, patient):
    """(prior in C or None, source) of the scenario's ``navigation.prior`` (planning/
    prior_bank.py ``choose_prior``): the checkpoint's atlas prior, or the retrieval
    prior from the checkpoint's bank.  "auto" without a bank keeps the atlas prior
    (source "atlas (no prior bank)").

    Raises:
        NavigationError: "retrieval" and no readable bank, or an unreadable one.
    """
    from sono_drake.planning.prior_bank import choose_prior

    if mode == "atlas":
        return choose_prior(mode, patient.prior_C, None, patient.goals)
    bank = prior_bank(mode, folder, sensing.schema)
    if bank is None:
        return patient.prior_C, "atlas (no prior bank)"
    return choose_prior(mode, patient.prior_C, bank, patient.goals)


def prior_bank(mode: str, folder: Path, schema):
    """The checkpoint's prior bank for ``navigation.prior`` "retrieval" or "auto"
    (None: "auto" and the checkpoint has none).

    Raises:
        NavigationError: "retrieval" and no bank, or an unreadable one.
    """
    from sono_drake.planning.prior_bank import BANK_FILE, PriorBank, PriorBankError

    path = folder / BANK_FILE
    if mode == "auto" and not path.exists():
        return None
    try:
        return PriorBank.load(path, schema)
    except PriorBankError as error:
        raise NavigationError(
            f"navigation.prior {mode}: {error}; write one with `python "
            "scripts/prior_bank.py DATASET CHECKPOINT` or use prior: atlas"
        ) from None


def check_navigation_inputs(scenario) -> None:
    """Fail now, once, on what would fail every trial of the scenario alike: its
    planner settings, a checkpoint without navigation settings, a prior bank that
    ``navigation.prior`` asks for and cannot be read, a patient label file that is
    not there or a label map that does not load.  (What a patient cannot pose
    only its own trial finds out: ``NotPosedError``.)

    Raises:
        NavigationError: the first such problem, in one line.
    """
    from sono_drake.graph.sensing import SensingConfig
    from sono_drake.learning.checkpoint import CheckpointError, read_checkpoint_info
    from sono_drake.planning.patient_setup import (
        PatientSetupError,
        navigation_settings,
    )

    checked_planner_config(scenario)
    navigation_duration(scenario)
    folder = checkpoint_directory(scenario)
    try:
        info = read_checkpoint_info(folder)
        navigation_settings(info)
    except (CheckpointError, PatientSetupError) as error:
        raise NavigationError(f"checkpoint {folder}: {error}") from None
    if scenario.navigation.prior != "atlas":
        schema = SensingConfig.from_dict(info["sensing"]).schema
        prior_bank(scenario.navigation.prior, folder, schema)
    patient = scenario.patient
    if patient.label_file:
        from sono_drake.anatomy.label_maps import LabelMapError, load_label_map

        if not Path(patient.label_file).exists():
            raise NavigationError(
                f"patient.label_file {patient.label_file}: no such file or folder"
            )
        if patient.label_map != "auto":
            try:
                load_label_map(patient.label_map)
            except LabelMapError as error:
                raise NavigationError(f"patient.label_map: {error}") from None


# What run_navigation writes into its folder (summary.json last).
RUN_OUTPUTS = ("summary.json", "replay.html", "log.mcap", "traces.png", "scenario.yaml")


def planner_config_for(scenario):
    """The PlannerConfig of a scenario: the defaults, seeded by the scenario, with
    its navigation section's planner overrides."""
    from sono_drake.planning.planner import PlannerConfig

    nav = scenario.navigation
    overrides = {}
    if nav.candidates:
        overrides["candidates"] = nav.candidates
        # Fewer candidates than the default spread: all of them spread.
        overrides["spread_candidates"] = min(
            PlannerConfig.spread_candidates, nav.candidates
        )
    if nav.max_states:
        overrides["max_states"] = nav.max_states
    # -1 = the planner's default (the scenario checks every other value).
    for name in (
        "persist_actions",
        "persist_fallback_actions",
        "evidence_tau_scale",
        "local_tau_scale",
        "local_late_actions",
    ):
        if getattr(nav, name) >= 0:
            overrides[name] = getattr(nav, name)
    return replace(PlannerConfig(random_seed=scenario.random_seed), **overrides)


def checked_planner_config(scenario):
    """``planner_config_for``, its ValueError as a one-line NavigationError."""
    try:
        return planner_config_for(scenario)
    except ValueError as error:
        raise NavigationError(f"navigation planner settings: {error}") from None


def start_candidates(scenario, patient, settings) -> np.ndarray:
    """Start poses X_BP (n, 4, 4): the scenario's start_q on the skin, or random
    free starts drawn from start_seed with the dataset's start-region rule (more
    than start_index + 1, since the arm may not reach some)."""
    from sono_drake.planning.patient_setup import draw_start_poses
    from sono_drake.trajectories.skin_poses import poses_from_q

    nav = scenario.navigation
    scene = patient.scene
    if nav.start_q:
        X, _, _ = poses_from_q(scene.surface, np.asarray([nav.start_q], float))
        return scene.project(X)
    rng = np.random.default_rng((nav.start_seed, 7919))
    starts = draw_start_poses(patient, settings, 3 * (nav.start_index + 1) + 8, rng)
    if len(starts) <= nav.start_index:
        raise NotPosedError(
            f"only {len(starts)} free start poses found on this patient; "
            f"navigation.start_index {nav.start_index} is out of range"
        )
    return starts


def _sha256(path: Path) -> str:
    from sono_drake.atomic import sha256_file

    return sha256_file(path) if Path(path).is_file() else ""


def default_duration(scenario) -> float:
    """Sim seconds that cover a trial: the approach, the ticks the budget needs
    and the hold.  Ticks without a move (waiting for contact or a plan) add no
    action.  A plan is released L = latency / planner_period ticks after its
    inputs were read, and the actions executed meanwhile use up its steps: with
    1-step plans at h = 1 the plan read as an action is executed comes with no
    step left, and the one after it L ticks later, so an action can cost 2 L
    ticks.  Each action is given that many, and at least 2."""
    nav = scenario.navigation
    approach = 6.0
    ticks_per_action = max(2.0, 2.0 * round(nav.latency_s / nav.planner_period))
    return (
        approach
        + ticks_per_action * (nav.budget + 4) * nav.planner_period
        + nav.hold_after_end
    )


def navigation_duration(scenario, duration: float | None = None) -> float:
    """The simulated seconds of a trial: ``duration``, else the scenario's
    simulation_duration, else the budget's ``default_duration``, which has the
    same bound as a given one (a run's logs grow with its length).

    Raises:
        NavigationError: a budget that implies more than MAX_SIMULATION_S.
    """
    from sono_drake.sim.scenario import MAX_SIMULATION_S

    if duration or scenario.simulation_duration:
        return float(duration or scenario.simulation_duration)
    implied = default_duration(scenario)
    if implied > MAX_SIMULATION_S:
        nav = scenario.navigation
        raise NavigationError(
            f"navigation.budget ({nav.budget} actions) at planner_period "
            f"{nav.planner_period} s and latency {nav.latency_s} s needs "
            f"{implied:.0f} s of simulation, above the {MAX_SIMULATION_S:.0f} s "
            "maximum: lower them, or give the run a duration (simulation_duration, "
            "--duration)"
        )
    return implied


# ---- simulation -------------------------------------------------------------------
@dataclass
class NavigationTraces:
    """Logged signals of one trial (every scenario.log_period)."""

    times: np.ndarray
    status: np.ndarray  # controller_status
    torque: np.ndarray
    wrench: np.ndarray  # true probe wrench (face and handle), W, about P
    wrench_measured: np.ndarray
    handle_wrench: np.ndarray  # the handle's share of wrench (as sim.run.Traces)
    state: np.ndarray  # (N, 14)
    arm_contact: np.ndarray  # contact counts, as sim.run.Traces
    face_contact: np.ndarray
    handle_contact: np.ndarray
    planner: np.ndarray  # (N, 4) PLANNER_STATUS_FIELDS
    simulated_s: float
    wall_s: float
    planner_wall_s: float


def simulate_navigation(
    handles, scenario, duration: float | None = None, progress: bool = False
) -> NavigationTraces:
    """Run the diagram until the trial ends (+ hold) or ``duration``."""
    from pydrake.common import RandomGenerator
    from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
    from pydrake.systems.framework import EventStatus

    nav = scenario.navigation
    duration = navigation_duration(scenario, duration)
    simulator = Simulator(handles.diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    context = simulator.get_mutable_context()
    handles.diagram.SetRandomContext(context, RandomGenerator(scenario.random_seed))
    handles.set_initial_conditions(context)
    planner = handles.planner
    planner_context = planner.GetMyContextFromRoot(context)

    # At least one log period and one MCAP publish (an imaging period) after the
    # end, so that the traces, the summary read from them and the MCAP log hold
    # the tick that ended the trial.
    hold = max(nav.hold_after_end, scenario.log_period, 1.0 / nav.imaging_rate_hz)

    def monitor(root_context):
        state = planner.loop_state(planner_context)
        if (
            state.end_time is not None
            and root_context.get_time() >= state.end_time + hold - 1e-9
        ):
            return EventStatus.ReachedTermination(planner, "trial ended")
        return EventStatus.Succeeded()

    simulator.set_monitor(monitor)
    planner.records.clear()  # diagnostics of this run only (WorldModelPlanner)
    planner.exact_d_goals.clear()
    simulator.Initialize()
    tty = progress and sys.stderr.isatty()
    start = time.perf_counter()
    t = 0.0
    last_report = -10.0
    while t < duration - 1e-9:
        target = min(duration, t + 1.0)
        status = simulator.AdvanceTo(target)
        t = context.get_time()
        state = planner.loop_state(planner_context)
        if progress and (tty or t - last_report >= 5.0):
            line = (
                f"  t {t:6.2f} s  mode {state.mode:<12s} actions {state.actions:3d}"
                f"  d_goal {_or_nan(state.d_goal):.3f}"
            )
            print(
                "\r" + line if tty else line, end="" if tty else "\n", file=sys.stderr
            )
            last_report = t
        if status.reason() == status.ReturnReason.kReachedTerminationCondition:
            break
    wall = time.perf_counter() - start
    if tty:
        print(file=sys.stderr)
    planner_wall = 1e-3 * sum(
        r.compute_ms for r in planner.records.values() if r.compute_ms is not None
    )
    from sono_drake.sim.diagram import CONTACT_SIGNALS
    from sono_drake.sim.run import samples_at

    logs = {name: logger.FindLog(context) for name, logger in handles.loggers.items()}
    times = logs["status"].sample_times().copy()
    contact = {}
    for name in CONTACT_SIGNALS:
        # Logged every plant step: the sample that holds at each log time.
        logger = handles.loggers[name]
        final = logger.get_input_port().Eval(logger.GetMyContextFromRoot(context))
        contact[name] = samples_at(
            logs[name].sample_times(), logs[name].data().T, times, final
        )
    return NavigationTraces(
        times=times,
        status=logs["status"].data().T.copy(),
        torque=logs["torque"].data().T.copy(),
        wrench=contact["wrench"],
        wrench_measured=contact["wrench_measured"],
        handle_wrench=contact["handle_wrench"],
        state=logs["state"].data().T.copy(),
        arm_contact=contact["arm_contact"][:, 0],
        face_contact=contact["face_contact"][:, 0],
        handle_contact=contact["handle_contact"][:, 0],
        planner=logs["planner"].data().T.copy(),
        simulated_s=float(t),
        wall_s=float(wall),
        planner_wall_s=float(planner_wall),
    )


def _or_nan(value) -> float:
    return float("nan") if value is None else float(value)


# ---- summary ----------------------------------------------------------------------
def _branch_ends(records) -> dict[str, int]:
    """End name -> count over the branches of every plan computed in the loop."""
    counts = Counter(
        end
        for record in records
        if record.planned and record.plan is not None
        for end in record.plan.branch_ends
    )
    return dict(sorted(counts.items()))


SCANNING_OR_ENDED = ("planning", "executing", "goal_reached", "no_goal", "safety_stop")


def tick_sample_indices(trace_times: np.ndarray, tick_times) -> np.ndarray:
    """Index of the last trace sample at or before each tick time (the first
    sample for a tick before it)."""
    index = np.searchsorted(np.asarray(trace_times), np.asarray(tick_times), "right")
    return np.clip(index - 1, 0, max(len(trace_times) - 1, 0))


def tick_poses_B(traces: NavigationTraces, handles, records, scene):
    """The probe's poses (n, 4, 4) in B at the planner ticks, from the trial's
    first tick (PLANNING) to the tick that ended it, each projected onto the skin
    as the loop reads it, and whether the last one ended the trial; (None, False)
    before the trial started.  The 5-ms trace itself jitters under force control;
    a tick is one action."""
    times, ended = [], False
    for record in records:
        if record.mode in SCANNING_OR_ENDED:
            times.append(record.time_s)
            if record.mode not in ("planning", "executing"):
                ended = True
                break
    if not times or not len(traces.times):
        return None, False
    index = tick_sample_indices(traces.times, times)
    poses = np.stack([_probe_pose_B(handles, traces.state[i, :7]) for i in index])
    return scene.project(poses), ended


def scan_path_mm(poses_B) -> float | None:
    """The probe's face-centre path (mm) through its poses at the planner ticks
    (``tick_poses_B``; None before the trial started)."""
    from sono_drake.evaluation.navigation import executed_path_length

    return None if poses_B is None else 1e3 * executed_path_length(poses_B)


def nearest_view_mm(poses_B, patient) -> float | None:
    """How near (mm) the probe's face centre came to a target-view position at the
    planner ticks (``tick_poses_B``; the kinematic evaluation's
    ``nearest_view_mm``); None before the trial started."""
    from sono_drake.evaluation.navigation import nearest_view_m

    return None if poses_B is None else 1e3 * nearest_view_m(poses_B, patient.views_B)


def final_pose_B(traces: NavigationTraces, handles, scene, poses_B, ended: bool):
    """Where the trial ended, on the skin: the probe's pose at the tick that ended
    it (``poses_B, ended`` from ``tick_poses_B``), projected onto the skin as the
    loop reads it, so that the ~7 mm the phantom indents under the probe is not
    counted as position error (the target views, d0 and the kinematic
    evaluation's poses all lie on the skin).  For a
    success the matching frame was sliced one imaging period before that tick
    (docs/closed_loop.md), under 0.5 mm of travel at the loop's speed.  An
    unfinished run: its last logged pose, projected.  None with no samples."""
    if not len(traces.times):
        return None
    if ended:
        return poses_B[-1]
    return scene.project(_probe_pose_B(handles, traces.state[-1, :7])[None])[0]


def _last_exact_d_goal(planner) -> float | None:
    exact = planner.exact_d_goals
    return round(exact[max(exact)], 6) if exact else None


def summarize_navigation(traces: NavigationTraces, handles, setup, scenario) -> dict:
    """summary.json's content (module docstring)."""
    from sono_drake.control.hybrid_force_position import STATUS_INDEX, SafetyEvent
    from sono_drake.evaluation.navigation import start_distances
    from sono_drake.planning.patient_setup import (
        final_position_error_mm,
        final_region_error_mm,
    )
    from sono_drake.sim.diagram import expected_twist
    from sono_drake.sim.run import (
        handle_force_figures,
        handle_fraction,
        true_normal_force,
    )
    from sono_drake.sim.systems.world_model_planner import MODE_ORDER

    planner = handles.planner
    joints = len(handles.controlled.limits.position_lower)
    t = traces.times
    mode_index = traces.planner[:, 0].astype(int) if len(t) else np.zeros(0, int)
    modes = [MODE_ORDER[i] for i in mode_index]
    scanning = np.array([m in ("planning", "executing") for m in modes], bool)
    force = true_normal_force(traces, handles) if len(t) else np.zeros(0)
    target = scenario.controller.force_target
    scan_force = force[scanning]
    records = sorted(planner.records.values(), key=lambda r: r.tick)
    compute = np.array([r.compute_ms for r in records if r.compute_ms is not None])
    final_state = traces.planner[-1] if len(t) else None
    outcome = modes[-1] if modes else "unfinished"
    if outcome in ("approaching", "planning", "executing"):
        outcome = "unfinished"
    scene = setup.patient.scene
    poses_B, ended = tick_poses_B(traces, handles, records, scene)
    X_BP_final = final_pose_B(traces, handles, scene, poses_B, ended)
    latched = int(traces.status[-1, STATUS_INDEX["safety_events"]]) if len(t) else 0
    statuses = [r.status for r in records if r.planned]
    path_mm = scan_path_mm(poses_B)
    nearest = nearest_view_mm(poses_B, setup.patient)
    events = [
        {"time_s": round(r.time_s, 4), "level": level, "message": message}
        for r in records
        for level, message in r.events
    ]
    excluded = max(traces.wall_s - traces.planner_wall_s, 1e-9)
    summary = {
        "outcome": outcome,
        "success": outcome == "goal_reached",
        "target": scenario.navigation.target,
        "actions": int(final_state[1]) if final_state is not None else 0,
        "plans": int(final_state[3]) if final_state is not None else 0,
        # Plans set aside for the goal plan being followed (plan persistence).
        "plans_set_aside": int(sum(r.kept for r in records)),
        # Actions the local search executed (PlannerConfig.local_tau_scale).
        "local_actions": int(sum(r.local for r in records)),
        # How the imagined branches of every plan ended ("goal", "limit" or the
        # failed check, planning.planner.INVALID_CHECKS) -> count.
        "branch_ends": _branch_ends(records),
        "final_d_goal": (
            None
            if final_state is None or not np.isfinite(final_state[2])
            else float(final_state[2])
        ),
        # Under observation noise, the exact graph's d_goal at the last tick that
        # observed (None without noise: final_d_goal is the exact one): a success
        # whose exact graph is above tau was a match of the noise's making.
        "final_exact_d_goal": _last_exact_d_goal(planner),
        "tau": float(setup.patient.tau),
        "final_position_error_mm": (
            None
            if X_BP_final is None
            else round(final_position_error_mm(setup.patient, X_BP_final), 3)
        ),
        # To the triangle of the target-view positions (evaluation.navigation).
        "final_region_error_mm": (
            None
            if X_BP_final is None
            else round(final_region_error_mm(setup.patient, X_BP_final), 3)
        ),
        "start_position_error_mm": round(
            final_position_error_mm(setup.patient, handles.X_BP_start), 3
        ),
        # The surface-path distance from the start to the nearest target view
        # (the kinematic evaluation's d0) and the executed path (scan_path_mm).
        "d0_mm": round(
            1e3
            * float(
                start_distances(
                    setup.patient.scene.surface,
                    handles.X_BP_start,
                    setup.patient.views_B,
                )[0]
            ),
            3,
        ),
        "path_mm": path_mm if path_mm is None else round(path_mm, 3),
        # How near a target-view position the probe came (nearest_view_mm).
        "nearest_view_mm": None if nearest is None else round(nearest, 3),
        "end_time_s": next(
            (
                r.time_s
                for r in records
                if r.mode in ("goal_reached", "no_goal", "safety_stop")
            ),
            None,
        ),
        "force": {
            "target_n": target,
            "band_n": [target - FORCE_BAND_N, target + FORCE_BAND_N],
            "scanning_s": float(scanning.sum() * scenario.log_period),
            "scanning_mean_n": float(scan_force.mean()) if len(scan_force) else None,
            "scanning_max_n": float(scan_force.max()) if len(scan_force) else None,
            "in_band_fraction": (
                float(np.mean(np.abs(scan_force - target) <= FORCE_BAND_N))
                if len(scan_force)
                else None
            ),
            "max_n": float(force.max()) if len(force) else None,
            # What the controller's F/T sensor read meanwhile (noise, bias and
            # low-pass of force_torque_sensor; the true force with the ideal one).
            "sensed_scanning_mean_n": (
                float(
                    traces.status[
                        scanning, STATUS_INDEX["normal_force_measured"]
                    ].mean()
                )
                if scanning.any()
                else None
            ),
            # Of the scanning time: the probe's handle touched the phantom too.
            "handle_contact_fraction": handle_fraction(traces.handle_contact, scanning),
            # Of the scanning time: the handle's mean share of the pressing
            # force while it touched, and the largest force on it.
            **handle_force_figures(traces, handles, scanning),
        },
        "planner": {
            "latency_s": scenario.navigation.latency_s,
            "period_s": scenario.navigation.planner_period,
            "compute_ms_median": float(np.median(compute)) if len(compute) else None,
            "compute_ms_max": float(compute.max()) if len(compute) else None,
            "compute_s_total": traces.planner_wall_s,
            "plans_goal_reached": statuses.count("GOAL_REACHED"),
            "plans_no_goal_reached": statuses.count("NO_GOAL_REACHED"),
            "plans_failed": statuses.count("FAILED"),
            "config": setup.planner_config.to_dict(),
        },
        "timing": {
            "simulated_s": traces.simulated_s,
            "wall_s": traces.wall_s,
            "real_time_factor": traces.simulated_s / max(traces.wall_s, 1e-9),
            # Without the planner's compute (its latency is simulated).
            "real_time_factor_excluding_planner": traces.simulated_s / excluded,
        },
        "safety": {
            "events_latched": [e.name for e in SafetyEvent if latched & int(e)],
            "safety_stop": outcome == "safety_stop",
            "log": events[:200],
        },
        # Over every logged sample of the run (scripts/joint_room.py reads the
        # same from log.mcap).
        "joints": joint_room(
            traces.state[:, :joints],
            handles.controlled.limits.position_lower,
            handles.controlled.limits.position_upper,
            scenario.controller.safety.joint_limit_margin,
        ),
        "checkpoint": {
            "path": str(setup.checkpoint_dir),
            "weights_sha256": setup.checkpoint_sha256,
        },
        "prior": {
            "mode": scenario.navigation.prior,
            "source": setup.prior_source,
            "C_m": None
            if setup.patient.prior_C is None
            else np.round(setup.patient.prior_C, 6).tolist(),
        },
        "start_posture": {
            "rule": scenario.navigation.start_posture,
            # The twist the array prior expects from the start (0 without one)
            # and the twist the start posture allows (the loop's bound), deg.
            "expected_twist_deg": round(
                math.degrees(expected_twist(setup.patient, handles.X_BP_start)), 2
            ),
            "twist_range_deg": [
                round(math.degrees(a), 2) for a in handles.twist_range_rad
            ],
            "array_prior": setup.patient.array_prior_C is not None,
        },
        "X_BP_start": np.round(handles.X_BP_start, 9).tolist(),
        "X_BP_final": None if X_BP_final is None else np.round(X_BP_final, 9).tolist(),
    }
    return summary


def joint_room(
    q: np.ndarray, lower: np.ndarray, upper: np.ndarray, margin: float
) -> dict:
    """How near joint angles q (samples x joints, rad) came to the limits: the
    share of samples with some joint in the soft zone (within ``margin`` of a
    limit, where the controller's guard fades the task's torque on that joint),
    the joints that entered it (1-based) and each joint's least room (deg)."""
    q = np.asarray(q, float).reshape(-1, len(lower))
    room = np.minimum(q - lower, upper - q)
    inside = room < margin
    return {
        "samples": int(len(q)),
        "soft_zone_margin_rad": float(margin),
        "zone_share": float(inside.any(axis=1).mean()) if len(q) else 0.0,
        "joints_in_zone": [int(j) + 1 for j in np.flatnonzero(inside.any(axis=0))],
        "min_room_deg": (
            np.degrees(room.min(axis=0)).round(1).tolist() if len(q) else []
        ),
    }


def _probe_pose_B(handles, q: np.ndarray) -> np.ndarray:
    X_BW = handles.station.X_WB.inverse().GetAsMatrix4()
    return X_BW @ handles.controlled.probe_pose_W(q)


# ---- pipeline -------------------------------------------------------------------
def log_metadata(scenario, name: str, setup) -> dict[str, dict[str, str]]:
    """The MCAP metadata records (versions, scenario, configs, checkpoint, seed)."""
    import json

    import torch
    from pydrake.common.yaml import yaml_dump_typed
    from pydrake.multibody.plant import MultibodyPlantConfig

    from sono_drake.learning.checkpoint import git_revision
    from sono_drake.sim.scenario import dump_scenario

    return {
        "versions": {
            "drake": _package_version("drake"),
            "torch": torch.__version__,
            "sono_drake_git": git_revision() or "unknown",
        },
        "scenario": {"name": name, "yaml": dump_scenario(scenario, name)},
        "plant_config": {
            "yaml": yaml_dump_typed(scenario.plant_config, schema=MultibodyPlantConfig)
        },
        "sensing": {"json": json.dumps(setup.checkpoint_info["sensing"])},
        "checkpoint": {
            "path": str(setup.checkpoint_dir),
            "weights_sha256": setup.checkpoint_sha256,
        },
        "seed": {
            "random_seed": str(scenario.random_seed),
            "start_seed": str(scenario.navigation.start_seed),
            "start_index": str(scenario.navigation.start_index),
        },
    }


def _package_version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


def run_navigation(
    scenario,
    out_dir,
    name: str = "scenario",
    duration: float | None = None,
    cache_dir=None,
    progress: bool = False,
    replay: bool = True,
    diagram_svg: str | Path | None = None,
    volume=None,
) -> dict:
    """Set up, build, simulate and write the trial's outputs (module docstring).

    ``volume``: the patient's LabelVolume when the caller has it loaded already.
    Returns the summary dict (also ``out_dir/summary.json``, written last).
    """
    from functools import partial

    from sono_drake.atomic import (
        atomic_write_json,
        atomic_write_text,
        prepare_output_dir,
        remove_earlier_outputs,
    )
    from sono_drake.logs.mcap_io import McapLog
    from sono_drake.logs.plots import plot_traces
    from sono_drake.sim.diagram import add_mcap_recorder, build_navigation_diagram
    from sono_drake.sim.scenario import dump_scenario

    # Checked before the setup, not after the trial's minutes, and before the
    # earlier run's outputs are removed.
    navigation_duration(scenario, duration)
    if diagram_svg:
        target = Path(diagram_svg).resolve()
        if target.is_dir() or not target.parent.is_dir():
            raise NavigationError(
                f"--diagram-svg {diagram_svg}: not a file path in an existing folder"
            )
    out_dir = prepare_output_dir(out_dir)
    if duration:  # recorded with the run: its scenario.yaml runs as long again
        scenario = replace(scenario, simulation_duration=float(duration))

    def say(message: str) -> None:
        if progress:
            print(message, file=sys.stderr)

    say("setting up the patient, its goal views and the world model...")
    # The setup checks the settings (target, checkpoint, label file, planner)
    # and writes only into the cache: a refusal leaves the earlier run whole.
    setup = prepare_navigation(scenario, cache_dir=cache_dir, volume=volume)
    # A failed setup's, a run with the replay's, and a scan run's traces.csv (which
    # this folder's summary would otherwise list as its own).
    remove_earlier_outputs(out_dir, RUN_OUTPUTS + ("traces.csv",))
    atomic_write_text(out_dir / "scenario.yaml", dump_scenario(scenario, name))
    log_path = out_dir / "log.mcap"
    with McapLog(log_path, metadata=log_metadata(scenario, name, setup)) as log:
        say("building the diagram (the phantom mesh is cached after the first run)...")
        handles = build_navigation_diagram(
            scenario,
            setup,
            cache_dir=cache_dir,
            recorder_factory=partial(
                add_mcap_recorder, log=log, setup=setup, scenario=scenario
            ),
        )
        if diagram_svg:
            write_diagram_svg(handles.diagram, diagram_svg)
        say(f"simulating (target {scenario.navigation.target})...")
        traces = simulate_navigation(handles, scenario, duration, progress=progress)
    summary = {
        "scenario_name": name,
        **summarize_navigation(traces, handles, setup, scenario),
    }
    plot_traces(log_path, out_dir / "traces.png")
    if replay:
        summary["replay"] = _write_replay(
            scenario, traces, handles, setup, out_dir, cache_dir
        )
    summary["outputs"] = sorted(
        p.name for p in out_dir.iterdir() if p.is_file() and not p.name.startswith(".")
    ) + ["summary.json"]
    atomic_write_json(out_dir / "summary.json", summary, indent=2)
    return summary


def write_diagram_svg(diagram, path) -> Path:
    """The diagram's graphviz picture: SVG through Graphviz's ``dot`` when it is
    installed (Debian/Ubuntu: apt install graphviz), else the .dot text next to
    ``path``.  Returns the file written."""
    import shutil
    import subprocess

    from sono_drake.atomic import atomic_write_text

    path = Path(path)
    dot_text = diagram.GetGraphvizString(max_depth=1)
    dot = shutil.which("dot")
    if dot is not None:
        try:
            result = subprocess.run(
                [dot, "-Tsvg"],
                input=dot_text,
                capture_output=True,
                text=True,
                timeout=60,
            )
        except subprocess.TimeoutExpired:
            result = None  # the .dot text below instead
        if result is not None and result.returncode == 0:
            atomic_write_text(path, result.stdout)
            return path
    dot_path = path.with_suffix(".dot")
    atomic_write_text(dot_path, dot_text)
    return dot_path


def followed_plan_lines(records, X_WB: np.ndarray) -> list[dict]:
    """Replay polylines (``sim.replay``) of the plans the loop FOLLOWED: each
    plan's chosen branch in W, shown from the tick it became the followed plan
    until another one did or a local move dropped it (``TickRecord.following``).
    A plan set aside for the followed one (plan persistence) is not drawn."""
    plans = {r.tick: r.plan for r in records if r.plan is not None}
    lines: list[dict] = []
    current, drawn = None, None  # followed plan tick, and its line (if drawn)
    for record in records:
        if record.following == current:
            continue
        if drawn is not None:
            drawn["until_s"] = float(record.time_s)
        current, drawn = record.following, None
        plan = plans.get(current)
        path = None
        if plan is not None and plan.branch_paths_B:
            path = plan.branch_paths_B[plan.chosen]
        if path is not None and len(path) >= 2:
            drawn = {
                "points": path @ X_WB[:3, :3].T + X_WB[:3, 3],
                "rgba": (0.95, 0.2, 0.15, 0.8),
                "time_s": float(record.time_s),
                "name": f"plan_{current:04d}_{record.tick:04d}",
                "width": 2.0,
            }
            lines.append(drawn)
    return lines


def _write_replay(
    scenario, traces, handles, setup, out_dir, cache_dir=None
) -> str | None:
    """replay.html (sim.replay) with the followed plans' chosen branches drawn on
    the skin (``followed_plan_lines``), its meshes from the run's cache; None when
    the replay module is unavailable."""
    try:
        from sono_drake.sim.replay import write_replay_html
    except ImportError:
        return None
    records = sorted(handles.planner.records.values(), key=lambda r: r.tick)
    lines = followed_plan_lines(records, handles.station.X_WB.GetAsMatrix4())
    path = write_replay_html(
        scenario,
        traces.times,
        traces.state[:, :7],
        out_dir / "replay.html",
        polylines_W=lines[-200:],
        volume=setup.volume,
        cache_dir=cache_dir,
    )
    return Path(path).name
