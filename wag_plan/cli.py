"""The `wag-plan` command line: one sub-command per pipeline stage.

Each stage lives in its own module that exposes ``register(subparsers)``; this
file only collects them, so adding a command never touches another one.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# Modules that define sub-commands, in the order `--help` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "wag_plan.data.cli",
    "wag_plan.encoders.cli",
    "wag_plan.training.command",
    "wag_plan.model.probe",
    "wag_plan.proposal.training",
    "wag_plan.proposal.label_command",
    "wag_plan.evaluation.cli",
    "wag_plan.lab.exploitation",
    "wag_plan.lab.cost_trace",
    "wag_plan.evaluation.compare",
    "wag_plan.lab.pose_fit",
    "wag_plan.reproduce",
    "wag_plan.aggregate",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wag-plan",
        description="World-as-Graph planning on PushT: collect data, train the encoder "
        "and the world model, and evaluate planning success.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"wag-plan {args.command}: error: {err}", file=sys.stderr)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
