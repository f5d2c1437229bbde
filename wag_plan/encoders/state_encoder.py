"""Object tokens built directly from the simulator state (no pixels, no training).

Each token is a fixed random-Fourier embedding of the normalised pose of one
object, so a token changes when, and only when, its object moves:

    slot 0 background: a constant token (nothing in the scene moves it);
    slot 1 goal zone:  the pose embedding of the fixed goal-zone T (constant);
    slot 2 block:      the pose embedding of the block (x, y, cos a, sin a);
    slot 3 agent:      the position embedding of the agent (x, y).

The goal zone and the block share one pose embedding, so ``||block - goal||``
grows with the block's pose error: a useful sanity signal for the planner.
Used for fast tests and as the upper-bound ablation of the pixel encoders.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from envs.geometry import GOAL_ZONE_POSE, WORLD_SIZE
from wag_plan.encoders.protocol import hash_config_and_weights

STATE_KIND = "state_encoder"


@dataclass(frozen=True)
class StateEncoderConfig:
    n_slots: int = 4
    slot_dim: int = 128
    # Frequency scale of the random features, in units of the normalised pose: 1 px of
    # agent motion at scale 6 changes the token by ~1 % of its norm (smooth, yet distinct).
    frequency_scale: float = 6.0
    seed: int = 0


def _pose_features(x: torch.Tensor, y: torch.Tensor, angle: torch.Tensor | None) -> torch.Tensor:
    """Normalised pose features (B, 2 or 4): x, y in [-1, 1] and (cos, sin) of the angle."""
    feats = [x / (WORLD_SIZE / 2) - 1.0, y / (WORLD_SIZE / 2) - 1.0]
    if angle is not None:
        feats += [torch.cos(angle), torch.sin(angle)]
    return torch.stack(feats, dim=-1)


class StateEncoder(torch.nn.Module):
    """Fixed (untrained) object tokens from state. Implements :class:`ObjectEncoder`."""

    kind = STATE_KIND

    def __init__(self, config: StateEncoderConfig = StateEncoderConfig()) -> None:
        super().__init__()
        if config.n_slots != 4:
            raise ValueError("the state encoder has exactly 4 object tokens")
        self.config = config
        self.n_slots, self.slot_dim = config.n_slots, config.slot_dim
        g = torch.Generator().manual_seed(config.seed)
        d = config.slot_dim
        # Buffers, not parameters: the features are fixed, and saved in the checkpoint.
        self.register_buffer("w_pose", torch.randn(4, d, generator=g) * config.frequency_scale)
        self.register_buffer("b_pose", torch.rand(d, generator=g) * 2 * math.pi)
        self.register_buffer("w_agent", torch.randn(2, d, generator=g) * config.frequency_scale)
        self.register_buffer("b_agent", torch.rand(d, generator=g) * 2 * math.pi)
        self.register_buffer("background", torch.randn(d, generator=g) / math.sqrt(d) * math.sqrt(2))

    def _embed(self, feats: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        # sqrt(2) cos(.) has unit mean square, matching the scale of the other tokens.
        return math.sqrt(2.0) * torch.cos(feats @ w + b)

    @torch.no_grad()
    def encode(self, pixels: np.ndarray | torch.Tensor | None = None,
               state: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
        """state: (B, >=5) agent x, y, block x, y, angle -> (B, 4, slot_dim) float32."""
        if state is None:
            raise ValueError("the state encoder needs `state` (B, >=5)")
        # np.array copies: a read-only input (a memory-mapped dataset) must not back a tensor.
        s = torch.as_tensor(np.array(state, dtype=np.float32) if not torch.is_tensor(state) else state,
                            dtype=torch.float32, device=self.w_pose.device)
        if s.ndim != 2 or s.shape[1] < 5:
            raise ValueError(f"state must be (B, >=5), got {tuple(s.shape)}")
        b = s.shape[0]
        agent = self._embed(_pose_features(s[:, 0], s[:, 1], None), self.w_agent, self.b_agent)
        block = self._embed(_pose_features(s[:, 2], s[:, 3], s[:, 4]), self.w_pose, self.b_pose)
        gx, gy, ga = (torch.full((1,), float(v), device=s.device) for v in GOAL_ZONE_POSE)
        goal = self._embed(_pose_features(gx, gy, ga), self.w_pose, self.b_pose).expand(b, -1)
        background = self.background.expand(b, -1)
        return torch.stack([background, goal, block, agent], dim=1)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.encode(state=state)

    def encoder_hash(self) -> str:
        return hash_config_and_weights(self.kind, asdict(self.config), self.state_dict())

    def checkpoint(self, info: dict[str, Any] | None = None) -> dict[str, Any]:
        return {"kind": self.kind, "config": asdict(self.config), "state_dict": self.state_dict(),
                "info": dict(info or {})}

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any]) -> "StateEncoder":
        enc = cls(StateEncoderConfig(**ckpt["config"]))
        enc.load_state_dict(ckpt["state_dict"])
        return enc.eval()
