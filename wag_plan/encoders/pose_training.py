"""Training of the pose encoder: keypoint regression on frames with known poses; resumable.

Each batch mixes frames rendered from uniformly random poses (``random_fraction``; the renderer
draws ~12k frames/s, so they cost nothing and cover poses the expert never visits) with frames of
a dataset's train split, whose stored states are the labels. Validation reads the pose errors of
fixed held-out frames (the dataset's val split, or random renders without a dataset); ``out``
receives the best weights by :func:`pose_score` (or the latest with ``keep="last"``) and
``out`` + ``.state.pt`` the latest model, optimiser, counters and random streams, so that a
resumed run continues exactly where an interrupted one stopped.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX, WORLD_SIZE
from envs.render import PushTRenderer
from wag_plan.atomic_io import check_config_matches, load_torch_checked, save_torch_atomic
from wag_plan.device import resolve_device
from wag_plan.encoders.frames import FrameSplit, evenly_spaced_rows, random_states
from wag_plan.encoders.pose_encoder import POSE_KIND, PoseEncoderConfig, PoseSlotEncoder, _config_dict, \
    block_keypoints
from wag_plan.encoders.slot_attention import pixels_to_tensor
from wag_plan.encoders.slot_cache import dataset_fingerprint
from wag_plan.encoders.pose_readout import pose_errors

STATE_SUFFIX = ".state.pt"
TRAIN_STATE_KIND = "pose_encoder_train_state"
VAL_SEED = 10_000  # the random-pose validation frames: never drawn by a training stream (seeded from 0 ..)


@dataclass(frozen=True)
class PoseTrainConfig:
    batch_size: int = 64
    steps: int = 12_000             # the cosine schedule's length (~12 min on 2 cores; a minutes budget may stop it earlier)
    lr: float = 2e-3
    lr_final: float = 0.02          # fraction of lr at the end of the schedule
    warmup_steps: int = 50
    weight_decay: float = 1e-4
    huber_px: float = 1.0           # the keypoint loss is quadratic below this error, linear above
    heatmap_weight: float = 1.0     # the heatmaps' cross-entropy against the keypoints' cells
    random_fraction: float = 0.5    # share of each batch rendered from random poses (1.0 without data)
    val_every: int = 500
    val_frames: int = 1000
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.random_fraction <= 1.0:
            raise ValueError(f"random_fraction must be in [0, 1], got {self.random_fraction}")
        if self.batch_size < 1 or self.steps < 1 or self.val_every < 1 or self.val_frames < 1:
            raise ValueError("batch_size, steps, val_every and val_frames must be >= 1")


def lr_at(step: int, cfg: PoseTrainConfig) -> float:
    warm = min(1.0, (step + 1) / max(1, cfg.warmup_steps))
    progress = min(1.0, step / cfg.steps)
    return cfg.lr * warm * (cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * progress)))


def pose_score(errors: dict[str, float]) -> float:
    """Higher is better: minus the median errors in units of the success thresholds."""
    return -((errors["agent_px"] + errors["block_px"]) / SUCCESS_POS_PX + errors["angle_rad"] / SUCCESS_ANGLE_RAD)


def cell_targets(points: torch.Tensor, grid: int) -> torch.Tensor:
    """points (B, K, 2) world px -> (B, K, grid*grid) bilinear weights on the four nearest cell centres
    (row-major), so that the weighted mean of the cell centres is the point itself (inside the grid)."""
    u = (points / (WORLD_SIZE / grid) - 0.5).clamp(0, grid - 1 - 1e-4)       # cell-centre coordinates
    i0 = u.floor()
    frac = u - i0
    i0 = i0.long()
    target = points.new_zeros(*points.shape[:2], grid * grid)
    for dx in (0, 1):
        for dy in (0, 1):
            wx = frac[..., 0] if dx else 1 - frac[..., 0]
            wy = frac[..., 1] if dy else 1 - frac[..., 1]
            index = (i0[..., 1] + dy) * grid + (i0[..., 0] + dx)
            target.scatter_add_(-1, index[..., None], (wx * wy)[..., None])
    return target


def keypoint_loss(model: PoseSlotEncoder, pixels: np.ndarray, states: np.ndarray, cfg: PoseTrainConfig,
                  device: torch.device) -> torch.Tensor:
    """Huber loss (px) of the keypoints against the true poses' plus ``heatmap_weight`` times the
    cross-entropy of each heatmap against the keypoint's bilinear cell weights: the cross-entropy
    gives every cell a direct signal from the first step (a near-uniform softmax gives its mean
    almost none), the Huber term the sub-cell precision. pixels (B, H, W, 3) uint8."""
    logits, offsets = model.heatmaps(pixels_to_tensor(pixels, device))
    target = block_keypoints(torch.as_tensor(states[:, :5], dtype=torch.float32, device=device))
    kp = model.keypoints_from_heatmaps(logits, offsets)
    ce = -(cell_targets(target, model.config.grid) * logits.log_softmax(-1)).sum(-1).mean()
    return F.huber_loss(kp, target, delta=cfg.huber_px) + cfg.heatmap_weight * ce


class TrainingFrames:
    """The batch stream: random renders and (optionally) a dataset's train split, from one seeded rng."""

    def __init__(self, data_dir: str | Path | None, image_size: int, cfg: PoseTrainConfig) -> None:
        self.split = FrameSplit(data_dir, "train") if data_dir is not None else None
        if self.split is not None and self.split.size != image_size:
            raise ValueError(f"{data_dir} holds {self.split.size} px frames, the encoder reads {image_size} px: "
                             f"train with --image-size {self.split.size} or use a dataset rendered at {image_size}")
        self.renderer = PushTRenderer(image_size)
        self.cfg = cfg
        self.n_random = cfg.batch_size if self.split is None else int(round(cfg.random_fraction * cfg.batch_size))

    def batch(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """-> pixels (B, H, W, 3) uint8, states (B, 7) float32."""
        states = random_states(self.n_random, rng)
        pixels = [self.renderer.frame(s) for s in states]
        n_data = self.cfg.batch_size - self.n_random
        if n_data and self.split is not None:
            px, st, _ = self.split.batch(rng.integers(0, len(self.split), n_data), with_masks=False)
            return np.concatenate([np.stack(pixels), px]) if pixels else px, np.concatenate([states, st])
        return np.stack(pixels), states


def validation_frames(data_dir: str | Path | None, image_size: int, n: int) -> dict[str, tuple[np.ndarray, ...]]:
    """Held-out frames by name: "random" (random poses) and, with a dataset, "val" (its val split)."""
    renderer = PushTRenderer(image_size)
    st = random_states(n, np.random.default_rng(VAL_SEED))
    out = {"random": (np.stack([renderer.frame(s) for s in st]), st)}
    if data_dir is not None:
        val = FrameSplit(data_dir, "val")
        px, vst, _ = val.batch(evenly_spaced_rows(len(val), n), with_masks=False)
        out["val"] = (px, vst)
    return out


def pose_precision(model: PoseSlotEncoder, pixels: np.ndarray, states: np.ndarray,
                   batch_size: int = 500) -> dict[str, float]:
    """Median agent / block px, block angle rad and share within success of the encoder's poses."""
    was = model.training
    model.eval()
    est = np.concatenate([model.poses(pixels[i:i + batch_size]).cpu().numpy()
                          for i in range(0, len(pixels), batch_size)])
    model.train(was)
    return pose_errors(est, states)


def train_pose_encoder(out: str | Path, data_dir: str | Path | None = None, minutes: float | None = None,
                       cfg: PoseTrainConfig = PoseTrainConfig(),
                       model_cfg: PoseEncoderConfig = PoseEncoderConfig(), resume: bool = False,
                       device: str = "auto", progress: bool = True, keep: str = "best") -> dict[str, Any]:
    """Train for ``cfg.steps`` steps in total, or until ``minutes`` of training wall clock in total
    (a resumed state's time counts). Returns the info stored in the checkpoint written to ``out``."""
    if keep not in ("best", "last"):
        raise ValueError(f"keep must be 'best' or 'last', got {keep!r}")
    out = Path(out)
    state_path = out.with_name(out.name + STATE_SUFFIX)
    dev = resolve_device(device)
    frames = TrainingFrames(data_dir, model_cfg.image_size, cfg)
    fingerprint = dataset_fingerprint(data_dir) if data_dir is not None else None
    torch.manual_seed(cfg.seed)
    model = PoseSlotEncoder(model_cfg).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    step, trained_s, best_score, history = 0, 0.0, -math.inf, []
    if resume and state_path.is_file():
        st = load_torch_checked(state_path, TRAIN_STATE_KIND)
        check_config_matches(state_path, st["config"], _config_dict(model_cfg))
        check_config_matches(state_path, st["train_config"], asdict(cfg))
        if st["data_fingerprint"] != fingerprint:
            raise ValueError(f"{state_path} was trained on other data (fingerprint {st['data_fingerprint']}, "
                             f"now {fingerprint}): train into another --out")
        model.load_state_dict(st["state_dict"])
        opt.load_state_dict(st["optimizer"])
        step, trained_s, best_score, history = st["step"], st["trained_s"], st["best_score"], list(st["history"])
        rng.bit_generator.state = st["rng_state"]
    elif resume:
        print(f"no training state at {state_path}: starting from scratch")

    val_sets = validation_frames(data_dir, model_cfg.image_size, cfg.val_frames)
    t_start = time.monotonic()
    deadline = t_start + 60.0 * minutes - trained_s if minutes is not None else math.inf
    bar = tqdm(total=cfg.steps, initial=step, disable=not progress, desc="train pose encoder", unit="step",
               dynamic_ncols=True)
    best_info: dict[str, Any] = {}

    def validate_and_save() -> None:
        nonlocal best_score, best_info
        errors = {name: pose_precision(model, px, st) for name, (px, st) in val_sets.items()}
        # The dataset's frames are what planning sees; random poses only when there is no dataset.
        score = pose_score(errors["val" if "val" in errors else "random"])
        now_s = trained_s + time.monotonic() - t_start
        history.append({"step": step, "train_s": round(now_s, 1), "score": score, **errors})
        bar.write(f"[val] step {step} t={now_s / 60:.1f} min " + " | ".join(
            f"{name}: agent {e['agent_px']:.2f} px block {e['block_px']:.2f} px {e['angle_rad']:.4f} rad "
            f"within {e['within_success']:.3f}" for name, e in errors.items()))
        improved = score > best_score
        best_score = max(best_score, score)
        if improved or keep == "last":
            best_info = {"objective": "pose keypoints", "step": step, "train_s": round(now_s, 1), "val": errors,
                         "score": score, "train_config": asdict(cfg),
                         "data_dir": None if data_dir is None else str(data_dir),
                         "signals": "simulator poses of random renders" + ("" if data_dir is None else
                                                                          " and of the dataset's frames")}
            save_torch_atomic(out, model.checkpoint(best_info))
        save_torch_atomic(state_path, {"kind": TRAIN_STATE_KIND, "config": _config_dict(model_cfg),
                                       "train_config": asdict(cfg), "data_fingerprint": fingerprint,
                                       "state_dict": model.state_dict(), "optimizer": opt.state_dict(),
                                       "step": step, "trained_s": now_s, "best_score": best_score,
                                       "history": history, "rng_state": rng.bit_generator.state})

    model.train()
    last_val = step
    while step < cfg.steps and time.monotonic() < deadline:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        pixels, states = frames.batch(rng)
        loss = keypoint_loss(model, pixels, states, cfg, dev)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        bar.update(1)
        if step % 20 == 0:
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        if step - last_val >= cfg.val_every:
            validate_and_save()
            last_val = step
    if step != last_val or not history or (keep == "last" and not best_info):
        validate_and_save()
    bar.close()
    if not best_info:  # a resumed run whose earlier best is still the best
        best_info = load_torch_checked(out, POSE_KIND)["info"]
    return dict(best_info, total_steps=step, total_train_s=round(trained_s + time.monotonic() - t_start, 1))
