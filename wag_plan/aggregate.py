"""`wag-plan aggregate`: rounds of data aggregation (DAgger) on a checkpoint's world model.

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

then `evaluate` runs the published protocol on the last round's checkpoint. The record stage's
success rate is each round's model measured on fresh train-split problems: the trend over the
rounds, free. Every stage is an ordinary `wag-plan` command (`OUT/stages.json` holds their
command lines); rerunning the same command resumes, as `wag-plan reproduce` does.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

from wag_plan.atomic_io import write_json_atomic
from wag_plan.evaluation.latent_model import ENCODER_FILE, PREDICTOR_FILES
from wag_plan.reproduce import (STAGES_FILE, Stage, StageFailed, StageLog, StageSettingsChanged, check_finished_stages,
                                read_json, run_stage)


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
    # None keeps the protocol's CEM budget (300 / 30 / 30); smaller values are for quick tests.
    samples: int | None = None
    iterations: int | None = None
    batch_size: int = 256
    device: str = "auto"
    threads: int | None = None

    def __post_init__(self) -> None:
        counts = {"--rounds": self.rounds, "--seeds-per-round": self.seeds_per_round,
                  "--episodes-per-seed": self.episodes_per_seed, "--extra-repeat": self.extra_repeat,
                  "--epochs-per-round": self.epochs_per_round, "--batch-size": self.batch_size,
                  "--samples": 1 if self.samples is None else self.samples,
                  "--iterations": 1 if self.iterations is None else self.iterations}
        small = {flag: value for flag, value in counts.items() if value < 1}
        if small:
            raise ValueError(f"these must be >= 1: {', '.join(f'{k} {v}' for k, v in small.items())}")
        if not self.eval_seeds:
            raise ValueError("--eval-seeds: give at least one seed")

    def round_seeds(self, k: int) -> list[int]:
        """The train-split problem seeds of round k (1-based)."""
        first = self.first_seed + (k - 1) * self.seeds_per_round
        return list(range(first, first + self.seeds_per_round))


def _common(cfg: AggregateConfig) -> list[str]:
    return ["--device", cfg.device, *(["--threads", str(cfg.threads)] if cfg.threads is not None else [])]


def _budget(cfg: AggregateConfig) -> list[str]:
    out: list[str] = []
    if cfg.samples is not None:
        out += ["--samples", str(cfg.samples), "--elites", str(max(1, cfg.samples // 10))]
    if cfg.iterations is not None:
        out += ["--iterations", str(cfg.iterations)]
    return out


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
                                   "--no-progress", *_budget(cfg), *_common(cfg)],
                  outputs=(rec, out / f"eval_r{k}")),
            Stage(f"encode-r{k}", ["encode", "--data", str(rec), "--checkpoint", str(encoder), *_common(cfg)]),
            Stage(f"train-r{k}", ["train", "--data", str(data), "--predictor", "wag", "--out", str(run),
                                  "--init-from", str(previous),
                                  "--extra-data", *[str(out / f"rec_r{j}") for j in range(1, k + 1)],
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
                                     *_budget(cfg), *_common(cfg)], outputs=(out / "eval",)))
    return stages


def assemble_round(checkpoint: Path, out: Path, k: int) -> Path:
    """OUT/ckpt_rK: every file of the starting checkpoint, with round k's best predictor as wag.pt."""
    target = out / f"ckpt_r{k}"
    target.mkdir(parents=True, exist_ok=True)
    sources = {p.name: p for p in checkpoint.iterdir() if p.is_file()}
    sources[PREDICTOR_FILES["wag"]] = out / f"ft_r{k}" / "best.pt"
    for name, src in sorted(sources.items()):
        tmp = target / f".{name}.tmp"
        shutil.copyfile(src, tmp)
        tmp.replace(target / name)
    return target


def _round_summary(cfg: AggregateConfig, out: Path) -> dict[str, object]:
    rounds = []
    for k in range(1, cfg.rounds + 1):
        recorded = read_json(out / f"eval_r{k}" / "results.json") or {}
        log = read_json(out / f"ft_r{k}" / "log.json") or {}
        epochs = log.get("epochs", [])
        rounds.append({"round": k, "seeds": cfg.round_seeds(k),
                       "planned_with": "start" if k == 1 else f"ckpt_r{k - 1}",
                       "train_problems_success_rate": recorded.get("mean_success_rate"),
                       "best_val_loss": min((e["val_loss"] for e in epochs), default=None),
                       "val_extra_rollout": epochs[-1].get("val_extra_rollout") if epochs else None})
    final = read_json(out / "eval" / "results.json") or {}
    return {"rounds": rounds, "evaluate": {k: final.get(k) for k in ("mean_success_rate", "std_success_rate",
                                                                    "seeds", "wall_time_s")}}


def run(cfg: AggregateConfig, checkpoint: Path, data: Path, out: Path) -> dict[str, object]:
    for name in (ENCODER_FILE, PREDICTOR_FILES["wag"], "episodes.npz"):
        if not (checkpoint / name).is_file():
            raise FileNotFoundError(f"--checkpoint {checkpoint} lacks {name}: give a WaG checkpoint folder "
                                    "(e.g. checkpoints/pusht)")
    if not (data / "meta.json").is_file():
        raise FileNotFoundError(f"--data {data} is no dataset (no meta.json): give the expert dataset the "
                                "checkpoint's predictor was trained on, encoded with its encoder")
    log = StageLog(out / STAGES_FILE)
    stages = aggregate_stages(cfg, checkpoint, data, out)
    check_finished_stages(stages, log, out)
    out.mkdir(parents=True, exist_ok=True)
    for stage in stages:
        if log.status(stage.name) == "finished":
            print(f"[aggregate] {stage.name}: done earlier, skipped", flush=True)
        else:
            run_stage(stage, log, out, command="aggregate")
        if stage.name.startswith("train-r"):
            k = int(stage.name.removeprefix("train-r"))
            if log.status(f"assemble-r{k}") != "finished":
                assemble_round(checkpoint, out, k)
                log.record(f"assemble-r{k}", status="finished")
    summary = _round_summary(cfg, out)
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
    p.add_argument("--planner", default=d.planner, help="the planner whose episodes are recorded (and evaluated)")
    p.add_argument("--extra-repeat", type=int, default=d.extra_repeat)
    p.add_argument("--epochs-per-round", type=int, default=d.epochs_per_round)
    p.add_argument("--lr-predictor", type=float, default=d.lr_predictor)
    p.add_argument("--lr-proprio", type=float, default=d.lr_proprio)
    p.add_argument("--lr-action", type=float, default=d.lr_action)
    p.add_argument("--lr-final", type=float, default=d.lr_final)
    p.add_argument("--eval-seeds", type=int, nargs="+", default=list(d.eval_seeds))
    p.add_argument("--samples", type=int, default=None, help="CEM samples (default: the protocol's 300)")
    p.add_argument("--iterations", type=int, default=None, help="CEM iterations (default: the protocol's 30)")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--device", default=d.device)
    p.add_argument("--threads", type=int, default=None)
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    try:
        cfg = AggregateConfig(rounds=args.rounds, first_seed=args.first_seed, seeds_per_round=args.seeds_per_round,
                              episodes_per_seed=args.episodes_per_seed, planner=args.planner,
                              extra_repeat=args.extra_repeat, epochs_per_round=args.epochs_per_round,
                              lr_predictor=args.lr_predictor, lr_proprio=args.lr_proprio, lr_action=args.lr_action,
                              lr_final=args.lr_final, eval_seeds=tuple(args.eval_seeds), samples=args.samples,
                              iterations=args.iterations, batch_size=args.batch_size, device=args.device,
                              threads=args.threads)
        summary = run(cfg, args.checkpoint, args.data, args.out)
    except (ValueError, FileNotFoundError, StageSettingsChanged) as err:
        print(f"wag-plan aggregate: {err}", file=sys.stderr)
        return 2
    except StageFailed as err:
        print(f"wag-plan aggregate: {err}", file=sys.stderr)
        return 1
    trend = ", ".join(f"{r['train_problems_success_rate']:.3f}" for r in summary["rounds"]  # type: ignore[index]
                      if r["train_problems_success_rate"] is not None)
    final = summary["evaluate"]["mean_success_rate"]  # type: ignore[index]
    print(f"aggregate: {cfg.rounds} rounds in {args.out}; success on each round's train problems {trend}; "
          f"final checkpoint {args.out / f'ckpt_r{cfg.rounds}'}: mean success {final:.3f} over seeds "
          f"{list(cfg.eval_seeds)}")
    return 0
