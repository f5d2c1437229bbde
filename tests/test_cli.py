"""The `wag-plan` command line: the pipeline's commands at the top, the research probes under `lab`."""

from __future__ import annotations

import re

import pytest

from wag_plan.cli import LAB, build_parser, main, subcommands

PIPELINE = ["collect", "derive", "import-zarr", "data-stats", "train-encoder", "encoder-report", "encode", "train",
            "train-proposal", "export-episodes", "evaluate", "compare", "plan-elites",
            "reproduce"]
LAB_COMMANDS = ["check-exploitation", "probe-predictor", "plot-costs", "fit-pose-readout", "label-proposal",
                "label-fit", "aggregate", "expert-eval"]


def _listed(help_text: str) -> list[str]:
    """The sub-command names a --help lists (argparse indents them by 4 under the positional)."""
    return re.findall(r"^    (\S+)", help_text, flags=re.MULTILINE)


def _help(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def test_top_level_help_lists_the_pipeline_then_lab(capsys):
    assert list(subcommands(build_parser())) == [*PIPELINE, LAB]
    text = _help(["--help"], capsys)
    assert _listed(text) == [*PIPELINE, LAB]
    assert "research probes and experiments" in text


def test_lab_help_lists_every_lab_command(capsys):
    assert list(subcommands(subcommands(build_parser())[LAB])) == LAB_COMMANDS
    assert _listed(_help([LAB, "--help"], capsys)) == LAB_COMMANDS


@pytest.mark.parametrize("name", LAB_COMMANDS)
def test_each_lab_command_has_its_help(name, capsys):
    text = _help([LAB, name, "--help"], capsys)
    assert text.startswith(f"usage: wag-plan lab {name} ")


@pytest.mark.parametrize("name", LAB_COMMANDS)
def test_an_old_top_level_name_says_where_it_moved(name, capsys):
    assert main([name, "--help"]) == 2
    assert capsys.readouterr().err.strip() == f"wag-plan {name} moved: run `wag-plan lab {name}`"


def test_no_command_or_no_lab_command_prints_the_help(capsys):
    assert main([]) == 2
    assert _listed(capsys.readouterr().out) == [*PIPELINE, LAB]
    assert main([LAB]) == 2
    assert _listed(capsys.readouterr().out) == LAB_COMMANDS


def test_a_lab_command_error_names_the_lab_command(capsys):
    assert main([LAB, "expert-eval", "--episodes", "0"]) == 2
    assert capsys.readouterr().err.startswith("wag-plan lab expert-eval: error: ")


def test_an_unknown_command_is_refused_by_argparse(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["no-such-command"])
    assert exit_info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
