"""An approach that lasts its time limit without contact fails safe in the Drake
loop: the scan scenario's 1 cm approach, given less time than it needs."""

from __future__ import annotations

import numpy as np

from sono_drake.control.hybrid_force_position import Mode, SafetyEvent
from sono_drake.sim.diagram import build_scan_diagram
from sono_drake.sim.run import simulate
from sono_drake.sim.scenario import DIAGRAMS_DIR, load_scenario


def test_an_approach_out_of_time_holds_before_it_touches(default_volume, phantom_cache):
    # The scan approaches 1 cm at 3 cm/s (0.33 s at the least) and first touches
    # at about 0.48 s; at 0.35 s the probe is still about 2 mm above the skin.
    text = (
        "{simulation_duration: 1.0, controller: {safety: {approach_time_limit: 0.35}}}"
    )
    scenario = load_scenario(DIAGRAMS_DIR / "scan.yaml", "scan", text)
    scan = build_scan_diagram(scenario, cache_dir=phantom_cache, volume=default_volume)
    traces = simulate(scan, scenario)
    events = traces.column("safety_events").astype(int)
    mode = traces.column("mode").astype(int)
    failed = np.flatnonzero(events & SafetyEvent.APPROACH_FAILED)
    assert len(failed) > 0
    # At the limit (within one log period), not before, and holding from then on.
    first = traces.times[failed[0]]
    assert 0.35 <= first <= 0.35 + scenario.log_period + 1e-9
    assert np.all(mode[traces.times < 0.35] == Mode.APPROACH)
    assert np.all(mode[failed] == Mode.HOLD)
    # It never touched the skin, and the hold keeps it off.
    assert np.all(traces.face_contact == 0)
    assert events[-1] & SafetyEvent.APPROACH_FAILED
    assert not events[-1] & ~int(
        SafetyEvent.APPROACH_FAILED | SafetyEvent.TORQUE_SATURATION
    )
