"""Options of ``wag-plan evaluate`` that were measured to give nothing and were removed.

Each keeps an error that says it was removed, what was measured and where the finding is
(docs/EXPERIMENTS.md, with the last commit where its code lived), so that a command that
used one fails loudly instead of running something else.
"""

from __future__ import annotations

import argparse
from typing import Any

# The last commit with the removed options' code: `git checkout` it to run them.
LAST_COMMIT = "f9f5d1d"

_PLANNERS_SECTION = "Planners beyond the published CEM"
_GRAD = "CEM + gradient refinement through the world model"
# option (or "--planner NAME") -> (what was measured, docs/EXPERIMENTS.md section)
REMOVED_OPTIONS: dict[str, tuple[str, str]] = {
    "--planner cem-grad": (f"{_GRAD}: 8% against CEM's 10% on seed 9 (planners.GradientRefinement stays in "
                           "the planners library)", _PLANNERS_SECTION),
    "--planner cem-policy-grad": (f"{_GRAD} from the proposal policy: 16% against cem-policy's 26% on seed 9",
                                  _PLANNERS_SECTION),
    "--refine-steps": (f"an option of the removed -grad planners ({_GRAD})", _PLANNERS_SECTION),
    "--refine-lr": (f"an option of the removed -grad planners ({_GRAD})", _PLANNERS_SECTION),
    "--precision": ("bfloat16 rollouts ran 7-9x slower on CPUs without AMX and left success unchanged within "
                    "noise; rollouts are float32", "Predictor speed"),
    "--late-blocks": ("nil: 68% / 68% / 70% with 1 / 2 / 5 late blocks on seed 9; the default, 1, is built in",
                      "A policy that can close the loop"),
}
REMOVED_PLANNERS: tuple[str, ...] = tuple(k.split()[1] for k in REMOVED_OPTIONS if k.startswith("--planner "))
REMOVED_FLAGS: tuple[str, ...] = tuple(k for k in REMOVED_OPTIONS if not k.startswith("--planner "))


def removed_message(option: str) -> str:
    """The error for a removed option (``"--precision"``) or planner (``"--planner cem-grad"``)."""
    finding, section = REMOVED_OPTIONS[option]
    return (f"{option} was removed: {finding}; the finding is in docs/EXPERIMENTS.md, \"{section}\" (the code "
            f"lived until git {LAST_COMMIT})")


def check_planner_name(name: str) -> str:
    """``name`` unless it is a removed planner, which raises ValueError with its message."""
    if name in REMOVED_PLANNERS:
        raise ValueError(removed_message(f"--planner {name}"))
    return name


def planner_argument(name: str) -> str:
    """argparse ``type=`` for ``--planner``: a removed name exits 2 with its message."""
    try:
        return check_planner_name(name)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


class RemovedFlag(argparse.Action):
    """A hidden flag that exits 2 with its removal message, whatever value it is given."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs="?", default=argparse.SUPPRESS, help=argparse.SUPPRESS)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        parser.error(removed_message(self.option_strings[0]))


def add_removed_flags(parser: argparse.ArgumentParser) -> None:
    """Register every removed flag on ``parser`` (hidden from --help)."""
    for flag in REMOVED_FLAGS:
        parser.add_argument(flag, action=RemovedFlag, dest=f"removed_{flag[2:].replace('-', '_')}")
