"""ContactMonitor: does a group of geometries (the wrist links and the probe
holder, the probe's face, its handle) touch the phantom?"""

from __future__ import annotations

from collections.abc import Iterable

from pydrake.common.value import AbstractValue
from pydrake.geometry import GeometryId
from pydrake.multibody.plant import ContactResults
from pydrake.systems.framework import BasicVector, LeafSystem


class ContactMonitor(LeafSystem):
    """Counts the contacts of the watched geometries.

    Input ports:
      contact_results  abstract ContactResults (the plant's contact_results port)
    Output ports:
      <output_name>    [1]  number of hydroelastic contact surfaces (or point
                            pairs) that involve a watched geometry.  The diagram
                            has three: ``arm_contact`` (wrist links, holder; > 0 is
                            an ARM_CONTACT event for the controller),
                            ``face_contact`` and ``handle_contact``

    The output is a direct function of the plant's contact results port: with
    the default live ports, the contacts of the current plant state; with
    sampled output ports (``plant_config.use_sampled_output_ports``, as the
    ``scan_legacy_tamsi`` scenario sets), those of the last plant step.  The
    controller reads it at every control period (docs/station.md).
    """

    def __init__(self, geometries: Iterable[GeometryId], output_name: str):
        super().__init__()
        self._watched = set(geometries)
        if not self._watched:
            raise ValueError("ContactMonitor needs at least one geometry")
        self._contact_port = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults())
        )
        self.DeclareVectorOutputPort(
            output_name,
            BasicVector(1),
            self._calc_count,
            prerequisites_of_calc={self._contact_port.ticket()},
        )

    def _calc_count(self, context, output) -> None:
        results: ContactResults = self._contact_port.Eval(context)
        watched = self._watched
        count = 0
        for i in range(results.num_hydroelastic_contacts()):
            surface = results.hydroelastic_contact_info(i).contact_surface()
            if surface.id_M() in watched or surface.id_N() in watched:
                count += 1
        for i in range(results.num_point_pair_contacts()):
            pair = results.point_pair_contact_info(i).point_pair()
            if pair.id_A in watched or pair.id_B in watched:
                count += 1
        output.SetAtIndex(0, float(count))
