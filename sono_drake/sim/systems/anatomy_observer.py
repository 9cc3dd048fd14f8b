"""AnatomyGraphObserver: the scene graph the probe sees, at the imaging rate."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import GeometryId
from pydrake.math import RigidTransform
from pydrake.multibody.plant import ContactResults
from pydrake.systems.framework import LeafSystem

from sono_drake.graph.anatomy_graph import GraphBatch


@dataclass(frozen=True)
class Observation:
    """One ultrasound frame (immutable: outputs hand out the state's own object)."""

    time_s: float
    # Acoustic contact (AnatomyGraphObserver's coupling rule).
    coupled: bool
    # Probe pose in the phantom's body frame B (4, 4), metres, as measured.
    X_BP: np.ndarray
    # The graph (a GraphBatch of one, full relation layout); empty when not coupled.
    graph: GraphBatch
    # (rows, cols) uint8 sector label image (schema node n + 1; 0 background), or
    # None when not coupled or before the first frame.
    image: np.ndarray | None
    # Pressing force along z_P (N) and the contact patch centroid's offset from the
    # face centre in the face plane (m), from the probe face's contacts.
    normal_force_n: float
    patch_offset_m: float
    # Frame counter (0 = the initial, empty observation).
    frame: int
    # The pose the image was sliced at (module docstring of the observer).
    X_BP_imaging: np.ndarray | None = None

    def __deepcopy__(self, memo):
        # Immutable (never mutated after construction): Drake clones abstract
        # state on every unrestricted update, and sharing is exact and cheap.
        return self


class AnatomyGraphObserver(LeafSystem):
    """Slices the patient's label map at the probe pose and extracts its graph.

    Input ports:
      body_poses       abstract vector of RigidTransform X_WBody by BodyIndex (the
                       plant's body_poses port)
      contact_results  abstract ContactResults (the plant's contact_results port)
    Output ports:
      observation      abstract Observation: the latest frame (reads state only)

    Every ``period`` (the imaging rate, an exact multiple of the plant step) a
    periodic unrestricted update computes X_BP = X_WB^-1 X_WP from the body poses
    and the coupling rule from the probe face's hydroelastic contacts: the probe is
    in acoustic contact when the pressing force along z_P is at least
    ``coupling_force_n`` AND the contact patch's centroid lies within
    ``coupling_offset_m`` of the face centre in the face's (x_P, y_P) plane (gel
    coupling under the array; a probe rocked onto one end of its face is not
    coupled).  Coupled: the sector image and graph (the sensing config's extractor
    over the label volume) at ``imaging_pose(X_BP)``; not coupled: an empty graph,
    flagged.

    ``imaging_pose`` (default: X_BP itself) maps the measured pose to the one the
    image is sliced at.  The navigation diagram passes the skin projection of the
    dataset (``PatientScene.project``): the label volume is rigid while the phantom
    indents ~7 mm under the probe, so slicing at the indented probe origin would
    shift the whole image by the indentation; the face's undeformed skin point
    images the anatomy as the dataset's poses (on the skin) do, the way tissue
    compressed under a real probe moves with it.

    The label volume and the extractor are constructor parameters (read-only),
    never state.
    """

    def __init__(
        self,
        volume,
        extractor,
        X_WB: RigidTransform,
        probe_body_index,
        X_BodyP: RigidTransform,
        face_geometry: GeometryId,
        period: float,
        coupling_force_n: float = 1.0,
        coupling_offset_m: float = 0.023,
        return_images: bool = True,
        imaging_pose=None,
    ):
        super().__init__()
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period}")
        self._volume = volume
        self._extractor = extractor
        self._X_BW = X_WB.inverse().GetAsMatrix4()
        self._probe_body_index = probe_body_index
        self._X_BodyP = X_BodyP.GetAsMatrix4()
        self._face = face_geometry
        self._coupling_force = float(coupling_force_n)
        self._coupling_offset = float(coupling_offset_m)
        self._return_images = bool(return_images)
        self._imaging_pose = imaging_pose
        self._schema = extractor.schema
        self._poses_port = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()])
        )
        self._contact_port = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults())
        )
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make(self.initial_observation())
        )
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update_frame)
        self.DeclareStateOutputPort("observation", self._state_index)

    def initial_observation(self) -> Observation:
        return Observation(
            time_s=0.0,
            coupled=False,
            X_BP=np.eye(4),
            graph=GraphBatch.empty(1, self._schema),
            image=None,
            normal_force_n=0.0,
            patch_offset_m=float("inf"),
            frame=0,
        )

    def probe_pose_B(self, context) -> np.ndarray:
        """X_BP (4, 4) from the body poses input."""
        X_WBody = self._poses_port.Eval(context)[self._probe_body_index]
        return self._X_BW @ X_WBody.GetAsMatrix4() @ self._X_BodyP

    def face_contact(self, context, X_WP: np.ndarray) -> tuple[float, float]:
        """(pressing force along z_P (N), patch centroid offset in the face plane
        (m); inf without contact) of the probe face's hydroelastic contacts."""
        results: ContactResults = self._contact_port.Eval(context)
        force = np.zeros(3)
        weighted = np.zeros(3)
        area = 0.0
        for i in range(results.num_hydroelastic_contacts()):
            info = results.hydroelastic_contact_info(i)
            surface = info.contact_surface()
            if surface.id_M() == self._face:
                sign = 1.0
            elif surface.id_N() == self._face:
                sign = -1.0
            else:
                continue
            force += sign * info.F_Ac_W().translational()
            a = surface.total_area()
            weighted += a * surface.centroid()
            area += a
        R, p = X_WP[:3, :3], X_WP[:3, 3]
        normal = -float(force @ R[:, 2])
        if area <= 0.0:
            return normal, float("inf")
        offset_P = R.T @ (weighted / area - p)
        return normal, float(np.hypot(offset_P[0], offset_P[1]))

    def _update_frame(self, context, state) -> None:
        previous: Observation = context.get_abstract_state(
            self._state_index
        ).get_value()
        X_BP = self.probe_pose_B(context)
        X_WP = np.linalg.inv(self._X_BW) @ X_BP
        force, offset = self.face_contact(context, X_WP)
        coupled = force >= self._coupling_force and offset <= self._coupling_offset
        image = None
        X_image = None
        if coupled:
            X_image = (
                X_BP
                if self._imaging_pose is None
                else np.asarray(self._imaging_pose(X_BP), float).reshape(4, 4)
            )
            if self._return_images:
                graph, images = self._extractor.extract_at_poses(
                    self._volume, X_image, return_images=True
                )
                image = images[0]
            else:
                graph = self._extractor.extract_at_poses(self._volume, X_image)
        else:
            graph = GraphBatch.empty(1, self._schema)
        state.get_mutable_abstract_state(self._state_index).set_value(
            Observation(
                time_s=float(context.get_time()),
                coupled=bool(coupled),
                X_BP=X_BP,
                graph=graph,
                image=image,
                normal_force_n=force,
                patch_offset_m=offset,
                frame=previous.frame + 1,
                X_BP_imaging=X_image,
            )
        )
