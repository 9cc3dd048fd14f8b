# Named closed-loop navigation trials: the scene-graph observer and the
# world-model planner drive the hybrid force/position controller on the phantom.
# Every field not listed takes its default from sono_drake/sim/scenario.py
# (Scenario, NavigationConfig and the dataclasses they nest).
#
#   sono-drake run                                     # the `default` trial
#   sono-drake run --scenario-file diagrams/navigation.yaml --scenario-name pancreas

# The embedded default: the gallbladder of synthetic patient 4 (cohort seed 0, a
# test patient the shipped model never saw), from a random free start.
default:
  patient: {seed: 0, index: 4, spacing_mm: 1.5}
  # The robot stands at the patient's feet and the patient lies rolled 30 deg onto
  # the left side (right flank raised, as for gallbladder scans), so that every
  # start of the start region and every target view is in the arm's reach.
  phantom: {yaw_deg: -90.0, roll_deg: 30.0, body_center_xy: [0.55, 0.0]}
  navigation:
    target: gallbladder
    start_seed: 0
    start_index: 0

# The pancreas of the same patient (views on the anterior abdomen).
pancreas:
  patient: {seed: 0, index: 4, spacing_mm: 1.5}
  phantom: {yaw_deg: -90.0, roll_deg: 30.0, body_center_xy: [0.55, 0.0]}
  navigation:
    target: pancreas
    start_seed: 0
    start_index: 0

# The default trial with realistic sensing: a noisy F/T sensor (as in
# diagrams/scan.yaml's scan_sensor_noise), perception noise on every observed graph
# (P = 0.1, planning/observation_noise.py) and a planner that needs two periods.
gallbladder_realistic:
  random_seed: 1
  patient: {seed: 0, index: 4, spacing_mm: 1.5}
  phantom: {yaw_deg: -90.0, roll_deg: 30.0, body_center_xy: [0.55, 0.0]}
  force_torque_sensor:
    force_noise_std: 0.15
    torque_noise_std: 0.005
    force_bias: [0.0, 0.0, 0.2]
    lowpass_time_constant: 0.005
  navigation:
    target: gallbladder
    start_seed: 0
    start_index: 0
    observation_noise: 0.1
    latency: 1.0
