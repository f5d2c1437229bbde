"""`wag-plan evaluate`'s options: the help's groups, the removed options' errors, and results
written before the removal still resuming and comparing."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from helpers_eval import write_tiny_checkpoint
from wag_plan.cli import main
from wag_plan.evaluation.removed import LAST_COMMIT, REMOVED_OPTIONS

FAST = ["--episodes", "3", "--samples", "8", "--elites", "2", "--iterations", "2", "--device", "cpu",
        "--threads", "1", "--no-progress"]
GROUPS = ("protocol:", "planner:", "model and cost:", "output:", "runtime:",
          "to be measured again on the new encoder and predictor:")
# The seed config (less the files' digests) that git f9f5d1d, the last commit with the removed
# options, fingerprinted for these runs on the tiny checkpoint (tests/golden: FAST, cem and mppi).
OLD_CONFIGS = Path(__file__).parent / "golden" / f"evaluate_fingerprint_{LAST_COMMIT}.json"


@pytest.fixture(scope="module")
def checkpoint(dataset, tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt"), dataset, models=("wag",))


def test_help_is_short_and_grouped_in_order(monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "80")  # what a pipe (`| wc -l`) gets
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    text = capsys.readouterr().out
    assert len(text.splitlines()) <= 70
    positions = [text.index(f"\n{title}\n") for title in GROUPS]
    assert positions == sorted(positions)
    for option in ("--refine-steps", "--refine-lr", "--precision", "--late-blocks", "cem-grad"):
        assert option not in text
    assert text.index("--ensemble") > positions[-1] and text.index("--cost ") > positions[-1]


@pytest.mark.parametrize("option", sorted(REMOVED_OPTIONS))
def test_a_removed_option_exits_2_naming_where_its_finding_is(option, capsys):
    flag, *value = option.split()
    for argv in ([flag, *(value or ["1"])], [f"{flag}={value[0] if value else '1'}"]):
        with pytest.raises(SystemExit) as exit_:
            main(["evaluate", *argv])
        assert exit_.value.code == 2
        err = capsys.readouterr().err
        section = REMOVED_OPTIONS[option][1]
        assert f"{option} was removed" in err and f'docs/EXPERIMENTS.md, "{section}"' in err
        assert f"git {LAST_COMMIT}" in err
    section_titles = [line for line in (Path(__file__).parents[1] / "docs" / "EXPERIMENTS.md").read_text().splitlines()
                      if line.startswith("## ")]
    assert any(title.startswith(f"## {section}") for title in section_titles)


def test_no_abbreviation_reaches_another_option(capsys):
    for abbreviation in ("--prec", "--late", "--refine", "--sample"):
        with pytest.raises(SystemExit) as exit_:
            main(["evaluate", abbreviation, "1"])
        assert exit_.value.code == 2 and "unrecognized arguments" in capsys.readouterr().err


def test_the_python_api_refuses_a_removed_planner():
    from wag_plan.evaluation import EvaluateOptions

    with pytest.raises(ValueError, match="--planner cem-grad was removed"):
        EvaluateOptions(planner="cem-grad")


@pytest.mark.parametrize("planner", ["cem", "mppi"])
def test_results_written_before_the_removal_keep_their_fingerprint(planner, checkpoint, tmp_path):
    """The refinement's settings and the rollout precision are still recorded at the values every
    result had, so result folders of the old code resume instead of being refused."""
    out = tmp_path / planner
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--planner", planner,
                 "--out", str(out), *FAST]) == 0
    config = json.loads((out / "seeds" / "seed_0.json").read_text())["config"]
    config.pop("files")
    # The tiny checkpoint's state encoder has had metric slots since f9f5d1d (the pose encoder's
    # layout), so its cost records slot_scale, as results of a metric encoder did then.
    assert config["cost"].pop("slot_scale") > 0 and config["cost"].pop("slot_scale_note")
    assert config == json.loads(OLD_CONFIGS.read_text())[planner]


def test_compare_reads_results_of_a_removed_option(checkpoint, tmp_path, capsys):
    new = tmp_path / "new"
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(checkpoint), "--out", str(new), *FAST]) == 0
    old = tmp_path / "old"
    shutil.copytree(new, old)
    results = json.loads((old / "results.json").read_text())
    # As a cem-grad run in bfloat16 recorded them before the options went.
    results.update(planner="cem-grad", rollout_precision="bfloat16",
                   planner_config={**results["planner_config"], "refine_steps": 3})
    solved = results["records"][0]["success"]
    results["records"][0]["success"] = not solved  # one discordant episode, so the pairing shows
    (old / "results.json").write_text(json.dumps(results))
    capsys.readouterr()
    assert main(["compare", str(old), str(new)]) == 0
    split = "A alone solved 0, B alone 1" if solved else "A alone solved 1, B alone 0"
    assert f"{split} of 3 paired episodes" in capsys.readouterr().out


def test_every_model_and_lower_bound_has_a_builder():
    from wag_plan.evaluation.agents.build import BY_MODEL, LOWER_BOUNDS
    from wag_plan.evaluation.config import MODEL_FREE_PLANNERS, MODEL_NAMES

    assert set(BY_MODEL) == set(MODEL_NAMES) and set(LOWER_BOUNDS) == set(MODEL_FREE_PLANNERS)
