"""Per-episode records, per-seed and overall summaries, and the printed table."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX, angle_distance, goal_errors
from wag_plan.evaluation.episodes import observation_state
from wag_plan.evaluation.loop import SeedOutcome


def _r(x: float, nd: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


FAILURE_CLASSES: tuple[str, ...] = ("success", "block never moved", "block placed, agent off",
                                     "agent placed, block off", "both near, joint error too big", "both off")
# The block "moved" once its pose differs from the start by more than this (px / rad): sub-pixel
# drift from contact solver noise is not a push.
_MOVED_PX, _MOVED_RAD = 1.0, 0.02
# Goal difficulty: how far the block's goal position lies from its start (px), in fixed bins so that
# rates stay comparable across datasets and runs (the predictor issue's thresholds).
DIFFICULTY_EDGES_PX: tuple[float, float] = (20.0, 60.0)
DIFFICULTY_BINS: tuple[str, ...] = ("block < 20 px", "block 20-60 px", "block > 60 px")


def failure_class(states: np.ndarray, goal: np.ndarray, success: bool) -> str:
    """Why an episode failed, from its observed states (T+1, 7) and goal (7,): one of FAILURE_CLASSES.

    The success criterion joins agent and block position errors in one 20 px norm; apart, each is
    "placed" when within 20 px (the block also within pi/9), judged at the last step.
    """
    if success:
        return FAILURE_CLASSES[0]
    start, final = states[0], states[-1]
    moved = np.hypot(*(states[:, 2:4] - start[2:4]).T).max() > _MOVED_PX or \
        angle_distance(states[:, 4], start[4]).max() > _MOVED_RAD
    if not moved:
        return FAILURE_CLASSES[1]
    agent_ok = float(np.hypot(*(final[0:2] - goal[0:2]))) < SUCCESS_POS_PX
    block_ok = float(np.hypot(*(final[2:4] - goal[2:4]))) < SUCCESS_POS_PX and \
        float(angle_distance(final[4], goal[4])) < SUCCESS_ANGLE_RAD
    if block_ok and agent_ok:
        return FAILURE_CLASSES[4]
    if block_ok:
        return FAILURE_CLASSES[2]
    return FAILURE_CLASSES[3] if agent_ok else FAILURE_CLASSES[5]


def block_goal_distance(record: dict[str, Any]) -> float:
    """How far the block's goal position lies from its start position (px), from a record's poses."""
    start, goal = record["start_state"], record["goal_state"]
    return float(math.hypot(goal[2] - start[2], goal[3] - start[3]))


def difficulty_bin(distance_px: float) -> str:
    """The DIFFICULTY_BINS name of a block start-to-goal distance: [0, 20), [20, 60], (60, inf)."""
    low, high = DIFFICULTY_EDGES_PX
    return DIFFICULTY_BINS[0] if distance_px < low else DIFFICULTY_BINS[1] if distance_px <= high else DIFFICULTY_BINS[2]


def by_difficulty(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Episodes, successes and success rate per DIFFICULTY_BINS bin; the bins partition ``records``."""
    out = {name: {"episodes": 0, "successes": 0} for name in DIFFICULTY_BINS}
    for r in records:
        cell = out[difficulty_bin(block_goal_distance(r))]
        cell["episodes"] += 1
        cell["successes"] += int(bool(r["success"]))
    for cell in out.values():
        cell["success_rate"] = cell["successes"] / cell["episodes"] if cell["episodes"] else None
    return out


def episode_records(outcome: SeedOutcome) -> list[dict[str, Any]]:
    """One JSON record per episode: where it started, its goal, when it succeeded, its final errors."""
    records = []
    for ep, tr in zip(outcome.episodes, outcome.traces):
        start = observation_state(ep.start_sim)
        dist, ang = goal_errors(start, ep.goal_state)
        records.append({
            "seed": ep.seed, "index": ep.index, "episode": ep.episode, "step": ep.step,
            "start_row": ep.start_row, "goal_row": ep.goal_row,
            "start_state": [_r(v) for v in start[:5]], "goal_state": [_r(v) for v in ep.goal_state[:5]],
            "start_goal_distance_px": _r(float(dist)), "start_goal_angle_rad": _r(float(ang)),
            "goal_replay_deviation": _r(ep.goal_deviation, 6),
            "success": tr.success_step is not None, "success_step": tr.success_step,
            "trivial": tr.success_step == 0, "steps": len(tr.actions),
            "final_pos_error_px": _r(tr.pos_error), "final_angle_error_rad": _r(tr.angle_error),
            "min_pos_error_px": _r(tr.min_pos_error),
            "actions_outside_space": int(tr.actions_outside_space),
            "final_state": [_r(v) for v in np.asarray(tr.state[-1])[:5]],
            "outcome": failure_class(np.asarray(tr.state), ep.goal_state, tr.success_step is not None),
        })
    return records


def seed_summary(seed: int, outcome: SeedOutcome) -> dict[str, Any]:
    """The per-seed result (saved on its own so that an interrupted run resumes per seed)."""
    records = episode_records(outcome)
    successes = sum(r["success"] for r in records)
    return {
        "seed": int(seed), "episodes": len(records), "successes": int(successes),
        "success_rate": successes / max(1, len(records)),
        "trivial": int(sum(r["trivial"] for r in records)),
        "plan_seconds": float(sum(outcome.plan_seconds)), "plan_calls": len(outcome.plan_seconds),
        "episode_plans": int(sum(outcome.plans_per_call)), "wall_time_s": float(outcome.wall_seconds),
        # Executed steps whose action the agent sent outside the env's space Box(-1, 1) (clipped).
        "actions_outside_space": int(sum(r["actions_outside_space"] for r in records)),
        "records": records,
    }


def overall_summary(seeds: Sequence[dict[str, Any]], header: dict[str, Any], wall_time_s: float) -> dict[str, Any]:
    """The results.json body: header (model, planner, budgets, configs) + aggregates + records."""
    rates = np.array([s["success_rate"] for s in seeds])
    records = [r for s in seeds for r in s["records"]]
    plan_s = sum(s["plan_seconds"] for s in seeds)
    n_plans = sum(s["episode_plans"] for s in seeds)
    n_calls = sum(s["plan_calls"] for s in seeds)
    deviation = [r["goal_replay_deviation"] for r in records]
    devices = sorted({s["device"] for s in seeds if s.get("device")})
    # Seeds resumed from a run made before the env clipped carry no count: the total is then unknown.
    outside = [s.get("actions_outside_space") for s in seeds]

    def mean_of(key: str) -> float | None:
        vals = [r[key] for r in records if r[key] is not None]
        return _r(float(np.mean(vals))) if vals else None

    return {
        **header,
        "mean_success_rate": float(rates.mean()) if len(rates) else None,
        # Population std over seeds (ddof = 0), as the published tables report it.
        "std_success_rate": float(rates.std()) if len(rates) else None,
        "episodes": len(records),
        "successes": int(sum(s["successes"] for s in seeds)),
        "trivial_episodes": int(sum(s["trivial"] for s in seeds)),
        "mean_final_pos_error_px": mean_of("final_pos_error_px"),
        "mean_final_angle_error_rad": mean_of("final_angle_error_rad"),
        "goal_distance_px": _r(float(np.median([r["start_goal_distance_px"] for r in records]))) if records else None,
        "goal_replay_max_deviation": _r(max(deviation), 6) if deviation else None,
        "seconds_per_plan": plan_s / n_plans if n_plans else 0.0,
        "seconds_per_batched_plan": plan_s / n_calls if n_calls else 0.0,
        # Seeds resumed from a run on another device: the pooled timings mix devices.
        "timing_devices": devices,
        "plan_calls": n_calls, "episode_plans": n_plans,
        "wall_time_s": float(wall_time_s),
        "seeds_wall_time_s": float(sum(s["wall_time_s"] for s in seeds)),
        "outcomes": {name: sum(r.get("outcome") == name for r in records) for name in FAILURE_CLASSES},
        # Records of hand-made or very old results may lack the poses: no split rather than a partial one.
        "by_difficulty": by_difficulty(records) if all("goal_state" in r and "start_state" in r for r in records)
        else None,
        "actions_outside_space": int(sum(outside)) if seeds and None not in outside else None,
        "seeds": [{k: s[k] for k in ("seed", "episodes", "successes", "success_rate", "trivial",
                                     "plan_seconds", "episode_plans", "wall_time_s", "device",
                                     "cost_over_iterations", "actions_outside_space")
                   if k in s} for s in seeds],
        "records": records,
    }


def format_table(summary: dict[str, Any]) -> str:
    """The human-readable report printed after the run."""
    lines = [f"{'seed':>6} {'episodes':>9} {'successes':>10} {'success rate':>13} {'s/plan':>8}"]
    for s in summary["seeds"]:
        per_plan = s["plan_seconds"] / s["episode_plans"] if s["episode_plans"] else 0.0
        lines.append(f"{s['seed']:>6} {s['episodes']:>9} {s['successes']:>10} {100 * s['success_rate']:>12.1f}% "
                     f"{per_plan:>8.3f}")
    n_seeds = len(summary["seeds"])
    lines += [
        f"mean over {n_seeds} seed(s): {100 * summary['mean_success_rate']:.1f}% "
        f"+- {100 * summary['std_success_rate']:.1f}% (std over seeds)",
        f"mean final errors: position {_fmt(summary['mean_final_pos_error_px'], 1)} px (agent + block), "
        f"angle {_fmt(summary['mean_final_angle_error_rad'], 3)} rad",
        f"median start-to-goal distance: {_fmt(summary['goal_distance_px'], 1)} px (agent + block joint); "
        f"{summary['trivial_episodes']} episode(s) started at the goal",
        f"goal replay from the start snapshot: max deviation from the recorded goal "
        f"{_fmt(summary['goal_replay_max_deviation'], 4)} (px / rad)",
        f"seconds per plan: {summary['seconds_per_plan']:.3f} per episode "
        f"({summary['seconds_per_batched_plan']:.2f} s per batched plan call)"
        + (f"; MIXED: seeds ran on {', '.join(summary['timing_devices'])} (per-seed s/plan above)"
           if len(summary.get("timing_devices", [])) > 1 else ""),
        "outcomes: " + ", ".join(f"{name} {count}" for name, count in summary.get("outcomes", {}).items()),
        "by goal difficulty: " + (format_difficulty(summary["by_difficulty"]) if summary.get("by_difficulty")
                                  else "n/a (records without start and goal poses)"),
        f"executed actions outside the action space Box(-1, 1) (clipped by the env): "
        f"{_fmt_count(summary.get('actions_outside_space'))}",
        f"total wall time: {summary['wall_time_s']:.1f} s",
        one_line(summary),
    ]
    return "\n".join(lines)


def format_difficulty(split: dict[str, dict[str, Any]]) -> str:
    """``block < 20 px 5/6 (83%), ...``: successes per goal-difficulty bin."""
    return ", ".join(f"{name} {c['successes']}/{c['episodes']}"
                     + (f" ({100 * c['success_rate']:.0f}%)" if c["episodes"] else "") for name, c in split.items())


def _fmt(x: float | None, nd: int) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def _fmt_count(n: int | None) -> str:
    return "n/a (a seed resumed from a run that did not count them)" if n is None else str(n)


def one_line(summary: dict[str, Any]) -> str:
    seeds = " ".join(str(s["seed"]) for s in summary["seeds"])
    return (f"summary: model={summary['model']} planner={summary['planner']} "
            f"({summary['planner_budget']}): {100 * summary['mean_success_rate']:.1f}% "
            f"+- {100 * summary['std_success_rate']:.1f}% success over seeds {seeds} "
            f"({summary['episodes']} episodes, median goal distance {_fmt(summary['goal_distance_px'], 1)} px, "
            f"{summary['seconds_per_plan']:.3f} s/plan, {summary['wall_time_s']:.0f} s)")
