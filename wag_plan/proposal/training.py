"""`wag-plan train-proposal`: fit the proposal policy to the dataset's hindsight goals.

A training pair is a window of ``horizon + 1`` frames ``frameskip`` apart from
one trajectory: input = its first frame's latents and its last frame's (the
goal), target = the recorded action blocks between them (z-scored), loss =
MSE. The best-validation checkpoint is kept (``OUT/best.pt``, what
``evaluate`` loads as ``CHECKPOINT/proposal.pt``); ``OUT/last.pt`` resumes.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from wag_plan.atomic_io import check_config_matches, load_torch_checked, save_torch_atomic, write_json_atomic
from wag_plan.model.normalization import NormStats
from wag_plan.model.rollout import WindowBatch
from wag_plan.proposal.policy import (PROPOSAL_KIND, ProposalConfig, ProposalPolicy, proposal_checkpoint,
                                     saved_proposal_config)
from wag_plan.training.data import (SplitWindows, check_resumable_checkpoint, open_slot_cache, read_dataset_meta,
                                    resolve_slots_hash)
from wag_plan.device import apply_threads, resolve_device
from wag_plan.training.distributed import epoch_batches, validation_batches


@dataclass(frozen=True)
class ProposalTrainConfig:
    epochs: int = 10
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.weight_decay < 0:
            raise ValueError(f"invalid proposal training config: {self}")


def _block_mse(predicted: torch.Tensor, target: torch.Tensor, blocks_to_goal: torch.Tensor | None) -> torch.Tensor:
    """MSE over all blocks (batch, horizon, action_dim), or over each window's first k blocks."""
    if blocks_to_goal is None:
        return nn.functional.mse_loss(predicted, target)
    steps = torch.arange(target.shape[1], device=target.device)
    reached = (steps[None, :] < blocks_to_goal[:, None]).to(predicted.dtype)[..., None]  # (batch, horizon, 1)
    return ((predicted - target).square() * reached).sum() / (reached.sum() * target.shape[-1])


def _loss(policy: ProposalPolicy, batch: WindowBatch, blocks_to_goal: torch.Tensor | None = None) -> torch.Tensor:
    """MSE of the blocks proposed from each window's first frame to its goal: its last frame, or
    with ``blocks_to_goal`` (batch,) frame k of window i and only its first k blocks."""
    if blocks_to_goal is None:
        goal_slots, goal_proprio = batch.slots[:, -1], batch.proprio[:, -1]
    else:
        rows = torch.arange(len(blocks_to_goal), device=blocks_to_goal.device)
        goal_slots, goal_proprio = batch.slots[rows, blocks_to_goal], batch.proprio[rows, blocks_to_goal]
    predicted = policy(batch.slots[:, 0], batch.proprio[:, 0], goal_slots, goal_proprio, blocks_to_goal)
    return _block_mse(predicted, batch.actions, blocks_to_goal)


def _blocks_to_goal(policy: ProposalPolicy, ids: torch.Tensor | list[int], random: bool,
                    device: torch.device) -> torch.Tensor | None:
    """k per window for a horizon-conditioned policy: drawn (training, from torch's seeded stream) or
    cycled over the window ids (validation); None for a fixed-horizon policy."""
    c = policy.config
    if not c.horizon_conditioned:
        return None
    if random:
        return torch.randint(1, c.horizon + 1, (len(ids),)).to(device)
    return (torch.as_tensor(ids, dtype=torch.int64) % c.horizon + 1).to(device)


@torch.no_grad()
def _validate(policy: ProposalPolicy, windows: SplitWindows, batch_size: int,
              device: torch.device) -> tuple[float, float]:
    """Mean val MSE of the policy, and of proposing the mean action (all zeros) as the baseline."""
    policy.eval()
    total, zero, count = 0.0, 0.0, 0
    for ids in validation_batches(len(windows), batch_size, 1):
        batch = windows.batch(ids).to(device)
        blocks_to_goal = _blocks_to_goal(policy, ids, False, device)
        total += float(_loss(policy, batch, blocks_to_goal)) * len(ids)
        zero += float(_block_mse(torch.zeros_like(batch.actions), batch.actions, blocks_to_goal)) * len(ids)
        count += len(ids)
    return total / max(count, 1), zero / max(count, 1)


def train_proposal(data_dir: Path, out_dir: Path, cfg: ProposalTrainConfig = ProposalTrainConfig(),
                   model_cfg: ProposalConfig = ProposalConfig(), slots_hash: str = "auto", device: str = "cpu",
                   resume: bool = False, max_minutes: float | None = None, progress: bool = True) -> dict[str, Any]:
    """Train; returns the log header with ``best_val_loss``, ``best_epoch``, ``history``."""
    from tqdm import tqdm

    started = time.monotonic()
    dev = resolve_device(device)
    encoder_hash = resolve_slots_hash(data_dir, slots_hash)
    slots = open_slot_cache(data_dir, encoder_hash, model_cfg.n_slots, model_cfg.slot_dim)
    # The same deterministic statistics as the predictor's, so both read the planner's latents alike.
    stats = NormStats.from_dataset_meta(read_dataset_meta(data_dir), model_cfg.frameskip)
    stats = stats.with_slot_statistics(slots["train"])
    n_frames = model_cfg.horizon + 1
    train_w = SplitWindows(data_dir, "train", slots["train"], n_frames, model_cfg.frameskip, stats)
    val_w = SplitWindows(data_dir, "val", slots["val"], n_frames, model_cfg.frameskip, stats)
    if len(train_w) < cfg.batch_size or len(val_w) == 0:
        raise ValueError(f"{data_dir}: {len(train_w)} train / {len(val_w)} val windows of {n_frames} frames; need "
                         f">= one batch ({cfg.batch_size}) of train and one val window")
    torch.manual_seed(cfg.seed)
    policy = ProposalPolicy(model_cfg).to(dev)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    history: list[dict[str, Any]] = []
    best_val, best_epoch, start_epoch = float("inf"), 0, 1
    if resume:
        checkpoint = load_torch_checked(last_path, PROPOSAL_KIND)
        check_config_matches(last_path, saved_proposal_config(last_path, checkpoint).to_dict(), model_cfg.to_dict())
        check_resumable_checkpoint(last_path, checkpoint, encoder_hash, stats)
        saved_train = {k: v for k, v in checkpoint["training"]["train_config"].items() if k != "epochs"}
        check_config_matches(last_path, saved_train, {k: v for k, v in asdict(cfg).items() if k != "epochs"})
        policy.load_state_dict(checkpoint["state_dict"])
        optimizer.load_state_dict(checkpoint["training"]["optimizer"])
        history = list(checkpoint["training"]["history"])
        best_val, best_epoch = float(checkpoint["training"]["best_val_loss"]), int(checkpoint["training"]["best_epoch"])
        start_epoch = int(checkpoint["epoch"]) + 1
    elif last_path.exists():
        raise ValueError(f"{out_dir} already holds a run (last.pt); pass --resume or choose another --out")
    header = {"proposal_config": model_cfg.to_dict(), "train_config": asdict(cfg), "encoder_hash": encoder_hash,
              "data_dir": str(data_dir), "train_windows": len(train_w), "val_windows": len(val_w)}
    for epoch in range(start_epoch, cfg.epochs + 1):
        # The budget is the run's total: a resumed run counts the epochs of earlier calls.
        if max_minutes is not None and history and sum(row["seconds"] for row in history) >= 60 * max_minutes:
            break
        t0 = time.monotonic()
        policy.train()
        torch.manual_seed(cfg.seed * 1_000 + epoch)
        batches = epoch_batches(len(train_w), cfg.batch_size, cfg.seed, epoch)
        total = 0.0
        for ids in tqdm(batches, desc=f"proposal epoch {epoch}/{cfg.epochs}", leave=False, disable=not progress,
                        mininterval=1.0):
            loss = _loss(policy, train_w.batch(ids).to(dev), _blocks_to_goal(policy, ids, True, dev))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += float(loss.detach())
        val, zero_val = _validate(policy, val_w, cfg.batch_size, dev)
        header["val_loss_of_zero_actions"] = zero_val  # the baseline: always propose the mean action
        improved = val < best_val
        if improved:
            best_val, best_epoch = val, epoch
        history.append({"epoch": epoch, "train_loss": total / len(batches), "val_loss": val,
                        "seconds": round(time.monotonic() - t0, 3), "best": improved})
        out_dir.mkdir(parents=True, exist_ok=True)
        if improved:
            save_torch_atomic(best_path, proposal_checkpoint(policy, stats, encoder_hash, epoch, val))
        training = {"optimizer": optimizer.state_dict(), "train_config": asdict(cfg), "history": history,
                    "best_val_loss": best_val, "best_epoch": best_epoch}
        # The log first: a crash between the two then reruns this epoch on resume, and the rerun
        # rewrites the log; the other order could leave a finished run whose log misses its last epoch.
        write_json_atomic(out_dir / "log.json", {**header, "best_epoch": best_epoch, "best_val_loss": best_val,
                                                 "epochs": history})
        save_torch_atomic(last_path, proposal_checkpoint(policy, stats, encoder_hash, epoch, val, training))
        if progress:
            tqdm.write(f"proposal epoch {epoch}: train {history[-1]['train_loss']:.4f} val {val:.4f} "
                       f"(zero actions {zero_val:.4f}){' best' if improved else ''}")
    header.setdefault("val_loss_of_zero_actions", float("nan"))
    return {**header, "best_epoch": best_epoch, "best_val_loss": best_val, "history": history,
            "seconds": time.monotonic() - started}


def _run(args: argparse.Namespace) -> int:
    apply_threads(args.threads)
    cfg = ProposalTrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed)
    model_cfg = ProposalConfig(width=args.width, hidden_layers=args.hidden_layers,
                               horizon_conditioned=args.horizon_conditioned)
    result = train_proposal(args.data, args.out, cfg, model_cfg, args.slots_hash, args.device, args.resume,
                            args.max_minutes, not args.no_progress)
    print(f"summary: proposal policy best val {result['best_val_loss']:.4f} at epoch {result['best_epoch']} "
          f"(zero actions {result['val_loss_of_zero_actions']:.4f}), {result['seconds']:.0f} s; "
          f"checkpoint {args.out / 'best.pt'}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train-proposal", help="train the goal-conditioned proposal policy that seeds CEM",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    d, m = ProposalTrainConfig(), ProposalConfig()
    p.add_argument("--data", type=Path, required=True, help="dataset directory with its slot cache")
    p.add_argument("--out", type=Path, default=Path("runs/proposal"))
    p.add_argument("--slots-hash", default="auto")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--width", type=int, default=m.width)
    p.add_argument("--hidden-layers", type=int, default=m.hidden_layers)
    p.add_argument("--horizon-conditioned", action="store_true",
                   help="train on goals 1..horizon blocks ahead, told which, so that the policy can be "
                        "replanned every block (`evaluate --planner policy --execute-blocks 1`)")
    p.add_argument("--device", default="auto", choices=("cpu", "cuda", "auto"))
    p.add_argument("--resume", action="store_true")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="start no epoch once the run's epochs (earlier calls' included) took this long")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's own, one per core); give fewer when another job "
                        "shares the cores: oversubscribed threads ran epochs 4-8x slower here")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)
