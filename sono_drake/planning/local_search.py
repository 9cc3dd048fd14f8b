"""Local search near an observed near-match: a compass search on the OBSERVED goal
distance, between the planner's imagined plans.

The learned model's imagination is weakest at the end of a trial: near a target
view, where the beam's tilt and twist decide whether the graph matches, and
failing trials often saw a view within a little of tau and then walked away
(docs/results/navigation_local_search.md).  Once an observed view nearly matches
the goal graphs (d_goal <= ``PlannerConfig.local_tau_scale`` x tau), the probe
stops following imagined plans and polls that view's neighbours by looking.

- Base: the best view of the search so far (its executed pose and observed d_goal).
- Polls: the base pose moved by one of 10 relative moves in its probe frame, a
  translation of ``step_mm`` along +-x or +-y or a rotation of ``turn_deg`` about
  +-x, +-y (tilts) or +-z (twist about the beam), in an order drawn from the
  trial's own random stream each sweep.  The probe goes from wherever it is
  straight to the polled pose (X^-1 X_base M; no undo moves), in actions of at
  most the dataset's step bounds (``max_step_mm`` / ``max_step_deg``, the same
  fraction of translation and rotation; at most 3 toward one pose), each
  observed and checked for success like every action.
- Any view of the search better than its base becomes the base (a poll's or one
  on the way to it), and the move that was being polled is polled first in the
  next sweep.  When a whole sweep finds nothing better, the moves halve once; when
  the halved sweep fails too, the base is a local minimum: the probe returns to
  it and the search ends.
- The planner then plans from there; a new search starts only at a view better
  than every earlier search's minimum.  No poll starts once the trial's
  searches have executed ``budget`` actions together; the poll under way and
  the way back to the base add at most 3 actions each.
- Late in a trial (``late_after`` executed actions or more, e.g. half the action
  budget; 0: never) a search may start at the trial's best observed view so far
  (the caller passes it), once that view has d_goal <= ``late_tau_scale`` x tau;
  the probe travels there first (at most ``MAX_TRAVEL`` actions), and the
  searches may execute ``budget`` more actions.  Such a search starts only
  when the way there (as many actions as the step bounds need) leaves some of
  that budget for polls: travel that would end with none buys nothing.  A
  trial that has not succeeded by then has followed imagined plans past views
  that came near the goal without matching it (near a steeply tilted target
  view a few degrees of tilt decide the match); the remaining actions go to
  looking around the best of them.  Early in a trial the looser threshold
  costs actions on trials the
  plans would have finished (docs/results/navigation_late_search.md).

Pure numpy; the caller executes the returned actions (the kinematic environment
in the evaluation, the station in the Drake loop) and reports each observation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sono_drake.data.samples import decode_actions
from sono_drake.imaging.poses import (
    rotation_matrix_from_vector,
    rotation_vector_from_matrix,
)

# Poll moves per sweep: 2 translations x 2 signs + 3 rotation axes x 2 signs.
POLL_MOVES = 10
# Actions toward one polled pose (or back to the base) at most: the projection
# onto the skin can keep the probe from reaching a pose exactly.
MAX_TRANSIT = 3
# Actions toward a late search's base (the trial's best view, elsewhere) at most.
MAX_TRAVEL = 30


def poll_moves(step_mm: float, turn_deg: float) -> np.ndarray:
    """The 10 relative moves (10, 4, 4) of one sweep in the probe frame."""
    vectors = np.zeros((POLL_MOVES, 6))
    for k, sign in enumerate((1.0, -1.0)):
        vectors[k, 0] = sign * step_mm
        vectors[2 + k, 1] = sign * step_mm
        for axis in range(3):
            vectors[4 + 2 * axis + k, 3 + axis] = sign * np.deg2rad(turn_deg)
    return decode_actions(vectors)


@dataclass
class LocalSearch:
    """One trial's local search (module docstring).

    Args:
        tau: the observed-match threshold; tau_scale: a search starts at an
            observed d_goal <= tau_scale x tau (0: never); step_mm, turn_deg: the
            first sweep's translation (mm) and rotation (deg); budget: executed
            actions of all the trial's searches' polls together; rng: the trial's
            stream (poll order); max_step_mm, max_step_deg: one action's bounds;
            late_tau_scale, late_after: the late start threshold and from how
            many executed actions of the trial it applies (0: never).
    """

    tau: float
    tau_scale: float
    step_mm: float
    turn_deg: float
    budget: int
    rng: np.random.Generator
    max_step_mm: float = 5.0
    max_step_deg: float = 4.0
    late_tau_scale: float = 0.0
    late_after: int = 0
    # The running search: base pose (4, 4) and its observed d_goal, the sweep
    # (0: full moves, 1: halved), the moves still to poll around the base.
    base: np.ndarray | None = None
    base_d: float = float("inf")
    sweep: int = 0
    queue: list = field(default_factory=list)
    # The pose being moved to (a poll's, or the base's on the way back), the
    # poll's move, the actions toward it so far and whether the last was cut.
    target: np.ndarray | None = None
    polled: int | None = None
    transit: int = 0
    cut: bool = False
    returning: bool = False
    # Travelling to a late search's base (the trial's best view, elsewhere).
    travel: bool = False
    # A new search starts only below this (the best minimum of the earlier ones).
    resume_below: float = float("inf")
    # Executed actions of all searches, and how many searches started.
    spent: int = 0
    searches: int = 0

    def __post_init__(self) -> None:
        for name in ("budget", "late_after"):
            if getattr(self, name) < 0:
                raise ValueError(f"LocalSearch.{name} >= 0: {getattr(self, name)}")
        for name in ("tau", "tau_scale", "step_mm", "turn_deg", "late_tau_scale"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"LocalSearch.{name} must be >= 0, got {value}")
        for name in ("max_step_mm", "max_step_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"LocalSearch.{name} must be > 0, got {value}")

    @classmethod
    def from_config(cls, config, tau: float, rng: np.random.Generator):
        """A trial's search with ``PlannerConfig``'s local_* settings (None when
        ``local_tau_scale`` is 0: off)."""
        if config.local_tau_scale <= 0:
            return None
        return cls(
            tau=tau,
            tau_scale=config.local_tau_scale,
            step_mm=config.local_step_mm,
            turn_deg=config.local_turn_deg,
            budget=config.local_actions,
            rng=rng,
            late_tau_scale=config.local_late_tau_scale,
            late_after=config.local_late_actions,
        )

    @property
    def active(self) -> bool:
        return self.base is not None

    def late(self, executed: int) -> bool:
        """Whether the late rule applies after ``executed`` actions of the trial."""
        return 0 < self.late_after <= executed and self.late_tau_scale > 0

    def _budget(self, executed: int) -> int:
        return self.budget * (2 if self.late(executed) else 1)

    def next_action(
        self, X: np.ndarray, d_goal: float, executed: int = 0, best=None
    ) -> np.ndarray | None:
        """The relative action (4, 4) to execute from pose X (observed d_goal there)
        after ``executed`` actions of the trial, or None when the planner should
        plan instead.  ``best``: the trial's best observed view so far (pose (4, 4),
        d_goal), where a late search starts when it is better than this view."""
        X = np.asarray(X, float)
        if self.base is None:
            start_X, start_d = X, float(d_goal)
            if best is not None and self.late(executed) and best[1] < d_goal:
                start_X, start_d = np.asarray(best[0], float), float(best[1])
            if not self._may_start(start_d, executed):
                return None
            travel = 0 if _same_pose(X, start_X) else self._travel_actions(X, start_X)
            if self.spent + travel >= self._budget(executed):
                return None  # no poll would be left after the way there
            self.base, self.base_d, self.sweep = start_X.copy(), start_d, 0
            self.searches += 1
            self._refill(first=None)
            if not _same_pose(X, self.base):
                self.travel, self.target, self.polled = True, self.base, None
                self.transit = 0
                return self._move(X)
        elif d_goal < self.base_d:
            self.base, self.base_d = X.copy(), float(d_goal)
            self.target, self.returning, self.travel = None, False, False
            self._refill(first=self.polled)
        elif self.travel and self.cut and self.transit < MAX_TRAVEL:
            return self._move(X)  # on the way to the late search's base
        elif (
            not self.travel
            and self.target is not None
            and self.cut
            and self.transit < MAX_TRANSIT
        ):
            return self._move(X)  # on the way to the polled pose
        elif self.returning:
            return self._finish()
        self.target, self.travel = None, False
        if not self.queue and self.sweep == 0:
            self.sweep = 1
            self._refill(first=None)
        if not self.queue or self.spent >= self._budget(executed):
            self.returning, self.polled, self.target = True, None, self.base
            if _same_pose(X, self.base):
                return self._finish()
        else:
            self.polled = self.queue.pop(0)
            scale = 2.0**-self.sweep
            moves = poll_moves(self.step_mm * scale, self.turn_deg * scale)
            self.target = self.base @ moves[self.polled]
        self.transit = 0
        return self._move(X)

    def _may_start(self, d_goal: float, executed: int) -> bool:
        scale = self.tau_scale
        if self.late(executed):
            scale = max(scale, self.late_tau_scale)
        return (
            self.tau_scale > 0
            and self.spent < self._budget(executed)
            and d_goal <= scale * self.tau
            and d_goal < self.resume_below
        )

    def _travel_actions(self, X: np.ndarray, X_target: np.ndarray) -> int:
        """Actions from X to a late search's base within the step bounds (at most
        ``MAX_TRAVEL``; the skin's projection may need a few more or fewer)."""
        distance_mm, _, angle_deg = _move_size(X, X_target)
        steps = max(distance_mm / self.max_step_mm, angle_deg / self.max_step_deg)
        return min(MAX_TRAVEL, int(np.ceil(steps - 1e-9)))

    def _refill(self, first: int | None) -> None:
        order = [int(k) for k in self.rng.permutation(POLL_MOVES)]
        if first is not None:
            order.remove(first)
            order.insert(0, first)
        self.queue = order

    def _move(self, X: np.ndarray) -> np.ndarray:
        """One action from X toward the target, within the step bounds."""
        action, self.cut = limited_move(
            X, self.target, self.max_step_mm, self.max_step_deg
        )
        self.transit += 1
        self.spent += 1
        return action

    def _finish(self) -> None:  # returns None: the planner's turn
        """End the search (the probe is back at its base, or as near as it got)."""
        self.resume_below = min(self.resume_below, self.base_d)
        self.base, self.queue, self.target, self.polled = None, [], None, None
        self.returning = False
        return None


def _same_pose(X: np.ndarray, Y: np.ndarray) -> bool:
    return bool(np.allclose(X, Y, atol=1e-9))


def _move_size(X: np.ndarray, X_target: np.ndarray) -> tuple[float, np.ndarray, float]:
    """(translation mm, rotation vector in X's frame, its angle deg) from X to
    X_target."""
    distance_mm = 1e3 * float(np.linalg.norm(X_target[:3, 3] - X[:3, 3]))
    rotation = rotation_vector_from_matrix(X[:3, :3].T @ X_target[:3, :3])
    return distance_mm, rotation, float(np.rad2deg(np.linalg.norm(rotation)))


def limited_move(
    X: np.ndarray, X_target: np.ndarray, max_mm: float, max_deg: float
) -> tuple[np.ndarray, bool]:
    """(relative action (4, 4) from X toward X_target, whether it was cut): the
    whole move, or the same fraction of its translation (position in the common
    frame) and rotation (about a fixed axis in X's frame) that keeps both within
    max_mm / max_deg."""
    distance_mm, rotation, angle_deg = _move_size(X, X_target)
    fraction = min(
        1.0, max_mm / max(distance_mm, 1e-12), max_deg / max(angle_deg, 1e-12)
    )
    if fraction >= 1.0:
        return np.linalg.inv(X) @ X_target, False
    X_next = np.eye(4)
    X_next[:3, 3] = X[:3, 3] + fraction * (X_target[:3, 3] - X[:3, 3])
    X_next[:3, :3] = X[:3, :3] @ rotation_matrix_from_vector(fraction * rotation)
    return np.linalg.inv(X) @ X_next, True
