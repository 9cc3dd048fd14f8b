"""LeafSystems of the Drake diagrams: hybrid_controller.py (the hybrid force/position
controller), probe_wrench.py (contact wrench on the probe), probe_pose_source.py
(a scan path as desired probe poses)."""
