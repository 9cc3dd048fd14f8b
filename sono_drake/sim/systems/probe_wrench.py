"""ProbeWrenchSensor: the contact wrench on the probe, from ContactResults."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import GeometryId
from pydrake.math import RigidTransform
from pydrake.multibody.plant import ContactResults, MultibodyPlant
from pydrake.multibody.tree import Body, Frame
from pydrake.systems.framework import BasicVector, LeafSystem


class ProbeWrenchSensor(LeafSystem):
    """The spatial force the environment exerts on the probe, about P, in W.

    Input ports:
      contact_results   abstract ContactResults (the plant's contact_results port;
                        with sampled output ports it holds the last step's result)
      body_poses        abstract vector of RigidTransform X_WB by BodyIndex (the
                        plant's body_poses port)
    Output ports:
      probe_wrench_measured  [6]  [torque (N m, about P's origin); force (N)],
                                  expressed in W

    Every hydroelastic contact whose surface touches a sensed probe geometry
    contributes its F_Ac_W (Drake reports it acting on the body of the surface's
    id_M at the surface centroid Ac; negated when the probe is id_N), shifted to P;
    point contacts add contact_force() at the contact point (acting on the body of
    geometry B).
    """

    def __init__(
        self,
        plant: MultibodyPlant,
        probe_body: Body,
        probe_frame: Frame,
        geometries: Iterable[GeometryId] | None = None,
    ):
        super().__init__()
        self._probe_body_index = probe_body.index()
        # The sensed geometries (the diagram: face and handle); default: all of
        # the body's.
        if geometries is None:
            geometries = plant.GetCollisionGeometriesForBody(probe_body)
        self._probe_geometries = set(geometries)
        # P's pose in the probe body frame (fixed: P is a frame on that body).
        self._p_BodyP = probe_frame.GetFixedPoseInBodyFrame().translation().copy()
        self._contact_port = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults())
        )
        self._poses_port = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()])
        )
        self.DeclareVectorOutputPort(
            "probe_wrench_measured",
            BasicVector(6),
            self._calc_probe_wrench_measured,
            prerequisites_of_calc={
                self._contact_port.ticket(),
                self._poses_port.ticket(),
            },
        )

    def _calc_probe_wrench_measured(self, context, output) -> None:
        # Runs every plant step: Python floats, and the body poses (a list of all
        # bodies' transforms) converted only when a sensed geometry is in contact.
        results: ContactResults = self._contact_port.Eval(context)
        probe = self._probe_geometries
        terms = []  # (sign, F_Ac_W, point of application Ac) per sensed contact
        for i in range(results.num_hydroelastic_contacts()):
            info = results.hydroelastic_contact_info(i)
            surface = info.contact_surface()
            if surface.id_M() in probe:
                sign = 1.0
            elif surface.id_N() in probe:
                sign = -1.0
            else:
                continue
            F = info.F_Ac_W().get_coeffs().tolist()  # [torque; force]
            terms.append((sign, F[:3], F[3:], surface.centroid().tolist()))
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            pair = info.point_pair()
            if pair.id_B in probe:
                sign = 1.0
            elif pair.id_A in probe:
                sign = -1.0
            else:
                continue
            terms.append(
                (
                    sign,
                    [0.0, 0.0, 0.0],
                    info.contact_force().tolist(),
                    info.contact_point().tolist(),
                )
            )
        tx = ty = tz = fx = fy = fz = 0.0
        if terms:
            X_WBody = self._poses_port.Eval(context)[self._probe_body_index]
            M = X_WBody.GetAsMatrix34()
            px, py, pz = (M[:, :3] @ self._p_BodyP + M[:, 3]).tolist()
            for sign, (m_x, m_y, m_z), (f_x, f_y, f_z), (cx, cy, cz) in terms:
                # The wrench at the point of application, shifted to P:
                # m_P = m + (c - p) x f.
                m_x, m_y, m_z = sign * m_x, sign * m_y, sign * m_z
                f_x, f_y, f_z = sign * f_x, sign * f_y, sign * f_z
                rx, ry, rz = cx - px, cy - py, cz - pz
                tx, ty, tz = (
                    tx + m_x + ry * f_z - rz * f_y,
                    ty + m_y + rz * f_x - rx * f_z,
                    tz + m_z + rx * f_y - ry * f_x,
                )
                fx, fy, fz = fx + f_x, fy + f_y, fz + f_z
        output.SetFromVector(np.array([tx, ty, tz, fx, fy, fz]))
