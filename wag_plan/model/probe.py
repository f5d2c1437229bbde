"""`wag-plan probe-predictor`: does a trained predictor's rollout follow the actions it is given?

On held-out windows (T_h history frames, then T_p future frames, all from the
dataset and its slot cache), the predictor is rolled out twice: with the
recorded action blocks and with the blocks of other windows (a fixed
permutation). Per token it reports

  pred_mse:      prediction vs the recorded future (both in the predictor's normalised space),
  copy_mse:      the last history frame held still vs the recorded future (the
                 baseline a dynamics model must beat),
  action_effect: MSE between the two rollouts (0 = the actions are ignored).

A planner can only steer what responds to the actions, so a slot whose
action_effect is 0 gives the latent cost nothing to optimise.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wag_plan.atomic_io import write_json_atomic
from wag_plan.encoders.protocol import SLOT_NAMES

@torch.inference_mode()
def probe_predictor(predictor_path: Path, data_dir: Path, windows: int = 512, seed: int = 0,
                    split: str = "val") -> dict[str, Any]:
    """The table above as a dict: ``{token: {pred_mse, copy_mse, action_effect}}`` plus counts."""
    from wag_plan.model import load_predictor
    from wag_plan.training.data import SplitWindows, open_slot_cache

    loaded = load_predictor(predictor_path)
    model, cfg = loaded.predictor.eval(), loaded.predictor.config
    slots = open_slot_cache(data_dir, loaded.encoder_hash, cfg.n_slots, cfg.slot_dim)
    split_windows = SplitWindows(data_dir, split, slots[split], cfg.history_len + cfg.pred_len, cfg.frameskip,
                                 loaded.stats)
    rng = np.random.default_rng(seed)
    n = min(windows, len(split_windows))
    batch = split_windows.batch(np.sort(rng.choice(len(split_windows), n, replace=False)))
    th = cfg.history_len
    history = (batch.slots[:, :th], batch.proprio[:, :th], batch.actions[:, :th - 1])
    future_actions = batch.actions[:, th - 1:]
    permutation = torch.from_numpy(rng.permutation(n))
    recorded = model.rollout(*history, future_actions)
    shuffled = model.rollout(*history, future_actions[permutation])
    true_slots, true_proprio = batch.slots[:, th:], batch.proprio[:, th:]
    copy_slots = batch.slots[:, th - 1:th].expand_as(true_slots)
    copy_proprio = batch.proprio[:, th - 1:th].expand_as(true_proprio)

    def mse(a: torch.Tensor, b: torch.Tensor) -> float:
        return float(((a - b) ** 2).mean())

    names = SLOT_NAMES if cfg.n_slots == len(SLOT_NAMES) else tuple(f"slot_{k}" for k in range(cfg.n_slots))
    tokens: dict[str, dict[str, float]] = {}
    for k, name in enumerate(names):
        tokens[name] = {"pred_mse": mse(recorded.slots[:, :, k], true_slots[:, :, k]),
                        "copy_mse": mse(copy_slots[:, :, k], true_slots[:, :, k]),
                        "action_effect": mse(recorded.slots[:, :, k], shuffled.slots[:, :, k])}
    tokens["proprio"] = {"pred_mse": mse(recorded.proprio, true_proprio), "copy_mse": mse(copy_proprio, true_proprio),
                         "action_effect": mse(recorded.proprio, shuffled.proprio)}
    return {"predictor": str(predictor_path), "data": str(data_dir), "split": split, "windows": n, "seed": seed,
            "config": cfg.to_dict(), "tokens": tokens}


def _run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    result = probe_predictor(args.predictor, args.data, args.windows, args.seed, args.split)
    print(f"{'token':12s} {'pred_mse':>10s} {'copy_mse':>10s} {'action_effect':>14s}")
    for name, row in result["tokens"].items():
        print(f"{name:12s} {row['pred_mse']:10.5f} {row['copy_mse']:10.5f} {row['action_effect']:14.5f}")
    if args.json:
        write_json_atomic(args.json, result)
    ignored = [n for n, r in result["tokens"].items() if r["action_effect"] < 1e-8 and n != "background"]
    print(f"probe: {result['windows']} {args.split} windows; tokens that ignore the actions: "
          f"{', '.join(ignored) if ignored else 'none'}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("probe-predictor", help="does the predictor's rollout follow its actions?",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--predictor", type=Path, required=True, help="a predictor checkpoint (best.pt, wag.pt)")
    p.add_argument("--data", type=Path, required=True, help="the dataset with the slot cache it was trained on")
    p.add_argument("--windows", type=int, default=512)
    p.add_argument("--split", default="val")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, help="also write the result here")
    p.set_defaults(func=_run)


