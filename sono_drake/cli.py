"""sono-drake: robotic ultrasound navigation with an anatomical scene-graph world
model, simulated in Drake.

Subcommands (each has --help):
  cohort            write the synthetic cohort (NIfTI label maps + cohort.json)
  anatomy-info      per-node voxels, volume, centroid and bbox of a label map
  anatomy-preview   axial/sagittal/coronal slices + skin surface as a PNG
  view              the anatomical scene graph at one probe pose (PNG + JSON)
  dataset           target views, probe trajectories and SG-pose samples
  train             train the scene-graph world model (also under torchrun)
  finetune          fine-tune a trained model on its own rollouts (as planned)
  eval-prediction   scene-graph prediction accuracy (paper Table I protocol)
  eval-navigation   closed-loop navigation (paper Table II protocol)
  run               one Drake scenario (default: a closed-loop navigation trial)
  trials            phantom trials: many closed-loop Drake navigation trials
  inspect           topics, metadata and traces of an MCAP log

Each subcommand lives in ``sono_drake/commands/<module>.py`` with two functions,
``add_arguments(parser)`` and ``main(args) -> int``; modules are imported only when
their subcommand runs, so `sono-drake --help` stays fast (no torch / Drake import).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from sono_drake.errors import SonoDrakeError

# subcommand -> (module under sono_drake.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "cohort": ("cohort", "write the synthetic cohort (NIfTI label maps)"),
    "anatomy-info": ("anatomy_info", "report the schema nodes of a label map"),
    "anatomy-preview": ("anatomy_preview", "slices + skin picture of a label map"),
    "view": ("view", "scene graph at one probe pose (PNG + JSON)"),
    "dataset": ("dataset", "target views, trajectories and SG-pose samples"),
    "train": ("train", "train the scene-graph world model"),
    "finetune": ("finetune", "fine-tune a trained model on its own rollouts"),
    "eval-prediction": ("eval_prediction", "prediction accuracy (paper Table I)"),
    "eval-navigation": ("eval_navigation", "closed-loop navigation (paper Table II)"),
    "run": ("run", "run one Drake scenario (default: a closed-loop navigation trial)"),
    "trials": ("trials", "phantom trials: many closed-loop Drake navigation trials"),
    "inspect": ("inspect_log", "topics, metadata and traces of an MCAP log"),
}

# Kept as the name commands already raise; the whole project shares one base class.
UserError = SonoDrakeError


def _load(module_name: str):
    return importlib.import_module(f"sono_drake.commands.{module_name}")


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sono-drake",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run `sono-drake <subcommand> --help` for the options of each.",
    )
    sub = parser.add_subparsers(dest="command", metavar="<subcommand>")
    # Only the requested subcommand's module is imported.
    requested = next((a for a in argv if not a.startswith("-")), None)
    for name, (module_name, help_text) in COMMANDS.items():
        if name == requested:
            module = _load(module_name)
            doc = (module.__doc__ or help_text).strip()
            p = sub.add_parser(
                name,
                help=help_text,
                description=doc,
                formatter_class=argparse.RawDescriptionHelpFormatter,
            )
            module.add_arguments(p)
            p.set_defaults(_module=module)
        else:
            sub.add_parser(name, help=help_text)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "_module", None):
        parser.print_help()
        return 0 if args.command is None else 2
    try:
        return int(args._module.main(args) or 0)
    except SonoDrakeError as error:
        message = " ".join(str(error).split())  # always one line
        print(f"sono-drake {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sono-drake {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `sono-drake anatomy-info X | head`
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error at exit
        return 0


if __name__ == "__main__":
    sys.exit(main())
