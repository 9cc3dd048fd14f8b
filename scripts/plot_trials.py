"""Draw trials.png for one or more `sono-drake trials` folders together.

Reads each folder's trials.json (rows only: nothing is re-run) and draws the
picture `sono-drake trials` writes (sono_drake/sim/trials_plot.py): executed path
and final error against each trial's start distance, and the successes' actions.
Several folders (e.g. the draws of seeds 0, 1 and 2) are drawn as one set; a
folder from before the picture existed gets one this way too.

  python scripts/plot_trials.py out/trials_s0 [out/trials_s1 ...] --out trials.png
      [--budget N]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sono_drake.sim.trials_plot import plot_trials


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("folders", nargs="+", type=Path, help="trials folders")
    parser.add_argument("--out", required=True, type=Path, help="the PNG to write")
    parser.add_argument(
        "--budget",
        type=int,
        default=None,
        help="actions per trial drawn (default: the first folder's, from its "
        "trials.json settings; 150 for one from before they recorded it)",
    )
    args = parser.parse_args(argv)
    rows, budgets = [], []
    for folder in args.folders:
        path = folder / "trials.json"
        try:
            result = json.loads(path.read_text())
            rows += result["trials"]
            budgets.append((result.get("settings") or {}).get("budget"))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            print(f"error: {path}: not a trials.json ({exc})", file=sys.stderr)
            return 2
    if len({b for b in budgets if b is not None}) > 1:
        print(f"warning: the folders' budgets differ: {budgets}", file=sys.stderr)
    budget = args.budget if args.budget is not None else budgets[0] or 150
    out = plot_trials({"trials": rows}, args.out, budget)
    print(f"wrote {out} ({len(rows)} trials from {len(args.folders)} folders)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
