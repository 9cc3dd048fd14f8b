"""Calibration of the phantom's stiffness: indentation at the force target vs modulus.

For each hydroelastic modulus, runs the ``--scenario-name`` scenario (default
``approach``: the probe settles at the force target on the default synthetic
phantom), prints that force target, and the mean indentation of the probe frame P
beyond the undeformed skin point while holding ("no hold within --duration" when
the run never held), so a scenario can pick ``phantom.hydroelastic_modulus`` for a
wanted tissue softness.  The last column is what the two limiting laws predict
from the first row: a fully paraboloidal contact indents as E^(-1/2), a patch that
has already spread across the whole elevation width as E^(-2/3).

  python scripts/calibrate_phantom.py [--moduli 4e5 2e5 1e5 5e4]
      [--scenario-name approach]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--moduli",
        type=float,
        nargs="+",
        default=[4.0e5, 2.0e5, 1.0e5, 5.0e4],
        help="hydroelastic moduli tried, Pa (default 4e5 2e5 1e5 5e4)",
    )
    parser.add_argument(
        "--scenario-file",
        "--scenario_file",
        dest="scenario_file",
        default=str(REPO / "diagrams" / "scan.yaml"),
    )
    parser.add_argument(
        "--scenario-name",
        "--scenario_name",
        dest="scenario_name",
        default="approach",
        help="a scan scenario of --scenario-file (default approach)",
    )
    parser.add_argument("--duration", type=float, default=3.0, help="simulated s")
    parser.add_argument(
        "--cache-dir", "--cache_dir", dest="cache_dir", help="phantom mesh cache"
    )
    args = parser.parse_args(argv)
    if not all(modulus > 0 for modulus in args.moduli):
        parser.error("--moduli must be > 0")
    if not args.duration > 0:
        parser.error("--duration must be > 0")

    from sono_drake.errors import SonoDrakeError
    from sono_drake.sim.diagram import build_scan_diagram
    from sono_drake.sim.run import simulate, summarize
    from sono_drake.sim.scenario import load_scenario, validate

    name = args.scenario_name
    scenarios = []
    try:
        for modulus in args.moduli:  # every modulus checked before the first run
            scenario = load_scenario(args.scenario_file, name)
            scenario.phantom.hydroelastic_modulus = modulus
            validate(scenario, name)
            scenarios.append(scenario)
    except (FileNotFoundError, ValueError, SonoDrakeError) as error:
        parser.error(str(error))
    print(f"force target {scenarios[0].controller.force_target:g} N ({name})")
    print("modulus_pa  force_n  indentation_mm  E^-1/2_mm  E^-2/3_mm")
    first = None
    for modulus, scenario in zip(args.moduli, scenarios, strict=True):
        scan = build_scan_diagram(scenario, cache_dir=args.cache_dir)
        traces = simulate(scan, scenario, duration=args.duration)
        force = summarize(traces, scan, scenario)["force"]
        if not force["hold_indentation_m"].get("samples"):
            print(f"{modulus:10.3g}  no hold within --duration", flush=True)
            continue
        depth_mm = 1e3 * force["hold_indentation_m"]["mean"]
        if first is None:
            first = (modulus, depth_mm)
        ratio = first[0] / modulus
        print(
            f"{modulus:10.3g}  {force['hold_n']['mean']:7.2f}  {depth_mm:14.1f}  "
            f"{first[1] * ratio**0.5:9.1f}  {first[1] * ratio ** (2 / 3):9.1f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
