"""How the collect expert's settings change its data: contact fraction and non-trivial goals, side by side.

    python benchmarks/expert_contact.py --episodes 60 [--workers 2] [--json FILE]

Runs the same noisy collect episodes (train split, seed 0, the first N indices,
no dataset written) under the previous expert settings, single changes of
them and the current ``COLLECT_EXPERT``, and prints per variant the fraction
of steps with agent-block contact and of 25-step windows in which the block
moves >= 20 px or turns >= pi/9 (what `wag-plan data-stats` measures on a
dataset), plus the noise-free expert's success rate (`wag-plan lab expert-eval`, 50
episodes) for the same structural settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from multiprocessing import Pool

import numpy as np

from wag_plan.data.collect import CollectConfig, run_episode
from wag_plan.data.stats import GOAL_OFFSET, nontrivial_goals
from wag_plan.data.windows import window_starts
from wag_plan.expert import COLLECT_EXPERT, ExpertConfig, evaluate_expert

# The settings before the contact retune (README, Data), then one change at a time, then today's.
PREVIOUS = dict(push_horizon=20, travel_weight=3.0, standoff_px=2.0, arrive_px=10.0, clearance_px=17.0,
                detour_prob=0.03, random_segment_prob=0.03)
VARIANTS: dict[str, dict[str, float]] = {
    "previous": PREVIOUS,
    "previous, push_horizon 30": {**PREVIOUS, "push_horizon": 30},
    "previous, travel_weight 6": {**PREVIOUS, "travel_weight": 6.0},
    "previous, standoff 0 / arrive 6": {**PREVIOUS, "standoff_px": 0.0, "arrive_px": 6.0},
    "previous, detours 1%": {**PREVIOUS, "detour_prob": 0.01, "random_segment_prob": 0.01},
    "current": {},
}
NOISE_FIELDS = ("action_noise_px", "push_angle_noise", "detour_prob", "random_segment_prob", "candidate_dropout")


def _episode(job: tuple[str, int]) -> tuple[str, float, float]:
    name, index = job
    expert = dataclasses.replace(COLLECT_EXPERT, **VARIANTS[name])
    rows = run_episode(CollectConfig(episodes=1, val_episodes=0, expert=expert), "train", index)
    state = rows["state"].astype(np.float64)
    starts = window_starts(np.array([len(state)]), GOAL_OFFSET + 1, 1)
    nontrivial = float(nontrivial_goals(state[starts], state[starts + GOAL_OFFSET]).mean())
    return name, float((rows["contacts"] > 0).mean()), nontrivial


def _noise_free_success(name: str) -> tuple[str, float]:
    structural = {k: v for k, v in VARIANTS[name].items() if k not in NOISE_FIELDS}
    return name, evaluate_expert(ExpertConfig(**structural), episodes=50).success_rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=60, help="noisy episodes per variant")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args()
    with Pool(args.workers) as pool:
        episodes = pool.map(_episode, [(name, i) for name in VARIANTS for i in range(args.episodes)])
        success = dict(pool.map(_noise_free_success, list(VARIANTS)))
    figures = {}
    print(f"{'variant':34s} contact  non-trivial  noise-free success   ({args.episodes} episodes each)")
    for name in VARIANTS:
        rows = np.array([r[1:] for r in episodes if r[0] == name])
        figures[name] = {"contact_fraction": float(rows[:, 0].mean()),
                         "nontrivial_window_fraction": float(rows[:, 1].mean()),
                         "noise_free_success": success[name]}
        f = figures[name]
        print(f"{name:34s} {f['contact_fraction']:.3f}    {f['nontrivial_window_fraction']:.3f}        "
              f"{f['noise_free_success']:.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"episodes": args.episodes, "variants": figures}, fh, indent=2)


if __name__ == "__main__":
    main()
