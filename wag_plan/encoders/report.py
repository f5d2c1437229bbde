"""``encoder-report``: decomposition metrics on held-out frames and a PNG of what the slots see."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wag_plan.encoders.frames import FrameSplit, random_states
from wag_plan.encoders.protocol import ObjectEncoder
from wag_plan.encoders.slot_attention import SlotAutoencoder
from wag_plan.encoders.training import evaluate, predict_masks

# Distinct colours for the per-slot argmax map (RGB).
_SLOT_COLOURS = np.array([(230, 230, 230), (60, 180, 75), (245, 130, 48), (0, 90, 255),
                          (145, 30, 180), (70, 240, 240)], dtype=np.uint8)


def held_out_frames(data_dir: str | Path | None, n: int, seed: int = 0,
                    size: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """pixels, states, masks of ``n`` val frames (evenly spaced), or of random poses without a dataset."""
    if data_dir is not None:
        val = FrameSplit(data_dir, "val")
        rows = np.unique(np.linspace(0, len(val) - 1, num=min(n, len(val))).round().astype(np.int64))
        return val.batch(rows)  # type: ignore[return-value]
    from envs.render import PushTRenderer
    r = PushTRenderer(size)
    st = random_states(n, np.random.default_rng(seed + 10_000))
    return np.stack([r.frame(s) for s in st]), st, np.stack([r.mask(s) for s in st])


def report(encoder: ObjectEncoder, data_dir: str | Path | None, n_frames: int = 1000,
           png: str | Path | None = None, n_show: int = 8) -> dict[str, Any]:
    if not isinstance(encoder, SlotAutoencoder):
        return {"encoder_kind": encoder.kind, "note": "state encoder: tokens come from the simulator state; "
                "no masks to score", "encoder_hash": encoder.encoder_hash()}
    pixels, _, masks = held_out_frames(data_dir, n_frames, size=encoder.config.image_size)
    res = evaluate(encoder, pixels, masks)
    res["encoder_hash"] = encoder.encoder_hash()
    res["objective"] = encoder.config.objective
    if png is not None:
        attn, dec, recon = predict_masks(encoder, pixels[:n_show])
        write_png(png, pixels[:n_show], recon, attn.astype(np.float32), dec.astype(np.float32), masks[:n_show])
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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise ValueError(f"could not write {path}")
