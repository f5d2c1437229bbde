"""`wag-plan compare`: paired success counts and the exact sign test, only on the same episodes."""

import json
import math
from pathlib import Path

import pytest

from wag_plan.cli import main
from wag_plan.evaluation.report.compare import compare, sign_test_p_value


def _results(path: Path, successes: list[bool], start_x: float = 100.0) -> Path:
    records = [{"seed": 0, "index": i, "start_row": 10 * i, "goal_row": 10 * i + 25,
                "start_state": [start_x, 200.0, 0.5], "success": ok} for i, ok in enumerate(successes)]
    path.mkdir(parents=True, exist_ok=True)
    (path / "results.json").write_text(json.dumps({"kind": "wag_plan_evaluation", "records": records}))
    return path


def test_sign_test_matches_the_binomial_tails() -> None:
    assert sign_test_p_value(0, 0) == 1.0
    assert sign_test_p_value(3, 3) == 1.0
    assert sign_test_p_value(14, 4) == pytest.approx(2 * sum(math.comb(18, i) for i in range(5)) / 2 ** 18)
    assert sign_test_p_value(14, 4) == sign_test_p_value(4, 14)
    assert sign_test_p_value(10, 0) == pytest.approx(2 / 2 ** 10)


def test_compare_counts_the_discordant_episodes(tmp_path: Path, capsys) -> None:
    a = _results(tmp_path / "a", [True, True, True, False, True, False])
    b = _results(tmp_path / "b", [True, False, False, False, True, True])
    c = compare(a, b / "results.json")
    assert (c.episodes, c.successes_a, c.successes_b, c.only_a, c.only_b) == (6, 4, 3, 2, 1)
    assert c.p_value == pytest.approx(1.0)
    assert main(["compare", str(a), str(b)]) == 0
    assert "A alone solved 2, B alone 1 of 6 paired episodes" in capsys.readouterr().out


def test_compare_refuses_other_episodes_and_other_files(tmp_path: Path, capsys) -> None:
    a = _results(tmp_path / "a", [True, False])
    other_trajectories = _results(tmp_path / "b", [True, False], start_x=300.0)  # same rows, other starts
    with pytest.raises(ValueError, match="hold different episodes"):
        compare(a, other_trajectories)
    (tmp_path / "x.json").write_text(json.dumps({"kind": "something else"}))
    assert main(["compare", str(a), str(tmp_path / "x.json")]) == 2
    assert "not a `wag-plan evaluate` results file" in capsys.readouterr().err
    assert main(["compare", str(a), str(tmp_path / "missing")]) == 2
