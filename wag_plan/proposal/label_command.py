"""``wag-plan label-proposal``: DAgger labels for the proposal policy (see ``proposal.dagger``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from wag_plan.evaluation.config import (ORACLE_PLANNER, LatentCostConfig, ProposalQueryConfig, ProtocolConfig,
                                        RuntimeConfig, budget_from_flags)
from wag_plan.proposal.dagger import DaggerConfig

_TEACHER_PLANNERS = ("cem-policy", "icem-policy")


def register(subparsers: argparse._SubParsersAction) -> None:
    d = DaggerConfig()
    p = subparsers.add_parser(
        "label-proposal", help="DAgger: run the proposal policy, label the states it reaches with the oracle",
        description="Run the checkpoint's proposal policy replanned every block on train-split problems; at "
                    "every plan the oracle (CEM in the true simulator, started from the policy, scored at its "
                    "best step) plans from the state the policy reached, and its first block becomes a training "
                    "target (`wag-plan train-proposal --labels OUT`). The policy plans from observations only; "
                    "the simulator is read to label training data.")
    p.add_argument("--checkpoint", type=Path, default=Path("checkpoints/pusht"),
                   help="directory with encoder.pt, wag.pt and proposal.pt (the policy that is run)")
    p.add_argument("--episodes-file", type=Path, required=True,
                   help="train-split problems: `wag-plan export-episodes --split train --window-seeds ...`")
    p.add_argument("--seeds", type=int, nargs="+", required=True, help="window seeds of --episodes-file to run")
    p.add_argument("--episodes", type=int, default=ProtocolConfig().episodes_per_seed, help="episodes per seed")
    p.add_argument("--out", type=Path, required=True, help="labels directory; resumes the seeds it holds")
    p.add_argument("--beta", type=float, default=d.beta,
                   help="probability per plan that the teacher's plan is executed instead of the policy's "
                        "(default %(default)s: the policy's own states)")
    p.add_argument("--label-blocks", type=int, default=d.label_blocks,
                   help="leading blocks of each teacher plan kept as targets (default %(default)s)")
    p.add_argument("--teacher", choices=_TEACHER_PLANNERS, default="cem-policy",
                   help="the oracle's search from the policy (default %(default)s)")
    p.add_argument("--samples", type=int, default=None, help=f"teacher samples (default {ORACLE_PLANNER.num_samples})")
    p.add_argument("--elites", type=int, default=None, help=f"teacher elites (default {ORACLE_PLANNER.num_elites})")
    p.add_argument("--iterations", type=int, default=None,
                   help=f"teacher iterations (default {ORACLE_PLANNER.iterations})")
    p.add_argument("--late-blocks", type=int, default=ProposalQueryConfig().late_blocks,
                   help="the blocks the policy is told once the goal's time has passed (as in evaluate)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda[:N]")
    p.add_argument("--workers", type=int, default=RuntimeConfig.workers,
                   help="processes for the teacher's simulator rollouts (default %(default)s)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's own)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from wag_plan.device import apply_threads
    from wag_plan.evaluation.runner import EvaluateOptions
    from wag_plan.proposal.dagger import label_proposal

    apply_threads(args.threads)
    opts = EvaluateOptions(
        seeds=tuple(args.seeds), checkpoint=args.checkpoint, episodes_file=args.episodes_file, model="oracle",
        planner=args.teacher, protocol=ProtocolConfig(episodes_per_seed=args.episodes, execute_blocks=1),
        planner_config=budget_from_flags("oracle", args.teacher, args.samples, args.elites, args.iterations, None),
        # Scored at its best step: the goal is due in fewer blocks than the plan holds once the loop runs.
        cost=LatentCostConfig(cost_over="min"), proposal_query=ProposalQueryConfig(late_blocks=args.late_blocks),
        runtime=RuntimeConfig(device=args.device, workers=args.workers, threads=args.threads),
        progress=not args.no_progress)
    summary = label_proposal(opts, DaggerConfig(beta=args.beta, label_blocks=args.label_blocks), args.out)
    print(f"summary: {summary['labels']} teacher labels in {args.out} over {len(summary['seeds'])} seeds; the "
          f"executed plans reached {100 * summary['success_rate']:.1f}% of the goals; {summary['seconds']:.0f} s")
    return 0
