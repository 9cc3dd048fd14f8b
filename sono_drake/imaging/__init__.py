"""Probe imaging: ConvexProbe geometry (probe.py), volume -> sector label images
(slicing.py), pictures (render.py) and SE(3) helpers (poses.py)."""
