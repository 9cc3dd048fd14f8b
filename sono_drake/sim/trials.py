"""Phantom trials: many closed-loop Drake navigation trials, summarised.

The paper's robot-phantom experiment (19 trials, 14 successes), here as full Drake
closed loops.  ``run_trials(base, out_dir, trials, ...)``:

- Trials: ``trials`` split evenly over the targets (the checkpoint's dataset
  targets unless given), each from a random free start pose (the dataset's
  start-region rule, not already a goal match, in the arm's reach) on a patient
  the model was not trained on: the checkpoint's test patients when the base
  scenario's patient is a synthetic cohort patient (synthetic patient ``k`` of the
  cohort seed is ``patient_00k``), else the scenario's own label map.  Trial i of a
  target uses test patient ``i mod P`` and start index ``i // P``: the
  ``i // P``-th reachable start of a draw from ``seed`` (``navigation.start_index``).
  Deterministic; the draw's size grows with the index, so two indices' starts
  come from different draws (and may lie closer than the draw's spacing), and
  the starts that already match a goal differ per target.
- Each trial is ``sim.navigation.run_navigation`` in ``out_dir/trial_XXX_<target>/``
  (summary.json, log.mcap, traces.png, scenario.yaml); a trial folder whose
  summary.json records the same trial spec, base scenario, checkpoint and results
  version (``trial_key``) is reused (resumable); any other is run again.  The trials'
  ``seed`` seeds their start poses and is each trial's ``random_seed`` (sensor
  noise, the planner's candidates) in place of the base scenario's.  Trials run in a
  local process pool or on Ray (``sono_drake.parallel``).  A trial that cannot
  be posed on its patient (no view of the target in the label map, no free start
  in the arm's reach: ``PatientSetupError``, ``SetupError``, ``NotPosedError``)
  is reported as NOT RUN with its reason and left out of the success rate (the
  summaries count it under ``not_run``); a trial that raises anything else is a
  failed trial, with its reason, and counts in the rate.  The others go on.  (The
  ``trials`` command ends with an error when every trial is NOT RUN: that is
  rather a setting, such as the phantom's place, than every patient's anatomy.)
  Settings that would fail every trial alike (planner settings, a checkpoint
  without navigation settings, a prior bank ``navigation.prior`` needs and
  cannot read: ``check_navigation_inputs``) stop the command before any trial.
- trials.md (the tables), trials.png (paths, final errors and actions at a
  glance: sim/trials_plot.py) and trials.json (every trial, per-target and overall
  summaries), written last (trials.json last of all).
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import warnings
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sono_drake.errors import SonoDrakeError


class TrialsError(SonoDrakeError):
    """Trials that cannot be set up (one line for the user)."""


@dataclass(frozen=True)
class TrialSpec:
    index: int
    target: str
    patient: str  # patient id, or the label file's name
    patient_index: int  # synthetic cohort index (-1: the scenario's label file)
    start_index: int
    start_seed: int
    random_seed: int

    @property
    def folder(self) -> str:
        return f"trial_{self.index:03d}_{self.target}"


def test_patient_indices(info: dict) -> list[tuple[str, int]]:
    """(id, synthetic index) of the checkpoint's test patients, which must be
    synthetic cohort patients (``patient_NNN``, as ``sono-drake cohort`` names
    them): the trials rebuild them from the cohort generator.  Any other id (a CT
    case's) is refused, not mapped to the synthetic patient of its number."""
    import re

    from sono_drake.planning.patient_setup import navigation_settings

    settings = navigation_settings(info)
    out = []
    for pid in settings.get("test_patients", []):
        match = re.fullmatch(r"patient_(\d+)", str(pid))
        if match is None:
            raise TrialsError(
                f"the checkpoint's test patient {pid!r} is not a synthetic cohort "
                "patient (patient_NNN), which phantom trials rebuild from the "
                "cohort generator; to run on your own label map, give the "
                "scenario a patient.label_file"
            )
        out.append((pid, int(match.group(1))))
    return out


def label_file_patient(label_file: str) -> str:
    """A label map's patient id, as the dataset builder names it: the file name
    without .nii / .nii.gz, or the folder's name for a ``labels.nii(.gz)``."""
    from sono_drake.data.build import LABEL_FILE_NAMES

    path = Path(label_file)
    if path.name.lower() in LABEL_FILE_NAMES and path.parent.name:
        return path.parent.name
    return path.name.split(".nii")[0]


def make_specs(
    base, info: dict, trials: int, seed: int, targets=None
) -> list[TrialSpec]:
    from sono_drake.planning.patient_setup import navigation_settings

    settings = navigation_settings(info)
    targets = list(targets or settings["targets"])
    organs = _schema_nodes(info)
    unknown = [t for t in targets if t not in organs]
    if unknown:
        raise TrialsError(
            f"unknown target organ(s) {', '.join(map(repr, unknown))}; the "
            f"checkpoint's schema has {', '.join(organs)}"
        )
    if len(set(targets)) < len(targets):
        raise TrialsError(f"targets named twice: {' '.join(targets)}")
    if trials < len(targets):
        raise TrialsError(f"--trials must be >= {len(targets)} (one per target)")
    if base.patient.label_file:
        patients = [(label_file_patient(base.patient.label_file), -1)]
    else:
        patients = test_patient_indices(info)
        if not patients:
            raise TrialsError("the checkpoint names no test patients to run on")
    specs = []
    per_target = [
        trials // len(targets) + (k < trials % len(targets))
        for k in range(len(targets))
    ]
    for k, target in enumerate(targets):
        for i in range(per_target[k]):
            pid, index = patients[i % len(patients)]
            specs.append(
                TrialSpec(
                    index=len(specs),
                    target=target,
                    patient=pid,
                    patient_index=index,
                    start_index=i // len(patients),
                    start_seed=seed,
                    random_seed=seed,
                )
            )
    return specs


def _schema_nodes(info: dict) -> tuple:
    """The organ names a checkpoint's graphs have (its training data's schema)."""
    from sono_drake.graph.schema import DEFAULT_SCHEMA, GraphSchema

    schema = info.get("sensing", {}).get("schema")
    return (GraphSchema.from_dict(schema) if schema else DEFAULT_SCHEMA).node_names


def checkpoint_identity(folder) -> str:
    """sha256 of a checkpoint's model.json and weights: another checkpoint, or the
    same folder retrained, has another."""
    from sono_drake.atomic import sha256_file

    folder = Path(folder)
    digest = hashlib.sha256((folder / "model.json").read_bytes())
    weights = folder / "model.safetensors"
    if weights.is_file():
        digest.update(sha256_file(weights).encode())
    return digest.hexdigest()


def inputs_identity(base) -> str:
    """What a trial's outcome depends on among the files the base scenario
    names: the checkpoint (``checkpoint_identity``), its prior bank when
    ``navigation.prior`` reads it, and the patient's label map and label-map
    YAML when it has one.  A bank regenerated or a segmentation fixed in place
    runs the trials again instead of reusing their results.  For the synthetic
    patient with the atlas prior it is the checkpoint's identity itself."""
    from sono_drake.anatomy.label_maps import is_label_map_file
    from sono_drake.data.build import file_digest
    from sono_drake.planning.prior_bank import BANK_FILE
    from sono_drake.sim.navigation import checkpoint_directory

    folder = checkpoint_directory(base)
    identity = checkpoint_identity(folder)
    extra = []
    if base.navigation.prior != "atlas" and (folder / BANK_FILE).is_file():
        extra.append(f"bank {file_digest(folder / BANK_FILE)}")
    patient = base.patient
    if patient.label_file:
        extra.append(f"labels {file_digest(patient.label_file)}")
        if is_label_map_file(patient.label_map):
            extra.append(f"label map {file_digest(patient.label_map)}")
    if not extra:
        return identity
    return hashlib.sha256("\n".join([identity, *extra]).encode()).hexdigest()


# The version of what a trial's outcome depends on in the code (the station, the
# controller, the loop): part of ``trial_key``, so that a folder from before a
# change that alters outcomes is run again rather than reused.  Bump it with
# such a change.  2026-12-25: the probe's handle collides, and the wait for a
# pending plan with steps is no longer idleness.  2026-12-25b: the late local
# search's travel budget, the start IK's clipped seed, the approach's retreat
# limit (the default trials came out the same) and saved NOT RUN reasons.
# (A new scenario field, such as controller.safety.approach_time_limit, changes
# the dumped base scenario and so every trial's key by itself: no bump needed.)
TRIAL_RESULTS_VERSION = "2026-12-25b"
# The default wall-clock limit of one trial (`sono-drake trials`, trial_time_limit):
# TRIAL_TIME_LIMIT_BASE_S plus TRIAL_TIME_LIMIT_PER_SIM_S per simulated second.
# A trial runs at about real time on one core, plus its set-up (seconds).
TRIAL_TIME_LIMIT_BASE_S = 1800.0
TRIAL_TIME_LIMIT_PER_SIM_S = 20.0


def trial_key(task) -> str:
    """What a trial's result depends on besides its spec: the base scenario (as
    YAML), its input files' identity (``inputs_identity``) and
    ``TRIAL_RESULTS_VERSION``."""
    text = f"{task.base_yaml}\n{task.inputs_id}\n{TRIAL_RESULTS_VERSION}"
    return hashlib.sha256(text.encode()).hexdigest()


# The scenario fields every trial sets from its spec (``trial_scenario``): what
# the base scenario says of them is not used (the targets come from --targets
# or the checkpoint, the seeds from --seed).
TRIAL_SET_FIELDS = (
    "random_seed",
    "navigation.target",
    "navigation.start_seed",
    "navigation.start_index",
    "navigation.start_q",
    "patient.index",
)


def trial_scenario(base, spec: TrialSpec):
    from copy import deepcopy

    scenario = deepcopy(base)
    scenario.random_seed = spec.random_seed
    scenario.navigation.target = spec.target
    scenario.navigation.start_seed = spec.start_seed
    scenario.navigation.start_index = spec.start_index
    scenario.navigation.start_q = []
    if spec.patient_index >= 0:
        scenario.patient.index = spec.patient_index
    return scenario


@dataclass(frozen=True)
class TrialTask:
    """One trial for a worker process (picklable: the scenario as YAML text)."""

    base_yaml: str  # sim.scenario.dump_scenario(base, "base")
    spec: TrialSpec
    out_dir: str
    cache_dir: str | None
    replay: bool
    inputs_id: str = ""  # inputs_identity of the base: checkpoint, bank, label map


def reusable_trial(task: TrialTask) -> dict | None:
    """The summary an earlier run left for this trial, or None (none, damaged,
    another spec, or another base scenario or checkpoint, or written without the
    replay.html asked for now).  A trial that could not be posed left one too:
    {"not_run": true, "reason": ...}."""
    summary_path = Path(task.out_dir) / task.spec.folder / "summary.json"
    if not summary_path.is_file():
        return None
    try:
        old = json.loads(summary_path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    same = old.get("trial") == asdict(task.spec) and old.get("trial_key") == trial_key(
        task
    )
    # Asked for a replay the earlier run did not write (--replay added), or one it
    # listed that is gone: run again.  "replay": null says the run was asked for
    # one and could not write it (no replay module): it would not now either.
    if same and task.replay and not old.get("not_run"):
        written = old.get("replay")
        if "replay" not in old or (
            written and not (summary_path.parent / written).is_file()
        ):
            return None
    return old if same else None


# On a Ray worker: the large inputs the driver shipped once (``install_shipped``).
_SHIPPED: dict = {}


def shipped_inputs(base) -> dict:
    """The large inputs every trial of ``base`` reads, loaded once on the driver:
    the world model (checkpoint folder -> (WorldModel, model.json)) and, for a
    scenario with a label file, its LabelVolume.  On Ray they go through the object
    store once per worker, so the workers need neither file on their disk."""
    from sono_drake.sim.navigation import checkpoint_directory, load_model, model_key
    from sono_drake.sim.station import load_patient_volume

    folder = checkpoint_directory(base)
    # Resolved here: a relative path would resolve elsewhere on a worker.
    shipped = {"checkpoint": (model_key(folder), load_model(folder))}
    patient = base.patient
    if patient.label_file:
        volume = load_patient_volume(patient)
        shipped["volume"] = (patient.label_file, patient.label_map, volume)
    return shipped


def install_shipped(shipped: dict) -> None:
    """Make this worker process use what ``shipped_inputs`` loaded on the driver."""
    from sono_drake.sim import navigation

    key, loaded = shipped["checkpoint"]
    navigation.install_model(key, loaded)
    _SHIPPED.clear()
    _SHIPPED.update(shipped)


def _shipped_volume(patient):
    """The shipped LabelVolume of ``patient``'s label file, or None."""
    shipped = _SHIPPED.get("volume")
    if shipped is not None and shipped[:2] == (patient.label_file, patient.label_map):
        return shipped[2]
    return None


def run_trial(task: TrialTask) -> dict:
    """One trial (reused when its summary.json records the same spec)."""
    from sono_drake.sim.navigation import run_navigation

    folder = Path(task.out_dir) / task.spec.folder
    summary_path = folder / "summary.json"
    spec = asdict(task.spec)
    earlier = reusable_trial(task)
    if earlier is not None:
        return earlier
    from sono_drake.atomic import atomic_write_json, remove_earlier_outputs
    from sono_drake.errors import SetupError
    from sono_drake.planning.patient_setup import PatientSetupError
    from sono_drake.sim.navigation import RUN_OUTPUTS, NotPosedError
    from sono_drake.sim.scenario import scenario_from_yaml

    scenario = trial_scenario(scenario_from_yaml(task.base_yaml, "base"), task.spec)
    try:
        summary = run_navigation(
            scenario,
            folder,
            name=task.spec.folder,
            cache_dir=task.cache_dir,
            replay=task.replay,
            volume=_shipped_volume(scenario.patient),
        )
    except (PatientSetupError, SetupError, NotPosedError) as error:
        # The trial cannot be posed here (module docstring): not run.  What the
        # setup left (scenario.yaml, an aborted log) goes; the reason stays, as
        # the folder's summary.json, so that a resumed run reuses it.
        remove_earlier_outputs(folder, RUN_OUTPUTS)
        result = {"not_run": True, "reason": " ".join(str(error).split())}
        if folder.is_dir():
            atomic_write_json(
                summary_path,
                {**result, "trial": spec, "trial_key": trial_key(task)},
                indent=2,
            )
        return result
    summary["trial"] = spec
    summary["trial_key"] = trial_key(task)
    atomic_write_json(summary_path, summary, indent=2)
    return summary


def _mean_sd(values) -> tuple[float | None, float | None]:
    """Mean and sample sd (``evaluation.navigation.sample_sd``, as the paper's) of
    the finite values; None where there are too few."""
    from sono_drake.evaluation.navigation import sample_sd

    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return None, None
    return float(np.mean(values)), sample_sd(values)


def _spl(attempted: list[dict]) -> float | None:
    """SPL (%) over the trials run (a crash or a failure weighs 0), or None when
    there are none or a success has no measured path (a folder from before paths
    were measured)."""
    from sono_drake.evaluation.navigation import spl_percent

    rows = [
        {**r, "success": bool(r.get("success")) and not r.get("failed")}
        for r in attempted
    ]
    if not rows or any(
        r["success"] and (r.get("path_mm") is None or r.get("d0_mm") is None)
        for r in rows
    ):
        return None
    return spl_percent(rows)


def summarize_trials(rows: list[dict]) -> dict:
    """Per-group summary of trial rows."""
    not_run = [r for r in rows if r.get("not_run")]
    attempted = [r for r in rows if not r.get("not_run")]
    done = [r for r in attempted if not r.get("failed")]
    wins = [r for r in done if r["success"]]
    actions = _mean_sd([r["actions"] for r in wins])
    error = _mean_sd([r["final_position_error_mm"] for r in wins])
    # The paper's robot-phantom error is over ALL its trials ("across all
    # trials", failures included); Table II's, and error above, over successes.
    error_all = _mean_sd([r["final_position_error_mm"] for r in done])
    regions = [r.get("final_region_error_mm") for r in wins]
    region = (None, None) if None in regions else _mean_sd(regions)
    in_band = [r["in_band_fraction"] for r in done if r["in_band_fraction"] is not None]
    latency = [
        r["compute_ms_median"] for r in done if r["compute_ms_median"] is not None
    ]
    latency_max = [r["compute_ms_max"] for r in done if r["compute_ms_max"] is not None]
    ends = sum((Counter(r.get("branch_ends", {})) for r in done), Counter())
    zone = [
        r["soft_zone_fraction"] for r in done if r.get("soft_zone_fraction") is not None
    ]
    handle = [
        r["handle_contact_fraction"]
        for r in done
        if r.get("handle_contact_fraction") is not None
    ]
    handle_force = [
        r["handle_normal_mean_n"]
        for r in done
        if r.get("handle_normal_mean_n") is not None
    ]
    return {
        "trials": len(rows),
        # Trials that could not be posed on their patient (not in the rate).
        "not_run": len(not_run),
        "completed": len(done),
        "failed": len(attempted) - len(done),
        "successes": len(wins),
        # Over the trials run (completed or failed).
        "success_rate": 100.0 * len(wins) / len(attempted) if attempted else None,
        "actions_mean": actions[0],
        "actions_sd": actions[1],
        "final_error_mm_mean": error[0],
        "final_error_mm_sd": error[1],
        "final_error_all_mm_mean": error_all[0],
        "final_error_all_mm_sd": error_all[1],
        # None where a reused trial's summary predates the column.
        "final_region_error_mm_mean": region[0],
        "final_region_error_mm_sd": region[1],
        "d0_mm_mean": _mean_sd([r.get("d0_mm") for r in wins])[0],
        "path_mm_mean": _mean_sd([r.get("path_mm") for r in wins])[0],
        # Success weighted by path length over every trial run (a failed or
        # crashed trial weighs 0; evaluation.navigation: Anderson et al. 2018), %.
        "spl": _spl(attempted),
        "local_actions_mean": _mean_sd([r.get("local_actions") for r in done])[0],
        "force_mean_n": _mean_sd([r["force_mean_n"] for r in done])[0],
        "force_max_n": max(
            (r["force_max_n"] for r in done if r["force_max_n"] is not None),
            default=None,
        ),
        "in_band_percent_mean": 100 * float(np.mean(in_band)) if in_band else None,
        "in_band_percent_min": 100 * float(np.min(in_band)) if in_band else None,
        # Time with a joint in the controller's soft joint-limit zone: % of each
        # run, mean over the trials, and how many trials had any.
        "soft_zone_percent_mean": 100 * float(np.mean(zone)) if zone else None,
        "soft_zone_trials": sum(1 for z in zone if z > 0) if zone else None,
        # Scanning time with the probe's handle touching the phantom too: % of each
        # run, mean over the trials, and how many trials had any.
        "handle_contact_percent_mean": 100 * float(np.mean(handle)) if handle else None,
        "handle_contact_trials": sum(1 for h in handle if h > 0) if handle else None,
        # The handle's share of the pressing force while it touched (N), mean
        # over the trials in which it did.
        "handle_normal_mean_n": (
            float(np.mean(handle_force)) if handle_force else None
        ),
        "planner_latency_ms_median": float(np.median(latency)) if latency else None,
        "planner_latency_ms_max": float(np.max(latency_max)) if latency_max else None,
        "safety_stops": sum(1 for r in done if r["safety_stop"]),
        "real_time_factor_median": (
            float(np.median([r["real_time_factor"] for r in done])) if done else None
        ),
        "real_time_factor_excluding_planner_median": (
            float(np.median([r["real_time_factor_excluding_planner"] for r in done]))
            if done
            else None
        ),
        # How the imagined branches of every plan ended ("goal", "limit" or the
        # failed validity check) -> count, summed over the trials.
        "branch_ends": dict(sorted(ends.items())),
    }


def trial_row(spec: TrialSpec, result) -> dict:
    row = {
        "index": spec.index,
        "target": spec.target,
        "patient": spec.patient,
        "start_index": spec.start_index,
        "folder": spec.folder,
    }
    if not isinstance(result, dict):
        row.update(
            failed=True, reason=getattr(result, "reason", str(result)), success=False
        )
        return row
    if result.get("not_run"):
        row.update(failed=False, not_run=True, reason=result["reason"], success=False)
        return row
    force, planner, timing = result["force"], result["planner"], result["timing"]
    row.update(
        failed=False,
        outcome=result["outcome"],
        success=bool(result["success"]),
        actions=int(result["actions"]),
        final_position_error_mm=result["final_position_error_mm"],
        final_region_error_mm=result.get("final_region_error_mm"),
        start_position_error_mm=result["start_position_error_mm"],
        force_mean_n=force["scanning_mean_n"],
        force_max_n=force["scanning_max_n"],
        in_band_fraction=force["in_band_fraction"],
        # None in a trial folder from before the handle collided.
        handle_contact_fraction=force.get("handle_contact_fraction"),
        # None when the handle never touched (or in a folder from before the
        # handle's own sensor).
        handle_normal_mean_n=force.get("handle_touching_normal_mean_n"),
        compute_ms_median=planner["compute_ms_median"],
        compute_ms_max=planner["compute_ms_max"],
        safety_stop=bool(result["safety"]["safety_stop"]),
        safety_events=result["safety"]["events_latched"],
        real_time_factor=timing["real_time_factor"],
        real_time_factor_excluding_planner=timing["real_time_factor_excluding_planner"],
        simulated_s=timing["simulated_s"],
        wall_s=timing["wall_s"],
        plans=int(result.get("plans", 0)),
        plans_set_aside=int(result.get("plans_set_aside", 0)),
        local_actions=int(result.get("local_actions", 0)),
        # A trial folder reused from before paths were measured has none.
        d0_mm=result.get("d0_mm"),
        # Share of the run with a joint in the guard's soft zone (None in a
        # folder from before it was measured).
        soft_zone_fraction=result.get("joints", {}).get("zone_share"),
        soft_zone_joints=result.get("joints", {}).get("joints_in_zone"),
        path_mm=result.get("path_mm"),
        # None in a trial folder from before it was measured.
        nearest_view_mm=result.get("nearest_view_mm"),
        # A trial folder reused from before branch ends were counted has none.
        branch_ends=dict(result.get("branch_ends", {})),
    )
    return row


def trial_time_limit(base) -> float:
    """Seconds of wall clock one trial of ``base`` may take by default: generous
    (20x its simulated duration, plus half an hour), only there so that a stuck
    trial cannot hold the run forever (``sono_drake.parallel``: in a worker
    process whatever it is stuck in; in this process, with one worker, Python
    code)."""
    from sono_drake.sim.navigation import default_duration

    duration = base.simulation_duration or default_duration(base)
    return TRIAL_TIME_LIMIT_BASE_S + TRIAL_TIME_LIMIT_PER_SIM_S * duration


def run_trials(
    base,
    out_dir,
    trials: int = 20,
    seed: int = 0,
    workers: int | None = 1,
    targets=None,
    cache_dir=None,
    replay: bool = False,
    progress: bool = True,
    backend: str = "local",
    ray_address: str | None = None,
    time_limit: float | None = None,
) -> dict:
    """Run and summarise the trials (module docstring); returns trials.json.

    ``time_limit``: wall-clock seconds one trial may take (None: no limit; the
    command's default is ``trial_time_limit``); a trial past it is a failed trial
    ("stopped at its time limit") and the others go on.

    ``backend="ray"`` runs the trials on a Ray cluster (``sono_drake.parallel``;
    ``workers`` None: all its CPUs): each trial folder is written on its worker
    into scratch space and comes back to this process, which writes it; the
    checkpoint's model and the scenario's label volume are loaded here and shipped
    once per worker (``shipped_inputs``), so the workers need neither file.
    """
    from sono_drake.atomic import (
        atomic_write_json,
        atomic_write_text,
        prepare_output_dir,
    )
    from sono_drake.learning.checkpoint import read_checkpoint_info
    from sono_drake.parallel import RemoteRun, map_with_progress
    from sono_drake.sim.navigation import (
        check_navigation_inputs,
        checkpoint_directory,
    )
    from sono_drake.sim.trials_plot import plot_trials

    if not base.navigation.enabled:
        raise TrialsError("the base scenario has no navigation.target")
    check_navigation_inputs(base)
    out_dir = prepare_output_dir(out_dir)
    info = read_checkpoint_info(checkpoint_directory(base))
    specs = make_specs(base, info, trials, seed, targets)
    # Only once the trials are drawn: a refusal leaves the earlier run whole.  The
    # tables and the picture go too, so that an interrupted run leaves no summary
    # of trials whose folders are partly new.
    for name in ("trials.json", "trials.md", "trials.png"):
        (out_dir / name).unlink(missing_ok=True)
    from sono_drake.sim.scenario import dump_scenario

    base_yaml = dump_scenario(base, "base")
    identity = inputs_identity(base)
    tasks = [
        TrialTask(base_yaml, s, str(out_dir), cache_dir, replay, identity)
        for s in specs
    ]
    results = map_with_progress(
        run_trial,
        tasks,
        workers=workers,
        time_limit=time_limit,
        desc="phantom trials",
        unit="trial",
        progress=progress,
        collect_failures=True,
        names=[s.folder for s in specs],
        backend=backend,
        ray_address=ray_address,
        remote=RemoteRun(
            output="out_dir",
            reuse=reusable_trial,
            install=install_shipped,
            shared=shipped_inputs(base) if backend == "ray" else None,
        ),
    )
    rows = [trial_row(s, r) for s, r in zip(specs, results, strict=True)]
    # Folders of an earlier run with other --trials or --targets (folders are
    # numbered over all targets): not this run's, though a glob over trial_*
    # (mcap_read.log_files, the scripts) would take them for its own.
    mine = {s.folder for s in specs}
    others = sorted(
        p.name for p in out_dir.glob("trial_*") if p.is_dir() and p.name not in mine
    )
    if others:
        print(
            f"note: {len(others)} trial folder(s) in {out_dir} are not this run's "
            f"({', '.join(others[:3])}{', ...' if len(others) > 3 else ''}): an "
            "earlier run's with other --trials or --targets; trials.json lists "
            "this run's",
            file=sys.stderr,
        )
    by_target = {
        t: summarize_trials([r for r in rows if r["target"] == t])
        for t in dict.fromkeys(s.target for s in specs)
    }
    result = {
        "format": "sono_drake.phantom_trials/1",
        "settings": {
            "trials": trials,
            "seed": seed,
            "workers": workers,
            "backend": backend,
            "targets": list(by_target),
            "budget": base.navigation.budget,
            "checkpoint": str(checkpoint_directory(base)),
        },
        "summary": {**by_target, "overall": summarize_trials(rows)},
        "trials": rows,
    }
    atomic_write_text(out_dir / "trials.md", trials_markdown(result))
    try:
        plot_trials(result, out_dir / "trials.png", base.navigation.budget)
    except Exception as exc:  # the picture must not cost the trials' record
        (out_dir / "trials.png").unlink(missing_ok=True)  # not an older run's
        warnings.warn(f"trials.png not drawn: {exc!r}", stacklevel=2)
    atomic_write_json(out_dir / "trials.json", result, indent=2)
    return result


def _cell(value, fmt=".1f"):
    return "n/a" if value is None else format(value, fmt)


def _small_force_cell(value: float) -> str:
    """A force in N to 0.01 N, "<0.01" for a smaller one (not "0.00")."""
    from sono_drake.logs.plots import force_text

    return force_text(value, unit="", small="<0.01")


def _force_or_na(value: float | None) -> str:
    return "n/a" if value is None else _small_force_cell(value)


def trials_markdown(result: dict) -> str:
    lines = [
        "# Phantom trials (Drake closed loop)",
        "",
        "Paper (robot-phantom experiment): 14/19 successes (73.7 %).",
        "",
        "| group | successes | rate % | actions (successes) | final error mm "
        "(successes) | final error mm (all trials: the paper's reading, 30.8) | "
        "force mean / max N | in band % mean (min) | joint soft zone "
        "% mean (trials) | handle touching % mean (trials), its pressing force N | "
        "planner ms median / "
        "max | safety stops | RTF (excl. planner) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in result["summary"].items():
        run = s["trials"] - s.get("not_run", 0)
        lines.append(
            f"| {name} | {s['successes']}/{run} | {_cell(s['success_rate'])} | "
            f"{_cell(s['actions_mean'])} ± {_cell(s['actions_sd'])} | "
            f"{_cell(s['final_error_mm_mean'])} ± {_cell(s['final_error_mm_sd'])} | "
            f"{_cell(s.get('final_error_all_mm_mean'))} ± "
            f"{_cell(s.get('final_error_all_mm_sd'))} | "
            f"{_cell(s['force_mean_n'], '.2f')} / {_cell(s['force_max_n'], '.2f')} | "
            f"{_cell(s['in_band_percent_mean'])} ({_cell(s['in_band_percent_min'])}) | "
            f"{_cell(s.get('soft_zone_percent_mean'))} "
            f"({_cell(s.get('soft_zone_trials'), 'd')}) | "
            f"{_cell(s.get('handle_contact_percent_mean'))} "
            f"({_cell(s.get('handle_contact_trials'), 'd')}), "
            f"{_force_or_na(s.get('handle_normal_mean_n'))} | "
            f"{_cell(s['planner_latency_ms_median'], '.0f')} / "
            f"{_cell(s['planner_latency_ms_max'], '.0f')} | {s['safety_stops']} | "
            f"{_cell(s['real_time_factor_median'], '.2f')} "
            f"({_cell(s['real_time_factor_excluding_planner_median'], '.2f')}) |"
        )
    skipped = {
        n: s["not_run"] for n, s in result["summary"].items() if s.get("not_run")
    }
    if skipped:
        lines += [
            "",
            "Not run (the trial cannot be posed on its patient; not in the rate, "
            "reasons in the last table): "
            + ", ".join(f"{name} {count}" for name, count in skipped.items())
            + ".",
        ]
    lines += [
        "",
        "Paths (successes; SPL: success weighted by path length over all trials):",
        "",
        "| group | d0 mm | path mm | SPL % | local-search actions per trial | "
        "final error to the views' triangle mm |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in result["summary"].items():
        lines.append(
            f"| {name} | {_cell(s.get('d0_mm_mean'))} | "
            f"{_cell(s.get('path_mm_mean'))} | {_cell(s.get('spl'))} | "
            f"{_cell(s.get('local_actions_mean'))} | "
            f"{_cell(s.get('final_region_error_mm_mean'))} |"
        )
    lines += ["", "Imagined branches, how they ended (% of all plans' branches):", ""]
    for name, s in result["summary"].items():
        ends = s["branch_ends"]
        total = sum(ends.values())
        shares = ", ".join(
            f"{end} {100 * count / total:.1f}"
            for end, count in sorted(ends.items(), key=lambda item: -item[1])
        )
        lines.append(f"- {name}: {shares or 'n/a'} ({total} branches)")
    lines += [
        "",
        "| trial | target | patient | start | outcome | actions | final error mm | "
        "force max N | in band % | handle touching % (its pressing force N) | "
        "joint soft zone % (joints) | "
        "safety |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["trials"]:
        head = (
            f"| {r['index']} | {r['target']} | {r['patient']} | {r['start_index']} | "
        )
        if r.get("failed") or r.get("not_run"):
            what = "NOT RUN" if r.get("not_run") else "FAILED"
            lines.append(head + f"{what}: {r['reason']} | | | | | | | |")
            continue
        band, zone = r["in_band_fraction"], r.get("soft_zone_fraction")
        handle = r.get("handle_contact_fraction")
        zone_joints = ", ".join(map(str, r.get("soft_zone_joints") or [])) or "none"
        lines.append(
            head + f"{r['outcome']} | {r['actions']} | "
            f"{_cell(r['final_position_error_mm'])} | "
            f"{_cell(r['force_max_n'], '.2f')} | "
            f"{_cell(None if band is None else 100 * band)} | "
            f"{_cell(None if handle is None else 100 * handle)}"
            + (
                f" ({_small_force_cell(r['handle_normal_mean_n'])})"
                if r.get("handle_normal_mean_n") is not None
                else ""
            )
            + " | "
            + ("n/a" if zone is None else f"{100 * zone:.1f} ({zone_joints})")
            + f" | {', '.join(r['safety_events']) or 'none'} |"
        )
    return "\n".join(lines) + "\n"
