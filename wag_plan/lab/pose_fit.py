"""`wag-plan lab fit-pose-readout`: fit the pose cost's two readouts on a dataset's train split.

* encoder readout: ``--frames`` random train frames, their cached slots (normalised with the
  predictor's statistics) and z-scored proprio -> their recorded poses;
* predicted readout: the checkpoint predictor rolled out on ``--windows`` random train windows
  (their recorded history and actions, T_p steps), every predicted step -> the pose recorded
  at that step.

Both are ridge regressions (``model.pose_readout.PoseReadout``, closed form, deterministic for a
seed). The held-out errors (median px / rad, and the share the success criterion would accept)
are measured on ``--val-windows`` windows of the val split: the encoder readout on the true
frames, the predicted readout at every rollout step, and, for comparison, the encoder readout on
the predicted slots (what reading a prediction as if it were an encoded frame gives). Written
atomically to ``CHECKPOINT/pose_readout.pt``, the one file ``evaluate --cost pose`` reads; ``--out``
writes it elsewhere instead (to compare fits, then copy the chosen one into the checkpoint).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wag_plan.data.windows import window_span
from wag_plan.device import apply_threads
from wag_plan.evaluation.world_model.latent_model import PREDICTOR_FILES
from wag_plan.evaluation.world_model.pose_cost import POSE_READOUT_FILE, PoseReadouts
from wag_plan.evaluation.report.store import file_digest

ROLLOUT_BATCH = 512


def _rollout_poses(predictor: Any, windows: Any, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted slots (n, T_p, S, D) and proprio (n, T_p, 4) of the windows ``ids``."""
    cfg = predictor.config
    slots, proprio = [], []
    for i in range(0, len(ids), ROLLOUT_BATCH):
        batch = windows.batch(ids[i:i + ROLLOUT_BATCH])
        rollout = predictor.rollout(*batch.rollout_inputs(cfg.history_len))
        slots.append(rollout.slots.numpy())
        proprio.append(rollout.proprio.numpy())
    return np.concatenate(slots), np.concatenate(proprio)


def _require_windows(windows: Any, split: str, n_frames: int, frameskip: int) -> None:
    if len(windows) == 0:
        raise ValueError(f"the {split} split has no window of {n_frames} frames at frameskip {frameskip} (every "
                         f"episode is shorter than {window_span(n_frames, frameskip)} steps); fit on a dataset with "
                         "longer episodes")


@torch.inference_mode()
def fit_pose_readouts(checkpoint_dir: Path, data_dir: Path, frames: int = 40_000, windows: int = 8_192,
                      val_windows: int = 1_024, ridge: float = 1.0, seed: int = 0) -> PoseReadouts:
    """The two readouts of ``checkpoint_dir``'s encoder and WaG predictor, fitted on ``data_dir``."""
    from wag_plan.model import load_predictor
    from wag_plan.encoders.pose_readout import PoseReadout, errors_by_step, fit_frame_readout, future_states
    from wag_plan.training.data import SplitWindows, open_slot_cache, require_slot_cache

    if min(frames, windows, val_windows) < 1 or ridge <= 0:
        raise ValueError(f"--frames, --windows and --val-windows must be >= 1 and --ridge > 0; got {frames}, "
                         f"{windows}, {val_windows} and {ridge}")
    started = time.monotonic()
    predictor_path = Path(checkpoint_dir) / PREDICTOR_FILES["wag"]
    loaded = load_predictor(predictor_path)
    predictor, cfg, stats = loaded.predictor.eval(), loaded.predictor.config, loaded.stats
    require_slot_cache(Path(data_dir), loaded.encoder_hash, "--data", "the checkpoint predictor's", "ENCODER")
    slots = open_slot_cache(Path(data_dir), loaded.encoder_hash, cfg.n_slots, cfg.slot_dim)
    rng = np.random.default_rng(seed)
    n_frames = cfg.history_len + cfg.pred_len

    encoder, n_fitted_frames = fit_frame_readout(Path(data_dir), slots["train"], stats, frames, rng, ridge)

    train_windows = SplitWindows(Path(data_dir), "train", slots["train"], n_frames, cfg.frameskip, stats)
    _require_windows(train_windows, "train", n_frames, cfg.frameskip)
    fit_ids = np.sort(rng.choice(len(train_windows), min(windows, len(train_windows)), replace=False))
    pred_slots, pred_proprio = _rollout_poses(predictor, train_windows, fit_ids)
    fit_states = future_states(Path(data_dir), "train", train_windows.starts[fit_ids], cfg.history_len,
                               cfg.pred_len, cfg.frameskip)
    predicted = PoseReadout.fit(pred_slots.reshape(-1, *pred_slots.shape[2:]), pred_proprio.reshape(-1, 4),
                                fit_states.reshape(-1, fit_states.shape[-1]), ridge)

    val = SplitWindows(Path(data_dir), "val", slots["val"], n_frames, cfg.frameskip, stats)
    _require_windows(val, "val", n_frames, cfg.frameskip)
    val_ids = np.sort(rng.choice(len(val), min(val_windows, len(val)), replace=False))
    val_slots, val_proprio = _rollout_poses(predictor, val, val_ids)
    val_states = future_states(Path(data_dir), "val", val.starts[val_ids], cfg.history_len, cfg.pred_len,
                               cfg.frameskip)
    true = val.batch(val_ids)
    true_slots, true_proprio = true.slots[:, cfg.history_len:].numpy(), true.proprio[:, cfg.history_len:].numpy()
    held_out = {"encoder_on_encoded_frames": errors_by_step(encoder, true_slots, true_proprio, val_states),
                "predicted_on_rollouts": errors_by_step(predicted, val_slots, val_proprio, val_states),
                "encoder_on_rollouts": errors_by_step(encoder, val_slots, val_proprio, val_states)}
    fit = {"data": str(data_dir), "frames": int(n_fitted_frames), "windows": int(len(fit_ids)),
           "val_windows": int(len(val_ids)), "ridge": float(ridge), "seed": int(seed),
           "predictor": str(predictor_path), "held_out_by_step": held_out,
           "seconds": round(time.monotonic() - started, 1)}
    return PoseReadouts(encoder.weights, predicted.weights, loaded.encoder_hash, file_digest(predictor_path), fit)


def _run(args: argparse.Namespace) -> int:
    apply_threads(args.threads)
    out = args.out or args.checkpoint / POSE_READOUT_FILE
    if out.is_dir():  # found now, not after minutes of fitting
        print(f"wag-plan lab fit-pose-readout: --out {out} is a folder; name the file to write (e.g. "
              f"{out / POSE_READOUT_FILE})", file=sys.stderr)
        return 2
    try:
        readouts = fit_pose_readouts(args.checkpoint, args.data, args.frames, args.windows, args.val_windows,
                                     args.ridge, args.seed)
    except (ValueError, FileNotFoundError) as err:
        print(f"wag-plan lab fit-pose-readout: {err}", file=sys.stderr)
        return 2
    readouts.save(out)
    held = readouts.fit["held_out_by_step"]
    print("held-out median errors k blocks ahead, block px / angle rad / share within the success criterion:")
    for name, rows in held.items():
        cells = "  ".join(f"k={k + 1}: {r['block_px']:5.1f} / {r['angle_rad']:.3f} / {r['within_success']:.0%}"
                          for k, r in enumerate(rows))
        print(f"  {name:26s} {cells}")
    last = held["predicted_on_rollouts"][-1]
    print(f"summary: pose readouts fitted on {readouts.fit['frames']} frames and {readouts.fit['windows']} rollouts "
          f"in {readouts.fit['seconds']:.0f} s; the predicted block {len(held['predicted_on_rollouts'])} blocks ahead "
          f"at {last['block_px']:.1f} px / {last['angle_rad']:.3f} rad; written to {out}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("fit-pose-readout", help="fit the readouts of the pose cost (`evaluate --cost pose`)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, default=Path("checkpoints/pusht"),
                   help="checkpoint folder with wag.pt (its slots' encoder is the dataset cache's)")
    p.add_argument("--data", type=Path, required=True,
                   help="the dataset the predictor was trained on, with the encoder's slot cache")
    p.add_argument("--out", type=Path, default=None, help=f"default CHECKPOINT/{POSE_READOUT_FILE}")
    p.add_argument("--frames", type=int, default=40_000, help="train frames for the encoder readout")
    p.add_argument("--windows", type=int, default=8_192, help="train windows rolled out for the predicted readout")
    p.add_argument("--val-windows", type=int, default=1_024, help="val windows for the held-out errors")
    p.add_argument("--ridge", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None)
    p.set_defaults(func=_run)
