"""Anatomical scene graphs: GraphSchema (schema.py), AnatomyGraph / GraphBatch
(anatomy_graph.py), sector image -> graph (extract.py, numba kernels in kernels.py)
and graph distance / goal matching (distance.py)."""
