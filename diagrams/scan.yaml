# Named scenarios of the Drake station driven by the hybrid force/position controller
# alone (no observer, no planner).  Every field not listed takes its default from
# sono_drake/sim/scenario.py (Scenario and the dataclasses it nests); Drake's own
# structs (plant_config: MultibodyPlantConfig, simulator_config: SimulatorConfig)
# take Drake's field names.
#
#   sono-drake run --scenario_file diagrams/scan.yaml --scenario_name scan --out out/scan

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
  probe: {resolution_hint: 0.010}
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
