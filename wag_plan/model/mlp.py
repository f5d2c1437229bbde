"""The plain residual MLP predictor: the baseline any graph model must beat.

One step per 5-step action block, on the last frame only:

    state_t   = [slots_t flattened (n_slots * dim), proprio_t (4)]         (B, n_slots * dim + 4)
    state_t+1 = state_t + MLP([state_t, block_t (10)])                     the change is predicted

rolled out block by block on its own predictions, so a training window's future loss over T_p
blocks is the multi-step loss of the rollout a planner calls, and predicted frame k depends on
candidate blocks 0 .. k only. The last layer starts at zero: an untrained model copies the last
frame, the baseline it has to beat.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from wag_plan.model.config import MlpConfig
from wag_plan.model.masking import SINGLE_PROCESS, BatchShard
from wag_plan.model.rollout import LatentPredictor, LossParts, Rollout, WindowBatch, check_window, future_loss

_ACTIVATIONS: dict[str, type[nn.Module]] = {"gelu": nn.GELU, "relu": nn.ReLU}


class MlpPredictor(LatentPredictor):
    """Residual MLP over the flattened tokens of one frame and one action block."""

    def __init__(self, config: MlpConfig) -> None:
        super().__init__()
        c = self.config = config
        self.state_dim = c.n_slots * c.slot_dim + c.proprio_dim
        layers: list[nn.Module] = []
        width_in = self.state_dim + c.action_dim
        for _ in range(c.hidden_layers):
            layers += [nn.Linear(width_in, c.width), _ACTIVATIONS[c.activation]()]
            width_in = c.width
        out = nn.Linear(width_in, self.state_dim)
        nn.init.zeros_(out.weight)
        nn.init.zeros_(out.bias)
        self.net = nn.Sequential(*layers, out)

    @property
    def max_chunk(self) -> int | None:
        return None  # block by block up to any horizon: nothing to slide

    @property
    def future_loss_is_rollout_loss(self) -> bool:
        return True  # forward is the plain rollout: nothing masked, nothing random

    def step(self, state: Tensor, block: Tensor) -> Tensor:
        """state (B, n_slots * dim + 4), block (B, 10) z-scored -> the next frame's state (B, n_slots * dim + 4)."""
        return state + self.net(torch.cat([state, block], dim=-1))

    def predict_chunk(self, history_slots: Tensor, history_proprio: Tensor, history_actions: Tensor,
                      next_actions: Tensor, final_only: bool = False) -> tuple[Tensor, Tensor]:
        c = self.config
        batch, steps = next_actions.shape[:2]
        # Only the last history frame is read; a shared (batch 1) history is expanded to the candidates.
        state = torch.cat([history_slots[:, -1].flatten(1), history_proprio[:, -1]], dim=-1).expand(batch, -1)
        states = []
        for k in range(steps):
            state = self.step(state, next_actions[:, k])
            if not final_only or k == steps - 1:
                states.append(state)
        out = torch.stack(states, dim=1)  # (B, steps or 1, state_dim)
        slots = out[..., : c.n_slots * c.slot_dim].reshape(batch, out.shape[1], c.n_slots, c.slot_dim)
        return slots, out[..., c.n_slots * c.slot_dim:]

    def forward(self, window: WindowBatch, shard: BatchShard = SINGLE_PROCESS) -> LossParts:
        """The future loss of the rollout over the window's T_p blocks (no masked-state loss: 0)."""
        c = self.config
        check_window(c, window)
        pred_slots, pred_proprio = self.predict_chunk(*window.rollout_inputs(c.history_len))
        futu = future_loss(pred_slots, pred_proprio, window.slots[:, c.history_len:], window.proprio[:, c.history_len:],
                           c.proprio_loss_weight)
        return LossParts(futu, torch.zeros_like(futu), futu)

    def rollout_tokens(self, rollout: Rollout) -> Tensor:
        raise ValueError("the MLP predictor has no token embedding: read rollout.slots and rollout.proprio")
