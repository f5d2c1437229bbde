"""`wag-plan reproduce`: the whole pipeline, with the defaults that made the shipped checkpoint.

Stages run in order, each one an ordinary ``wag-plan`` command (so every
figure can be rerun by hand): collect, data-stats, derive (planner-style
episodes from the collected states) and its data-stats, train-encoder,
encoder-report, encode (both datasets), train (on both), train-proposal,
the MLP baseline (train on both), export-episodes, then the
checkpoint folder is assembled and evaluated seven ways (the published CEM
protocol, the headline; CEM started from the proposal policy; the proposal
policy alone, executing each plan whole and replanned every block; CEM from
the policy in a trust region; the oracle, the true simulator, with CEM from
the policy: the planner's ceiling; and the MLP baseline with the published
CEM: the two-stage model a user might build instead, the pose encoder's slots
read by a plain MLP), and its ``provenance.json`` written.

Five predictor settings differ from the paper's PushT table, all measured
(README, Results and World model): T_p = 5 (the planning horizon; with the
paper's 3 the rollout past step 3 is untrained and the planner exploits it),
``--action-edges all`` (with the paper's pure KNN graph the slots rarely pick
the action token, and val loss is twice as high), ``--lambda-mask 0``
(without the masked-state loss the future val loss is lower and every WaG
planner succeeds more often), ``--masking none`` (with L_mask off, masking
only hides a slot in training that planning never hides) and a cosine
learning-rate schedule that ends within the time cap.

Resume: ``OUT/stages.json`` records each stage as started or finished (with
its command line, every call's commit, whether the checkout was modified, how
the call ended and its wall time; ``total_wall_s`` sums a stage's calls).
Rerunning the same command skips finished stages and restarts an interrupted
one with its own ``--resume``; a finished stage whose arguments
differ from the ones asked for now is refused, naming it. ``--rerun-from STAGE``
runs STAGE and every later one again (after a change to their flags): their
records, their outputs and the checkpoint's old provenance (and its assembled
copies, when the assembly comes after STAGE) are moved, not deleted, to
``OUT/superseded/<time>/``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from wag_plan.atomic_io import copy_file_atomic, write_json_atomic
from wag_plan.evaluation.world_model.latent_model import ENCODER_FILE, PREDICTOR_FILES, PROPOSAL_FILE
from wag_plan.model.config import MASKING_KINDS, MEMORY_UPDATES, MESSAGE_KINDS, WagConfig
from wag_plan.training.config import LR_SCHEDULES, TrainConfig

STAGES_FILE = "stages.json"
PROVENANCE_FILE = "provenance.json"
# What assemble_checkpoint copies into OUT/checkpoint, under the names the evaluator loads.
ASSEMBLED_FILES: tuple[str, ...] = (ENCODER_FILE, *PREDICTOR_FILES.values(), PROPOSAL_FILE)
# The predictors the pipeline trains as its model; the MLP is trained beside them as the baseline, so
# as the model itself it would only be trained twice (and mlp.pt written twice).
REPRODUCE_PREDICTORS: tuple[str, ...] = ("wag", "cjepa")
# The MLP baseline's base rate (issue 32's probe); its other settings are `wag-plan train`'s MLP defaults.
MLP_BASELINE_RATE = 1e-3
# WaG's node as the paper has it, i.e. what `wag-plan train` uses when these flags are left out. The
# train stage passes a node field only where it differs from this, so that runs made before the
# fields existed keep their argv (and resume), and another predictor keeps its own width and rates.
PAPER_NODE: dict[str, Any] = {"messages": WagConfig.messages, "memory_update": WagConfig.memory_update,
                              "mlp_width": WagConfig.mlp_width, "lr_predictor": TrainConfig.lr_predictor,
                              "lr_action": TrainConfig.lr_action}


def _flag(field: str) -> str:
    return "--" + field.replace("_", "-")


def require_counts(counts: dict[str, int]) -> None:
    """Refuse, naming them, the flags among ``counts`` (flag -> value) whose value is below 1."""
    small = {flag: value for flag, value in counts.items() if value < 1}
    if small:
        raise ValueError(f"these must be >= 1: {', '.join(f'{k} {v}' for k, v in small.items())}")


@dataclass(frozen=True)
class ReproduceConfig:
    """Budgets of the shipped run; they fit the whole pipeline into 2.5 hours on 2 CPU cores."""

    seed: int = 0
    workers: int = 2
    episodes: int = 2000
    val_episodes: int = 150
    episode_steps: int = 200
    # Planner-style episodes (`wag-plan derive`) from the collected states, joined to the predictor's
    # training windows (`train --extra-data`); 0 leaves them out. Measured with the MLP on true-pose
    # tokens at equal steps: the published CEM 79.3% -> 84.0% on seeds 0 1 2, 75.3% -> 80.7% on 3 4 5,
    # paired 24 vs 9 episodes over the 300, p = 0.014 (docs/EXPERIMENTS.md, "Planner-style data").
    derived_episodes: int = 4000
    derived_val_episodes: int = 200
    # The pose encoder (its 12,000 steps end well inside the 20 minutes): with the derived data and
    # the node update below, WaG + the published CEM plans at 68.7% on seeds 0 1 2 against the
    # Slot Attention checkpoint's 30.7% (docs/EXPERIMENTS.md, "The pose pipeline with the state-token
    # recipe"). `--encoder-kind supervised --encoder-minutes 40` is the previous shipped encoder.
    encoder_kind: str = "pose"
    encoder_minutes: float = 20.0
    # The latest encoder weights: the best attention-mask score (the selection of earlier versions)
    # picked weights whose slots found the block within 24.4 px against the last weights' 17.0 px; the
    # decoder-mask score used now peaked at the last validation of a 60-minute run (README, Object encoder).
    encoder_keep: str = "last"
    predictor: str = "wag"
    # A cosine schedule over this many epochs: the run finishes at its lowest rate. Six epochs over
    # the expert's and the derived windows (13,824 batches) are the schedule the recipe was found
    # with on true-pose tokens; 35.3 min on 2 cores, so the cap is there for slower machines only.
    predictor_epochs: int = 6
    predictor_batch_size: int = 256
    predictor_minutes: float = 120.0
    pred_len: int = 5
    action_edges: str = "all"
    # The paper weighs its masked-state loss 1.0. Without it (0.0) the future val loss fell from 0.117
    # to 0.092 and WaG + CEM rose from 16.0% to 24.7% on seeds 0 1 2 in a 20-minute trial (README,
    # Earlier checkpoints, item 8).
    lambda_mask: float = 0.0
    # With L_mask off, the paper's masking only hides a history slot in training, which the planner's
    # unmasked rollout never does. Off, with the cosine schedule, 11 epochs reached an (unmasked)
    # val loss of 0.146 against the masked cosine run's rollout loss of 0.169 and the constant-rate
    # run's 0.181 (`runs/wag_cosine_nomask`; README, World model).
    masking: str = "none"
    lr_schedule: str = "cosine"
    lr_final: float = 0.05
    # WaG's node update and its size (the paper's: node messages, a GRU, width 128, rate 5e-4). On
    # true-pose tokens with the derived data, typed messages and a residual update at width 256 and
    # rate 1e-3 planned at 70.7% against the paper's 17.3% (docs/EXPERIMENTS.md, "What WaG's block
    # lacks on state tokens"). Each reaches the train stage only when not the paper's value, so that
    # runs made before these fields existed keep their stage settings (and resume).
    messages: str = "typed"
    memory_update: str = "residual"
    mlp_width: int = 256
    lr_predictor: float = 1e-3
    lr_action: float = 1e-3
    # Trained on goals 1..5 blocks ahead and told which, so that it can be replanned every block; a
    # wider, deeper MLP trained longer than the first policy's 512 x 2 for 10 epochs, whose val loss
    # it beat from epoch 4 on (README, Planners beyond the published CEM).
    proposal_epochs: int = 20
    proposal_width: int = 1024
    proposal_hidden_layers: int = 3
    proposal_horizon_conditioned: bool = True
    # The plain MLP predictor on the same slots and data (`mlp.pt`, `evaluate --model mlp`), the baseline
    # WaG is measured against: 3 x 512, one block, rate 1e-3 cosine to 0 (issue 32's probe recipe), 13
    # epochs over both datasets (13.0 min on 2 cores); on the pose encoder's slots it planned with the
    # published CEM at 74.0% / 70.0% (seeds 0-2 / 3-5) where WaG planned at 68.7% / 65.3% (docs/EXPERIMENTS.md,
    # "The two-stage baseline").
    # 0 leaves it out.
    mlp_baseline_epochs: int = 13
    trust_region_weight: float = 3.0  # --proposal-weight of the cem-policy evaluation in a trust region
    eval_seeds: tuple[int, ...] = (0, 1, 2)
    eval_episodes: int = 50
    # None keeps the protocol's CEM budget (300 / 30 / 30); smaller values are for quick tests.
    eval_samples: int | None = None
    eval_iterations: int | None = None
    device: str = "auto"

    def __post_init__(self) -> None:
        # Checked here, not only by the stage that uses them: that stage may run an hour in.
        if self.lambda_mask < 0 or self.trust_region_weight < 0:
            raise ValueError(f"--lambda-mask and --trust-region-weight must be >= 0, got {self.lambda_mask} and "
                             f"{self.trust_region_weight}")
        if not 0.0 <= self.lr_final <= 1.0:  # the range TrainConfig accepts
            raise ValueError(f"--lr-final is a fraction of the base rate, in [0, 1]; got {self.lr_final}")
        if self.derived_episodes < 0 or self.derived_val_episodes < 0 or \
                (self.derived_episodes > 0 and self.derived_val_episodes == 0):
            raise ValueError(f"--derived-episodes >= 0 (0: none) and, with derived episodes, --derived-val-episodes "
                             f">= 1; got {self.derived_episodes} and {self.derived_val_episodes}")
        if self.predictor not in REPRODUCE_PREDICTORS:
            raise ValueError(f"--predictor is one of {REPRODUCE_PREDICTORS}, got {self.predictor!r}; the MLP is "
                             f"trained beside it as the baseline (--mlp-baseline-epochs)")
        if self.mlp_baseline_epochs < 0:
            raise ValueError(f"--mlp-baseline-epochs >= 0 (0: no MLP baseline); got {self.mlp_baseline_epochs}")
        counts = {"--workers": self.workers, "--episodes": self.episodes, "--val-episodes": self.val_episodes,
                  "--episode-steps": self.episode_steps, "--predictor-epochs": self.predictor_epochs,
                  "--predictor-batch-size": self.predictor_batch_size, "--pred-len": self.pred_len,
                  "--proposal-epochs": self.proposal_epochs, "--proposal-width": self.proposal_width,
                  "--proposal-hidden-layers": self.proposal_hidden_layers, "--eval-episodes": self.eval_episodes,
                  "--eval-samples": 1 if self.eval_samples is None else self.eval_samples,
                  "--eval-iterations": 1 if self.eval_iterations is None else self.eval_iterations}
        require_counts(counts)
        if self.encoder_minutes <= 0 or self.predictor_minutes <= 0:
            raise ValueError(f"--encoder-minutes and --predictor-minutes must be > 0, got {self.encoder_minutes} "
                             f"and {self.predictor_minutes}")
        if not self.eval_seeds:
            raise ValueError("--eval-seeds: give at least one seed")
        if self.messages not in MESSAGE_KINDS or self.memory_update not in MEMORY_UPDATES:
            raise ValueError(f"--messages is one of {MESSAGE_KINDS} and --memory-update one of {MEMORY_UPDATES}; "
                             f"got {self.messages!r} and {self.memory_update!r}")
        changed = [_flag(field) for field, paper in PAPER_NODE.items() if getattr(self, field) != paper]
        if changed and self.predictor != "wag":
            raise ValueError(f"{', '.join(changed)} set WaG's node and apply to --predictor wag only; with "
                             f"--predictor {self.predictor} give the paper's values {PAPER_NODE}")
        if self.mlp_width < 1 or self.lr_predictor <= 0 or self.lr_action <= 0:
            raise ValueError(f"--mlp-width must be >= 1 and the rates > 0; got {self.mlp_width}, "
                             f"{self.lr_predictor}, {self.lr_action}")


class StageFailed(RuntimeError):
    """A stage's command exited non-zero; its own output says why."""


class UnknownStage(ValueError):
    """``--rerun-from`` named no stage of the pipeline."""


class StageSettingsChanged(ValueError):
    """A finished stage ran with other arguments than the ones asked for now."""


OUT_TOKEN = "<OUT>"


def stage_settings(argv: list[str], out: Path) -> list[str]:
    """A stage's arguments with the run folder written as ``<OUT>``, so that a copy of a run
    folder still matches the arguments its stages ran with."""
    root = str(out)
    return [OUT_TOKEN + a[len(root):] if a == root or a.startswith(root + "/") else a for a in argv]


@dataclass(frozen=True)
class Stage:
    name: str
    argv: list[str]
    resume_flag: str | None = None  # flag that makes the command continue an interrupted run
    resume_marker: Path | None = None  # the file or folder an interrupted run leaves to resume from
    outputs: tuple[Path, ...] = ()  # what it writes; moved aside by --rerun-from


class StageLog:
    """``OUT/stages.json``: what has run, how, and for how long (rewritten atomically)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.entries: dict[str, dict[str, Any]] = json.loads(path.read_text()) if path.is_file() else {}

    def status(self, name: str) -> str | None:
        return self.entries.get(name, {}).get("status")

    def record(self, name: str, **fields: Any) -> None:
        self.entries.setdefault(name, {}).update(fields)
        write_json_atomic(self.path, self.entries)

    def forget(self, name: str) -> None:
        if self.entries.pop(name, None) is not None:
            write_json_atomic(self.path, self.entries)


def _paths(out: Path) -> dict[str, Path]:
    return {
        "data": out / "data",
        "derived": out / "data-planner",
        "derived_stats": out / "data_planner_stats.json",
        "encoder": out / "encoder.pt",
        "predictor_run": out / "predictor",
        "proposal_run": out / "proposal",
        "mlp_run": out / "mlp",
        "eval_mlp": out / "eval-mlp",
        "eval_cem_policy": out / "eval-cem-policy",
        "eval_policy": out / "eval-policy",
        "eval_policy_closed_loop": out / "eval-policy-closed-loop",
        "eval_cem_policy_trust": out / "eval-cem-policy-trust",
        "eval_oracle_cem_policy": out / "eval-oracle-cem-policy",
        "checkpoint": out / "checkpoint",
        "eval": out / "eval",
        "data_stats": out / "data_stats.json",
        "encoder_report": out / "encoder_report.json",
    }


def pipeline_stages(cfg: ReproduceConfig, out: Path) -> list[Stage]:
    """The command lines of the pipeline, in order."""
    p = _paths(out)
    ckpt = p["checkpoint"]
    seeds = [str(s) for s in cfg.eval_seeds]
    budget: list[str] = []
    if cfg.eval_samples is not None:
        budget += ["--samples", str(cfg.eval_samples), "--elites", str(max(1, cfg.eval_samples // 10))]
    if cfg.eval_iterations is not None:
        budget += ["--iterations", str(cfg.eval_iterations)]

    def evaluate_stage(name: str, planner: list[str], results: Path, planner_budget: list[str],
                       model: str = cfg.predictor) -> Stage:
        return Stage(name, ["evaluate", "--seeds", *seeds, "--checkpoint", str(ckpt), "--model", model,
                            *planner, "--episodes", str(cfg.eval_episodes), "--out", str(results),
                            "--device", cfg.device, "--no-progress", *planner_budget], None, outputs=(results,))
    derived_stages: list[Stage] = [] if cfg.derived_episodes == 0 else [
        Stage("derive", ["derive", "--source", str(p["data"]), "--out", str(p["derived"]), "--kind", "planner",
                         "--episodes", str(cfg.derived_episodes), "--val-episodes", str(cfg.derived_val_episodes),
                         "--seed", str(cfg.seed), "--workers", str(cfg.workers), "--no-progress"],
              "--resume", p["derived"] / ".partial", outputs=(p["derived"],)),
        Stage("derived-stats", ["data-stats", str(p["derived"]), "--json", str(p["derived_stats"])], None,
              outputs=(p["derived_stats"],)),
        Stage("encode-derived", ["encode", "--data", str(p["derived"]), "--checkpoint", str(p["encoder"]),
                                 "--device", cfg.device], None, outputs=(p["derived"] / "slots",)),
    ]
    with_mlp = cfg.mlp_baseline_epochs > 0
    train_mlp: list[Stage] = [] if not with_mlp else [
        Stage("train-mlp", ["train", "--data", str(p["data"]), "--predictor", "mlp", "--out", str(p["mlp_run"]),
                            "--epochs", str(cfg.mlp_baseline_epochs), "--batch-size", str(cfg.predictor_batch_size),
                            "--lr-predictor", str(MLP_BASELINE_RATE), "--lr-schedule", "cosine", "--lr-final", "0",
                            "--max-minutes", str(cfg.predictor_minutes), "--device", cfg.device,
                            "--seed", str(cfg.seed), "--no-progress",
                            *(["--extra-data", str(p["derived"])] if derived_stages else [])],
              "--resume", p["mlp_run"] / "last.pt", outputs=(p["mlp_run"],))]
    evaluate_mlp = [evaluate_stage("evaluate-mlp", [], p["eval_mlp"], budget, model="mlp")] if with_mlp else []
    return [
        Stage("collect", ["collect", "--out", str(p["data"]), "--workers", str(cfg.workers),
                          "--seed", str(cfg.seed), "--episodes", str(cfg.episodes),
                          "--val-episodes", str(cfg.val_episodes), "--episode-steps", str(cfg.episode_steps),
                          "--no-progress"], "--resume", p["data"] / ".partial", outputs=(p["data"],)),
        Stage("data-stats", ["data-stats", str(p["data"]), "--json", str(p["data_stats"]),
                             "--preview", str(out / "data_preview.png")], None,
              outputs=(p["data_stats"], out / "data_preview.png")),
        *derived_stages[:2],
        Stage("train-encoder", ["train-encoder", "--data", str(p["data"]), "--out", str(p["encoder"]),
                                "--kind", cfg.encoder_kind, "--minutes", str(cfg.encoder_minutes),
                                "--keep", cfg.encoder_keep, "--device", cfg.device, "--seed", str(cfg.seed)],
              "--resume", p["encoder"].with_name(p["encoder"].name + ".state.pt"),
              outputs=(p["encoder"], p["encoder"].with_name(p["encoder"].name + ".state.pt"))),
        Stage("encoder-report", ["encoder-report", "--checkpoint", str(p["encoder"]), "--data", str(p["data"]),
                                 "--readout-frames", "5000", "--ruler-bases", "40",
                                 "--ruler-png", str(out / "encoder_ruler.png"),
                                 "--json", str(p["encoder_report"]), "--png", str(out / "encoder_report.png")],
              None, outputs=(p["encoder_report"], out / "encoder_report.png", out / "encoder_ruler.png")),
        Stage("encode", ["encode", "--data", str(p["data"]), "--checkpoint", str(p["encoder"]),
                         "--device", cfg.device], None, outputs=(p["data"] / "slots",)),
        *derived_stages[2:],
        Stage("train", ["train", "--data", str(p["data"]), "--predictor", cfg.predictor,
                        "--out", str(p["predictor_run"]), "--epochs", str(cfg.predictor_epochs),
                        "--batch-size", str(cfg.predictor_batch_size),
                        "--max-minutes", str(cfg.predictor_minutes), "--device", cfg.device,
                        "--seed", str(cfg.seed), "--pred-len", str(cfg.pred_len),
                        "--lambda-mask", str(cfg.lambda_mask), "--no-progress",
                        "--lr-schedule", cfg.lr_schedule, "--lr-final", str(cfg.lr_final),
                        *(["--action-edges", cfg.action_edges, "--masking", cfg.masking]
                          if cfg.predictor == "wag" else []),
                        *[arg for field, paper in PAPER_NODE.items() if getattr(cfg, field) != paper
                          for arg in (_flag(field), str(getattr(cfg, field)))],
                        *(["--extra-data", str(p["derived"])] if derived_stages else [])],
              "--resume", p["predictor_run"] / "last.pt", outputs=(p["predictor_run"],)),
        Stage("train-proposal", ["train-proposal", "--data", str(p["data"]), "--out", str(p["proposal_run"]),
                                 "--epochs", str(cfg.proposal_epochs), "--batch-size", str(cfg.predictor_batch_size),
                                 "--width", str(cfg.proposal_width), "--hidden-layers", str(cfg.proposal_hidden_layers),
                                 "--device", cfg.device, "--seed", str(cfg.seed), "--no-progress",
                                 *(["--horizon-conditioned"] if cfg.proposal_horizon_conditioned else [])],
              "--resume", p["proposal_run"] / "last.pt", outputs=(p["proposal_run"],)),
        *train_mlp,
        Stage("export-episodes", ["export-episodes", "--data", str(p["data"]),
                                  "--out", str(ckpt / "episodes.npz")], None, outputs=(ckpt / "episodes.npz",)),
        evaluate_stage("evaluate", [], p["eval"], budget),
        *evaluate_mlp,
        evaluate_stage("evaluate-cem-policy", ["--planner", "cem-policy"], p["eval_cem_policy"], budget),
        evaluate_stage("evaluate-policy", ["--planner", "policy"], p["eval_policy"], []),  # no search, no budget
        evaluate_stage("evaluate-policy-closed-loop", ["--planner", "policy", "--execute-blocks", "1"],
                       p["eval_policy_closed_loop"], []),
        evaluate_stage("evaluate-cem-policy-trust",
                       ["--planner", "cem-policy", "--proposal-weight", str(cfg.trust_region_weight)],
                       p["eval_cem_policy_trust"], budget),
        # The planner's ceiling: the same policy-seeded CEM with the true simulator as the model.
        evaluate_stage("evaluate-oracle-cem-policy", ["--planner", "cem-policy", "--workers", str(cfg.workers)],
                       p["eval_oracle_cem_policy"], budget, model="oracle"),
    ]


def run_stage(stage: Stage, log: StageLog, out: Path, command: str = "reproduce") -> None:
    """Run one stage's command in a subprocess, recording the call in ``log``; ``command``: the
    `wag-plan` command whose rerun resumes it (named in the failure)."""
    argv = list(stage.argv)
    if log.status(stage.name) == "started" and stage.resume_flag and stage.resume_marker is not None \
            and stage.resume_marker.exists():
        argv.append(stage.resume_flag)
    # Every call of the stage is kept (a resumed stage may span several commits); the entry's own
    # argv, git_commit and wall_s are the last call's, the one that finished it.
    commit, dirty = _git_commit(), _git_dirty()
    attempts = [*log.entries.get(stage.name, {}).get("attempts", []),
                {"argv": ["wag-plan", *argv], "git_commit": commit, "git_dirty": dirty,
                 "started": time.strftime("%Y-%m-%dT%H:%M:%S")}]
    log.record(stage.name, status="started", argv=["wag-plan", *argv], settings=stage_settings(stage.argv, out),
               git_commit=commit, git_dirty=dirty, attempts=attempts)
    print(f"[{command}] {stage.name}: wag-plan {' '.join(argv)}", flush=True)
    start = time.time()
    ended = "interrupted"
    try:
        # A subprocess per stage: each command owns its process (threads, progress bars, memory).
        result = subprocess.run([sys.executable, "-m", "wag_plan", *argv])
        ended = "finished" if result.returncode == 0 else f"failed (exit {result.returncode})"
    finally:
        # Recorded however the call ends (a failure, Ctrl-C), so that the time spent on a stage's
        # unfinished calls is not lost from its total; only a SIGKILL of this process escapes it.
        attempts[-1].update(wall_s=round(time.time() - start, 1), ended=ended)
        log.record(stage.name, attempts=attempts, total_wall_s=stage_wall_seconds(attempts))
    if result.returncode != 0:
        raise StageFailed(f"stage {stage.name} failed (exit {result.returncode}); rerun `wag-plan {command}` "
                           "with the same arguments to resume")
    log.record(stage.name, status="finished", wall_s=attempts[-1]["wall_s"])


def stage_wall_seconds(attempts: list[dict[str, Any]]) -> float:
    """Wall seconds of all of a stage's calls that recorded one (a resumed stage spans several)."""
    return round(sum(a.get("wall_s", 0.0) for a in attempts), 1)


RERUN_HINT = ("add --rerun-from {stage} to run it and every later stage again (their outputs are moved to "
              "OUT/superseded/)")


def check_finished_stages(stages: list[Stage], log: StageLog, out: Path, hint: str = RERUN_HINT) -> None:
    """Refuse to reuse a finished stage that ran with other arguments than the ones asked for now
    (provenance would record the new ones beside outputs of the old). Entries written before
    stages recorded their settings are not checked. ``hint``: what else the user may do, with
    ``{stage}`` for the stage's name."""
    for stage in stages:
        entry = log.entries.get(stage.name, {})
        if entry.get("status") != "finished" or "settings" not in entry:
            continue
        wanted = stage_settings(stage.argv, out)
        if entry["settings"] != wanted:
            ran = " ".join(entry["settings"])
            raise StageSettingsChanged(
                f"stage {stage.name} finished earlier with other arguments:\n  ran:     {ran}\n"
                f"  now:     {' '.join(wanted)}\nrerun with the original arguments to resume, or "
                + hint.format(stage=stage.name))


def assemble_checkpoint(cfg: ReproduceConfig, out: Path) -> Path:
    """Copy the encoder, the best predictor and the best proposal policy into OUT/checkpoint
    (episodes are exported there)."""
    p = _paths(out)
    ckpt = p["checkpoint"]
    ckpt.mkdir(parents=True, exist_ok=True)
    for src, name in ((p["encoder"], ENCODER_FILE), (p["predictor_run"] / "best.pt", PREDICTOR_FILES[cfg.predictor]),
                      (p["proposal_run"] / "best.pt", PROPOSAL_FILE)):
        copy_file_atomic(src, ckpt / name)
    if cfg.mlp_baseline_epochs:
        copy_file_atomic(p["mlp_run"] / "best.pt", ckpt / PREDICTOR_FILES["mlp"])
    return ckpt


def _git_commit() -> str:
    """The checkout's HEAD ("" outside a git checkout)."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        return ""


def _git_dirty() -> bool | None:
    """Whether tracked files differ from HEAD (the code that ran is then not the commit's);
    None outside a git checkout."""
    try:
        done = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                              text=True, cwd=Path(__file__).parent)
    except OSError:
        return None
    return bool(done.stdout.strip()) if done.returncode == 0 else None


def versions() -> dict[str, str]:
    """The code and library versions a provenance records."""
    import numpy
    import pymunk
    import torch

    import wag_plan

    return {"wag_plan": wag_plan.__version__, "git_commit": _git_commit(), "python": platform.python_version(),
            "torch": torch.__version__, "numpy": numpy.__version__, "pymunk": pymunk.version,
            "platform": platform.platform()}


def read_json(path: Path) -> Any:
    return json.loads(path.read_text()) if path.is_file() else None


def results_summary(results: dict[str, Any]) -> dict[str, Any]:
    """An evaluation's results.json without its per-episode lists."""
    return {k: v for k, v in results.items() if k not in ("episodes", "records")}


def mlp_baseline_provenance(run: Path, evaluation: Path) -> dict[str, Any]:
    """provenance.json's ``mlp_baseline``: the MLP run's training log and its evaluation's summary."""
    return {"training_log": read_json(run / "log.json"),
            "evaluate": results_summary(read_json(evaluation / "results.json") or {})}


def write_provenance(cfg: ReproduceConfig, out: Path, log: StageLog, command: list[str]) -> Path:
    """OUT/checkpoint/provenance.json from the stage log and the stages' own JSON outputs."""
    p = _paths(out)
    train_log = read_json(p["predictor_run"] / "log.json") or {}
    results = read_json(p["eval"] / "results.json") or {}
    data_meta = read_json(p["data"] / "meta.json") or {}
    provenance = {
        "command": command,
        "config": asdict(cfg),
        "stages": log.entries,
        "versions": versions(),  # when this file was written; stages[...]["git_commit"]: when each ran
        "dataset": {"meta": {k: data_meta.get(k) for k in ("seed", "render_size", "splits", "policy", "stats")},
                    "stats": read_json(p["data_stats"])},
        "derived_dataset": None if cfg.derived_episodes == 0 else {
            "meta": {k: (read_json(p["derived"] / "meta.json") or {}).get(k) for k in ("seed", "splits", "policy")},
            "stats": read_json(p["derived_stats"])},
        "encoder": {"kind": cfg.encoder_kind, "metrics": read_json(p["encoder_report"])},
        "predictor": {"kind": cfg.predictor, "training_log": train_log},
        "proposal": {"training_log": read_json(p["proposal_run"] / "log.json")},
        "evaluate": results_summary(results),
        "evaluate_cem_policy": results_summary(read_json(p["eval_cem_policy"] / "results.json") or {}),
        "evaluate_policy": results_summary(read_json(p["eval_policy"] / "results.json") or {}),
        "evaluate_policy_closed_loop": results_summary(read_json(p["eval_policy_closed_loop"] / "results.json") or {}),
        "evaluate_cem_policy_trust": results_summary(read_json(p["eval_cem_policy_trust"] / "results.json") or {}),
        "evaluate_oracle_cem_policy": results_summary(read_json(p["eval_oracle_cem_policy"] / "results.json") or {}),
        "mlp_baseline": None if cfg.mlp_baseline_epochs == 0 else mlp_baseline_provenance(p["mlp_run"], p["eval_mlp"]),
    }
    path = p["checkpoint"] / PROVENANCE_FILE
    write_json_atomic(path, provenance)
    return path


def stage_index(stages: list[Stage], name: str) -> int:
    """Position of stage ``name`` (the ``--rerun-from`` argument) in the pipeline."""
    names = [stage.name for stage in stages]
    if name not in names:
        raise UnknownStage(f"--rerun-from: unknown stage {name!r}; the stages are {names}")
    return names.index(name)


def supersede(stages: list[Stage], first: str, log: StageLog, out: Path) -> Path:
    """Forget stage ``first`` and every later one (and the assembly, if it comes after ``first``);
    move their outputs to OUT/superseded/<time>/ so that nothing is lost. Returns that folder."""
    index = stage_index(stages, first)
    target = out / "superseded" / time.strftime("%Y%m%d-%H%M%S")

    def move(path: Path) -> None:
        if path.exists():
            destination = target / path.relative_to(out)
            destination.parent.mkdir(parents=True, exist_ok=True)
            path.rename(destination)

    forgotten = [stage.name for stage in stages[index:]]
    if index <= stage_index(stages, "evaluate"):  # the checkpoint is assembled just before "evaluate"
        forgotten.append("assemble")
    dropped = {name: log.entries[name] for name in forgotten if name in log.entries}
    if dropped:
        write_json_atomic(target / STAGES_FILE, dropped)  # the records of what is moved, kept with it
    ckpt = _paths(out)["checkpoint"]
    # The provenance describes the old stages, and the assembled copies are the old outputs:
    # neither may stay in OUT/checkpoint looking current while the stages run again.
    move(ckpt / PROVENANCE_FILE)
    if "assemble" in forgotten:
        for name in ASSEMBLED_FILES:
            move(ckpt / name)
    for stage in stages[index:]:
        for path in stage.outputs:
            move(path)
    for name in forgotten:
        log.forget(name)
    return target


def run(cfg: ReproduceConfig, out: Path, command: list[str], rerun_from: str | None = None) -> Path:
    log = StageLog(out / STAGES_FILE)
    stages = pipeline_stages(cfg, out)
    # Before anything moves: the stages that are kept must have run with today's arguments.
    kept = stages if rerun_from is None else stages[:stage_index(stages, rerun_from)]
    check_finished_stages(kept, log, out)
    if rerun_from is not None:  # before OUT is created: an unknown stage leaves nothing behind
        moved = supersede(stages, rerun_from, log, out)
        print(f"[reproduce] rerunning from {rerun_from}; earlier outputs of those stages in {moved}", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    for stage in stages:
        if stage.name == "evaluate" and log.status("assemble") != "finished":
            assemble_checkpoint(cfg, out)
            log.record("assemble", status="finished")
        if log.status(stage.name) == "finished":
            print(f"[reproduce] {stage.name}: done earlier, skipped", flush=True)
            continue
        run_stage(stage, log, out)
    path = write_provenance(cfg, out, log, command)
    total = sum(e.get("total_wall_s", e.get("wall_s", 0.0)) for e in log.entries.values())
    results = read_json(_paths(out)["eval"] / "results.json") or {}
    print(f"reproduce: checkpoint {path.parent} ({total / 60:.1f} min of stages); mean success "
          f"{results.get('mean_success_rate', float('nan')):.3f} over seeds {list(cfg.eval_seeds)}")
    return path


def register(subparsers: argparse._SubParsersAction) -> None:
    defaults = ReproduceConfig()
    p = subparsers.add_parser(
        "reproduce", help="run the whole pipeline (collect .. evaluate) and assemble a checkpoint",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="run folder; rerun the same command to resume")
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--workers", type=int, default=defaults.workers)
    p.add_argument("--episodes", type=int, default=defaults.episodes, help="training episodes to collect")
    p.add_argument("--val-episodes", type=int, default=defaults.val_episodes)
    p.add_argument("--episode-steps", type=int, default=defaults.episode_steps)
    p.add_argument("--derived-episodes", type=int, default=defaults.derived_episodes,
                   help="planner-style episodes derived from the collected states and trained on beside them "
                        "(`wag-plan derive`; 0: none)")
    p.add_argument("--derived-val-episodes", type=int, default=defaults.derived_val_episodes)
    p.add_argument("--encoder-kind", choices=("pose", "supervised", "unsupervised", "state"),
                   default=defaults.encoder_kind)
    p.add_argument("--encoder-minutes", type=float, default=defaults.encoder_minutes)
    p.add_argument("--encoder-keep", choices=("best", "last"), default=defaults.encoder_keep,
                   help="encoder weights to use: the latest (default) or the best validation score")
    p.add_argument("--predictor", choices=REPRODUCE_PREDICTORS, default=defaults.predictor)
    p.add_argument("--predictor-epochs", type=int, default=defaults.predictor_epochs)
    p.add_argument("--predictor-batch-size", type=int, default=defaults.predictor_batch_size)
    p.add_argument("--predictor-minutes", type=float, default=defaults.predictor_minutes)
    p.add_argument("--pred-len", type=int, default=defaults.pred_len, help="T_p of the predictor (paper: 3)")
    p.add_argument("--action-edges", choices=("graph", "all"), default=defaults.action_edges,
                   help="WaG's action edges (paper: graph)")
    p.add_argument("--lambda-mask", type=float, default=defaults.lambda_mask,
                   help="weight of the masked-state loss (paper: 1.0)")
    p.add_argument("--masking", choices=MASKING_KINDS, default=defaults.masking,
                   help="WaG's history masking in training (paper: centrality)")
    p.add_argument("--messages", choices=MESSAGE_KINDS, default=None,
                   help=f"WaG's TGNN messages: node (paper), edge (a message of receiver and sender) or typed "
                        f"(each token's own sender and receiver weights); default {defaults.messages}")
    p.add_argument("--memory-update", choices=MEMORY_UPDATES, default=None,
                   help=f"WaG's memory node update: gru (paper) or residual (the token plus a learned change); "
                        f"default {defaults.memory_update}")
    p.add_argument("--mlp-width", type=int, default=None, help=f"WaG's MLP width; default {defaults.mlp_width}")
    p.add_argument("--lr-predictor", type=float, default=None,
                   help=f"WaG's predictor rate; default {defaults.lr_predictor}")
    p.add_argument("--lr-action", type=float, default=None,
                   help=f"WaG's action-encoder rate; default {defaults.lr_action}")
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=defaults.lr_schedule,
                   help="the predictor's learning-rate schedule (paper: constant)")
    p.add_argument("--lr-final", type=float, default=defaults.lr_final,
                   help="with --lr-schedule cosine: the final rate as a fraction of the base")
    p.add_argument("--proposal-epochs", type=int, default=defaults.proposal_epochs)
    p.add_argument("--proposal-width", type=int, default=defaults.proposal_width)
    p.add_argument("--proposal-hidden-layers", type=int, default=defaults.proposal_hidden_layers)
    p.add_argument("--proposal-horizon-conditioned", action=argparse.BooleanOptionalAction,
                   default=defaults.proposal_horizon_conditioned,
                   help="train the proposal policy with --horizon-conditioned (default on; --no-... for the "
                        "fixed 25-step policy)")
    p.add_argument("--mlp-baseline-epochs", type=int, default=defaults.mlp_baseline_epochs,
                   help="epochs of the MLP baseline on the same slots (mlp.pt, evaluated with the published CEM; "
                        "0: none)")
    p.add_argument("--trust-region-weight", type=float, default=defaults.trust_region_weight,
                   help="--proposal-weight of the evaluate-cem-policy-trust stage")
    p.add_argument("--eval-seeds", type=int, nargs="+", default=list(defaults.eval_seeds))
    p.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes)
    p.add_argument("--eval-samples", type=int, default=None, help="CEM samples (default: the protocol's 300)")
    p.add_argument("--eval-iterations", type=int, default=None, help="CEM iterations (default: the protocol's 30)")
    p.add_argument("--device", default=defaults.device)
    p.add_argument("--rerun-from", metavar="STAGE",
                   help="run STAGE and all later stages again (their old outputs go to OUT/superseded/)")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    try:
        cfg = _config_from_args(args)
    except ValueError as err:
        print(f"wag-plan reproduce: {err}", file=sys.stderr)
        return 2
    try:
        run(cfg, args.out, ["wag-plan", *sys.argv[1:]], args.rerun_from)
    except (UnknownStage, StageSettingsChanged) as err:
        print(f"wag-plan reproduce: {err}", file=sys.stderr)
        return 2
    except StageFailed as err:
        print(f"wag-plan reproduce: {err}", file=sys.stderr)
        return 1
    return 0


def _config_from_args(args: argparse.Namespace) -> ReproduceConfig:
    # The node flags left out: WaG's recipe for WaG; for another predictor the paper's node, which the
    # train stage leaves out, so that it trains with its own width and rates.
    given = {field: getattr(args, field) for field in PAPER_NODE if getattr(args, field) is not None}
    if given and args.predictor != "wag":
        raise ValueError(f"{', '.join(map(_flag, given))} set WaG's node and apply to --predictor wag only")
    node = {**(PAPER_NODE if args.predictor != "wag" else {f: getattr(ReproduceConfig, f) for f in PAPER_NODE}),
            **given}
    return ReproduceConfig(seed=args.seed, workers=args.workers, episodes=args.episodes,
                           val_episodes=args.val_episodes, episode_steps=args.episode_steps,
                           derived_episodes=args.derived_episodes, derived_val_episodes=args.derived_val_episodes,
                           encoder_kind=args.encoder_kind,
                           encoder_minutes=args.encoder_minutes, encoder_keep=args.encoder_keep,
                           predictor=args.predictor,
                           predictor_epochs=args.predictor_epochs,
                           predictor_batch_size=args.predictor_batch_size, predictor_minutes=args.predictor_minutes,
                           pred_len=args.pred_len, action_edges=args.action_edges, lambda_mask=args.lambda_mask,
                           masking=args.masking, **node, lr_schedule=args.lr_schedule,
                           lr_final=args.lr_final,
                           proposal_epochs=args.proposal_epochs, proposal_width=args.proposal_width,
                           proposal_hidden_layers=args.proposal_hidden_layers,
                           proposal_horizon_conditioned=args.proposal_horizon_conditioned,
                           mlp_baseline_epochs=args.mlp_baseline_epochs,
                           trust_region_weight=args.trust_region_weight,
                           eval_seeds=tuple(args.eval_seeds), eval_episodes=args.eval_episodes,
                           eval_samples=args.eval_samples, eval_iterations=args.eval_iterations,
                           device=args.device)
