"""The one rollout API both predictors share, and the batch types they train on.

``predictor.rollout(history_slots, history_proprio, history_actions, candidate_actions)``
predicts the H frames after the last history frame:

* history_slots:     (B or 1, T_h, n_slots, dim)  encoder slots of the history frames
* history_proprio:   (B or 1, T_h, 4)             z-scored proprio of those frames
* history_actions:   (B or 1, T_h - 1, 10)        z-scored action blocks taken from history frames 0 .. T_h - 2
* candidate_actions: (B, H, 10)                   z-scored blocks; block 0 is taken from the last
                                                  history frame, block k from predicted frame k - 1

A history with batch 1 is shared by all B candidates (what a planner has) and
is encoded once. Predictors cover ``max_chunk`` frames in one pass; past it the
rollout slides the history window onto the latest T_h frames (predicted ones
included) and goes on. Differentiable unless run under ``torch.no_grad``.
With ``final_only=True`` only the last frame is read out (horizon 1 in the
result): a planner scoring the last step needs no more, and the read-out heads
of the other frames are about an eighth of a rollout's arithmetic.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from wag_plan.model.config import PredictorConfig
from wag_plan.model.masking import SINGLE_PROCESS, BatchShard
from wag_plan.model.tokens import FrameTokenizer


@dataclass(frozen=True)
class Rollout:
    """Predicted future frames.

    slots:   (batch, horizon, n_slots, dim) predicted slot latents (slot space); horizon 1 with final_only
    proprio: (batch, horizon, 4) predicted proprio, z-scored; horizon 1 with final_only
    candidate_actions: (batch, horizon, 10) the z-scored blocks the rollout was given
    The full token tensor, when needed: ``predictor.rollout_tokens(rollout)``.
    """

    slots: Tensor
    proprio: Tensor
    candidate_actions: Tensor


@dataclass(frozen=True)
class WindowBatch:
    """Training windows of T = T_h + T_p frames.

    slots:   (batch, T, n_slots, dim)
    proprio: (batch, T, 4) z-scored
    actions: (batch, T - 1, 10) z-scored; block t is taken from frame t
    """

    slots: Tensor
    proprio: Tensor
    actions: Tensor

    def to(self, device: torch.device | str) -> WindowBatch:
        return WindowBatch(self.slots.to(device), self.proprio.to(device), self.actions.to(device))

    def rollout_inputs(self, history_len: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The window as ``LatentPredictor.rollout`` takes it: history slots (batch, T_h, n_slots, dim),
        history proprio (batch, T_h, 4), the T_h - 1 blocks between history frames, and the T_p
        blocks that lead from the last history frame on (batch, T_p, 10)."""
        return (self.slots[:, :history_len], self.proprio[:, :history_len], self.actions[:, :history_len - 1],
                self.actions[:, history_len - 1:])


@dataclass(frozen=True)
class LossParts:
    """Scalar losses: total = lambda_mask * mask + lambda_futu * futu."""

    total: Tensor
    mask: Tensor
    futu: Tensor


Dim = tuple[str, "int | None"]


def check_shape(name: str, tensor: Tensor, expected: Sequence[Dim]) -> None:
    """Raise a ValueError naming the expected and the given shape (None = any size)."""
    shape = tuple(tensor.shape)
    wanted = "(" + ", ".join(label if size is None else f"{label}={size}" for label, size in expected) + ")"
    if len(shape) != len(expected):
        raise ValueError(f"{name}: expected {len(expected)} dims {wanted}, got shape {shape}")
    wrong = [f"{label} should be {size}, is {got}" for (label, size), got in zip(expected, shape)
             if size is not None and got != size]
    if wrong:
        raise ValueError(f"{name}: expected shape {wanted}, got {shape} ({'; '.join(wrong)})")


def _check_batch(name: str, tensor: Tensor, batch: int) -> None:
    if tensor.shape[0] not in (1, batch):
        raise ValueError(f"{name}: batch must be 1 (a shared history) or {batch} (one per candidate), "
                         f"got shape {tuple(tensor.shape)}")


def check_rollout_inputs(config: PredictorConfig, history_slots: Tensor, history_proprio: Tensor,
                         history_actions: Tensor, candidate_actions: Tensor) -> int:
    """Validate the rollout inputs against the config; returns the candidate batch B."""
    c = config
    check_shape("candidate_actions", candidate_actions, [("batch", None), ("horizon", None), ("action", c.action_dim)])
    batch, horizon = candidate_actions.shape[:2]
    if horizon < 1:
        raise ValueError(f"candidate_actions: need a horizon >= 1, got shape {tuple(candidate_actions.shape)}")
    check_shape("history_slots", history_slots,
                [("batch", None), ("history", c.history_len), ("slots", c.n_slots), ("dim", c.slot_dim)])
    check_shape("history_proprio", history_proprio, [("batch", None), ("history", c.history_len),
                                                     ("proprio", c.proprio_dim)])
    check_shape("history_actions", history_actions, [("batch", None), ("history - 1", c.history_len - 1),
                                                      ("action", c.action_dim)])
    for name, tensor in (("history_slots", history_slots), ("history_proprio", history_proprio),
                         ("history_actions", history_actions)):
        _check_batch(name, tensor, batch)
    return batch


def check_window(config: PredictorConfig, window: WindowBatch) -> None:
    """Validate a training window batch against the config."""
    c = config
    frames = c.history_len + c.pred_len
    check_shape("window.slots", window.slots, [("batch", None), ("frames", frames), ("slots", c.n_slots),
                                               ("dim", c.slot_dim)])
    batch = window.slots.shape[0]
    check_shape("window.proprio", window.proprio, [("batch", batch), ("frames", frames), ("proprio", c.proprio_dim)])
    check_shape("window.actions", window.actions, [("batch", batch), ("frames - 1", frames - 1),
                                                   ("action", c.action_dim)])


def future_loss(pred_slots: Tensor, pred_proprio: Tensor, slots: Tensor, proprio: Tensor,
                proprio_weight: float) -> Tensor:
    """L_futu: MSE over the future slots plus ``proprio_weight`` x MSE over the future proprio.
    Both are means over their elements, so each step counts equally (the paper's 1/|T_pred| sum).
    The action token is never a target."""
    return torch.mean((pred_slots - slots) ** 2) + proprio_weight * torch.mean((pred_proprio - proprio) ** 2)


def masked_state_loss(pred_slots: Tensor, slots: Tensor, slot_mask: Tensor) -> Tensor:
    """L_mask: MSE over the masked slots of history frames 1 .. T_h - 1; 0 when nothing is masked.

    pred_slots, slots: (batch, time, n_slots, dim); slot_mask: (batch, n_slots) bool.
    """
    weight = slot_mask[:, None, :, None].to(pred_slots.dtype)
    n_values = weight.sum() * pred_slots.shape[1] * pred_slots.shape[-1]
    return (((pred_slots - slots) ** 2) * weight).sum() / n_values.clamp(min=1.0)


class LatentPredictor(nn.Module):
    """Base of the WaG, C-JEPA and MLP predictors: the shared rollout around ``predict_chunk``.

    ``forward(window, shard)`` returns the training ``LossParts`` (so that
    DistributedDataParallel wraps the training step); planning calls ``rollout``.
    """

    config: PredictorConfig
    tokenizer: FrameTokenizer

    @property
    def max_chunk(self) -> int | None:
        """Frames one ``predict_chunk`` call may cover (None: any number)."""
        return self.config.pred_len

    @property
    def future_loss_is_rollout_loss(self) -> bool:
        """Whether the training step's L_futu is the loss of the plain ``rollout`` over the window
        (nothing masked, no random graph), so validation need not run the rollout again."""
        return False

    def predict_chunk(self, history_slots: Tensor, history_proprio: Tensor, history_actions: Tensor,
                      next_actions: Tensor, final_only: bool = False) -> tuple[Tensor, Tensor]:
        """Same inputs as ``rollout`` (next_actions: (B, steps, 10), steps <= max_chunk).
        Returns predicted slots (B, steps, n_slots, dim) and z-scored proprio (B, steps, 4);
        with ``final_only`` only the last step's (B, 1, ...)."""
        raise NotImplementedError

    def forward(self, window: WindowBatch, shard: BatchShard = SINGLE_PROCESS) -> LossParts:
        raise NotImplementedError

    def rollout(self, history_slots: Tensor, history_proprio: Tensor, history_actions: Tensor,
                candidate_actions: Tensor, final_only: bool = False) -> Rollout:
        """Predict the H = candidate_actions.shape[1] frames after the last history frame, or with
        ``final_only`` only the H-th (see module doc)."""
        batch = check_rollout_inputs(self.config, history_slots, history_proprio, history_actions, candidate_actions)
        horizon = candidate_actions.shape[1]
        chunk = self.max_chunk or horizon
        history_len = self.config.history_len
        slots, proprio, actions = history_slots, history_proprio, history_actions
        predicted_slots: list[Tensor] = []
        predicted_proprio: list[Tensor] = []
        done = 0
        while done < horizon:
            steps = min(chunk, horizon - done)
            next_actions = candidate_actions[:, done: done + steps]
            last_chunk = done + steps == horizon
            # Earlier chunks are read out in full: their frames become the next history.
            chunk_slots, chunk_proprio = self.predict_chunk(slots, proprio, actions, next_actions,
                                                            final_only=final_only and last_chunk)
            if not final_only or last_chunk:
                predicted_slots.append(chunk_slots)
                predicted_proprio.append(chunk_proprio)
            done += steps
            if done < horizon:
                # Slide: the latest T_h frames (predicted ones included) become the history; their
                # action blocks are the ones taken from each of them but the last.
                slots = torch.cat([slots.expand(batch, -1, -1, -1), chunk_slots], dim=1)[:, -history_len:]
                proprio = torch.cat([proprio.expand(batch, -1, -1), chunk_proprio], dim=1)[:, -history_len:]
                actions = torch.cat([actions.expand(batch, -1, -1), next_actions], dim=1)
                actions = actions[:, actions.shape[1] - (history_len - 1):]  # not -(T_h - 1): T_h = 1 keeps none
        return Rollout(torch.cat(predicted_slots, dim=1), torch.cat(predicted_proprio, dim=1), candidate_actions)

    def rollout_tokens(self, rollout: Rollout) -> Tensor:
        """The full token tensor of the predicted frames, (batch, horizon, n_tokens, dim).

        Frame k's action token embeds candidate block k + 1 (the block taken from it); the
        last frame's embeds the zero (dataset-mean) block, as no block follows it. Kept out
        of ``rollout`` so that planning does not pay for it.
        """
        blocks = rollout.candidate_actions
        if rollout.slots.shape[1] != blocks.shape[1]:
            raise ValueError(f"rollout_tokens needs every predicted frame: the rollout holds {rollout.slots.shape[1]} "
                             f"of {blocks.shape[1]} (made with final_only=True?)")
        following = torch.cat([blocks[:, 1:], torch.zeros_like(blocks[:, :1])], dim=1)
        return self.tokenizer(rollout.slots, rollout.proprio, following)
