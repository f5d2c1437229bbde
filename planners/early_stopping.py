"""Stopping a problem once its elite cost stops improving (off unless configured)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from planners.settings_checks import check_float, check_int


@dataclass(frozen=True, kw_only=True)
class EarlyStopping:
    """Stop a problem after ``patience`` consecutive iterations without improvement.

    An iteration improves when its elite mean cost is below the best elite mean
    cost so far by more than ``max(atol, rtol * |best|)``. Each problem stops on
    its own (and is then frozen), so a problem's result does not depend on the
    others in the batch; the call returns when every problem has stopped.
    """

    patience: int = 3
    rtol: float = 1e-4
    atol: float = 0.0

    def __post_init__(self) -> None:
        check_int("early_stopping.patience", self.patience, minimum=1)
        check_float("early_stopping.rtol", self.rtol, at_least=0.0)
        check_float("early_stopping.atol", self.atol, at_least=0.0)


class StallCounter:
    """Per-problem count of iterations since the elite cost last improved."""

    def __init__(self, rule: EarlyStopping, n_problems: int, like: Tensor) -> None:
        self.rule = rule
        self.best = torch.full((n_problems,), float("inf"), dtype=like.dtype, device=like.device)
        self.stalled_for = torch.zeros(n_problems, dtype=torch.long, device=like.device)

    def update(self, elite_cost: Tensor, active: Tensor) -> Tensor:
        """Record ``elite_cost (P,)`` for the ``active (P,)`` problems; return (P,) bool: stop now."""
        elite_cost = elite_cost.to(self.best.dtype)
        margin = torch.clamp(self.rule.rtol * self.best.abs(), min=self.rule.atol)
        first = ~torch.isfinite(self.best)
        improved = torch.where(first, torch.isfinite(elite_cost), elite_cost < self.best - margin)
        improved &= active
        self.best = torch.where(improved, elite_cost, self.best)
        self.stalled_for = torch.where(improved, 0, self.stalled_for + active.long())
        return active & (self.stalled_for >= self.rule.patience)
