"""`wag-plan lab expert-eval`: the success rate of the noise-free scripted expert.

The expert (wag_plan.expert) drives the noisy data collection; run noise-free from random
starts towards random target poses, its success rate is the ceiling the dataset's
demonstrations set, against which a planner's success reads.
"""

from __future__ import annotations

import argparse

from wag_plan.atomic_io import write_json_atomic


def _run(args: argparse.Namespace) -> int:
    from wag_plan.expert import ExpertConfig, evaluate_expert

    result = evaluate_expert(ExpertConfig(), episodes=args.episodes, seed=args.seed, max_steps=args.max_steps)
    if args.json:
        write_json_atomic(args.json, result.to_json())
    print(f"expert (noise-free): success {result.success_rate:.3f} over {result.episodes} episodes, "
          f"final error {result.mean_final_pos_error:.1f} px / {result.mean_final_angle_error:.3f} rad, "
          f"{result.mean_steps_to_success:.0f} steps to success")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("expert-eval", help="success rate of the noise-free scripted expert",
                              description="Run the expert from random starts towards random target poses.")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--json", help="write the result to this JSON file")
    p.set_defaults(func=_run)
