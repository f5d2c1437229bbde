"""`wag-plan plan-elites`: the elites of every CEM iteration at planning calls from a dataset's states."""

from __future__ import annotations

import argparse
from pathlib import Path

from wag_plan.device import apply_threads
from wag_plan.evaluation.config import LEARNED_MODELS, PlannerConfig, budget_from_flags
from wag_plan.harvest import elites as elites_module
from wag_plan.harvest.elites import EliteHarvestConfig, harvest_elites


def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    apply_threads(args.threads)
    cfg = EliteHarvestConfig(calls=args.calls, val_calls=args.val_calls,
                             elites_per_iteration=args.elites_per_iteration, batch=args.batch, seed=args.seed)
    budget = budget_from_flags(args.model, "cem", args.samples, args.elites, args.iterations, None)
    with tqdm(total=cfg.calls + cfg.val_calls, unit="call", desc="plan-elites", disable=args.no_progress) as bar:
        plans = harvest_elites(args.checkpoint, args.data, cfg, args.model, budget, args.device, bar.update)
    plans.save(args.out)
    counts = ", ".join(f"{len(p)} {name}" for name, p in plans.splits.items())
    print(f"kept {counts} plans of {plans.steps} steps from {cfg.calls} + {cfg.val_calls} planning calls "
          f"({args.model}, {plans.meta['wall_s']:.0f} s) in {args.out}; execute them with `wag-plan derive --kind "
          f"elites --plans {args.out} --source {args.data} --out DIR`")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    defaults, budget = EliteHarvestConfig(), PlannerConfig()
    p = subparsers.add_parser("plan-elites", help="the planner's elites at planning calls from a dataset's states",
                              description=elites_module.__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, default=Path("checkpoints/pusht"),
                   help="encoder.pt, the model's predictor file, episodes.npz")
    p.add_argument("--model", choices=LEARNED_MODELS, default="wag",
                   help="the learned predictor that plans (as wag-plan evaluate --model)")
    p.add_argument("--data", type=Path, required=True, help="the dataset whose states the calls start from")
    p.add_argument("--out", type=Path, required=True, help="the plan set to write (.npz)")
    for name in ("calls", "val_calls", "elites_per_iteration", "batch", "seed"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(defaults, name),
                       help=f"default {getattr(defaults, name)}")
    p.add_argument("--samples", type=int, default=None, help=f"CEM samples (default {budget.num_samples})")
    p.add_argument("--elites", type=int, default=None, help=f"CEM elites (default {budget.num_elites})")
    p.add_argument("--iterations", type=int, default=None, help=f"CEM iterations (default {budget.iterations})")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's own)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)
