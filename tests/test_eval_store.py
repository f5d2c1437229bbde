"""The per-seed result files: resume only what the same configuration wrote, refuse the rest clearly."""

from __future__ import annotations

from pathlib import Path

import pytest

from wag_plan.evaluation.report.store import ResultStore

CONFIG = {"model": "wag", "planner": "cem"}


def test_a_finished_seed_is_resumed_by_the_same_configuration_only(tmp_path: Path) -> None:
    ResultStore(tmp_path, CONFIG).save_seed(0, {"seed": 0, "successes": 3})
    assert ResultStore(tmp_path, CONFIG).load_seed(0) == {"seed": 0, "successes": 3}
    assert ResultStore(tmp_path, CONFIG).load_seed(1) is None
    assert ResultStore(tmp_path, CONFIG, resume=False).load_seed(0) is None
    with pytest.raises(ValueError, match=r"another configuration \(differs in \['planner'\]\)"):
        ResultStore(tmp_path, {**CONFIG, "planner": "mppi"}).load_seed(0)


@pytest.mark.parametrize("content, message", [("{not json", "unreadable partial result"),
                                              ("[1, 2]", "is not a seed result"),
                                              ('{"fingerprint": "x"}', "is not a seed result")])
def test_a_damaged_seed_file_is_refused_with_what_to_do(tmp_path: Path, content: str, message: str) -> None:
    store = ResultStore(tmp_path, CONFIG)
    store.seed_path(0).parent.mkdir(parents=True)
    store.seed_path(0).write_text(content)
    with pytest.raises(ValueError, match=message) as err:
        store.load_seed(0)
    assert "--no-resume" in str(err.value)


def _seed_result(seed: int, device: str | None) -> dict:
    record = {"goal_replay_deviation": 0.0, "final_pos_error_px": 10.0, "final_angle_error_rad": 0.1,
              "start_goal_distance_px": 100.0, "outcome": "success"}
    result = {"seed": seed, "episodes": 1, "successes": 1, "success_rate": 1.0, "trivial": 0, "plan_seconds": 2.0,
              "episode_plans": 2, "plan_calls": 2, "wall_time_s": 3.0, "records": [record]}
    return result if device is None else {**result, "device": device}


def test_pooled_timings_say_when_resumed_seeds_ran_on_another_device() -> None:
    from wag_plan.evaluation.report.summary import format_table, overall_summary

    header = {"model": "wag", "planner": "cem", "planner_budget": "300/30/30"}
    same = overall_summary([_seed_result(0, "cpu"), _seed_result(1, "cpu")], header, 6.0)
    assert same["timing_devices"] == ["cpu"] and "MIXED" not in format_table(same)
    mixed = overall_summary([_seed_result(0, "cuda"), _seed_result(1, "cpu")], header, 6.0)
    assert mixed["timing_devices"] == ["cpu", "cuda"]
    assert [s["device"] for s in mixed["seeds"]] == ["cuda", "cpu"]
    assert "MIXED: seeds ran on cpu, cuda" in format_table(mixed)
    # A seed file written before devices were recorded pools without a claim either way.
    assert overall_summary([_seed_result(0, None)], header, 3.0)["timing_devices"] == []


def test_actions_outside_the_space_are_totalled_and_older_seeds_still_resume(tmp_path: Path) -> None:
    from wag_plan.evaluation.report.summary import format_table, overall_summary

    header = {"model": "wag", "planner": "cem", "planner_budget": "300/30/30"}
    counted = [{**_seed_result(0, "cpu"), "actions_outside_space": 3}, {**_seed_result(1, "cpu"),
                                                                        "actions_outside_space": 4}]
    summary = overall_summary(counted, header, 6.0)
    assert summary["actions_outside_space"] == 7 and [s["actions_outside_space"] for s in summary["seeds"]] == [3, 4]
    assert "(clipped by the env): 7" in format_table(summary)
    # A seed saved before the count existed (same configuration, so the same fingerprint) resumes;
    # the total is then unknown rather than an undercount.
    store = ResultStore(tmp_path, CONFIG)
    store.save_seed(0, _seed_result(0, "cpu"))
    resumed = ResultStore(tmp_path, CONFIG).load_seed(0)
    assert resumed is not None and "actions_outside_space" not in resumed
    mixed = overall_summary([resumed, counted[1]], header, 6.0)
    assert mixed["actions_outside_space"] is None
    assert "actions_outside_space" not in mixed["seeds"][0] and mixed["seeds"][1]["actions_outside_space"] == 4
    assert "(clipped by the env): n/a" in format_table(mixed)
