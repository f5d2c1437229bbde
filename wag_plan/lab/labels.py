"""``wag-plan lab label-proposal``: DAgger labels for the proposal policy (see ``lab.dagger``);
``wag-plan lab label-fit``: how far policies, or a second teacher, are from those labels."""

from __future__ import annotations

import argparse
from pathlib import Path

from wag_plan.evaluation.config import (ORACLE_PLANNER, LatentCostConfig, ProposalQueryConfig, ProtocolConfig,
                                        RuntimeConfig, budget_from_flags)
from wag_plan.lab.dagger import DaggerConfig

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

    f = subparsers.add_parser(
        "label-fit", help="how far policies (or another labelling run) are from a run's teacher labels",
        description="The mean squared error (z-scored) of the first block at every labelled state: each "
                    "--policy's against the labels of --labels, and with --same-states DIR the labels of DIR "
                    "against them, DIR having labelled the same states (the same policy and problems, another "
                    "teacher): how much two teachers disagree.")
    f.add_argument("--labels", type=Path, required=True, help="a `wag-plan lab label-proposal --out` directory")
    f.add_argument("--seeds", type=int, nargs="+", default=None, help="its seeds to read (default: all)")
    f.add_argument("--policy", type=Path, nargs="*", default=(), metavar="PROPOSAL_PT",
                   help="proposal checkpoints to score (e.g. checkpoints/pusht/proposal.pt)")
    f.add_argument("--same-states", type=Path, default=None, metavar="DIR",
                   help="another labelling run of the same seeds and states to compare teachers with")
    f.set_defaults(func=_run_fit)


def _run_fit(args: argparse.Namespace) -> int:
    import numpy as np

    from wag_plan.proposal import load_proposal
    from wag_plan.lab.dagger import first_block_errors, policy_first_blocks
    from wag_plan.proposal.teacher_labels import load_label_seeds

    seeds = None if args.seeds is None else tuple(args.seeds)
    labels = load_label_seeds(args.labels, seeds)
    rows = []
    for path in args.policy:
        errors = first_block_errors(policy_first_blocks(load_proposal(path).policy, labels), labels)
        rows.append((str(path), errors))
    if args.same_states is not None:
        other = load_label_seeds(args.same_states, seeds)
        if not (np.array_equal(other.slots, labels.slots) and np.array_equal(other.blocks_to_goal, labels.blocks_to_goal)):
            raise ValueError(f"{args.same_states} did not label the same states as {args.labels} (another policy, "
                             "other problems or other seeds)")
        rows.append((f"teacher of {args.same_states}", first_block_errors(other.actions[:, 0], labels)))
    if not rows:
        raise ValueError("nothing to compare: give --policy PT ... and/or --same-states DIR")
    for name, errors in rows:
        print(f"{name}: first-block MSE {errors.mean():.4f} (median {np.median(errors):.4f})")
    print(f"summary: {len(rows)} compared against {len(labels)} labels of {args.labels}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from wag_plan.device import apply_threads
    from wag_plan.evaluation.options import EvaluateOptions
    from wag_plan.lab.dagger import label_proposal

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
