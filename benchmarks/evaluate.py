"""Time one batched latent plan at the protocol's budget and project `wag-plan evaluate --seeds 0 1 2`.

    python benchmarks/evaluate.py [--model wag|cjepa] [--iterations 3] [--threads 1]

Uses an UNTRAINED predictor of the default config (speed does not depend on the
weights) and the state encoder, on a synthetic batch of 50 problems; runs
``--iterations`` CEM iterations of 300 samples and extrapolates to 30
iterations x 6 batched plans (3 seeds x 2 plans per episode).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# Run as a script, this folder comes first on sys.path and its planners.py would shadow the package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from wag_plan.encoders import StateEncoder  # noqa: E402
from wag_plan.evaluation.agents.latent import LatentPlanningAgent  # noqa: E402
from wag_plan.evaluation.config import PlannerConfig, ProtocolConfig, RuntimeConfig  # noqa: E402
from wag_plan.evaluation.world_model.costs import LatentCost  # noqa: E402
from wag_plan.evaluation.world_model.latent_model import EncoderPredictorModel  # noqa: E402
from wag_plan.evaluation.agents.planning import make_planner  # noqa: E402
from wag_plan.evaluation.protocol import PlanRequest  # noqa: E402
from wag_plan.model import CJepaConfig, NormStats, WagConfig, build_predictor  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", choices=("wag", "cjepa"), default="wag")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--episodes", type=int, default=50)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    protocol = ProtocolConfig()
    predictor = build_predictor(WagConfig() if args.model == "wag" else CJepaConfig()).eval()
    stats = NormStats((0.0,) * 10, (0.2,) * 10, (256.0, 256.0, 0.0, 0.0), (100.0, 100.0, 50.0, 50.0))
    model = EncoderPredictorModel(StateEncoder(), predictor, stats, torch.device("cpu"))
    budget = PlannerConfig(iterations=args.iterations)
    agent = LatentPlanningAgent(model, lambda s: make_planner("cem", budget, s), LatentCost(), protocol,
                                RuntimeConfig())
    n, rng = args.episodes, np.random.default_rng(0)
    state = np.concatenate([rng.uniform(50, 450, (n, 3, 4)), rng.uniform(0, 6, (n, 3, 1)),
                            np.zeros((n, 3, 2))], axis=-1).astype(np.float32)
    req = PlanRequest(history_pixels=np.zeros((n, 3, 64, 64, 3), np.uint8),
                      history_proprio=state[..., [0, 1, 5, 6]].copy(),
                      history_actions=np.zeros((n, 2, 5, 2), np.float32),
                      goal_pixels=np.zeros((n, 64, 64, 3), np.uint8), goal_proprio=state[:, -1, [0, 1, 5, 6]].copy(),
                      problem_ids=np.arange(n), steps_left=np.full(n, 50), history_state=state,
                      goal_state=state[:, -1].copy())
    with torch.inference_mode():
        t = time.perf_counter()
        agent.plan(req, 0)
        dt = time.perf_counter() - t
    per_iter = dt / args.iterations
    projected = per_iter * 30 * 2 * 3
    print(f"{args.model}: {n} problems x 300 samples, {args.iterations} CEM iterations in {dt:.1f} s "
          f"({per_iter:.2f} s per iteration, threads={torch.get_num_threads()}); projected 3 seeds at 300/30/30: "
          f"{projected / 60:.1f} min ({projected / (n * 6):.2f} s per episode plan)")


if __name__ == "__main__":
    main()
