# Named scenarios of the Drake station driven by the hybrid force/position controller
# alone (no observer, no planner).  Every field not listed takes its default from
# sono_drake/sim/scenario.py (Scenario and the dataclasses it nests); Drake's own
# structs (plant_config: MultibodyPlantConfig, simulator_config: SimulatorConfig)
# take Drake's field names.
#
#   sono-drake run --scenario-file diagrams/scan.yaml --scenario-name scan --out out/scan
#
# docs/station.md explains the plant, the curved probe face, arm-contact safety and
# the sensor/model realism knobs these scenarios exercise.

# Approach the right upper quadrant from 1 cm above the skin, settle at 6 N, then
# slide 5 cm superiorly at 1 cm/s with the array transverse.
scan:
  simulation_duration: 8.5
  plant_config:
    time_step: 0.002
    discrete_contact_approximation: lagged
    use_sampled_output_ports: false
    contact_model: hydroelastic
  patient: {seed: 0, index: 0, spacing_mm: 1.5}
  log_period: 0.005
  phantom:
    mesh: {voxel_size: 0.012}
    hydroelastic_modulus: 4.0e+5
  probe: {resolution_hint: 0.005}
  controller:
    force_target: 6.0
    control_period: 0.002
  scan_path:
    waypoints: [[0.05, -0.025], [0.05, 0.025]]
    speed: 0.01
    start_dwell: 2.0
    end_dwell: 1.0
    hover_height: 0.01
    array_direction: [1.0, 0.0, 0.0]

# Approach and hold at one skin point.
approach:
  simulation_duration: 3.0
  scan_path:
    waypoints: [[0.05, 0.0]]
    start_dwell: 3.0
    end_dwell: 0.0

# Settle at 6 N, then command a push ramping to 30 N: the safety layer retracts when
# the contact force passes controller.safety.force_limit (25 N) and holds clear.
push_limit:
  simulation_duration: 6.0
  scan_path:
    waypoints: [[0.05, 0.0]]
    start_dwell: 6.0
    end_dwell: 0.0
    force_profile: [[0.0, 6.0], [2.0, 6.0], [4.0, 30.0]]

# The first station's plant (Drake's deprecated TAMSI solver at 1 ms, sampled
# output ports, 1 ms control), kept only to compare against the default.
scan_legacy_tamsi:
  simulation_duration: 8.5
  allow_legacy_tamsi: true
  plant_config:
    time_step: 0.001
    discrete_contact_approximation: tamsi
    use_sampled_output_ports: true
    contact_model: hydroelastic
  controller: {control_period: 0.001}
  scan_path:
    waypoints: [[0.05, -0.025], [0.05, 0.025]]

# Arm-contact safety: the probe lies tilted 78 deg from the skin normal (leaning in
# elevation) and approaches from 10 cm along its axis, so the holder reaches the
# skin before the face does: ARM_CONTACT, retraction along -z_P, hold.
wrist_contact:
  simulation_duration: 4.0
  scan_path:
    waypoints: [[0.05, 0.0]]
    start_dwell: 4.0
    end_dwell: 0.0
    hover_height: 0.1
    tilt_deg: 78.0

# A realistic F/T sensor on the scan: 0.15 N / 0.005 N m white noise per axis,
# a 0.2 N bias along the probe axis, and a 5 ms first-order low-pass.
scan_sensor_noise:
  simulation_duration: 8.5
  random_seed: 1
  force_torque_sensor:
    force_noise_std: 0.15
    torque_noise_std: 0.005
    force_bias: [0.0, 0.0, 0.2]
    lowpass_time_constant: 0.005
  scan_path:
    waypoints: [[0.05, -0.025], [0.05, 0.025]]

# The controller's model carries 0.1 kg more payload than the simulated probe
# (a mis-weighed holder): its gravity compensation lifts ~1 N too hard (a slower
# approach: the approach law has only normal_damping * approach_speed = 1.8 N;
# 0.2 kg stalls it, docs/station.md) and in contact the force integral removes it.
scan_payload_mismatch:
  simulation_duration: 9.5
  robot: {payload_mass_error: 0.1}
  scan_path:
    waypoints: [[0.05, -0.025], [0.05, 0.025]]
    start_dwell: 3.0

# A softer phantom, closer to abdominal tissue (docs/station.md, "Phantom
# stiffness"): about 15 mm indentation at 6 N instead of about 7 mm.
scan_soft_phantom:
  simulation_duration: 8.5
  phantom: {hydroelastic_modulus: 1.0e+5}
  scan_path:
    waypoints: [[0.05, -0.025], [0.05, 0.025]]
