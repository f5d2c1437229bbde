"""TEST FIXTURES: test doubles and tiny checkpoints for the evaluation tests (never used by results).

* :class:`KinematicStubModel` - a hand-written LatentWorldModel TEST DOUBLE: slots hold the
  normalised agent and block positions read from the observation state, and its "rollout"
  moves the agent by the commanded relative actions (the block never moves). It lets tests
  check the latent planner's plumbing (z-scoring, chunking, cost direction) without a
  trained network.
* :func:`write_tiny_checkpoint` - a loadable checkpoint directory: the state encoder, an
  UNTRAINED tiny predictor (WaG, C-JEPA or the MLP) and the episode bundle of a dataset.
* :func:`encoded_scripted_checkpoint` - a scripted dataset, a tiny WaG checkpoint on it, and the
  dataset's slot cache through that checkpoint's encoder.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from wag_plan.evaluation.world_model.costs import as_tensor
from wag_plan.evaluation.episodes import export_bundle
from wag_plan.evaluation.world_model.latent_model import (BUNDLE_FILE, ENCODER_FILE, PREDICTOR_FILES,
                                                          EncoderPredictorModel)
from wag_plan.evaluation.protocol import LatentState

_SCALE = 100.0  # px per latent unit


class KinematicStubModel:
    """TEST DOUBLE of :class:`~wag_plan.evaluation.protocol.LatentWorldModel` (see module doc).

    slots (B, T, 4, 4): slot 2 = block (x, y) / 100, slot 3 = agent (x, y) / 100, others 0.
    proprio is z-scored with mean 256 / std 100 on positions and std 100 on velocities.
    Actions are z-scored with ``action_mean`` / ``action_std`` per component.
    """

    history_len = 3
    frameskip = 5
    action_dim = 10
    observes_state = True

    def __init__(self, action_mean: float = 0.0, action_std: float = 0.2) -> None:
        self.device = torch.device("cpu")
        self.mean, self.std = float(action_mean), float(action_std)
        self.rollout_calls: list[int] = []

    def encode(self, pixels: np.ndarray, proprio: np.ndarray, state: np.ndarray | None = None) -> LatentState:
        if state is None:
            raise ValueError("the stub reads observation states")
        s = as_tensor(state, self.device)
        slots = torch.zeros(*s.shape[:-1], 4, 4)
        slots[..., 2, :2] = s[..., 2:4] / _SCALE
        slots[..., 3, :2] = s[..., 0:2] / _SCALE
        p = as_tensor(proprio, self.device)
        return LatentState(slots, (p - torch.tensor([256.0, 256.0, 0.0, 0.0])) / _SCALE)

    def normalize_actions(self, blocks: np.ndarray) -> Tensor:
        flat = np.asarray(blocks, dtype=np.float32).reshape(*blocks.shape[:-2], self.action_dim)
        return (as_tensor(flat, self.device) - self.mean) / self.std

    def denormalize_actions(self, tokens: Tensor) -> np.ndarray:
        raw = (tokens.double() * self.std + self.mean).cpu().numpy()
        return raw.reshape(*raw.shape[:-1], self.frameskip, 2)

    def rollout(self, history: LatentState, history_actions: Tensor, candidates: Tensor,
                final_only: bool = False) -> LatentState:
        # Always returns every step: ``final_only`` is a hint the protocol lets a model ignore.
        self.rollout_calls.append(int(candidates.shape[0]))
        b, h, _ = candidates.shape
        rel = (candidates * self.std + self.mean).reshape(b, h, self.frameskip, 2)
        # Relative actions of 1.0 move the target 100 px, i.e. one latent unit.
        moves = rel.sum(dim=2).cumsum(dim=1)  # (B, H, 2) latent units
        last = history.slots[:, -1].expand(b, -1, -1)  # a batch-1 history is shared by all candidates
        slots = last[:, None].repeat(1, h, 1, 1)
        slots[:, :, 3, :2] = last[:, None, 3, :2] + moves
        proprio = history.proprio[:, -1:].expand(b, -1, -1).repeat(1, h, 1)
        proprio[..., :2] = proprio[..., :2] + moves
        return LatentState(slots, proprio)


def write_tiny_checkpoint(out_dir: str | Path, dataset_dir: str | Path, models: tuple[str, ...] = ("wag",),
                          seed: int = 0) -> Path:
    """encoder.pt (the state encoder), <model>.pt (untrained tiny predictors), episodes.npz."""
    import json

    from wag_plan.atomic_io import save_torch_atomic
    from wag_plan.encoders import StateEncoder
    from wag_plan.model import CJepaConfig, MlpConfig, NormStats, WagConfig, build_predictor, checkpoint_dict

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    encoder = StateEncoder()
    save_torch_atomic(out / ENCODER_FILE, encoder.checkpoint())
    meta = json.loads((Path(dataset_dir) / "meta.json").read_text())
    stats = NormStats.from_dataset_meta(meta, frameskip=5)
    configs = {"wag": WagConfig(mlp_width=32, proprio_head_width=16),
               "cjepa": CJepaConfig(depth=1, n_heads=4, mlp_width=32, dropout=0.0),
               "mlp": MlpConfig(width=32, hidden_layers=1)}
    for name in models:
        torch.manual_seed(seed)
        predictor = build_predictor(configs[name])
        save_torch_atomic(out / PREDICTOR_FILES[name],
                          checkpoint_dict(predictor, stats, encoder.encoder_hash(), epoch=0, val_loss=math.nan))
    export_bundle(dataset_dir, out / BUNDLE_FILE)
    return out


def encoded_scripted_checkpoint(root: str | Path, train_episodes: int = 2) -> tuple[Path, Path]:
    """(dataset, checkpoint) under ``root``: a scripted dataset of 60-step episodes (2 val), a
    tiny WaG checkpoint on it, and the dataset encoded with its encoder (`wag-plan encode`)."""
    from wag_plan.cli import main
    from helpers_scripted_push import ScriptedPushConfig, write_scripted_dataset

    root = Path(root)
    data = write_scripted_dataset(root / "data", ScriptedPushConfig(n_train_episodes=train_episodes,
                                                                    n_val_episodes=2, episode_length=60))
    checkpoint = write_tiny_checkpoint(root / "ckpt", data, models=("wag",))
    if main(["encode", "--data", str(data), "--checkpoint", str(checkpoint / ENCODER_FILE), "--device", "cpu"]) != 0:
        raise RuntimeError(f"wag-plan encode failed on {data}")
    return data, checkpoint


# Two states (agent x, y, block x, y, angle, vx, vy) whose poses differ by 10 px (agent), 12 px and
# 0.2 rad (block), and their squared pose error in success units (20 px, pi/9; the angle by its chord).
POSE_PAIR = (torch.tensor([[100.0, 120.0, 300.0, 250.0, 0.3, 0, 0]]),
             torch.tensor([[110.0, 120.0, 300.0, 262.0, 0.5, 0, 0]]))
POSE_PAIR_SQUARED_ERROR = (10 ** 2 + 12 ** 2) / 400 + (2 * (9 / math.pi) * math.sin(0.1)) ** 2


def metric_slot_cost(encoder, slots_a: Tensor, slots_b: Tensor, history_len: int = 3) -> float:
    """The latent cost (slot term only) between two frames' raw slots (1, 4, 128), scaled as
    EncoderPredictorModel scales it for ``encoder``, under slot statistics with a random mean."""
    from types import SimpleNamespace

    from wag_plan.evaluation.config import LatentCostConfig
    from wag_plan.evaluation.world_model.costs import LatentCost
    from wag_plan.model.normalization import NormStats

    stats = NormStats(action_mean=(0.0,) * 10, action_std=(1.0,) * 10, proprio_mean=(0.0,) * 4,
                      proprio_std=(1.0,) * 4, slot_mean=tuple(np.random.default_rng(0).normal(size=512)),
                      slot_std=0.37)
    cfg = SimpleNamespace(history_len=history_len, frameskip=5, action_dim=10, n_slots=4, slot_dim=128)
    model = EncoderPredictorModel(encoder, SimpleNamespace(config=cfg), stats, torch.device("cpu"))
    cost = LatentCost(LatentCostConfig(proprio_weight=0.0), slot_scale=model.slot_cost_scale)
    zeros = torch.zeros(1, 4)
    a, b = stats.normalize_slots(slots_a), stats.normalize_slots(slots_b)
    return float(cost(LatentState(a, zeros), LatentState(b, zeros)))
