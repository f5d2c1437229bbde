"""``load_encoder(path)``: the right :class:`ObjectEncoder` class for a checkpoint."""

from __future__ import annotations

from pathlib import Path

import torch

from wag_plan.atomic_io import load_torch_checked
from wag_plan.encoders.pose_encoder import POSE_KIND, PoseSlotEncoder
from wag_plan.encoders.protocol import ObjectEncoder
from wag_plan.encoders.slot_attention import SLOT_KIND, SlotAutoencoder
from wag_plan.encoders.state_encoder import STATE_KIND, StateEncoder

_CLASSES = {POSE_KIND: PoseSlotEncoder, SLOT_KIND: SlotAutoencoder, STATE_KIND: StateEncoder}


def load_encoder(path: str | Path, device: str | torch.device = "cpu") -> ObjectEncoder:
    """Load a ``pose_encoder``, ``slot_encoder`` or ``state_encoder`` checkpoint (weights_only), in eval mode on ``device``."""
    errors = []
    for kind, cls in _CLASSES.items():
        try:
            ckpt = load_torch_checked(path, kind)
        except ValueError as err:
            errors.append(str(err))
            continue
        return cls.from_checkpoint(ckpt).to(device).eval()
    raise ValueError(f"{path} is not an encoder checkpoint: {errors[0]}")
