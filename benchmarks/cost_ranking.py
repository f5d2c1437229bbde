"""How well the latent cost ranks real outcomes: Spearman(latent cost, state cost) around goals.

    python benchmarks/cost_ranking.py --data runs/reproduce_pose/data [--slots-hash HASH] [--goals 300]

For goals 25 steps ahead in val episodes, the candidates are the states of the same episode from
the goal's start row on (up to 50 of them): real outcomes, near and far. Each is scored against
the goal by the latent cost with the protocol's weights, with the slot term scaled by 3 ... 300,
and with the slots alone; the printed number is the mean over goals of the rank correlation with
the state cost (position / 20 px + angle / (pi/9)). The slot statistics are the ones `wag-plan
train` computes from the train cache (README, Object encoder, "The latent cost reads the pose
slots in their metric").
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from envs.geometry import goal_errors
from wag_plan.encoders.ruler import spearman
from wag_plan.model.normalization import NormStats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--slots-hash", help="slot cache under DATA/slots (default: the single one there)")
    ap.add_argument("--goals", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    hashes = [p.name for p in (args.data / "slots").iterdir() if p.is_dir()]
    h = args.slots_hash or (hashes[0] if len(hashes) == 1 else None)
    if h is None:
        raise SystemExit(f"give --slots-hash: {args.data}/slots holds {hashes}")
    meta = json.loads((args.data / "meta.json").read_text())
    stats = NormStats.from_dataset_meta(meta, 5).with_slot_statistics(
        np.load(args.data / "slots" / h / "train" / "slots.npy", mmap_mode="r"))
    slots = torch.as_tensor(np.load(args.data / "slots" / h / "val" / "slots.npy").astype(np.float32))
    proprio = torch.as_tensor(np.load(args.data / "val" / "proprio.npy").astype(np.float32))
    states = np.load(args.data / "val" / "state.npy")
    ends = np.load(args.data / "val" / "episode_ends.npy")  # cumulative, exclusive (docs/FORMATS.md)
    episode = np.searchsorted(ends, np.arange(len(states)), side="right")
    z_slots, z_proprio = stats.normalize_slots(slots), stats.normalize_proprio(proprio)
    scales = (1.0, 3.0, 10.0, 30.0, 95.0, 300.0)
    rho: dict[str, list[float]] = {**{f"slot term x {s:g}": [] for s in scales}, "slots alone": []}
    rng = np.random.default_rng(args.seed)
    for start in rng.integers(0, len(states) - 60, args.goals):
        goal = start + 25
        cand = np.arange(start, start + 50)
        cand = cand[episode[cand] == episode[goal]]
        if len(cand) < 10:
            continue
        slot = (z_slots[cand] - z_slots[goal]).square().mean(dim=(1, 2)).numpy()
        prop = (z_proprio[cand] - z_proprio[goal]).square().mean(dim=1).numpy()
        pos, ang = goal_errors(states[cand], states[goal][None])
        true = pos / 20 + ang / (math.pi / 9)
        for s in scales:
            rho[f"slot term x {s:g}"].append(spearman(s * slot + prop, true))
        rho["slots alone"].append(spearman(slot, true))
    print(f"slot cache {h}: slot_std {stats.slot_std:.4f}, n_slots * slot_dim * slot_std^2 = "
          f"{slots.shape[1] * slots.shape[2] * stats.slot_std ** 2:.2f}; {len(rho['slots alone'])} goals")
    for name, values in rho.items():
        print(f"  {name:20s} Spearman {np.mean(values):.3f}")


if __name__ == "__main__":
    main()
