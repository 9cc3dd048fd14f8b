"""A target prior retrieved from the goal graphs: where, on the training patients,
views that look like the goal were seen.

The planner's prior rules (``PlannerConfig.prior_radius_mm``: the fallback's pull
and the goal radius) need a position of the target view in the canonical frame C.
The atlas prior (``patient_setup.target_priors``) is one point per target: the mean
target-view position of the training patients.  A patient whose target views lie
elsewhere (a gallbladder seen from the flank because the anterior windows do not
qualify) is then pulled to the wrong place: the atlas prior of the shipped dataset
misses test patient_004's gallbladder views by 110 mm.

The goal graphs themselves say more.  A ``PriorBank`` holds waypoints of the
training trajectories with their face-centre positions in C; the retrieval prior of
a goal set is the per-axis median position of the ``neighbours`` waypoints whose
graphs lie nearest the goal set (``graph.distance.batch_goal_distance``, the d_goal
of every match test).  Only the goal graphs and training data go in: no test
patient's pose.

Which prior a trial uses (``choose_prior``, the evaluation's and the Drake loop's
``prior`` setting): "atlas" (the default), "retrieval", or "auto": the atlas prior
unless the retrieved one lies more than ``PRIOR_SWITCH_MM`` from it.  That is the
default goal radius (``PlannerConfig.prior_goal_radius_mm``): beyond it the atlas
rules refuse an imagined goal at the very place the goal graphs point to.

Measured (docs/results/navigation_retrieval_prior.md): the retrieved prior lies
nearer the target views than the atlas prior on every split (validation cohort
10.7 against 18.4 mm on average, test patients 9.8 against 26.6 mm, patient_004's
gallbladder 5 against 110 mm), but no trial rate gains from it: retrieval
everywhere reached 288 of 320 validation trials against the atlas prior's 294
(the atlas prior itself draws 288 on other noise streams);
"auto" changes only patient_004's gallbladder, whose trials reach 16 of 30 at
h = 1 (atlas: 15; h = 5: 12 and 12) with a prior 5 mm from its views: they fail
on the probe's orientation, not on where to go.  So the atlas prior stays the
default.

The bank (``PriorBankConfig``):
- waypoints whose d_goal to their own trajectory's goal set is at most
  ``tau_scale`` x tau (views near a target view of some training patient: the
  candidates a goal graph can resemble); at most ``size`` of them, drawn with
  ``seed``, in dataset order;
- attributes and pair features stored as float16, presence and relations as
  uint8 (0 / 1 in observed graphs): a bank built from a dataset and one read back
  from its file (``prior_bank.npz`` beside a checkpoint's model.json) are the same
  numbers, so the evaluation (which builds it) and the Drake loop (which reads it)
  retrieve the same prior.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sono_drake.atomic import atomic_write
from sono_drake.errors import SonoDrakeError

# GraphBatch is imported where graphs are made, so the scenario and the CLI read
# PRIORS without loading the graph code.
if TYPE_CHECKING:
    from sono_drake.graph.anatomy_graph import GraphBatch

BANK_FILE = "prior_bank.npz"
GRAPH_KEYS = ("presence", "attributes", "pair_features", "relations")


PRIORS = ("atlas", "retrieval", "auto")
# "auto" switches to the retrieval prior beyond this distance from the atlas prior
# (mm): the default goal radius (module docstring).
PRIOR_SWITCH_MM = 90.0


class PriorBankError(SonoDrakeError, ValueError):
    """A bank that cannot be built or read."""


@dataclass(frozen=True)
class PriorBankConfig:
    # Waypoints with d_goal (to their own goal set) <= tau_scale x tau go in.
    tau_scale: float = 2.0
    # At most this many waypoints (drawn with ``seed``).
    size: int = 4000
    # The prior is the median position of this many nearest waypoints.
    neighbours: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.tau_scale) and self.tau_scale > 0):
            raise ValueError(f"PriorBankConfig.tau_scale must be > 0: {self.tau_scale}")
        if self.size < 1 or self.neighbours < 1:
            raise ValueError(
                "PriorBankConfig.size and neighbours must be >= 1: "
                f"{self.size}, {self.neighbours}"
            )


@dataclass(frozen=True)
class PriorBank:
    graphs: GraphBatch
    # (n, 3) face-centre positions in C (m).
    positions_C: np.ndarray
    config: PriorBankConfig = PriorBankConfig()

    def __post_init__(self) -> None:
        positions = np.asarray(self.positions_C, float)
        if positions.shape != (len(self.graphs), 3):
            raise PriorBankError(
                f"a bank of {len(self.graphs)} graphs needs (n, 3) positions, got "
                f"{positions.shape}"
            )
        if len(positions) == 0:
            raise PriorBankError("the prior bank is empty")
        object.__setattr__(self, "positions_C", positions)

    def __len__(self) -> int:
        return len(self.graphs)

    def prior(self, goals) -> np.ndarray:
        """(3,) the retrieval prior of a goal set (module docstring), in C (m).
        Ties in distance go to the earlier waypoint."""
        from sono_drake.graph.distance import batch_goal_distance

        d = batch_goal_distance(self.graphs, goals)
        nearest = np.argsort(d, kind="stable")[: self.config.neighbours]
        return np.median(self.positions_C[nearest], axis=0)

    def save(self, path: str | Path) -> Path:
        """Write the bank (one npz, atomically)."""
        arrays = _stored(self.graphs)
        meta = {
            "config": asdict(self.config),
            "nodes": list(self.graphs.schema.node_names),
        }

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as handle:
                np.savez_compressed(
                    handle,
                    positions_C=self.positions_C.astype(np.float64),
                    meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
                    **arrays,
                )

        return atomic_write(path, write)

    @classmethod
    def load(cls, path: str | Path, schema) -> PriorBank:
        """Read a bank written by ``save``; ``schema``: the checkpoint's.

        Raises:
            PriorBankError: no such file, not a bank, or another graph schema.
        """
        path = Path(path)
        if not path.is_file():
            raise PriorBankError(f"no prior bank at {path}")
        try:
            with np.load(path) as data:
                meta = json.loads(bytes(data["meta"]).decode())
                arrays = {key: data[key] for key in GRAPH_KEYS}
                positions = data["positions_C"]
        except (OSError, KeyError, ValueError) as error:
            raise PriorBankError(f"{path} is not a prior bank: {error}") from None
        from sono_drake.graph.anatomy_graph import GraphBatch

        if list(meta.get("nodes", [])) != list(schema.node_names):
            raise PriorBankError(
                f"{path}: its graphs have nodes {meta.get('nodes')}, the model's "
                f"schema {list(schema.node_names)}"
            )
        graphs = GraphBatch(*[arrays[key] for key in GRAPH_KEYS], schema=schema)
        return cls(graphs, positions, PriorBankConfig(**meta["config"]))


def build_prior_bank(
    split,
    tau: float,
    schema,
    config: PriorBankConfig = PriorBankConfig(),
    leave_out: int | None = None,
) -> PriorBank:
    """The bank of a dataset's TRAINING split (``data.store.DatasetSplit``; module
    docstring); ``leave_out``: a patient index of the split whose waypoints stay
    out (for navigating that training patient).

    Raises:
        PriorBankError: no waypoint qualifies.
    """
    from sono_drake.graph.anatomy_graph import GraphBatch

    rows = np.asarray(split.trajectories, np.int64)
    d_goal = np.asarray(split.goal_distance, float)
    keep = d_goal <= config.tau_scale * tau
    if leave_out is not None:
        for offset, length, patient, *_ in rows:
            if patient == leave_out:
                keep[offset : offset + length] = False
    chosen = np.flatnonzero(keep)
    if len(chosen) == 0:
        raise PriorBankError(
            f"no training waypoint lies within {config.tau_scale:g} x tau of its "
            "goal set: nothing to retrieve a prior from"
        )
    if len(chosen) > config.size:
        rng = np.random.default_rng(config.seed)
        chosen = np.sort(rng.choice(chosen, config.size, replace=False))
    graphs = GraphBatch(
        *[np.asarray(getattr(split, key))[chosen] for key in GRAPH_KEYS], schema=schema
    )
    stored = _stored(graphs)
    graphs = GraphBatch(*[stored[key] for key in GRAPH_KEYS], schema=schema)
    positions = np.asarray(split.poses)[chosen][:, :3, 3]
    return PriorBank(graphs, positions, config)


def _stored(graphs) -> dict:
    """The bank's storage types (module docstring)."""
    return {
        "presence": np.rint(graphs.presence).astype(np.uint8),
        "attributes": graphs.attributes.astype(np.float16),
        "pair_features": graphs.pair_features.astype(np.float16),
        "relations": np.rint(graphs.relations).astype(np.uint8),
    }


def write_checkpoint_bank(checkpoint_dir: str | Path, train, manifest: dict) -> Path:
    """Build the bank of a dataset's training split (``train``, with its
    ``manifest``) and write it beside a checkpoint's model.json, for the Drake
    loop's retrieval prior (``sono-drake train`` and ``finetune`` call this;
    ``scripts/prior_bank.py`` adds one to an existing checkpoint)."""
    from sono_drake.data.store import dataset_sensing

    schema = dataset_sensing(manifest).schema
    bank = build_prior_bank(train, float(manifest["tau"]["tau"]), schema)
    return bank.save(Path(checkpoint_dir) / BANK_FILE)


def choose_prior(
    mode: str, atlas_C, bank: PriorBank | None, goals, switch_mm=PRIOR_SWITCH_MM
) -> tuple[np.ndarray | None, str]:
    """(prior in C or None, "atlas" | "retrieval" | "none") of a goal set under
    ``mode`` (module docstring).  "auto" without an atlas prior retrieves; without
    a bank it keeps the atlas prior.

    Raises:
        ValueError: an unknown mode, or "retrieval" without a bank.
    """
    if mode not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}: {mode!r}")
    if mode == "retrieval" and bank is None:
        raise ValueError("the retrieval prior needs a prior bank")
    if mode == "atlas" or bank is None:
        return (None, "none") if atlas_C is None else (np.asarray(atlas_C), "atlas")
    retrieved = bank.prior(goals)
    if mode == "retrieval" or atlas_C is None:
        return retrieved, "retrieval"
    if 1e3 * np.linalg.norm(retrieved - np.asarray(atlas_C, float)) > switch_mm:
        return retrieved, "retrieval"
    return np.asarray(atlas_C), "atlas"
