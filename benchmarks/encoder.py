"""Encode throughput of the slot encoder (frames/s), the number behind `wag-plan encode`'s budget.

    python benchmarks/encoder.py [--checkpoint PATH] [--threads 2] [--frames 4096] [--batch-size 512]

Without a checkpoint it times a freshly initialised encoder of the default config (same cost).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from envs.render import PushTRenderer
from wag_plan.encoders.frames import random_states
from wag_plan.encoders.loading import load_encoder
from wag_plan.encoders.slot_attention import SlotAutoencoder


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=4096)
    ap.add_argument("--batch-size", type=int, default=512)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    enc = load_encoder(args.checkpoint) if args.checkpoint else SlotAutoencoder().eval()
    r = PushTRenderer(64)
    frames = np.stack([r.frame(s) for s in random_states(args.batch_size, np.random.default_rng(0))])
    enc.encode(pixels=frames[:64])  # warm-up (allocator, oneDNN primitives)
    n, t = 0, time.perf_counter()
    while n < args.frames:
        enc.encode(pixels=frames)
        n += len(frames)
    dt = time.perf_counter() - t
    fps = n / dt
    print(f"{n} frames in {dt:.2f} s on {args.threads} threads: {fps:.0f} frames/s; "
          f"300k frames would take {300_000 / fps / 60:.1f} min")


if __name__ == "__main__":
    main()
