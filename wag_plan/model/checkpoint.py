"""Predictor checkpoints: build from a config, save, and load with checks.

A checkpoint is a dict (loadable with ``weights_only=True``) holding:
  kind="predictor", config (plain dict, ``predictor`` = "wag" | "cjepa" | "mlp"),
  norm_stats (action / proprio mean and std), encoder_hash (the slot cache it
  was trained on), epoch, val_loss, state_dict; ``last.pt`` adds the training
  state (optimizer, history) under "training".
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

import torch

from wag_plan.atomic_io import check_config_matches, load_torch_checked
from wag_plan.model.cjepa import CJepaPredictor
from wag_plan.model.config import CJepaConfig, MlpConfig, PredictorConfig, WagConfig, config_from_dict
from wag_plan.model.mlp import MlpPredictor
from wag_plan.model.normalization import NormStats
from wag_plan.model.rollout import LatentPredictor
from wag_plan.model.wag import WagPredictor

PREDICTOR_KIND = "predictor"


def build_predictor(config: PredictorConfig) -> LatentPredictor:
    """A freshly initialised predictor for ``config``."""
    if isinstance(config, WagConfig):
        return WagPredictor(config)
    if isinstance(config, CJepaConfig):
        return CJepaPredictor(config)
    if isinstance(config, MlpConfig):
        return MlpPredictor(config)
    raise TypeError(f"not a predictor config: {type(config).__name__}")


def checkpoint_dict(predictor: LatentPredictor, stats: NormStats, encoder_hash: str, epoch: int,
                    val_loss: float, training: dict[str, Any] | None = None) -> dict[str, Any]:
    """Everything a planner needs to rebuild ``predictor``; ``training`` only for resumable checkpoints."""
    state = {name: tensor.detach().cpu() for name, tensor in predictor.state_dict().items()}
    out: dict[str, Any] = {
        "kind": PREDICTOR_KIND,
        "config": predictor.config.to_dict(),
        "norm_stats": stats.to_dict(),
        "encoder_hash": encoder_hash,
        "epoch": int(epoch),
        "val_loss": float(val_loss),
        "state_dict": state,
    }
    if training is not None:
        out["training"] = training
    return out


@dataclass(frozen=True)
class LoadedPredictor:
    """A trained predictor in eval mode, with what it needs around it."""

    predictor: LatentPredictor
    stats: NormStats
    encoder_hash: str
    epoch: int
    val_loss: float
    raw: dict[str, Any]


def load_predictor(path: str | os.PathLike, requested: PredictorConfig | dict[str, Any] | None = None,
                   device: str | torch.device = "cpu", beyond_horizon: str | None = None,
                   token_layout: tuple[int, int] | None = None) -> LoadedPredictor:
    """Load a predictor checkpoint (``best.pt`` or ``last.pt``).

    ``requested``: the config the caller expects; a checkpoint trained with a
    different one is refused, showing both. None accepts the saved config.
    ``beyond_horizon``: for a WaG predictor, override how rollouts longer than
    T_p go on ("memory" | "slide"); it changes no weight, only the rollout.
    ``token_layout``: (n_slots, slot_dim) of the slots it will be given (the encoder's); a
    predictor trained on another layout is refused.
    """
    checkpoint = load_torch_checked(path, PREDICTOR_KIND)
    saved = checkpoint.get("config")
    if not isinstance(saved, dict):
        raise ValueError(f"{path}: predictor checkpoint without a config")
    config = config_from_dict(saved)
    if token_layout is not None and (config.n_slots, config.slot_dim) != tuple(token_layout):
        raise ValueError(f"{path}: a {saved['predictor']} predictor trained on tokens of {config.n_slots} slots x "
                         f"{config.slot_dim}, but these are {token_layout[0]} x {token_layout[1]}; train it on "
                         "this encoder's slot cache (`wag-plan encode`, then `wag-plan train --data DATA`)")
    if requested is not None:
        wanted = requested if isinstance(requested, dict) else requested.to_dict()
        # Compared as loaded: a field the checkpoint predates takes its default, as it does in the model.
        check_config_matches(path, config.to_dict(), wanted)
    if beyond_horizon is not None:
        if not isinstance(config, WagConfig):
            raise ValueError(f"{path}: beyond_horizon applies to WaG predictors only, this is {saved['predictor']!r}")
        config = dataclasses.replace(config, beyond_horizon=beyond_horizon)
    predictor = build_predictor(config)
    try:
        predictor.load_state_dict(checkpoint["state_dict"])
    except (KeyError, RuntimeError) as err:
        raise ValueError(f"{path}: state_dict does not fit its config: {err}") from err
    predictor.to(device).eval()
    return LoadedPredictor(predictor, NormStats.from_dict(checkpoint["norm_stats"]), str(checkpoint["encoder_hash"]),
                           int(checkpoint["epoch"]), float(checkpoint["val_loss"]), checkpoint)
