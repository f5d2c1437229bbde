"""Training loop of the slot encoder: time / step budget, validation, best checkpoint, resume.

``out`` receives the best checkpoint so far (by :func:`metrics.validation_score` of the
decoder's masks on held-out val frames), or with ``keep="last"`` the latest validated one;
``out`` + ``.state.pt`` holds the latest model, optimiser and counters so ``resume=True``
continues where an interrupted run stopped.

The score reads the decoder's masks, which it draws from the slots alone, not the attention
masks: those are capped near 0.85 by their 32 x 32 grid within minutes, so their maximum was an
early, noisy pick whose slots located the block 30% less precisely (README, Object encoder).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from wag_plan.atomic_io import check_config_matches, load_torch_checked, save_torch_atomic
from wag_plan.device import resolve_device
from wag_plan.encoders.frames import FrameSplit, evenly_spaced_rows
from wag_plan.encoders.losses import LossConfig, supervised_loss, unsupervised_loss
from wag_plan.encoders.metrics import decomposition_metrics, validation_score
from wag_plan.encoders.slot_attention import SlotAutoencoder, SlotEncoderConfig, pixels_to_tensor
from wag_plan.encoders.slot_cache import dataset_fingerprint

STATE_SUFFIX = ".state.pt"
TRAIN_STATE_KIND = "slot_encoder_train_state"
SCORE_OF = "decoder masks"  # what the saved best_score measured; an older state's is not comparable


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 32
    lr: float = 2e-3
    warmup_steps: int = 50
    lr_decay_steps: int = 3000      # lr halves every this many steps after warm-up (smooth): 2e-3 is unstable late
    grad_clip: float = 1.0
    decode_fraction: float = 0.25   # decoder cells reconstructed per step (random; the decoder is pixel-wise)
    val_every: int = 250
    val_frames: int = 512
    seed: int = 0
    loss: LossConfig = field(default_factory=LossConfig)


def _lr_at(step: int, cfg: TrainConfig) -> float:
    warm = min(1.0, (step + 1) / max(1, cfg.warmup_steps))
    decay = 0.5 ** (max(0, step - cfg.warmup_steps) / cfg.lr_decay_steps)
    return cfg.lr * warm * decay


@torch.inference_mode()
def predict_masks(model: SlotAutoencoder, pixels: np.ndarray, batch_size: int = 256,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pixels (B, H, W, 3) uint8 -> attention masks (B, S, H, W) float16 (the slots' last attention,
    bilinearly upsampled to the frame), decoder alpha masks (B, S, H, W) float16, recon (B, H, W, 3) uint8."""
    was = model.training
    model.eval()
    attn, masks, recons = [], [], []
    size = model.config.image_size
    for i in range(0, len(pixels), batch_size):
        x = pixels_to_tensor(pixels[i:i + batch_size], model.device)
        slots, logits = model.encode_tensor(x)
        up = F.interpolate(logits, size=(size, size), mode="bilinear", align_corners=False).softmax(1)
        recon, m = model.decode(slots)
        attn.append(up.half().cpu().numpy())
        masks.append(m.half().cpu().numpy())
        recons.append(((recon.clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).cpu().numpy())
    model.train(was)
    return np.concatenate(attn), np.concatenate(masks), np.concatenate(recons)


def evaluate(model: SlotAutoencoder, pixels: np.ndarray, masks: np.ndarray) -> dict[str, Any]:
    """Metrics of the decoder's alpha masks (what ``decode(slots)`` draws from the slots alone, so
    what the planner's latents hold; Slot Attention's usual evaluation) and, prefixed ``attn_``, of
    the attention masks (which slot claimed each pixel while encoding)."""
    attn, dec, recon = predict_masks(model, pixels)
    res = decomposition_metrics(masks, dec)
    res["score"] = validation_score(res)
    a = decomposition_metrics(masks, attn)
    res.update({f"attn_{k}": v for k, v in a.items() if k != "n_frames"})
    res["attn_score"] = validation_score(a)
    res["recon_mse"] = float((((recon.astype(np.float32) - pixels) / 127.5) ** 2).mean())
    return res


def _saved_best_score(out: Path, state_step: int) -> float:
    """The score of the weights at ``out`` when they are newer than the training state.

    ``out`` is written before the state, so a run stopped between the two leaves ``out`` one
    validation ahead; its score must stay the one to beat, or the resumed run could replace
    those weights with worse ones whose score merely beats the state's older best.
    """
    if not out.is_file():
        return -math.inf
    info = load_torch_checked(out, "slot_encoder").get("info", {})
    if info.get("step", -1) <= state_step or info.get("score_of", SCORE_OF) != SCORE_OF:
        return -math.inf
    return float(info.get("val", {}).get("score", -math.inf))


def train_slot_encoder(data_dir: str | Path, out: str | Path, objective: str = "supervised",
                       steps: int | None = None, minutes: float | None = None,
                       cfg: TrainConfig = TrainConfig(), model_cfg: SlotEncoderConfig | None = None,
                       resume: bool = False, device: str = "auto", progress: bool = True,
                       keep: str = "best") -> dict[str, Any]:
    """Train until ``steps`` total steps or ``minutes`` of training wall clock, whichever first.

    Both budgets are totals over the run: a resumed state's steps and trained time count
    (``trained_s``, as of its last validation), so an interrupted run resumed with the same
    flags stops where the uninterrupted one would have, not a whole budget later.

    ``keep``: "best" (the best validation score of the decoder's masks) or "last" (the latest
    weights) goes to ``out``.
    Returns the training info of that checkpoint (also stored in it under ``info``).
    """
    if steps is None and minutes is None:
        raise ValueError("give a budget: steps and/or minutes")
    if keep not in ("best", "last"):
        raise ValueError(f"keep must be 'best' or 'last', got {keep!r}")
    out = Path(out)
    state_path = out.with_name(out.name + STATE_SUFFIX)
    dev = resolve_device(device)
    train, val = FrameSplit(data_dir, "train"), FrameSplit(data_dir, "val")
    if len(train) == 0 or len(val) == 0:
        raise ValueError(f"{data_dir}: train and val splits must both be non-empty")
    model_cfg = model_cfg or SlotEncoderConfig(objective=objective, image_size=train.size)
    if model_cfg.objective != objective:
        model_cfg = replace(model_cfg, objective=objective)
    if model_cfg.image_size != train.size:
        raise ValueError(f"dataset frames are {train.size} px, encoder expects {model_cfg.image_size}")

    torch.manual_seed(cfg.seed)
    model = SlotAutoencoder(model_cfg).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    step, trained_s, cpu_s, best_score, history = 0, 0.0, 0.0, -math.inf, []
    data_fingerprint = dataset_fingerprint(data_dir)
    cell_gen_state: torch.Tensor | None = None
    if resume and state_path.is_file():
        st = load_torch_checked(state_path, TRAIN_STATE_KIND)
        check_config_matches(state_path, st["config"], asdict(model_cfg))
        # States written before these were recorded are not checked against them.
        if "train_config" in st:
            check_config_matches(state_path, st["train_config"], asdict(cfg))
        if st.get("data_fingerprint", data_fingerprint) != data_fingerprint:
            raise ValueError(f"{state_path} was trained on another dataset (or another version of {data_dir}): "
                             f"its best score was measured on other val frames; train into another --out")
        model.load_state_dict(st["state_dict"])
        opt.load_state_dict(st["optimizer"])
        step, trained_s, best_score, history = st["step"], st["trained_s"], st["best_score"], list(st["history"])
        if st.get("score_of") != SCORE_OF:  # a state from when the score read the attention masks
            best_score = -math.inf
        cpu_s = st.get("trained_cpu_s", 0.0)
        best_score = max(best_score, _saved_best_score(out, st["step"]))
        if "rng_state" in st:  # the batch and decoder-cell streams where they stood: resume continues exactly
            rng.bit_generator.state = st["rng_state"]
            cell_gen_state = st["cell_gen_state"]
        else:  # an older state: a fresh but reproducible stream
            rng = np.random.default_rng([cfg.seed, step])
    elif resume:
        print(f"no training state at {state_path}: starting from scratch")

    vrows = evenly_spaced_rows(len(val), cfg.val_frames)
    vpix, _, vmasks = val.batch(vrows)
    supervised = objective == "supervised"
    t_start, cpu_start = time.monotonic(), time.process_time()
    deadline = t_start + 60.0 * minutes - trained_s if minutes is not None else math.inf
    target = steps if steps is not None else None
    bar = tqdm(total=target, initial=step, disable=not progress, desc=f"train {objective}",
               unit="step", dynamic_ncols=True)
    best_info: dict[str, Any] = {}

    def validate_and_save() -> None:
        nonlocal best_score, best_info
        m = evaluate(model, vpix, vmasks)
        now_s = trained_s + time.monotonic() - t_start
        # CPU seconds of this process (all threads): on a shared machine wall clock overstates the cost.
        now_cpu = cpu_s + time.process_time() - cpu_start
        entry = {"step": step, "train_s": round(now_s, 1), "train_cpu_s": round(now_cpu, 1), **{k: m[k] for k in
                 ("score", "fg_ari", "iou_agent", "iou_block", "iou_goal_zone", "slot_order_consistency",
                  "attn_score", "attn_fg_ari", "attn_iou_agent", "attn_iou_block", "recon_mse")}}
        history.append(entry)
        bar.write(f"[val] step {step} t={now_s / 60:.1f} min (cpu {now_cpu / 60:.1f}) score {m['score']:.3f} "
                  f"fg_ari {m['fg_ari']:.3f} iou agent {m['iou_agent']:.3f} block {m['iou_block']:.3f} goal "
                  f"{m['iou_goal_zone']:.3f} order {m['slot_order_consistency']:.3f} | attention fg_ari "
                  f"{m['attn_fg_ari']:.3f} iou agent {m['attn_iou_agent']:.3f} block {m['attn_iou_block']:.3f} "
                  f"| mse {m['recon_mse']:.4f}")
        improved = m["score"] > best_score
        best_score = max(best_score, m["score"])
        if improved or keep == "last":
            best_info = {"objective": objective, "step": step, "train_s": round(now_s, 1),
                         "train_cpu_s": round(now_cpu, 1),
                         "val": {k: v for k, v in m.items() if isinstance(v, (int, float, bool))},
                         "train_config": asdict(cfg), "data_dir": str(data_dir), "score_of": SCORE_OF}
            save_torch_atomic(out, model.checkpoint(best_info))
        save_torch_atomic(state_path, {"kind": TRAIN_STATE_KIND, "config": asdict(model_cfg),
                                       "train_config": asdict(cfg), "data_fingerprint": data_fingerprint,
                                       "state_dict": model.state_dict(), "optimizer": opt.state_dict(),
                                       "step": step, "trained_s": now_s, "trained_cpu_s": now_cpu,
                                       "best_score": best_score, "score_of": SCORE_OF,
                                       "history": history, "rng_state": rng.bit_generator.state,
                                       "cell_gen_state": cell_gen.get_state()})

    model.train()
    last_val = step
    n_cells = model_cfg.decoder_grid ** 2
    cell_gen = torch.Generator().manual_seed(cfg.seed + step)
    if cell_gen_state is not None:
        cell_gen.set_state(cell_gen_state)
    while (target is None or step < target) and time.monotonic() < deadline:
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, cfg)
        px, _, masks = train.batch(rng.integers(0, len(train), cfg.batch_size), with_masks=supervised)
        x = pixels_to_tensor(px, dev)
        cells = None
        if cfg.decode_fraction < 1.0:
            cells = torch.randperm(n_cells, generator=cell_gen)[:max(1, int(cfg.decode_fraction * n_cells))]
            cells = cells.sort().values.to(dev)
        outp = model(x, cells)
        p = model_cfg.decoder_patch
        if supervised:
            losses = supervised_loss(outp, x, torch.as_tensor(masks, device=dev), cfg.loss, p, cells)
        else:
            losses = unsupervised_loss(outp, x, cfg.loss, p, cells)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        step += 1
        bar.update(1)
        if step % 10 == 0:
            bar.set_postfix({k: f"{float(v.detach()):.4f}" for k, v in losses.items()})
        if step - last_val >= cfg.val_every:
            validate_and_save()
            last_val = step
    # keep="last" after a resume with nothing left to train still writes the latest weights to out.
    if step != last_val or not history or (keep == "last" and not best_info):
        validate_and_save()
    bar.close()
    if not best_info:  # resumed run whose earlier best is still the best
        best_info = load_torch_checked(out, "slot_encoder")["info"]
    best_info = dict(best_info, total_steps=step, total_train_s=round(trained_s + time.monotonic() - t_start, 1))
    return best_info
