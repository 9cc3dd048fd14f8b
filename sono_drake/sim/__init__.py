"""Drake simulation of the scanning station (the only package that imports Drake).

scenario.py (typed scenario dataclasses, YAML loading), phantom_mesh.py (body mask ->
hydroelastic tet .vtk + .obj visual, cached), phantom_surface.py (skin ray casts on
that mesh), scan_path.py (skin waypoints -> timed desired probe poses), station.py
(plant + scene graph: iiwa7, probe, phantom on a table), probe_ik.py (start
configuration), diagram.py (the only place that wires systems), run.py (simulate,
summarise, plot, write outputs); systems/ holds the LeafSystems.
"""
