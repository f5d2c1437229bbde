"""Object tokens built directly from the simulator state (no pixels, no training).

The tokens are the pose encoder's slot layout (``pose_slots``) filled with the TRUE poses:

    slot 0 background: constant (nothing in the scene moves it);
    slot 1 goal zone:  the block features of the fixed goal-zone pose (constant);
    slot 2 block:      the block's (x, y, cos a, sin a), scaled;
    slot 3 agent:      the agent's (x, y), scaled.

Each token is linear in its object's (x, y, cos a, sin a), which a plain MLP predictor can read
and predict, and the squared slot distance between two frames is their pose error in units of the
success thresholds (20 px, pi/9), so the latent cost on these tokens is the state cost
(``metric_slots``). Used for fast tests and as the state ablation of the pixel encoders.

An earlier version embedded the poses with random Fourier features (config fields
``frequency_scale`` and ``seed``); its checkpoints are refused on load, naming the command
that writes the current one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX
from wag_plan.encoders import pose_slots
from wag_plan.encoders.protocol import hash_config_and_weights

STATE_KIND = "state_encoder"
_FOURIER_FIELDS = ("frequency_scale", "seed")  # the random-Fourier version's config


@dataclass(frozen=True)
class StateEncoderConfig:
    """The pose encoder's slot scales (``pose_slots.PoseScales``), at its defaults."""

    n_slots: int = 4
    slot_dim: int = 128
    pos_scale_px: float = SUCCESS_POS_PX
    angle_scale_rad: float = SUCCESS_ANGLE_RAD
    block_weight: float = 1.0
    embedding_seed: int = 0

    def __post_init__(self) -> None:
        if self.n_slots != pose_slots.N_SLOTS:
            raise ValueError(f"the state encoder has exactly {pose_slots.N_SLOTS} object tokens, got n_slots "
                             f"{self.n_slots}")
        pose_slots.check_scales(self)


class StateEncoder(torch.nn.Module):
    """Fixed (untrained) object tokens from state. Implements :class:`ObjectEncoder`."""

    kind = STATE_KIND
    # Squared slot distance = pose distance in success units (module doc): the latent cost reads
    # the slot term in that metric (EncoderPredictorModel.slot_cost_scale).
    metric_slots = True
    reads_pixels = False

    def __init__(self, config: StateEncoderConfig = StateEncoderConfig()) -> None:
        super().__init__()
        self.config = config
        self.n_slots, self.slot_dim = config.n_slots, config.slot_dim
        # Not persistent, as in the pose encoder: the embedding follows from the config alone.
        self.register_buffer("embedding", pose_slots.pose_embedding(config), persistent=False)

    @torch.no_grad()
    def encode(self, pixels: np.ndarray | torch.Tensor | None = None,
               state: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
        """state: (B, >=5) agent x, y, block x, y, angle -> (B, 4, slot_dim) float32."""
        if state is None:
            raise ValueError("the state encoder needs `state` (B, >=5)")
        # np.array copies: a read-only input (a memory-mapped dataset) must not back a tensor.
        s = torch.as_tensor(np.array(state, dtype=np.float32) if not torch.is_tensor(state) else state,
                            dtype=torch.float32, device=self.embedding.device)
        if s.ndim != 2 or s.shape[1] < 5:
            raise ValueError(f"state must be (B, >=5), got {tuple(s.shape)}")
        return pose_slots.slots_from_poses(s, self.config, self.embedding)

    def poses_from_slots(self, slots: torch.Tensor) -> torch.Tensor:
        """(..., 4, slot_dim) -> (..., 5) the poses the slots hold (exact on encoded slots)."""
        return pose_slots.poses_from_slots(slots, self.config, self.embedding)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.encode(state=state)

    def encoder_hash(self) -> str:
        return hash_config_and_weights(self.kind, asdict(self.config), self.state_dict())

    def checkpoint(self, info: dict[str, Any] | None = None) -> dict[str, Any]:
        return {"kind": self.kind, "config": asdict(self.config), "state_dict": self.state_dict(),
                "info": dict(info or {})}

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any]) -> "StateEncoder":
        config = dict(ckpt["config"])
        if any(name in config for name in _FOURIER_FIELDS):
            raise ValueError("this state encoder checkpoint embeds poses with random Fourier features, the "
                             "version before the metric state tokens; write the current one with `wag-plan "
                             "train-encoder --kind state --out ENCODER.pt`, then `wag-plan encode --data DATA "
                             "--checkpoint ENCODER.pt` and train the predictor on that slot cache")
        enc = cls(StateEncoderConfig(**config))
        enc.load_state_dict(ckpt["state_dict"])
        return enc.eval()
