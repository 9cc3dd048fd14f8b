"""ProbePoseSource: plays a ScanPath as the desired probe pose and normal force."""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import BasicVector, LeafSystem
from pydrake.trajectories import PiecewisePose

from sono_drake.sim.scan_path import ScanPath


class ProbePoseSource(LeafSystem):
    """Time-indexed desired probe pose (and force) of a precomputed scan path.

    Output ports:
      probe_pose_desired   abstract RigidTransform X_WP(t): the path's pose, held
                           at its last sample after the end
      probe_force_desired  [1] desired normal force (N): the path's force profile,
                           or ``default_force`` when it has none

    Outputs depend on time only (no inputs, no state).  Poses are interpolated by
    Drake's PiecewisePose (linear position, slerp rotation) between the path's 10 ms
    samples.
    """

    def __init__(self, path: ScanPath, default_force: float):
        super().__init__()
        self._path = path
        self._default_force = float(default_force)
        poses = [
            RigidTransform(RotationMatrix(R), p)
            for p, R in zip(path.positions_W, path.rotations_W, strict=True)
        ]
        self._trajectory = PiecewisePose.MakeLinear(list(path.times), poses)
        self._end_time = float(path.times[-1])
        self._final_pose = poses[-1]
        self.DeclareAbstractOutputPort(
            "probe_pose_desired",
            lambda: AbstractValue.Make(RigidTransform()),
            self._calc_probe_pose_desired,
            prerequisites_of_calc={self.time_ticket()},
        )
        self.DeclareVectorOutputPort(
            "probe_force_desired",
            BasicVector(1),
            self._calc_probe_force_desired,
            prerequisites_of_calc={self.time_ticket()},
        )

    @property
    def path(self) -> ScanPath:
        return self._path

    def _calc_probe_pose_desired(self, context, output) -> None:
        t = context.get_time()
        if t >= self._end_time:
            output.set_value(self._final_pose)
        else:
            output.set_value(self._trajectory.GetPose(t))

    def _calc_probe_force_desired(self, context, output) -> None:
        output.SetAtIndex(
            0, self._path.force_at(context.get_time(), self._default_force)
        )
