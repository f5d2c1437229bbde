"""`wag-plan compare`: paired success counts and the exact sign test, only on the same episodes."""

import json
import math
from pathlib import Path

import pytest

from wag_plan.cli import main
from wag_plan.evaluation.report.compare import compare, sign_test_p_value
from wag_plan.evaluation.report.summary import DIFFICULTY_BINS, by_difficulty, difficulty_bin, format_difficulty


def _results(path: Path, successes: list[bool], start_x: float = 100.0, seed: int = 0) -> Path:
    records = [{"seed": seed, "index": i, "start_row": 10 * i, "goal_row": 10 * i + 25,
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


def test_compare_pools_other_seeds_into_one_test_and_refuses_an_episode_twice(tmp_path: Path, capsys) -> None:
    a0, b0 = _results(tmp_path / "a0", [True, False, True]), _results(tmp_path / "b0", [False, True, True])
    a3, b3 = _results(tmp_path / "a3", [True, True], seed=3), _results(tmp_path / "b3", [False, False], seed=3)
    c = compare([a0, a3], [b0, b3])
    assert compare(str(a0), str(b0)).episodes == 3  # one path given as a str is one file, not characters
    assert (c.episodes, c.successes_a, c.successes_b, c.only_a, c.only_b) == (5, 4, 2, 3, 1)
    assert c.p_value == pytest.approx(sign_test_p_value(3, 1))
    assert main(["compare", str(a0), str(b0), "--also", str(a3), str(b3)]) == 0
    out = capsys.readouterr().out
    assert f"A {a0} + {a3}: 4 of 5 solved" in out and "A alone solved 3, B alone 1 of 5 paired episodes" in out
    with pytest.raises(ValueError, match="episodes already pooled"):
        compare([a0, a0], [b0, b3])
    with pytest.raises(ValueError, match="hold different episodes"):
        compare([a0, a3], [b0])


def _record(block_move_px: float, success: bool) -> dict:
    start = [100.0, 100.0, 250.0, 250.0, 0.3]
    goal = [400.0, 400.0, 250.0 + 0.6 * block_move_px, 250.0 - 0.8 * block_move_px, 2.0]  # agent far: ignored
    return {"seed": 0, "index": 0, "start_row": 0, "goal_row": 25, "start_state": start, "goal_state": goal,
            "success": success}


def test_goal_difficulty_bins_partition_the_episodes_at_fixed_edges() -> None:
    assert [difficulty_bin(d) for d in (0.0, 19.99, 20.0, 60.0, 60.01, 300.0)] == \
        [DIFFICULTY_BINS[0], DIFFICULTY_BINS[0], DIFFICULTY_BINS[1], DIFFICULTY_BINS[1], DIFFICULTY_BINS[2],
         DIFFICULTY_BINS[2]]
    rng = __import__("numpy").random.default_rng(0)
    records = [_record(float(d), bool(ok)) for d, ok in zip(rng.uniform(0, 150, 40), rng.random(40) < 0.5)]
    split = by_difficulty(records)
    assert list(split) == list(DIFFICULTY_BINS)
    assert sum(c["episodes"] for c in split.values()) == 40
    assert sum(c["successes"] for c in split.values()) == sum(r["success"] for r in records)
    assert split == by_difficulty(list(reversed(records)))  # order does not matter
    moved = [math.hypot(r["goal_state"][2] - r["start_state"][2], r["goal_state"][3] - r["start_state"][3])
             for r in records]
    assert split[DIFFICULTY_BINS[0]]["episodes"] == sum(d < 20 for d in moved)
    assert split[DIFFICULTY_BINS[2]]["episodes"] == sum(d > 60 for d in moved)
    empty = by_difficulty([_record(100.0, True)])
    assert empty[DIFFICULTY_BINS[0]] == {"episodes": 0, "successes": 0, "success_rate": None}
    assert "block > 60 px 1/1 (100%)" in format_difficulty(empty)


def test_compare_splits_the_paired_counts_by_goal_difficulty(tmp_path: Path, capsys) -> None:
    def write(path: Path, successes: list[bool]) -> Path:
        records = [{**_record(move, ok), "index": i} for i, (move, ok) in enumerate(zip((5.0, 30.0, 90.0, 95.0), successes))]
        path.mkdir()
        (path / "results.json").write_text(json.dumps({"kind": "wag_plan_evaluation", "records": records}))
        return path

    a, b = write(tmp_path / "a", [True, True, False, True]), write(tmp_path / "b", [True, False, True, True])
    c = compare(a, b)
    assert c.by_difficulty == {DIFFICULTY_BINS[0]: (1, 1, 1), DIFFICULTY_BINS[1]: (1, 1, 0),
                               DIFFICULTY_BINS[2]: (2, 1, 2)}
    assert main(["compare", str(a), str(b)]) == 0
    assert "block > 60 px 1 / 2 of 2" in capsys.readouterr().out
