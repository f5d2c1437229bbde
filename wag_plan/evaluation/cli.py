"""``wag-plan evaluate`` and ``wag-plan export-episodes``."""

from __future__ import annotations

import argparse
from pathlib import Path

from wag_plan.evaluation.config import (COST_OVER, COST_SPACES, MODEL_NAMES, ORACLE_PLANNER, PLANNER_NAMES, ROLLOUT_PRECISIONS,
                                        LatentCostConfig, PlannerConfig, ProposalQueryConfig, ProtocolConfig,
                                        RuntimeConfig, SLOT_WEIGHTS_HELP, budget_from_flags)

_DEFAULT_PROTOCOL = ProtocolConfig()
_DEFAULT_COST = LatentCostConfig()
_DEFAULT_BUDGET = PlannerConfig()


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate", help="plan on held-out start/goal pairs and report the success rate",
        description="Evaluate planning success on PushT with the published protocol: per seed, "
                    f"{_DEFAULT_PROTOCOL.episodes_per_seed} start/goal pairs {_DEFAULT_PROTOCOL.goal_offset} steps "
                    f"apart, a {_DEFAULT_PROTOCOL.budget_steps}-step budget, success (20 px over agent + block, "
                    "pi/9) at any step.")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--checkpoint", type=Path, default=Path("checkpoints/pusht"),
                   help="directory with encoder.pt, wag.pt / cjepa.pt and episodes.npz")
    p.add_argument("--episodes-file", type=Path, default=None, help="episode bundle (default: CHECKPOINT/episodes.npz)")
    p.add_argument("--episodes", type=int, default=_DEFAULT_PROTOCOL.episodes_per_seed, help="episodes per seed")
    p.add_argument("--planner", choices=PLANNER_NAMES, default="cem",
                   help="cem | mppi | icem | shooting (random shooting); cem-policy (CEM started from the "
                        "checkpoint's proposal policy, std 0.5), icem-policy (iCEM from it) | policy (the "
                        "proposal policy's actions, no search) | cem-grad, cem-policy-grad (the same, then "
                        "gradient refinement through the world model); or the model-free lower bounds random "
                        "(random actions) and noop (zero relative actions)")
    p.add_argument("--model", choices=MODEL_NAMES, default="wag",
                   help="wag | cjepa (latent world models) | oracle (the true simulator, privileged) | "
                        "oracle-latent (the true simulator's frames, encoded and scored with the checkpoint's "
                        "encoder and latent cost: what a perfect predictor would reach; privileged, slow)")
    p.add_argument("--samples", type=int, default=None,
                   help=f"planner samples (default {_DEFAULT_BUDGET.num_samples}; oracle {ORACLE_PLANNER.num_samples})")
    p.add_argument("--elites", type=int, default=None,
                   help=f"planner elites (default {_DEFAULT_BUDGET.num_elites}; oracle {ORACLE_PLANNER.num_elites})")
    p.add_argument("--iterations", type=int, default=None,
                   help=f"planner iterations (default {_DEFAULT_BUDGET.iterations}; oracle {ORACLE_PLANNER.iterations})")
    p.add_argument("--init-std", type=float, default=None,
                   help=f"the planner's initial std over z-scored actions (default {_DEFAULT_BUDGET.init_std}, "
                        "the published protocol's)")
    p.add_argument("--refine-steps", type=int, default=None,
                   help=f"the -grad planners' Adam steps through the model (default {_DEFAULT_BUDGET.refine_steps})")
    p.add_argument("--refine-lr", type=float, default=None,
                   help=f"the -grad planners' learning rate (default {_DEFAULT_BUDGET.refine_lr})")
    p.add_argument("--temperature", type=float, default=None,
                   help=f"--planner mppi's temperature in cost units (default {_DEFAULT_BUDGET.mppi_temperature}; "
                        "smaller = greedier)")
    p.add_argument("--execute-blocks", type=int, default=None,
                   help=f"blocks of each plan executed before replanning (default: all {_DEFAULT_PROTOCOL.horizon}, "
                        "the published protocol; 1 = replan every block, closed loop)")
    p.add_argument("--slot-weight", type=float, default=_DEFAULT_COST.slot_weight,
                   help="weight of the slots' MSE to the goal in the latent cost")
    p.add_argument("--proprio-weight", type=float, default=_DEFAULT_COST.proprio_weight,
                   help="weight of the z-scored proprio's MSE to the goal in the latent cost")
    p.add_argument("--slot-weights", type=float, nargs="+", default=None, metavar="W",
                   help=SLOT_WEIGHTS_HELP)
    p.add_argument("--proposal-weight", type=float, default=_DEFAULT_COST.proposal_weight,
                   help="with cem-policy(-grad): add this weight x the mean squared distance (z-scored) of a "
                        "candidate from the proposal policy's actions to its cost (a trust region; 0 = none)")
    p.add_argument("--late-blocks", type=int, default=ProposalQueryConfig().late_blocks,
                   help="with a horizon-conditioned proposal policy: the blocks it is told it has once the "
                        "goal's nominal time (25 steps) has passed")
    p.add_argument("--cost-over", choices=COST_OVER, default=_DEFAULT_COST.cost_over,
                   help="score a candidate at its last predicted step (the published protocol) or at its best "
                        "one (min; success counts at any step); for the oracle too")
    p.add_argument("--cost", choices=COST_SPACES, default=_DEFAULT_COST.space,
                   help="latent: the protocol's MSE to the goal's latents; pose: the oracle's state distance "
                        "between poses read from the predicted step and from the goal image by the readouts "
                        "of CHECKPOINT/pose_readout.pt (`wag-plan fit-pose-readout`)")
    p.add_argument("--within-budget", action="store_true",
                   help="score only the predicted blocks inside the episode's remaining env steps (matters "
                        "with --execute-blocks < 5, where late plans reach past the budget); for the oracle too")
    p.add_argument("--ensemble", type=Path, nargs="+", default=(), metavar="PREDICTOR_PT",
                   help="more predictors of --model's kind, trained on the checkpoint encoder's slots (e.g. another "
                        "seed's `wag-plan train` best.pt): a plan's cost is the mean of every predictor's latent "
                        "cost, the checkpoint's included, so plans the models disagree on cost more")
    p.add_argument("--out", type=Path, default=None,
                   help="results directory (default results/evaluate-MODEL-PLANNER); resumes finished seeds")
    p.add_argument("--no-resume", action="store_true", help="recompute every seed, overwriting OUT")
    p.add_argument("--video", type=Path, default=None, help="write an mp4 and a PNG frame strip (observed over imagined, 8 steps) of each of "
                        "the first episodes of the first seed here")
    p.add_argument("--video-episodes", type=int, default=4)
    p.add_argument("--record", type=Path, default=None,
                   help="replay every executed episode into a dataset in this directory (one in ten to its val "
                        "split), to train the world model on what the planner does: `wag-plan train --extra-data`")
    p.add_argument("--record-past-success", action="store_true",
                   help="with --record: plan and act on to the step budget after an episode's success, so that "
                        "short successful episodes also yield training windows (success still counts at its first "
                        "step; the final errors become the last step's)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda[:N]")
    p.add_argument("--precision", choices=ROLLOUT_PRECISIONS, default=ROLLOUT_PRECISIONS[0],
                   help="the world model's rollouts in float32 (default) or bfloat16 (faster on CPUs with AMX and "
                        "on GPUs, 7-9x SLOWER on CPUs without bf16 units, e.g. AVX2-only; predictions differ "
                        "slightly, recorded in results.json)")
    p.add_argument("--workers", type=int, default=RuntimeConfig.workers,
                   help="processes for the oracle's simulator rollouts (default %(default)s)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's own, one per core); give 1 when another "
                        "job shares the cores: contended threads ran the small per-problem rollouts up to 10x slower")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_evaluate)

    e = subparsers.add_parser(
        "export-episodes", help="extract the evaluation episodes of a dataset into an episodes.npz",
        description="Write the held-out trajectories (sim states + actions; only the needed 26-row windows of "
                    "seeds 0..9 when the split is large) that `wag-plan evaluate` samples from.")
    e.add_argument("--data", type=Path, required=True, help="dataset directory (docs/FORMATS.md)")
    e.add_argument("--out", type=Path, required=True, help="e.g. checkpoints/pusht/episodes.npz")
    e.add_argument("--split", default="val")
    e.add_argument("--window-seeds", type=int, nargs="+", default=None,
                   help="when the split is too large to ship whole: the evaluation seeds whose start/goal windows "
                        "are kept (default 0..9; e.g. other seeds of the train split to record plans on)")
    e.add_argument("--window-episodes", type=int, default=50, help="episodes per seed kept (default %(default)s)")
    e.set_defaults(func=_run_export)


def _budget(args: argparse.Namespace) -> PlannerConfig | None:
    return budget_from_flags(args.model, args.planner, args.samples, args.elites, args.iterations, args.init_std,
                             args.refine_steps, args.refine_lr, args.temperature)


def _run_evaluate(args: argparse.Namespace) -> int:
    from wag_plan.evaluation.runner import EvaluateOptions, evaluate

    opts = EvaluateOptions(
        seeds=tuple(args.seeds), checkpoint=args.checkpoint, episodes_file=args.episodes_file,
        model=args.model, planner=args.planner, out=args.out, video=args.video,
        video_episodes=args.video_episodes, record=args.record, record_past_success=args.record_past_success,
        protocol=ProtocolConfig(episodes_per_seed=args.episodes, execute_blocks=args.execute_blocks),
        planner_config=_budget(args),
        cost=LatentCostConfig(slot_weight=args.slot_weight, proprio_weight=args.proprio_weight,
                              cost_over=args.cost_over, proposal_weight=args.proposal_weight,
                              slot_weights=args.slot_weights, within_budget=args.within_budget,
                              space=args.cost),
        proposal_query=ProposalQueryConfig(late_blocks=args.late_blocks),
        runtime=RuntimeConfig(device=args.device, workers=args.workers, threads=args.threads),
        resume=not args.no_resume, progress=not args.no_progress, rollout_precision=args.precision,
        ensemble=tuple(args.ensemble))
    evaluate(opts)
    return 0


def _run_export(args: argparse.Namespace) -> int:
    from wag_plan.evaluation.episodes import export_bundle

    from wag_plan.evaluation.episodes import WINDOW_SEEDS

    seeds = tuple(args.window_seeds) if args.window_seeds else WINDOW_SEEDS
    meta = export_bundle(args.data, args.out, split=args.split, window_seeds=seeds,
                         window_episodes=args.window_episodes)
    print(f"wrote {args.out}: {meta['mode']} {meta['split']} split of {args.data}")
    return 0
