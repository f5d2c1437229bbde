"""One validation pass of `wag-plan train`: the rollout loss read off the training step vs computed again.

    python benchmarks/validation.py --predictor runs/wag/best.pt --data data/pusht64 [--json OUT]

For a WaG predictor with nothing masked and a deterministic graph (``wag-plan
reproduce``'s recipe) the validation's ``val_rollout`` equals the future term of
the training loss, and ``training.loop.evaluate`` takes it from there. This
times ``evaluate`` over the whole val split both ways, interleaved ``--repeats``
times (the machine is shared: the minimum of each is reported), and checks that
the two give the same losses.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from unittest import mock

import torch

from wag_plan.atomic_io import write_json_atomic
from wag_plan.model import load_predictor
from wag_plan.training import loop
from wag_plan.training.data import SplitWindows, open_slot_cache, resolve_slots_hash
from wag_plan.training.distributed import init_distributed

WAYS = ("shortcut", "rollout computed again")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--predictor", type=Path, required=True, help="a WaG checkpoint trained with --masking none")
    parser.add_argument("--data", type=Path, required=True, help="its dataset (with the slot cache)")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    loaded = load_predictor(args.predictor)
    model, cfg = loaded.predictor, loaded.predictor.config
    if not model.future_loss_is_rollout_loss:
        raise SystemExit(f"{args.predictor}: its validation computes the rollout anyway (masking or random "
                         "graphs); nothing to compare")
    cache = open_slot_cache(args.data, resolve_slots_hash(args.data, "auto"), cfg.n_slots, cfg.slot_dim)
    val = SplitWindows(args.data, "val", cache["val"], cfg.history_len + cfg.pred_len, cfg.frameskip, loaded.stats)
    ctx = init_distributed("cpu")
    seconds: dict[str, list[float]] = {way: [] for way in WAYS}
    losses: dict[str, list[float]] = {}
    for _ in range(args.repeats):
        for way in WAYS:
            # The second way is the code path of a run whose losses differ (masked, random graphs).
            with mock.patch.object(type(model), "future_loss_is_rollout_loss", way == WAYS[0]):
                start = time.perf_counter()
                losses[way] = loop.evaluate(model, val, args.batch_size, ctx, seed=0)
                seconds[way].append(time.perf_counter() - start)
    fastest = {way: min(times) for way, times in seconds.items()}
    result = {"predictor": str(args.predictor), "val_windows": len(val), "threads": args.threads,
              "seconds_min": fastest, "seconds_all": seconds, "losses": losses,
              "same_losses": losses[WAYS[0]] == losses[WAYS[1]], "load_average": os.getloadavg()[0]}
    print(f"{len(val)} val windows: {fastest[WAYS[0]]:.1f} s with the shortcut, {fastest[WAYS[1]]:.1f} s computing "
          f"the rollout again (x{fastest[WAYS[1]] / fastest[WAYS[0]]:.2f}); same losses: {result['same_losses']}")
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
