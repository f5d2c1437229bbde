"""The six tokens of a time step: 4 object slots, one proprio token, one action token.

Token order per step is ``[slot_0 .. slot_{N-1}, proprio, action]``. The action
token of step t embeds the action block taken FROM frame t (leading to frame
t + 1). Proprio and action arrive z-scored with the dataset's train-split
statistics and are mapped to the slot dimension by one linear layer each
(the paper's proprio and action encoders, trained with their own learning
rates).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def proprio_index(n_slots: int) -> int:
    """Position of the proprio token within a step."""
    return n_slots


def action_index(n_slots: int) -> int:
    """Position of the action token within a step."""
    return n_slots + 1


class ProprioEncoder(nn.Module):
    """z-scored proprio (agent x, y, vx, vy) -> token. ``(..., 4) -> (..., dim)``."""

    def __init__(self, proprio_dim: int, dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(proprio_dim, dim)

    def forward(self, proprio: Tensor) -> Tensor:
        return self.linear(proprio)


class ActionEncoder(nn.Module):
    """z-scored action block (5 relative env actions, step-major) -> token. ``(..., 10) -> (..., dim)``."""

    def __init__(self, action_dim: int, dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(action_dim, dim)

    def forward(self, actions: Tensor) -> Tensor:
        return self.linear(actions)


class FrameTokenizer(nn.Module):
    """Assembles the per-step token tensor from slots, proprio and action blocks."""

    def __init__(self, n_slots: int, slot_dim: int, proprio_dim: int, action_dim: int) -> None:
        super().__init__()
        self.n_slots = n_slots
        self.proprio_encoder = ProprioEncoder(proprio_dim, slot_dim)
        self.action_encoder = ActionEncoder(action_dim, slot_dim)

    def forward(self, slots: Tensor, proprio: Tensor, actions: Tensor) -> Tensor:
        """slots: (..., n_slots, dim); proprio: (..., 4); actions: (..., 10) -> tokens: (..., n_slots + 2, dim).

        Leading dims broadcast, e.g. (1, time) slots of a shared history against
        (batch, time) candidate actions."""
        proprio_token = self.proprio_encoder(proprio).unsqueeze(-2)
        action_token = self.action_encoder(actions).unsqueeze(-2)
        lead = torch.broadcast_shapes(slots.shape[:-2], proprio_token.shape[:-2], action_token.shape[:-2])
        parts = [t.expand(*lead, -1, -1) for t in (slots, proprio_token, action_token)]
        return torch.cat(parts, dim=-2)
