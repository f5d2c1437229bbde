"""The predictor training loop: epochs over slot-cache windows, validation, checkpoints, resume.

Determinism: every random draw derives from the seed. The epoch's window
order from (seed, epoch); random masks from (seed, epoch, step) over the whole
global batch; torch's global generator (dropout, uniform graphs) is reseeded
from (seed, epoch, rank) at the start of each epoch. So a run resumed from
``last.pt`` (model, optimizer, epoch counter, log) after a whole epoch continues
bit for bit as if it had never stopped, without carrying generator states
around. An epoch cut by ``--max-minutes`` is not finished on resume: training
goes on with the next epoch.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from wag_plan.atomic_io import check_config_matches, load_torch_checked, save_torch_atomic
from wag_plan.model.checkpoint import PREDICTOR_KIND, build_predictor, checkpoint_dict
from wag_plan.model.config import GRAPH_FIELDS, PredictorConfig, config_from_dict
from wag_plan.model.normalization import NormStats
from wag_plan.model.rollout import LatentPredictor, WindowBatch, future_loss
from wag_plan.training.config import TrainConfig
from wag_plan.training.data import (INIT_FROM_STATS_RTOL, MixedWindows, SplitWindows, check_resumable_checkpoint,
                                    check_trained_on, extra_windows, open_slot_cache, read_dataset_meta,
                                    resolve_slots_hash)
from wag_plan.training.distributed import (Distributed, epoch_batches, init_distributed, shard_bounds,
                                           shutdown_distributed, validation_batches)
from wag_plan.training.logs import write_logs

# Tags that keep the derived seeds of different uses apart.
_TAG_STEP, _TAG_VALIDATION, _TAG_TORCH = 1, 2, 3


def derived_seed(*parts: int) -> int:
    """A 63-bit seed from integers (numpy's SeedSequence mixes them)."""
    return int(np.random.SeedSequence(list(parts)).generate_state(1, dtype=np.uint64)[0] & ((1 << 63) - 1))


def seeded_generator(*parts: int) -> torch.Generator:
    return torch.Generator().manual_seed(derived_seed(*parts))


@dataclass(frozen=True)
class TrainOptions:
    data_dir: Path
    out_dir: Path
    model: PredictorConfig
    train: TrainConfig
    slots_hash: str = "auto"
    device: str = "auto"
    resume: bool = False
    max_minutes: float | None = None
    progress: bool = True
    # Windows of further datasets (the planner's recorded episodes, `evaluate --record`, one per
    # round of data aggregation) added to every epoch, ``extra_repeat`` times each; their val
    # splits are reported together, not selected on.
    extra_data: tuple[Path, ...] = ()
    extra_repeat: int | tuple[int, ...] = 1  # one count for all extra sets, or one each
    # Start from these predictor weights (fine-tuning) instead of a fresh initialisation.
    init_from: Path | None = None
    # Train on the first ``max_episodes`` episodes of --data's train split only (data-volume curves);
    # validation and the normalisation statistics still come from the whole dataset.
    max_episodes: int | None = None

    def sources(self) -> dict[str, Any]:
        """What a resumed run must share with the one it continues, beyond the configs."""
        return {"extra_data": [str(path) for path in self.extra_data] or None,
                # A single count stays an int, as runs made before per-set counts recorded it.
                "extra_repeat": (None if not self.extra_data else self.extra_repeat
                                 if isinstance(self.extra_repeat, int) else list(self.extra_repeat)),
                "init_from": None if self.init_from is None else str(self.init_from),
                "max_episodes": self.max_episodes}


@dataclass(frozen=True)
class TrainSummary:
    epochs_done: int
    best_epoch: int
    best_val_loss: float
    history: list[dict[str, Any]]
    stopped_early: bool
    seconds: float
    main_process: bool


def base_learning_rates(cfg: TrainConfig) -> dict[str, float]:
    """The paper's three learning rates, by parameter group name."""
    return {"predictor": cfg.lr_predictor, "proprio_encoder": cfg.lr_proprio, "action_encoder": cfg.lr_action}


def optimizer_param_groups(model: LatentPredictor, cfg: TrainConfig) -> list[dict[str, Any]]:
    """Three groups: proprio encoder, action encoder, everything else. A predictor without a
    tokenizer (the MLP reads proprio and actions in its first layer) has empty encoder groups."""
    tokenizer = getattr(model, "tokenizer", None)
    proprio = [] if tokenizer is None else list(tokenizer.proprio_encoder.parameters())
    action = [] if tokenizer is None else list(tokenizer.action_encoder.parameters())
    encoder_ids = {id(p) for p in proprio + action}
    rest = [p for p in model.parameters() if id(p) not in encoder_ids]
    rates = base_learning_rates(cfg)
    return [{"params": params, "lr": rates[name], "name": name}
            for name, params in (("predictor", rest), ("proprio_encoder", proprio), ("action_encoder", action))]


class _Budget:
    """Wall-clock limit, agreed on by all processes (else one would wait forever for the others).

    ``spent_s``: what earlier calls of a resumed run already trained (its epochs' seconds), so
    that ``max_minutes`` is the run's total and a resumed run stops where an uninterrupted one would.
    """

    def __init__(self, max_minutes: float | None, ctx: Distributed, spent_s: float = 0.0) -> None:
        self.deadline = None if max_minutes is None else time.monotonic() + 60.0 * max_minutes - spent_s
        self.ctx = ctx

    def exhausted(self) -> bool:
        if self.deadline is None:
            return False
        flag = torch.tensor([1.0 if time.monotonic() > self.deadline else 0.0], device=self.ctx.device)
        self.ctx.all_reduce_sum(flag)
        return bool(flag.item() > 0)


def _sum_losses(ctx: Distributed, sums: torch.Tensor) -> list[float]:
    """sums: (k + 1,) = k losses * n, then n, summed locally -> the k global means."""
    ctx.all_reduce_sum(sums)
    n = max(float(sums[-1]), 1.0)
    return [float(v) / n for v in sums[:-1]]


def rollout_loss(model: LatentPredictor, window: WindowBatch) -> Tensor:
    """L_futu of the plain rollout a planner calls: nothing masked, the recorded action blocks.

    The training loss (``model(window)``) hides masked slots in the history even when
    lambda_mask is 0, so it is not the loss of the rollout the planner uses; two of our
    predictors ranked in opposite orders by the two (README, World model)."""
    th = model.config.history_len
    predicted = model.rollout(*window.rollout_inputs(th))
    return future_loss(predicted.slots, predicted.proprio, window.slots[:, th:], window.proprio[:, th:],
                       model.config.proprio_loss_weight)


@torch.no_grad()
def evaluate(model: LatentPredictor, windows: SplitWindows | MixedWindows, batch_size: int, ctx: Distributed,
             seed: int) -> list[float]:
    """Mean (total, mask, futu, rollout) loss over the split, masks and random graphs drawn the
    same way every epoch; rollout = ``rollout_loss``."""
    model.eval()
    sums = torch.zeros(5, dtype=torch.float64, device=ctx.device)
    # The uniform-graph ablations draw edges from torch's global generator: seeded per batch here
    # (and restored after), so every epoch's val loss sees the same graphs, whatever trained before.
    with torch.random.fork_rng(devices=[ctx.device] if ctx.device.type == "cuda" else []):
        for index, ids in enumerate(validation_batches(len(windows), batch_size, ctx.world_size)):
            torch.manual_seed(derived_seed(_TAG_VALIDATION, seed, index, ctx.rank))
            lo, hi = shard_bounds(len(ids), ctx.rank, ctx.world_size)
            shard = ctx.shard(len(ids), seeded_generator(_TAG_VALIDATION, seed, index))
            window = windows.batch(ids[lo:hi]).to(ctx.device)
            parts = model(window, shard)
            rollout = parts.futu if model.future_loss_is_rollout_loss else rollout_loss(model, window)
            n = hi - lo
            sums += torch.stack([parts.total * n, parts.mask * n, parts.futu * n, rollout * n,
                                 torch.tensor(float(n), device=ctx.device)]).to(sums)
    return _sum_losses(ctx, sums)


def set_learning_rates(optimizer: torch.optim.Optimizer, cfg: TrainConfig, factor: float) -> None:
    """Every group's rate = its base rate in ``cfg`` (by group name) x ``factor``."""
    base = base_learning_rates(cfg)
    for group in optimizer.param_groups:
        group["lr"] = base[group["name"]] * factor


def _train_epoch(wrapped: nn.Module, model: LatentPredictor, optimizer: torch.optim.Optimizer,
                 windows: SplitWindows | MixedWindows, cfg: TrainConfig, epoch: int, ctx: Distributed,
                 budget: _Budget, progress: bool) -> tuple[list[float], int, bool]:
    """One pass over the epoch's batches. Returns mean losses, batches done, whether cut short."""
    model.train()
    torch.manual_seed(derived_seed(_TAG_TORCH, cfg.seed, epoch, ctx.rank))
    batches = epoch_batches(len(windows), cfg.batch_size, cfg.seed, epoch)[:cfg.epoch_batches]
    sums = torch.zeros(4, dtype=torch.float64, device=ctx.device)
    bar = tqdm(batches, desc=f"epoch {epoch}/{cfg.epochs}", unit="batch", disable=not (progress and ctx.is_main),
               leave=False, mininterval=1.0)
    done, cut = 0, False
    for step, ids in enumerate(bar):
        lo, hi = shard_bounds(len(ids), ctx.rank, ctx.world_size)
        shard = ctx.shard(len(ids), seeded_generator(_TAG_STEP, cfg.seed, epoch, step))
        # Set from (epoch, step) alone, so a resumed run follows the same schedule with no state.
        set_learning_rates(optimizer, cfg, cfg.lr_factor(epoch, step, len(batches)))
        with torch.autocast(ctx.device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bfloat16"):
            parts = wrapped(windows.batch(ids[lo:hi]).to(ctx.device), shard)
        optimizer.zero_grad(set_to_none=True)
        parts.total.backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        n = hi - lo
        sums += torch.stack([parts.total.detach() * n, parts.mask.detach() * n, parts.futu.detach() * n,
                             torch.tensor(float(n), device=ctx.device)]).to(sums)
        done += 1
        if step % 20 == 0:
            bar.set_postfix(loss=f"{parts.total.item():.4f}")
        if budget.exhausted():
            cut = done < len(batches)
            break
    bar.close()
    return _sum_losses(ctx, sums), done, cut


def _check_resumable(path: Path, checkpoint: dict[str, Any], options: TrainOptions, encoder_hash: str,
                     stats: NormStats) -> None:
    # As loaded: a field the checkpoint predates takes its default, as it does in the model.
    check_config_matches(path, config_from_dict(checkpoint["config"]).to_dict(), options.model.to_dict())
    check_resumable_checkpoint(path, checkpoint, encoder_hash, stats)
    # Runs saved before the schedule existed trained at constant rates, before --precision in float32,
    # before --epoch-batches whole epochs.
    saved = {"lr_schedule": "constant", "lr_final": TrainConfig.lr_final, "precision": "float32", "epoch_batches": None,
             **checkpoint["training"]["train_config"]}
    check_config_matches(path, saved, options.train.identity())
    # Runs saved before these options existed had none of them.
    sources = dict(checkpoint["training"].get("sources", replace(options, extra_data=(), init_from=None).sources()))
    sources.setdefault("max_episodes", None)  # runs saved before --max-episodes
    if isinstance(sources["extra_data"], str):  # runs saved when --extra-data took one directory
        sources["extra_data"] = [sources["extra_data"]]
    check_config_matches(path, sources, options.sources())


def _init_weights(model: LatentPredictor, options: TrainOptions, encoder_hash: str, stats: NormStats) -> None:
    """Load ``options.init_from``'s weights, refused unless they were trained for this model on these slots."""
    path = options.init_from
    checkpoint = load_torch_checked(path, PREDICTOR_KIND)
    saved, requested = config_from_dict(checkpoint["config"]).to_dict(), options.model.to_dict()
    if saved["predictor"] == requested["predictor"] == "wag":
        # The graph holds no weights: the same weights may pass their messages on another graph.
        saved = {**saved, **{name: requested[name] for name in GRAPH_FIELDS}}
    check_config_matches(path, saved, requested)
    check_trained_on(path, checkpoint, encoder_hash, stats,
                     other_cache="--init-from weights fit another encoder's slots",
                     other_stats="fine-tune --init-from on the dataset it was trained on",
                     rtol=INIT_FROM_STATS_RTOL)
    model.load_state_dict(checkpoint["state_dict"])


def train(options: TrainOptions) -> TrainSummary:
    """Train a predictor; writes RUN_DIR/{best.pt,last.pt,log.csv,log.json}."""
    ctx = init_distributed(options.device)
    try:
        return _train(options, ctx)
    finally:
        shutdown_distributed(ctx)


def _train(options: TrainOptions, ctx: Distributed) -> TrainSummary:
    started = time.monotonic()
    cfg, model_cfg, out_dir = options.train, options.model, options.out_dir
    if cfg.batch_size % ctx.world_size:
        raise ValueError(f"--batch-size {cfg.batch_size} is the global batch; it must divide evenly over "
                         f"{ctx.world_size} processes")
    meta = read_dataset_meta(options.data_dir)
    encoder_hash = resolve_slots_hash(options.data_dir, options.slots_hash)
    slots = open_slot_cache(options.data_dir, encoder_hash, model_cfg.n_slots, model_cfg.slot_dim)
    stats = NormStats.from_dataset_meta(meta, model_cfg.frameskip).with_slot_statistics(slots["train"])
    n_frames = model_cfg.history_len + model_cfg.pred_len
    train_windows = SplitWindows(options.data_dir, "train", slots["train"], n_frames, model_cfg.frameskip, stats,
                                 max_episodes=options.max_episodes)
    val_windows = SplitWindows(options.data_dir, "val", slots["val"], n_frames, model_cfg.frameskip, stats)
    if len(train_windows) < cfg.batch_size:
        raise ValueError(f"the train split has {len(train_windows)} windows of {n_frames} frames, fewer than "
                         f"one batch of {cfg.batch_size}; lower --batch-size")
    if len(val_windows) < ctx.world_size:
        raise ValueError(f"the val split has {len(val_windows)} windows of {n_frames} frames; need >= "
                         f"{ctx.world_size}")
    extra_val: MixedWindows | None = None
    epoch_windows: SplitWindows | MixedWindows = train_windows
    if options.extra_data:
        extra_train, extra_val = extra_windows(options.extra_data, options.extra_repeat, encoder_hash, n_frames,
                                               model_cfg.frameskip, stats, model_cfg.n_slots, model_cfg.slot_dim,
                                               main_data=options.data_dir)
        assert extra_val is not None  # with_val
        epoch_windows = MixedWindows([(train_windows, 1), *extra_train])
        if len(extra_val) < ctx.world_size:
            raise ValueError(f"--extra-data's val split has {len(extra_val)} windows of {n_frames} frames; need >= "
                             f"{ctx.world_size}")

    full_batches = len(epoch_windows) // cfg.batch_size
    if cfg.epoch_batches is not None and cfg.epoch_batches > full_batches:
        # Silently training fewer steps would break what the cap is for: equal steps across datasets.
        raise ValueError(f"--epoch-batches {cfg.epoch_batches} is more than the {full_batches} full batches of "
                         f"{cfg.batch_size} an epoch of this data holds; lower it (at most {full_batches}) or drop it")

    torch.manual_seed(cfg.seed)  # same initial weights in every process
    model = build_predictor(model_cfg)
    if options.init_from is not None and not options.resume:
        _init_weights(model, options, encoder_hash, stats)
    model = model.to(ctx.device)
    optimizer = torch.optim.AdamW(optimizer_param_groups(model, cfg), weight_decay=cfg.weight_decay)
    history: list[dict[str, Any]] = []
    best_val, best_epoch, start_epoch = math.inf, 0, 1
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    if options.resume:
        checkpoint = load_torch_checked(last_path, PREDICTOR_KIND)
        _check_resumable(last_path, checkpoint, options, encoder_hash, stats)
        model.load_state_dict(checkpoint["state_dict"])
        training = checkpoint["training"]
        optimizer.load_state_dict(training["optimizer"])
        history = list(training["history"])
        best_val, best_epoch = float(training["best_val_loss"]), int(training["best_epoch"])
        start_epoch = int(checkpoint["epoch"]) + 1
    elif last_path.exists():
        raise ValueError(f"{out_dir} already holds a run (last.pt); pass --resume to continue it or choose "
                         "another --out")

    wrapped: nn.Module = model
    if ctx.active:
        # A KNN graph may leave the action token nobody's neighbour in a step, so its encoder can
        # go without a gradient; DDP must then not wait for it. No device_ids: the batches are
        # already on this process's device, so DDP has nothing to scatter.
        wrapped = DistributedDataParallel(model, device_ids=None, find_unused_parameters=True)
    header = {"predictor_config": model_cfg.to_dict(), "train_config": cfg.to_dict(),
              "data": {"data_dir": str(options.data_dir), "encoder_hash": encoder_hash,
                       "train_windows": len(train_windows), "val_windows": len(val_windows),
                       "world_size": ctx.world_size, **options.sources(),
                       "extra_windows": None if extra_val is None else len(epoch_windows) - len(train_windows)},
              "epoch_definition": "one pass over all full global batches of the train split's windows (and the "
                                  "--extra-data train windows, each --extra-repeat times); with --epoch-batches N "
                                  "the first N of that pass's shuffled batches"}
    budget = _Budget(options.max_minutes, ctx, spent_s=sum(float(row["seconds"]) for row in history))
    # A resumed run whose budget earlier calls already spent trains no further.
    spent = bool(history) and budget.exhausted()
    stopped_early = spent and len(history) < cfg.epochs
    last_epoch = start_epoch - 1 if spent else cfg.epochs
    for epoch in range(start_epoch, last_epoch + 1):
        epoch_start = time.monotonic()
        train_losses, n_batches, cut = _train_epoch(wrapped, model, optimizer, epoch_windows, cfg, epoch, ctx,
                                                    budget, options.progress)
        val_losses = evaluate(model, val_windows, cfg.batch_size, ctx, cfg.seed)
        extra = {} if extra_val is None else \
            {"val_extra_rollout": evaluate(model, extra_val, cfg.batch_size, ctx, cfg.seed)[3]}
        improved = val_losses[0] < best_val
        if improved:
            best_val, best_epoch = val_losses[0], epoch
        row = {"epoch": epoch, "train_loss": train_losses[0], "train_mask": train_losses[1],
               "train_futu": train_losses[2], "val_loss": val_losses[0], "val_mask": val_losses[1],
               "val_futu": val_losses[2], "val_rollout": val_losses[3], **extra,
               "seconds": round(time.monotonic() - epoch_start, 3), "batches": n_batches, "partial": cut,
               "best": improved}
        history.append(row)
        if ctx.is_main:
            out_dir.mkdir(parents=True, exist_ok=True)
            if improved:
                save_torch_atomic(best_path, checkpoint_dict(model, stats, encoder_hash, epoch, val_losses[0]))
            training = {"optimizer": optimizer.state_dict(), "train_config": cfg.identity(), "history": history,
                        "best_val_loss": best_val, "best_epoch": best_epoch, "sources": options.sources()}
            save_torch_atomic(last_path, checkpoint_dict(model, stats, encoder_hash, epoch, val_losses[0],
                                                         training))
            write_logs(out_dir, history, {**header, "best_epoch": best_epoch, "best_val_loss": best_val})
            if options.progress:
                tqdm.write(f"epoch {epoch}/{cfg.epochs}: train {train_losses[0]:.5f} val {val_losses[0]:.5f} "
                           f"(mask {val_losses[1]:.5f}, futu {val_losses[2]:.5f}, rollout {val_losses[3]:.5f})"
                           f"{' best' if improved else ''} "
                           f"{row['seconds']:.1f}s")
        ctx.barrier()
        if cut or budget.exhausted():
            stopped_early = epoch < cfg.epochs or cut
            break
    return TrainSummary(len(history), best_epoch, best_val, history, stopped_early, time.monotonic() - started,
                        ctx.is_main)
