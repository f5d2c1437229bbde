"""Encode throughput (frames/s) of the pose encoder beside the Slot Attention encoder, in one run.

    python benchmarks/encoder.py [--pose PATH] [--slot PATH] [--threads 2] [--frames 4096] [--batch-size 512]

The machine is noisy, so the two are timed in alternating rounds on the same frames and each
reports its median round. A checkpoint left out is timed as a freshly initialised encoder of its
default config (the same cost as a trained one). The number behind `wag-plan encode`'s budget.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from envs.render import PushTRenderer
from wag_plan.encoders.frames import random_states
from wag_plan.encoders.loading import load_encoder
from wag_plan.encoders.pose_encoder import PoseSlotEncoder
from wag_plan.encoders.slot_attention import SlotAutoencoder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pose", help="pose encoder checkpoint (default: the default config, untrained)")
    ap.add_argument("--slot", help="slot encoder checkpoint (default: the default config, untrained)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=4096, help="frames per encoder per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=512)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    encoders = {"pose": load_encoder(args.pose) if args.pose else PoseSlotEncoder().eval(),
                "slot": load_encoder(args.slot) if args.slot else SlotAutoencoder().eval()}
    r = PushTRenderer(64)
    frames = np.stack([r.frame(s) for s in random_states(args.batch_size, np.random.default_rng(0))])
    for enc in encoders.values():
        enc.encode(pixels=frames[:64])  # warm-up (allocator, oneDNN primitives)
    rates: dict[str, list[float]] = {name: [] for name in encoders}
    for _ in range(args.rounds):
        for name, enc in encoders.items():
            n, t = 0, time.perf_counter()
            while n < args.frames:
                enc.encode(pixels=frames)
                n += len(frames)
            rates[name].append(n / (time.perf_counter() - t))
    for name, r_ in rates.items():
        fps = statistics.median(r_)
        print(f"{name:5s} encoder: {fps:7.0f} frames/s on {args.threads} threads (median of {args.rounds} rounds "
              f"of {args.frames}); 4M frames would take {4e6 / fps / 60:.1f} min")


if __name__ == "__main__":
    main()
