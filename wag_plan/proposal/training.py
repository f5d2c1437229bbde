"""`wag-plan train-proposal`: fit the proposal policy to the dataset's hindsight goals.

A training pair is a window of ``horizon + 1`` frames ``frameskip`` apart from
one trajectory: input = its first frame's latents and its last frame's (the
goal), target = the recorded action blocks between them (z-scored), loss =
MSE. The best-validation checkpoint is kept (``OUT/best.pt``, what
``evaluate`` loads as ``CHECKPOINT/proposal.pt``); ``OUT/last.pt`` resumes.

``--labels DIR`` adds the teacher-labelled states of ``wag-plan lab label-proposal``
(DAgger, ``lab.dagger``) to every epoch, ``--labels-repeat`` times each, as
batches of their own; ``--init-from`` starts from a trained policy's weights.
``--extra-data DIR`` adds the windows of recorded episodes (``wag-plan evaluate
--record``, encoded) with their own hindsight goals, ``--extra-repeat`` times each:
whatever a recorded episode did is a correct demonstration of reaching the state
it reached, so the policy's own (or a noisy copy's) episodes teach it the states
it drifts into with no teacher at all (goal-conditioned supervised learning).
Validation stays on the expert val split.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from wag_plan.atomic_io import check_config_matches, load_torch_checked, save_torch_atomic, write_json_atomic
from wag_plan.model.normalization import NormStats
from wag_plan.model.rollout import WindowBatch
from wag_plan.proposal.policy import (PROPOSAL_KIND, ProposalConfig, ProposalPolicy, proposal_checkpoint,
                                     saved_proposal_config)
from wag_plan.training.data import (INIT_FROM_STATS_RTOL, MixedWindows, SplitWindows, check_resumable_checkpoint,
                                    check_trained_on, extra_windows, open_slot_cache, read_dataset_meta,
                                    resolve_slots_hash)
from wag_plan.device import apply_threads, resolve_device
from wag_plan.training.distributed import epoch_batches, validation_batches


# The sources of a run saved before --labels, --init-from or --extra-data existed.
NO_SOURCES: dict[str, Any] = {"labels": [], "init_from": None, "extra_data": [], "extra_repeat": None}


@dataclass(frozen=True)
class ProposalTrainConfig:
    epochs: int = 10
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    # Times each teacher label (--labels) appears per epoch: a few thousand labels against
    # hundreds of thousands of expert windows would otherwise barely move the policy.
    labels_repeat: int = 1

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.weight_decay < 0 or self.labels_repeat < 1:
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


def _label_loss(policy: ProposalPolicy, labels: dict[str, torch.Tensor], ids: np.ndarray) -> torch.Tensor:
    """MSE of the policy's leading blocks against the teacher's, at the states the policy reached;
    a block past the one the goal was due in (blocks_to_goal) is not scored, as for the expert."""
    rows = torch.as_tensor(ids, dtype=torch.int64, device=labels["slots"].device)
    k = labels["blocks_to_goal"][rows]
    told = k if policy.config.horizon_conditioned else None
    predicted = policy(labels["slots"][rows], labels["proprio"][rows], labels["goal_slots"][rows],
                       labels["goal_proprio"][rows], told)
    target = labels["actions"][rows]
    return _block_mse(predicted[:, :target.shape[1]], target, k)


def _epoch_schedule(n_windows: int, n_labels: int, cfg: ProposalTrainConfig, epoch: int) -> list[tuple[str, np.ndarray]]:
    """The epoch's batches, ("expert", window ids) and ("labels", label ids), in a seeded order."""
    schedule = [("expert", ids) for ids in epoch_batches(n_windows, cfg.batch_size, cfg.seed, epoch)]
    if n_labels:
        repeated = np.random.default_rng([cfg.seed, epoch, 1]).permutation(np.tile(np.arange(n_labels), cfg.labels_repeat))
        schedule += [("labels", repeated[i:i + cfg.batch_size]) for i in range(0, len(repeated), cfg.batch_size)]
        order = np.random.default_rng([cfg.seed, epoch, 2]).permutation(len(schedule))
        schedule = [schedule[i] for i in order]
    return schedule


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
                   resume: bool = False, max_minutes: float | None = None, progress: bool = True,
                   labels: tuple[Path, ...] = (), init_from: Path | None = None,
                   extra_data: tuple[Path, ...] = (), extra_repeat: int = 1) -> dict[str, Any]:
    """Train; returns the log header with ``best_val_loss``, ``best_epoch``, ``history``.

    labels: ``wag-plan lab label-proposal`` output directories mixed into every epoch; init_from: a
    proposal checkpoint (same config, same slot statistics) whose weights the run starts from;
    extra_data: recorded datasets encoded with the same encoder, whose windows (and hindsight
    goals) join the expert's, ``extra_repeat`` times each."""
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
    epoch_windows: SplitWindows | MixedWindows = train_w
    if extra_data:
        # The policy is validated on the expert's val split alone, so the extra sets need no val window.
        extra_train, _ = extra_windows(extra_data, extra_repeat, encoder_hash, n_frames, model_cfg.frameskip, stats,
                                       model_cfg.n_slots, model_cfg.slot_dim, main_data=data_dir, with_val=False)
        epoch_windows = MixedWindows([(train_w, 1), *extra_train])
    # What the run trains on besides the expert, checked again on --resume.
    sources = {"labels": [str(d) for d in labels], "init_from": None if init_from is None else str(init_from),
               "extra_data": [str(d) for d in extra_data], "extra_repeat": extra_repeat if extra_data else None}
    label_rows = _load_labels(labels, encoder_hash, stats, model_cfg, dev)
    n_labels = 0 if label_rows is None else len(label_rows["slots"])
    torch.manual_seed(cfg.seed)
    policy = ProposalPolicy(model_cfg).to(dev)
    if init_from is not None and not resume:
        _init_weights(policy, Path(init_from), encoder_hash, stats)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    history: list[dict[str, Any]] = []
    best_val, best_epoch, start_epoch = float("inf"), 0, 1
    if resume:
        checkpoint = load_torch_checked(last_path, PROPOSAL_KIND)
        check_config_matches(last_path, saved_proposal_config(last_path, checkpoint).to_dict(), model_cfg.to_dict())
        check_resumable_checkpoint(last_path, checkpoint, encoder_hash, stats)
        # A run saved before labels_repeat existed trained with none: the default.
        saved_train = {"labels_repeat": ProposalTrainConfig.labels_repeat,
                       **{k: v for k, v in checkpoint["training"]["train_config"].items() if k != "epochs"}}
        check_config_matches(last_path, saved_train, {k: v for k, v in asdict(cfg).items() if k != "epochs"})
        check_config_matches(last_path, {**NO_SOURCES, **checkpoint["training"].get("sources", {})}, sources)
        policy.load_state_dict(checkpoint["state_dict"])
        optimizer.load_state_dict(checkpoint["training"]["optimizer"])
        history = list(checkpoint["training"]["history"])
        best_val, best_epoch = float(checkpoint["training"]["best_val_loss"]), int(checkpoint["training"]["best_epoch"])
        start_epoch = int(checkpoint["epoch"]) + 1
    elif last_path.exists():
        raise ValueError(f"{out_dir} already holds a run (last.pt); pass --resume or choose another --out")
    header = {"proposal_config": model_cfg.to_dict(), "train_config": asdict(cfg), "encoder_hash": encoder_hash,
              "data_dir": str(data_dir), "train_windows": len(train_w), "val_windows": len(val_w)}
    if labels or init_from is not None or extra_data:  # only then, so earlier runs' logs read as they did
        header.update(sources, teacher_labels=n_labels)
    if extra_data:
        header["extra_windows_per_epoch"] = len(epoch_windows) - len(train_w)
    for epoch in range(start_epoch, cfg.epochs + 1):
        # The budget is the run's total: a resumed run counts the epochs of earlier calls.
        if max_minutes is not None and history and sum(row["seconds"] for row in history) >= 60 * max_minutes:
            break
        t0 = time.monotonic()
        policy.train()
        torch.manual_seed(cfg.seed * 1_000 + epoch)
        batches = _epoch_schedule(len(epoch_windows), n_labels, cfg, epoch)
        total = 0.0
        for source, ids in tqdm(batches, desc=f"proposal epoch {epoch}/{cfg.epochs}", leave=False,
                                disable=not progress, mininterval=1.0):
            if source == "labels":
                assert label_rows is not None
                loss = _label_loss(policy, label_rows, ids)
            else:
                loss = _loss(policy, epoch_windows.batch(ids).to(dev), _blocks_to_goal(policy, ids, True, dev))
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
                    "best_val_loss": best_val, "best_epoch": best_epoch, "sources": sources}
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


def _load_labels(dirs: tuple[Path, ...], encoder_hash: str, stats: NormStats, model_cfg: ProposalConfig,
                 device: torch.device) -> dict[str, torch.Tensor] | None:
    """The teacher labels of ``dirs`` as tensors on ``device``, checked against the policy's shapes."""
    if not dirs:
        return None
    from wag_plan.proposal.teacher_labels import load_label_dirs

    found = load_label_dirs(tuple(dirs), encoder_hash, stats)
    expected = (model_cfg.n_slots, model_cfg.slot_dim)
    if tuple(found.slots.shape[1:]) != expected or found.actions.shape[-1] != model_cfg.action_dim:
        raise ValueError(f"--labels hold slots {found.slots.shape[1:]} and blocks of {found.actions.shape[-1]}, the "
                         f"policy reads {expected} and proposes blocks of {model_cfg.action_dim}")
    if found.actions.shape[1] > model_cfg.horizon:
        raise ValueError(f"--labels hold {found.actions.shape[1]} blocks, the policy proposes {model_cfg.horizon}")
    arrays = {f.name: torch.as_tensor(getattr(found, f.name)) for f in dataclasses.fields(found)}
    return {name: value.to(device) for name, value in arrays.items()}


def _init_weights(policy: ProposalPolicy, path: Path, encoder_hash: str, stats: NormStats) -> None:
    """Load a trained policy's weights into ``policy``: same config, made on the same slots."""
    checkpoint = load_torch_checked(path, PROPOSAL_KIND)
    check_config_matches(path, saved_proposal_config(path, checkpoint).to_dict(), policy.config.to_dict())
    check_trained_on(path, checkpoint, encoder_hash, stats,
                     other_cache="--init-from weights fit another encoder's slots",
                     other_stats="start --init-from on the dataset it was trained on", rtol=INIT_FROM_STATS_RTOL)
    policy.load_state_dict(checkpoint["state_dict"])


def _run(args: argparse.Namespace) -> int:
    apply_threads(args.threads)
    cfg = ProposalTrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                              labels_repeat=args.labels_repeat)
    model_cfg = ProposalConfig(width=args.width, hidden_layers=args.hidden_layers,
                               horizon_conditioned=args.horizon_conditioned)
    result = train_proposal(args.data, args.out, cfg, model_cfg, args.slots_hash, args.device, args.resume,
                            args.max_minutes, not args.no_progress, tuple(args.labels), args.init_from,
                            tuple(args.extra_data), args.extra_repeat)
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
    p.add_argument("--labels", type=Path, nargs="+", default=(), metavar="DIR",
                   help="teacher-labelled states from `wag-plan lab label-proposal --out DIR` (DAgger), mixed into "
                        "every epoch")
    p.add_argument("--labels-repeat", type=int, default=d.labels_repeat,
                   help="each --labels state appears this many times per epoch (default %(default)s)")
    p.add_argument("--init-from", type=Path, default=None, metavar="PROPOSAL.pt",
                   help="start from this trained policy's weights (same --width/--hidden-layers, same slots)")
    p.add_argument("--extra-data", type=Path, nargs="+", default=(), metavar="DIR",
                   help="recorded episodes (`wag-plan evaluate --record DIR`, then `wag-plan encode --data DIR`) "
                        "whose windows and hindsight goals join the expert's every epoch")
    p.add_argument("--extra-repeat", type=int, default=1,
                   help="each --extra-data window appears this many times per epoch (default %(default)s)")
    p.add_argument("--device", default="auto", choices=("cpu", "cuda", "auto"))
    p.add_argument("--resume", action="store_true")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="start no epoch once the run's epochs (earlier calls' included) took this long")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's own, one per core); give fewer when another job "
                        "shares the cores: oversubscribed threads ran epochs 4-8x slower here")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)
