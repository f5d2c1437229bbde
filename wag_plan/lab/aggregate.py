"""`wag-plan lab aggregate`: rounds of data aggregation (DAgger) on a checkpoint's world model.

The published CEM exploits the predictor where the expert's data never went: its plans are
cheaper in the model than the recorded, goal-reaching actions in almost every episode. Each
round here trains the predictor on what the planner actually does:

  record-rK   `wag-plan evaluate --record`: the planner, on the latest checkpoint, solves
              start/goal problems of the dataset's TRAIN split (seeds of their own, never an
              evaluation episode); every executed episode is replayed into a dataset;
  encode-rK   `wag-plan encode` of that dataset with the checkpoint's encoder;
  train-rK    `wag-plan train --init-from` the latest predictor (and `--config-from` it), on
              the expert windows plus every round's recorded windows so far (`--extra-data
              rec_r1 .. rec_rK`, `--extra-repeat`), best.pt still chosen on the expert val split;
  assemble-rK OUT/ckpt_rK: the starting checkpoint with that best.pt as its predictor;

then `evaluate` runs the same planner, with the same flags (by default the published protocol),
on the last round's checkpoint. To go on from a finished run, start another --out from its last
checkpoint with ``--prior-recordings`` naming its recorded sets (and ``--first-seed`` past its
problems): every round then also trains on those. The record stage's success rate is each round's
model measured on fresh train-split problems: the trend over the rounds, free. Every stage is an
ordinary `wag-plan` command (`OUT/stages.json` holds their command lines); rerunning the same
command resumes, as `wag-plan reproduce` does.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from wag_plan.atomic_io import copy_file_atomic, load_torch_checked, write_json_atomic
from wag_plan.evaluation.config import COST_OVER, PLANNER_NAMES
from wag_plan.evaluation.world_model.latent_model import ENCODER_FILE, PREDICTOR_FILES
from wag_plan.model.checkpoint import PREDICTOR_KIND
from wag_plan.reproduce import (PROVENANCE_FILE, STAGES_FILE, Stage, StageFailed, StageLog, StageSettingsChanged,
                                check_finished_stages, read_json, require_counts, results_summary, run_stage, versions)
from wag_plan.training.data import require_slot_cache

DEVICES = ("auto", "cpu", "cuda")  # what every stage's command accepts
# A finished run folder keeps its rounds: to go on, start a new one from its last checkpoint.
NEW_RUN_HINT = ("start another --out with --checkpoint OUT/ckpt_rK --prior-recordings OUT/rec_r1 .. OUT/rec_rK "
                "to go on from a finished run "
                "(stage {stage} cannot change in this one)")


@dataclass(frozen=True)
class AggregateConfig:
    """The rounds measured in README (World model, "Training on what the planner does")."""

    rounds: int = 4
    first_seed: int = 100  # of the train split's start/goal problems; round k takes the next seeds_per_round
    seeds_per_round: int = 6
    episodes_per_seed: int = 50
    planner: str = "cem"  # the published protocol: what the headline number measures
    extra_repeat: int = 10
    epochs_per_round: int = 2
    lr_predictor: float = 1e-4  # a fifth of the base rates: a fine-tune, not a new run
    lr_proprio: float = 2e-5
    lr_action: float = 1e-4
    lr_final: float = 0.05
    eval_seeds: tuple[int, ...] = (0, 1, 2)
    # Recorded sets of an earlier run (encoded with the same encoder), trained on in every round.
    prior_recordings: tuple[str, ...] = ()
    # None keeps the protocol's CEM budget (300 / 30 / 30); smaller values are for quick tests.
    samples: int | None = None
    iterations: int | None = None
    # The planner's closed-loop settings, as `wag-plan evaluate` takes them; None keeps evaluate's
    # default (the published protocol). They apply to the record stages and the final evaluation
    # alike, so the rounds train on the episodes of the planner that is then measured.
    proposal_weight: float | None = None
    execute_blocks: int | None = None
    cost_over: str | None = None
    within_budget: bool = False
    # The record stages plan on past each success to the step budget (`evaluate --record-past-success`),
    # so that a planner that succeeds early still yields windows; the final evaluation stops at success.
    record_past_success: bool = False
    batch_size: int = 256
    device: str = "auto"
    threads: int | None = None

    def __post_init__(self) -> None:
        counts = {"--rounds": self.rounds, "--seeds-per-round": self.seeds_per_round,
                  "--episodes-per-seed": self.episodes_per_seed, "--extra-repeat": self.extra_repeat,
                  "--epochs-per-round": self.epochs_per_round, "--batch-size": self.batch_size,
                  "--samples": 1 if self.samples is None else self.samples,
                  "--iterations": 1 if self.iterations is None else self.iterations,
                  "--execute-blocks": 1 if self.execute_blocks is None else self.execute_blocks}
        require_counts(counts)
        if self.proposal_weight is not None and self.proposal_weight < 0:
            raise ValueError(f"--proposal-weight must be >= 0, got {self.proposal_weight}")
        if self.cost_over is not None and self.cost_over not in COST_OVER:
            raise ValueError(f"--cost-over must be one of {COST_OVER}, got {self.cost_over!r}")
        if not self.eval_seeds:
            raise ValueError("--eval-seeds: give at least one seed")
        if len(set(self.prior_recordings)) != len(self.prior_recordings):
            raise ValueError(f"--prior-recordings names a set twice: {list(self.prior_recordings)}")
        if not 0.0 <= self.lr_final <= 1.0:
            raise ValueError(f"--lr-final is a fraction of the base rate, in [0, 1]; got {self.lr_final}")
        if self.device not in DEVICES:
            raise ValueError(f"--device must be one of {DEVICES}, got {self.device!r}")

    def round_seeds(self, k: int) -> list[int]:
        """The train-split problem seeds of round k (1-based)."""
        first = self.first_seed + (k - 1) * self.seeds_per_round
        return list(range(first, first + self.seeds_per_round))


def _common(cfg: AggregateConfig) -> list[str]:
    """The device and thread flags every stage's command takes."""
    return ["--device", cfg.device, *(["--threads", str(cfg.threads)] if cfg.threads is not None else [])]


def _planner_flags(cfg: AggregateConfig) -> list[str]:
    """The planner's budget and closed-loop flags, where they are not the protocol's."""
    out: list[str] = []
    if cfg.samples is not None:
        out += ["--samples", str(cfg.samples), "--elites", str(max(1, cfg.samples // 10))]
    for flag, value in (("--iterations", cfg.iterations), ("--proposal-weight", cfg.proposal_weight),
                        ("--execute-blocks", cfg.execute_blocks), ("--cost-over", cfg.cost_over)):
        if value is not None:
            out += [flag, str(value)]
    return out + (["--within-budget"] if cfg.within_budget else [])


def round_checkpoint(out: Path, k: int, start: Path) -> Path:
    """The checkpoint round k plans with: the starting one for k = 1, else the previous round's."""
    return start if k == 1 else out / f"ckpt_r{k - 1}"


def aggregate_stages(cfg: AggregateConfig, checkpoint: Path, data: Path, out: Path) -> list[Stage]:
    """The command lines of every round, in order (the assembly steps run in-process)."""
    episodes = out / "train_episodes.npz"
    all_seeds = [s for k in range(1, cfg.rounds + 1) for s in cfg.round_seeds(k)]
    stages = [Stage("export", ["export-episodes", "--data", str(data), "--split", "train", "--out", str(episodes),
                               "--window-seeds", *map(str, all_seeds),
                               "--window-episodes", str(cfg.episodes_per_seed)], outputs=(episodes,))]
    encoder = checkpoint / ENCODER_FILE
    for k in range(1, cfg.rounds + 1):
        rec, run = out / f"rec_r{k}", out / f"ft_r{k}"
        previous = checkpoint / PREDICTOR_FILES["wag"] if k == 1 else out / f"ft_r{k - 1}" / "best.pt"
        stages += [
            Stage(f"record-r{k}", ["evaluate", "--seeds", *map(str, cfg.round_seeds(k)),
                                   "--checkpoint", str(round_checkpoint(out, k, checkpoint)),
                                   "--episodes-file", str(episodes), "--episodes", str(cfg.episodes_per_seed),
                                   "--planner", cfg.planner, "--record", str(rec), "--out", str(out / f"eval_r{k}"),
                                   "--no-progress", *_planner_flags(cfg),
                                   *(["--record-past-success"] if cfg.record_past_success else []), *_common(cfg)],
                  outputs=(rec, out / f"eval_r{k}")),
            Stage(f"encode-r{k}", ["encode", "--data", str(rec), "--checkpoint", str(encoder), *_common(cfg)]),
            Stage(f"train-r{k}", ["train", "--data", str(data), "--predictor", "wag", "--out", str(run),
                                  "--init-from", str(previous),
                                  "--extra-data", *cfg.prior_recordings,
                                  *[str(out / f"rec_r{j}") for j in range(1, k + 1)],
                                  "--extra-repeat", str(cfg.extra_repeat), "--epochs", str(cfg.epochs_per_round),
                                  "--batch-size", str(cfg.batch_size), "--lr-schedule", "cosine",
                                  "--lr-final", str(cfg.lr_final), "--lr-predictor", str(cfg.lr_predictor),
                                  "--lr-proprio", str(cfg.lr_proprio), "--lr-action", str(cfg.lr_action),
                                  "--config-from", str(previous), "--no-progress", *_common(cfg)],
                  "--resume", run / "last.pt", outputs=(run,)),
        ]
    final = out / f"ckpt_r{cfg.rounds}"
    stages.append(Stage("evaluate", ["evaluate", "--seeds", *map(str, cfg.eval_seeds), "--checkpoint", str(final),
                                     "--planner", cfg.planner, "--out", str(out / "eval"), "--no-progress",
                                     *_planner_flags(cfg), *_common(cfg)], outputs=(out / "eval",)))
    return stages


def assemble_round(checkpoint: Path, out: Path, k: int) -> Path:
    """OUT/ckpt_rK: the starting checkpoint's files with round k's best predictor as wag.pt (its
    provenance.json, which describes another wag.pt, is replaced by the round's: ``write_round_provenance``)."""
    target = out / f"ckpt_r{k}"
    target.mkdir(parents=True, exist_ok=True)
    sources = {p.name: p for p in checkpoint.iterdir() if p.is_file() and p.name != PROVENANCE_FILE}
    sources[PREDICTOR_FILES["wag"]] = out / f"ft_r{k}" / "best.pt"
    for name, src in sorted(sources.items()):
        copy_file_atomic(src, target / name)
    return target


def _round_of(stage_name: str) -> int | None:
    """K of a round's stage ("record-r2" -> 2); None for the export and the final evaluation."""
    prefix, _, k = stage_name.rpartition("-r")
    return int(k) if prefix and k.isdigit() else None


def write_round_provenance(cfg: AggregateConfig, checkpoint: Path, out: Path, k: int, log: StageLog,
                           command: list[str]) -> None:
    """OUT/ckpt_rK/provenance.json: how round k's predictor was made, on which starting checkpoint."""
    stages = {name: entry for name, entry in log.entries.items()
              if name == "export" or _round_of(name) in range(1, k + 1)}
    write_json_atomic(out / f"ckpt_r{k}" / PROVENANCE_FILE, {
        "made_by": "wag-plan lab aggregate", "command": command, "round": k, "config": asdict(cfg),
        "base_checkpoint": str(checkpoint), "base_provenance": read_json(checkpoint / PROVENANCE_FILE),
        "stages": stages, "versions": versions(),
        "predictor": {"kind": "wag", "training_log": read_json(out / f"ft_r{k}" / "log.json")},
        "recorded_with_previous_model": results_summary(read_json(out / f"eval_r{k}" / "results.json") or {})})


def round_summary(cfg: AggregateConfig, out: Path) -> dict[str, Any]:
    """Per round: the success of the model that planned it on its train problems, and its
    fine-tune's losses; then the final evaluation's figures."""
    rounds = []
    for k in range(1, cfg.rounds + 1):
        recorded = read_json(out / f"eval_r{k}" / "results.json") or {}
        epochs = (read_json(out / f"ft_r{k}" / "log.json") or {}).get("epochs", [])
        rounds.append({"round": k, "seeds": cfg.round_seeds(k),
                       "planned_with": "the starting checkpoint" if k == 1 else f"ckpt_r{k - 1}",
                       "train_problems_success_rate": recorded.get("mean_success_rate"),
                       "best_val_loss": min((e["val_loss"] for e in epochs), default=None),
                       # Over the recorded sets of rounds 1..k together: not comparable across rounds.
                       "val_extra_rollout_pooled": epochs[-1].get("val_extra_rollout") if epochs else None})
    final = read_json(out / "eval" / "results.json") or {}
    return {"rounds": rounds, "evaluate": {k: final.get(k) for k in ("mean_success_rate", "std_success_rate",
                                                                    "seeds", "wall_time_s")}}


def _check_inputs(checkpoint: Path, data: Path, prior_recordings: tuple[str, ...] = ()) -> None:
    """Refuse, before hours of planning, a checkpoint folder or datasets the rounds cannot use."""
    for name in (ENCODER_FILE, PREDICTOR_FILES["wag"], "episodes.npz"):
        if not (checkpoint / name).is_file():
            raise FileNotFoundError(f"--checkpoint {checkpoint} lacks {name}: give a WaG checkpoint folder "
                                    "(e.g. checkpoints/pusht)")
    if not (data / "meta.json").is_file():
        raise FileNotFoundError(f"--data {data} is no dataset (no meta.json): give the expert dataset the "
                                "checkpoint's predictor was trained on, encoded with its encoder")
    encoder_hash = load_torch_checked(checkpoint / PREDICTOR_FILES["wag"], PREDICTOR_KIND).get("encoder_hash")
    for flag, folder in (("--data", data), *(("--prior-recordings", Path(p)) for p in prior_recordings)):
        if flag != "--data" and not (folder / "meta.json").is_file():
            raise FileNotFoundError(f"--prior-recordings {folder} is no recorded dataset (no meta.json): give the "
                                    "rec_rK folders of an earlier `wag-plan lab aggregate` run")
        require_slot_cache(folder, str(encoder_hash), flag, "the checkpoint's encoder", str(checkpoint / ENCODER_FILE))


def _record_already_written(stage: Stage, log: StageLog, out: Path) -> bool:
    """A record stage killed after `evaluate --record` wrote its dataset but before the log said so
    cannot run again (a finished record is never overwritten); its outputs are complete, so it is done."""
    k = _round_of(stage.name)
    return (stage.name.startswith("record-r") and log.status(stage.name) == "started"
            and (out / f"rec_r{k}" / "meta.json").is_file() and (out / f"eval_r{k}" / "results.json").is_file())


def run(cfg: AggregateConfig, checkpoint: Path, data: Path, out: Path, command: list[str]) -> dict[str, Any]:
    """Run (or resume) every round, then the final evaluation; returns ``round_summary``."""
    _check_inputs(checkpoint, data, cfg.prior_recordings)
    log = StageLog(out / STAGES_FILE)
    stages = aggregate_stages(cfg, checkpoint, data, out)
    check_finished_stages(stages, log, out, hint=NEW_RUN_HINT)
    out.mkdir(parents=True, exist_ok=True)
    for stage in stages:
        if log.status(stage.name) == "finished":
            print(f"[aggregate] {stage.name}: done earlier, skipped", flush=True)
        elif _record_already_written(stage, log, out):
            print(f"[aggregate] {stage.name}: its dataset and results were written by the last call", flush=True)
            log.record(stage.name, status="finished")
        else:
            run_stage(stage, log, out, command="lab aggregate")
        k = _round_of(stage.name)
        if stage.name.startswith("train-r") and k is not None:
            if log.status(f"assemble-r{k}") != "finished":
                assemble_round(checkpoint, out, k)
                log.record(f"assemble-r{k}", status="finished")
            write_round_provenance(cfg, checkpoint, out, k, log, command)
    summary = round_summary(cfg, out)
    write_json_atomic(out / "summary.json", summary)
    return summary


def register(subparsers: argparse._SubParsersAction) -> None:
    d = AggregateConfig()
    p = subparsers.add_parser("aggregate", help="rounds of data aggregation: train the world model on the "
                              "planner's own episodes", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, default=Path("checkpoints/pusht"), help="the starting checkpoint")
    p.add_argument("--data", type=Path, required=True,
                   help="the expert dataset its predictor was trained on, with the encoder's slot cache")
    p.add_argument("--out", type=Path, required=True, help="run folder; rerun the same command to resume")
    p.add_argument("--rounds", type=int, default=d.rounds)
    p.add_argument("--first-seed", type=int, default=d.first_seed,
                   help="first train-split problem seed; round k plans on the next --seeds-per-round")
    p.add_argument("--seeds-per-round", type=int, default=d.seeds_per_round)
    p.add_argument("--episodes-per-seed", type=int, default=d.episodes_per_seed)
    p.add_argument("--planner", choices=PLANNER_NAMES, default=d.planner,
                   help="the planner whose episodes are recorded (and evaluated)")
    p.add_argument("--extra-repeat", type=int, default=d.extra_repeat)
    p.add_argument("--epochs-per-round", type=int, default=d.epochs_per_round)
    p.add_argument("--lr-predictor", type=float, default=d.lr_predictor)
    p.add_argument("--lr-proprio", type=float, default=d.lr_proprio)
    p.add_argument("--lr-action", type=float, default=d.lr_action)
    p.add_argument("--lr-final", type=float, default=d.lr_final)
    p.add_argument("--eval-seeds", type=int, nargs="+", default=list(d.eval_seeds))
    p.add_argument("--prior-recordings", nargs="+", default=[], metavar="DIR",
                   help="recorded sets of an earlier run (its OUT/rec_rK, encoded with this checkpoint's "
                        "encoder), trained on in every round: to go on from a finished run's last checkpoint")
    p.add_argument("--samples", type=int, default=None, help="CEM samples (default: the protocol's 300)")
    p.add_argument("--iterations", type=int, default=None, help="CEM iterations (default: the protocol's 30)")
    p.add_argument("--proposal-weight", type=float, default=None,
                   help="the proposal planners' trust region (as wag-plan evaluate; default: evaluate's)")
    p.add_argument("--execute-blocks", type=int, default=None,
                   help="blocks of each plan executed before replanning (as wag-plan evaluate; default: all 5)")
    p.add_argument("--cost-over", choices=COST_OVER, default=None,
                   help="score a candidate at its last or its best predicted step (as wag-plan evaluate)")
    p.add_argument("--within-budget", action="store_true",
                   help="score only the blocks inside the episode's remaining steps (as wag-plan evaluate)")
    p.add_argument("--record-past-success", action="store_true",
                   help="the record stages plan on to the step budget after each success (evaluate "
                        "--record-past-success), so a planner that succeeds early still yields training windows")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--device", choices=DEVICES, default=d.device)
    p.add_argument("--threads", type=int, default=None)
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    try:
        cfg = AggregateConfig(rounds=args.rounds, first_seed=args.first_seed, seeds_per_round=args.seeds_per_round,
                              episodes_per_seed=args.episodes_per_seed, planner=args.planner,
                              extra_repeat=args.extra_repeat, epochs_per_round=args.epochs_per_round,
                              lr_predictor=args.lr_predictor, lr_proprio=args.lr_proprio, lr_action=args.lr_action,
                              lr_final=args.lr_final, eval_seeds=tuple(args.eval_seeds),
                              prior_recordings=tuple(str(p) for p in args.prior_recordings), samples=args.samples,
                              iterations=args.iterations, proposal_weight=args.proposal_weight,
                              execute_blocks=args.execute_blocks, cost_over=args.cost_over,
                              within_budget=args.within_budget, record_past_success=args.record_past_success,
                              batch_size=args.batch_size, device=args.device,
                              threads=args.threads)
        summary = run(cfg, args.checkpoint, args.data, args.out, ["wag-plan", *sys.argv[1:]])
    except (ValueError, FileNotFoundError, StageSettingsChanged) as err:
        print(f"wag-plan lab aggregate: {err}", file=sys.stderr)
        return 2
    except StageFailed as err:
        print(f"wag-plan lab aggregate: {err}", file=sys.stderr)
        return 1
    rates = [r["train_problems_success_rate"] for r in summary["rounds"]]
    final = summary["evaluate"]["mean_success_rate"]
    print(f"aggregate: {cfg.rounds} rounds in {args.out}; success on each round's train problems "
          f"{', '.join(f'{r:.3f}' for r in rates if r is not None)}; final checkpoint "
          f"{args.out / f'ckpt_r{cfg.rounds}'}: mean success "
          f"{'n/a' if final is None else f'{final:.3f}'} over seeds {list(cfg.eval_seeds)}")
    return 0
