"""LeafSystems of the Drake diagrams: hybrid_controller.py (the hybrid force/position
controller), probe_wrench.py (contact wrench on the probe: face and handle),
contact_monitor.py (wrist links / holder, face or handle touching the phantom),
force_torque_sensor.py (F/T noise, bias,
low-pass), probe_pose_source.py (a scan path as desired probe poses)."""
