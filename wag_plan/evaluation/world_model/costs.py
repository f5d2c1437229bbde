"""Planning costs: latent distance to the goal (world models) and state distance (the oracle)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from envs.geometry import goal_errors
from wag_plan.evaluation.config import LatentCostConfig, OracleCostConfig
from wag_plan.evaluation.protocol import LatentState


class LatentCost:
    """``slot_weight * slot_scale * MSE(slots) + proprio_weight * MSE(proprio)`` of one step against the goal.

    Slots are compared position by position: every encoder of this project keeps a
    fixed slot order, so no per-candidate matching is needed (C-JEPA's Hungarian step).
    ``slot_scale`` comes from the model, not the user: 1 for the slot encoders, and for an encoder
    whose slots are a pose metric (the pose encoder) the factor that makes the slot term the squared
    pose error in units of the success thresholds (``EncoderPredictorModel.slot_cost_scale``).
    """

    def __init__(self, config: LatentCostConfig = LatentCostConfig(), slot_scale: float = 1.0) -> None:
        if not slot_scale > 0:
            raise ValueError(f"slot_scale must be > 0, got {slot_scale}")
        self.config = config
        self.slot_scale = float(slot_scale)

    def check_slots(self, n_slots: int) -> None:
        """Refuses per-slot weights that do not name every slot of the model, before any planning."""
        weights = self.config.slot_weights
        if weights is not None and len(weights) != n_slots:
            raise ValueError(f"--slot-weights gives {len(weights)} weights but the model has {n_slots} slots; "
                             f"give one per slot, in the encoder's order (background, goal zone, block, agent)")

    def __call__(self, predicted: LatentState, goal: LatentState) -> Tensor:
        """predicted, goal: slots (B, S, D), proprio (B, 4) -> costs (B,)."""
        if self.config.slot_weights is None:
            slot = (predicted.slots - goal.slots).square().mean(dim=(-2, -1))
        else:
            self.check_slots(predicted.slots.shape[-2])
            per_slot = (predicted.slots - goal.slots).square().mean(dim=-1)  # (B, S)
            weights = per_slot.new_tensor(self.config.slot_weights)
            slot = (per_slot * weights).sum(dim=-1) / len(self.config.slot_weights)
        proprio = (predicted.proprio - goal.proprio).square().mean(dim=-1)
        return self.config.slot_weight * self.slot_scale * slot + self.config.proprio_weight * proprio

    def of_encoded(self, encoded: LatentState, goal: LatentState) -> Tensor:
        """The cost of ENCODED frames (not predictions) against the goal, (B,); the latent cost reads
        both alike (the pose cost does not)."""
        return self(encoded, goal)

    @property
    def reads_last_step_only(self) -> bool:
        """Whether ``of_rollout`` reads nothing but the last step (so a rollout may skip the others)."""
        return self.config.cost_over == "last"

    def of_rollout(self, predicted: LatentState, goal: LatentState, steps: Tensor | None = None) -> Tensor:
        """predicted: slots (B, H, S, D), proprio (B, H, 4); goal: one step, (B or 1, ...) -> (B,).

        The cost of the last predicted step, or of the best one with ``cost_over="min"``.
        steps: (B,) int, how many leading steps of each row count (the rest lie past the
        episode's budget); None = all of them.
        """
        if steps is None and self.reads_last_step_only:
            return self(predicted.take_time(-1), goal)
        per_step = torch.stack([self(predicted.take_time(t), goal) for t in range(predicted.slots.shape[1])], dim=-1)
        if steps is None:
            return per_step.amin(dim=-1)
        steps = steps.to(per_step.device).clamp(1, per_step.shape[-1])
        if self.reads_last_step_only:
            return per_step.gather(-1, (steps - 1)[:, None])[:, 0]
        counted = torch.arange(per_step.shape[-1], device=per_step.device) < steps[:, None]
        return per_step.masked_fill(~counted, float("inf")).amin(dim=-1)


def blocks_in_budget(steps_left: np.ndarray, frameskip: int, horizon: int) -> np.ndarray:
    """(n,) env steps left -> (n,) int64 action blocks of a plan that start inside the budget, in [1, horizon]."""
    blocks = -(-np.asarray(steps_left, dtype=np.int64) // frameskip)  # ceil
    return np.clip(blocks, 1, horizon)


def state_cost(final_states: np.ndarray, goal_states: np.ndarray,
               config: OracleCostConfig = OracleCostConfig()) -> np.ndarray:
    """The success metric's errors in units of their thresholds: (..., >=5) x (..., >=5) -> (...)."""
    pos, ang = goal_errors(final_states, goal_states)
    return pos / config.pos_scale_px + ang / config.angle_scale_rad


def as_tensor(x: np.ndarray, device: torch.device) -> Tensor:
    return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32, device=device)
