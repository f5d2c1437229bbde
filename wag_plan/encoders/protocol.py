"""The interface every object encoder offers, and content hashing of encoders.

Downstream stages (slot cache, world model, planner) only see this protocol, so
the pixel-based slot encoder and the simulator-state encoder are interchangeable.
Slot order is fixed by every implementation: slot 0 background (+ walls),
slot 1 goal zone, slot 2 block, slot 3 agent for the supervised and state
encoders; the unsupervised encoder keeps *a* fixed order (learned queries), found
by ``wag-plan encoder-report``.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

# Object ids of the fixed slot assignment (the renderer's mask ids).
SLOT_NAMES: tuple[str, ...] = ("background", "goal_zone", "block", "agent")


@runtime_checkable
class ObjectEncoder(Protocol):
    """Maps observations to ``n_slots`` object tokens of ``slot_dim`` each."""

    kind: str          # checkpoint kind: "pose_encoder", "slot_encoder" or "state_encoder"
    n_slots: int
    slot_dim: int
    # Optional (absent = False): the squared distance between two frames' slots is a pose distance in
    # units of the success thresholds (the pose encoder), so the latent cost reads it as it is.

    def encode(self, pixels: np.ndarray | torch.Tensor | None = None,
               state: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
        """pixels: (B, H, W, 3) uint8 frames; state: (B, >=5) agent x, y, block x, y, angle.

        Returns (B, n_slots, slot_dim) float32 on the encoder's device, deterministic.
        Each encoder uses the input it needs and raises ``ValueError`` if it is missing.
        """
        ...

    def encoder_hash(self) -> str:
        """Content hash of config + weights: the name of this encoder's slot cache."""
        ...

    def checkpoint(self) -> dict[str, Any]:
        """A ``weights_only``-loadable dict with ``kind``, ``config`` and ``state_dict``."""
        ...


def hash_config_and_weights(kind: str, config: dict[str, Any], state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 over kind, canonical JSON of the config and every tensor's name, dtype, shape and bytes.

    Returns the first 16 hex digits: collisions are irrelevant at this scale and
    the short form keeps cache paths readable.
    """
    h = hashlib.sha256()
    h.update(kind.encode())
    h.update(json.dumps(config, sort_keys=True).encode())
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        # reshape(-1): a channels-last weight with a size-1 dimension counts as contiguous yet keeps
        # a stride > 1 there, which view() refuses; the flattened bytes are the same either way.
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]
