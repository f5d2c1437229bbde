"""``encoder-report``: decomposition metrics on held-out frames and a PNG of what the slots see."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from wag_plan.atomic_io import write_png_atomic
from wag_plan.encoders.frames import FrameSplit, evenly_spaced_rows, random_states
from wag_plan.encoders.metrics import decomposition_metrics
from wag_plan.encoders.pose_encoder import PoseSlotEncoder
from wag_plan.encoders.pose_readout import PoseReadout, pose_errors
from wag_plan.encoders.protocol import ObjectEncoder
from wag_plan.encoders.slot_attention import SlotAutoencoder
from wag_plan.encoders.slot_cache import slot_statistics
from wag_plan.encoders.training import evaluate, predict_masks

# Distinct colours for the per-slot argmax map (RGB).
_SLOT_COLOURS = np.array([(230, 230, 230), (60, 180, 75), (245, 130, 48), (0, 90, 255),
                          (145, 30, 180), (70, 240, 240)], dtype=np.uint8)


def held_out_frames(data_dir: str | Path | None, n: int, seed: int = 0,
                    size: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pixels, states, masks of ``n`` val frames (evenly spaced), or of random poses without a dataset."""
    if data_dir is not None:
        val = FrameSplit(data_dir, "val")
        rows = evenly_spaced_rows(len(val), n)
        return val.batch(rows)  # type: ignore[return-value]
    from envs.render import PushTRenderer
    r = PushTRenderer(size)
    st = random_states(n, np.random.default_rng(seed + 10_000))
    return np.stack([r.frame(s) for s in st]), st, np.stack([r.mask(s) for s in st])


def _encode(encoder: ObjectEncoder, pixels: np.ndarray, batch_size: int = 500) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, n_slots, dim) float32 slots."""
    with torch.no_grad():
        return np.concatenate([encoder.encode(pixels[i:i + batch_size]).cpu().numpy()
                               for i in range(0, len(pixels), batch_size)])


def slot_pose_precision(encoder: ObjectEncoder, data_dir: str | Path, val_pixels: np.ndarray,
                        val_states: np.ndarray, n_train: int, ridge: float = 1.0) -> dict[str, float]:
    """How precisely the slots alone locate the objects: a ridge readout (:class:`PoseReadout`) fitted on
    ``n_train`` evenly spaced train frames' slots (normalised as the predictor sees them), scored on
    the val frames. Returns median agent / block px, block angle rad and the share within the success
    criterion, prefixed ``readout_``. val_pixels: (N, H, W, 3) uint8; val_states: (N, 7)."""
    train = FrameSplit(data_dir, "train")
    rows = evenly_spaced_rows(len(train), n_train)
    train_pixels, train_states, _ = train.batch(rows, with_masks=False)
    train_slots = _encode(encoder, train_pixels)
    mean, std = slot_statistics(train_slots)
    no_proprio = np.zeros((len(rows), 4))  # slots only: the proprio token would give the agent away
    readout = PoseReadout.fit((train_slots - mean) / std, no_proprio, train_states, ridge=ridge)
    val_slots = (_encode(encoder, val_pixels) - mean) / std
    errors = pose_errors(readout.predict(val_slots, np.zeros((len(val_slots), 4))), val_states)
    return {f"readout_{k}": v for k, v in errors.items()} | {"readout_train_frames": len(rows),
                                                             "readout_ridge": ridge}


def report(encoder: ObjectEncoder, data_dir: str | Path | None, n_frames: int = 1000,
           png: str | Path | None = None, n_show: int = 8, readout_frames: int = 0) -> dict[str, Any]:
    """Decomposition metrics of ``n_frames`` val frames; with ``readout_frames`` > 0 (and a dataset) also
    :func:`slot_pose_precision` fitted on that many train frames."""
    if isinstance(encoder, PoseSlotEncoder):
        return _pose_report(encoder, data_dir, n_frames, png, n_show, readout_frames)
    if not isinstance(encoder, SlotAutoencoder):
        return {"encoder_kind": encoder.kind, "note": "state encoder: tokens come from the simulator state; "
                "no masks to score", "encoder_hash": encoder.encoder_hash()}
    pixels, states, masks = held_out_frames(data_dir, n_frames, size=encoder.config.image_size)
    res = evaluate(encoder, pixels, masks)
    if readout_frames > 0:
        if data_dir is None:
            raise ValueError("--readout-frames needs --data (the readout is fitted on the train split)")
        res.update(slot_pose_precision(encoder, data_dir, pixels, states, readout_frames))
    res["encoder_hash"] = encoder.encoder_hash()
    res["objective"] = encoder.config.objective
    if png is not None:
        attn, dec, recon = predict_masks(encoder, pixels[:n_show])
        write_png(png, pixels[:n_show], recon, attn.astype(np.float32), dec.astype(np.float32), masks[:n_show])
    return res


def _pose_report(encoder: PoseSlotEncoder, data_dir: str | Path | None, n_frames: int, png: str | Path | None,
                 n_show: int, readout_frames: int) -> dict[str, Any]:
    """The pose encoder's report: the decomposition metrics of the masks its ``decode`` draws from the
    slots alone, the precision of the poses it reads and, with ``readout_frames``, of a ridge readout."""
    pixels, states, masks = held_out_frames(data_dir, n_frames, size=encoder.config.image_size)
    slots = torch.as_tensor(_encode(encoder, pixels))
    recon, dec = encoder.decode(slots)
    res: dict[str, Any] = decomposition_metrics(masks, dec.numpy())
    # The slots hold the poses the encoder read: no second pass over the frames.
    res.update({f"pose_{k}": v for k, v in pose_errors(encoder.poses_from_slots(slots).numpy(), states).items()})
    if readout_frames > 0:
        if data_dir is None:
            raise ValueError("--readout-frames needs --data (the readout is fitted on the train split)")
        res.update(slot_pose_precision(encoder, data_dir, pixels, states, readout_frames))
    res["encoder_kind"] = encoder.kind
    res["encoder_hash"] = encoder.encoder_hash()
    if png is not None:
        rec = ((recon[:n_show].clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).numpy()
        d = dec[:n_show].numpy()
        write_png(png, pixels[:n_show], rec, d, d, masks[:n_show])
    return res


def write_png(path: str | Path, pixels: np.ndarray, recon: np.ndarray, attn_masks: np.ndarray,
              dec_masks: np.ndarray, true_masks: np.ndarray, scale: int = 3) -> None:
    """One row per frame: input | recon | truth | attention argmax | decoder argmax |
    decoder alpha of slot 0..S-1 (times the input; dark where the slot is absent)."""
    rows = []
    for px, rc, am, dm, tm in zip(pixels, recon, attn_masks, dec_masks, true_masks):
        tiles = [px, rc, _SLOT_COLOURS[tm], _SLOT_COLOURS[am.argmax(0)], _SLOT_COLOURS[dm.argmax(0)]]
        for k in range(dm.shape[0]):
            a = dm[k][..., None]
            tiles.append((px * a + 40 * (1 - a)).astype(np.uint8))
        row = np.concatenate([np.pad(t, ((1, 1), (1, 1), (0, 0)), constant_values=128) for t in tiles], axis=1)
        rows.append(row)
    img = np.concatenate(rows, axis=0)
    img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    write_png_atomic(path, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
