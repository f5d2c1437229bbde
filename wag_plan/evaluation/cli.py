"""``wag-plan evaluate`` and ``wag-plan export-episodes``."""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path

from wag_plan.evaluation.config import (COST_OVER, COST_SPACES, MODEL_NAMES, ORACLE_PLANNER, PLANNER_NAMES,
                                        LatentCostConfig, PlannerConfig, ProtocolConfig, RuntimeConfig,
                                        budget_from_flags)
from wag_plan.evaluation.removed import add_removed_flags, planner_argument

_DEFAULT_PROTOCOL = ProtocolConfig()
_DEFAULT_COST = LatentCostConfig()
_DEFAULT_BUDGET = PlannerConfig()


class _NoHyphenBreaks(argparse.HelpFormatter):
    """Wraps help at spaces only, so that names like cem-policy stay whole."""

    def _split_lines(self, text: str, width: int) -> list[str]:
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)


def register(subparsers: argparse._SubParsersAction) -> None:
    """export-episodes, then evaluate (the order of ``wag-plan --help``: the pipeline's)."""
    _register_export(subparsers)
    _register_evaluate(subparsers)


def _register_export(subparsers: argparse._SubParsersAction) -> None:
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


def _register_evaluate(subparsers: argparse._SubParsersAction) -> None:
    d = _DEFAULT_PROTOCOL
    p = subparsers.add_parser(
        "evaluate", help="plan on held-out start/goal pairs and report the success rate",
        usage="wag-plan evaluate [options]", allow_abbrev=False,  # no abbreviation may reach a removed flag
        formatter_class=_NoHyphenBreaks,
        description=f"Planning success on PushT with the published protocol: per seed, {d.episodes_per_seed} "
                    f"start/goal pairs {d.goal_offset} steps apart, a {d.budget_steps}-step budget, success at any "
                    "step (docs/PROTOCOL.md).")
    g = p.add_argument_group("protocol")
    g.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], metavar="S")
    g.add_argument("--checkpoint", type=Path, default=Path("checkpoints/pusht"), metavar="DIR",
                   help="encoder.pt, wag.pt / cjepa.pt / mlp.pt, episodes.npz")
    g.add_argument("--episodes-file", type=Path, default=None, metavar="NPZ",
                   help="episode bundle (default CHECKPOINT/episodes.npz)")
    g.add_argument("--episodes", type=int, default=d.episodes_per_seed, metavar="N",
                   help="episodes per seed (default %(default)s)")

    g = p.add_argument_group("planner", "budget defaults: " + _budget_defaults())
    g.add_argument("--planner", type=planner_argument, choices=PLANNER_NAMES, default="cem", metavar="NAME",
                   help=f"{' | '.join(PLANNER_NAMES)} (default %(default)s; docs/PROTOCOL.md)")
    g.add_argument("--samples", type=int, default=None, metavar="N")
    g.add_argument("--elites", type=int, default=None, metavar="N")
    g.add_argument("--iterations", type=int, default=None, metavar="N")
    g.add_argument("--init-std", type=float, default=None, metavar="X",
                   help="initial std, z-scored actions (default 1; -policy 0.5)")
    g.add_argument("--temperature", type=float, default=None, metavar="X",
                   help=f"mppi's temperature in cost units (default {_DEFAULT_BUDGET.mppi_temperature})")
    g.add_argument("--execute-blocks", type=int, default=None, metavar="K",
                   help=f"blocks executed per plan (default all {d.horizon}; 1 = closed loop)")
    g.add_argument("--cost-over", choices=COST_OVER, default=_DEFAULT_COST.cost_over,
                   help="score a plan's last (default) or best step")
    g.add_argument("--within-budget", action="store_true", help="score only the blocks inside the step budget")
    g.add_argument("--proposal-weight", type=float, default=_DEFAULT_COST.proposal_weight, metavar="W",
                   help="-policy planners: trust region around the policy")

    g = p.add_argument_group("model and cost")
    g.add_argument("--model", choices=MODEL_NAMES, default="wag",
                   help="world model; oracle / oracle-latent: the simulator")
    g.add_argument("--slot-weight", type=float, default=_DEFAULT_COST.slot_weight, metavar="W",
                   help="weight of the slots' MSE in the latent cost")
    g.add_argument("--proprio-weight", type=float, default=_DEFAULT_COST.proprio_weight, metavar="W",
                   help="weight of the proprio's MSE in the latent cost")

    g = p.add_argument_group("output")
    g.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="results (default results/evaluate-MODEL-PLANNER)")
    g.add_argument("--no-resume", action="store_true", help="recompute every seed, overwriting OUT")
    g.add_argument("--video", type=Path, default=None, metavar="DIR",
                   help="mp4 + PNG frame strip (observed over imagined) of the first seed's first episodes")
    g.add_argument("--video-episodes", type=int, default=4, metavar="N", help="episodes filmed (default %(default)s)")
    g.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="the executed episodes as a dataset, for train --extra-data")
    g.add_argument("--record-past-success", action="store_true",
                   help="with --record: act on to the budget after success")

    g = p.add_argument_group("runtime", "not the protocol; float rounding can differ with threads or device")
    g.add_argument("--device", default="auto", help="auto | cpu | cuda[:N]")
    g.add_argument("--workers", type=int, default=RuntimeConfig.workers, metavar="N",
                   help="oracle's simulator processes (default %(default)s)")
    g.add_argument("--threads", type=int, default=None, metavar="N",
                   help="torch CPU threads (give 1 when the cores are shared)")
    g.add_argument("--no-progress", action="store_true")

    g = p.add_argument_group("to be measured again on the new encoder and predictor",
                             "no gain on the shipped ones (docs/EXPERIMENTS.md)")
    g.add_argument("--ensemble", type=Path, nargs="+", default=(), metavar="PT",
                   help="more predictors; the cost is their mean")
    g.add_argument("--slot-weights", type=float, nargs="+", default=None, metavar="W",
                   help="one weight per slot: background, goal, block, agent")
    g.add_argument("--cost", choices=COST_SPACES, default=_DEFAULT_COST.space,
                   help="pose: CHECKPOINT/pose_readout.pt's pose cost")
    add_removed_flags(p)
    p.set_defaults(func=_run_evaluate)



def _budget(args: argparse.Namespace) -> PlannerConfig | None:
    return budget_from_flags(args.model, args.planner, args.samples, args.elites, args.iterations, args.init_std,
                             args.temperature)


def _budget_defaults() -> str:
    b, o = _DEFAULT_BUDGET, ORACLE_PLANNER
    return (f"samples/elites/iterations {b.num_samples}/{b.num_elites}/{b.iterations}, "
            f"oracle {o.num_samples}/{o.num_elites}/{o.iterations}")


def _run_evaluate(args: argparse.Namespace) -> int:
    from wag_plan.evaluation.options import EvaluateOptions
    from wag_plan.evaluation.runner import evaluate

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
        runtime=RuntimeConfig(device=args.device, workers=args.workers, threads=args.threads),
        resume=not args.no_resume, progress=not args.no_progress, ensemble=tuple(args.ensemble))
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
