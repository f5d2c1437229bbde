"""The `wag-plan` command line: the pipeline's stages, and the research probes under `wag-plan lab`.

Each command lives in its own module that exposes ``register(subparsers)``; this file only
collects them, so adding a command never touches another one. ``wag-plan --help`` lists the
pipeline a user runs (data, encoder, world model, evaluation, reproduce); the probes and
experiments that answer research questions about it are ``wag-plan lab NAME``. A probe's old
top-level name (``wag-plan check-exploitation``) exits 2 naming its new place.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys
from collections.abc import Sequence

# Modules that define the pipeline's commands, in the order `wag-plan --help` lists them.
PIPELINE_MODULES: tuple[str, ...] = (
    "wag_plan.data.cli",  # collect, derive, import-zarr, data-stats
    "wag_plan.encoders.cli",  # train-encoder, encoder-report, encode
    "wag_plan.training.command",  # train
    "wag_plan.proposal.training",  # train-proposal
    "wag_plan.evaluation.cli",  # export-episodes, evaluate
    "wag_plan.evaluation.report.compare",  # compare
    "wag_plan.harvest.cli",  # plan-elites
    "wag_plan.reproduce",  # reproduce
)

# Modules that define the `wag-plan lab` commands, in the order `wag-plan lab --help` lists them.
LAB_MODULES: tuple[str, ...] = (
    "wag_plan.lab.exploitation",  # check-exploitation
    "wag_plan.lab.probe_predictor",  # probe-predictor
    "wag_plan.lab.cost_trace",  # plot-costs
    "wag_plan.lab.pose_fit",  # fit-pose-readout
    "wag_plan.lab.labels",  # label-proposal, label-fit
    "wag_plan.lab.aggregate",  # aggregate
    "wag_plan.lab.expert_eval",  # expert-eval
)

LAB = "lab"


def _register(subparsers: argparse._SubParsersAction, modules: tuple[str, ...]) -> None:
    for module_name in modules:
        importlib.import_module(module_name).register(subparsers)


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The sub-command parsers of ``parser`` by name, in the order its --help lists them."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wag-plan",
        description="World-as-Graph planning on PushT: collect data, train the encoder "
        "and the world model, and evaluate planning success. Research probes: `wag-plan lab --help`.",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    _register(commands, PIPELINE_MODULES)
    lab = commands.add_parser(LAB, help="research probes and experiments",
                              description="Research probes and experiments on the pipeline's models "
                              "(wag_plan/lab/): `wag-plan lab NAME --help` for each.")
    _register(lab.add_subparsers(dest="lab_command", metavar="LAB_COMMAND"), LAB_MODULES)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    lab = subcommands(parser)[LAB]
    if argv and argv[0] in subcommands(lab):
        print(f"wag-plan {argv[0]} moved: run `wag-plan {LAB} {argv[0]}`", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if args.command == LAB and getattr(args, "lab_command", None) is None:
        lab.print_help()
        return 2
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    name = f"{LAB} {args.lab_command}" if args.command == LAB else args.command
    try:
        result = args.func(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"wag-plan {name}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        if err.errno != errno.ENOSPC:
            raise
        # A full disk: the atomic writes left no half-written file; say so rather than a traceback.
        print(f"wag-plan {name}: error: {err.strerror}", file=sys.stderr)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
