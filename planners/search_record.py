"""Bookkeeping of an iterative search: best sample seen, per-iteration costs, activity."""

from __future__ import annotations

import torch
from torch import Tensor

from planners.early_stopping import EarlyStopping, StallCounter
from planners.protocol import CostHistory


class SearchRecord:
    """Tracks, per problem, the best candidate so far and the history rows.

    Problems become inactive when early stopping fires; inactive problems are
    frozen: their best sample, history values and iteration count stop changing.
    """

    def __init__(self, start_actions: Tensor, early_stopping: EarlyStopping | None) -> None:
        """start_actions: (P, H, A) fallback best (replaced at the first iteration)."""
        n_problems = start_actions.shape[0]
        device = start_actions.device
        self.best_actions = start_actions.clone()
        self.best_costs = torch.full((n_problems,), float("inf"), dtype=start_actions.dtype, device=device)
        self.iterations = torch.zeros(n_problems, dtype=torch.long, device=device)
        self.active = torch.ones(n_problems, dtype=torch.bool, device=device)
        self._rows_best: list[Tensor] = []
        self._rows_elite: list[Tensor] = []
        self._stalls = None if early_stopping is None else StallCounter(early_stopping, n_problems, start_actions)
        self._problem_index = torch.arange(n_problems, device=device)

    def update(self, population: Tensor, costs: Tensor, elite_cost: Tensor) -> None:
        """Fold in one iteration. population (P, N, H, A), costs (P, N), elite_cost (P,)."""
        active = self.active
        iteration_best, best_index = costs.min(dim=1)
        if self.best_costs.dtype != costs.dtype:
            self.best_costs = self.best_costs.to(costs.dtype)
        improved = active & (iteration_best < self.best_costs)
        self.best_costs = torch.where(improved, iteration_best, self.best_costs)
        best_sample = population[self._problem_index, best_index]
        self.best_actions = torch.where(improved[:, None, None], best_sample, self.best_actions)
        self._rows_best.append(self._carry_forward(self._rows_best, iteration_best, active))
        self._rows_elite.append(self._carry_forward(self._rows_elite, elite_cost, active))
        self.iterations += active.long()
        if self._stalls is not None:
            self.active = active & ~self._stalls.update(elite_cost, active)

    @staticmethod
    def _carry_forward(rows: list[Tensor], values: Tensor, active: Tensor) -> Tensor:
        return values if not rows else torch.where(active, values, rows[-1])

    @property
    def any_active(self) -> bool:
        return bool(self.active.any())

    def history(self) -> CostHistory:
        """Stacked rows: best (T, P), elite_mean (T, P)."""
        return CostHistory(best=torch.stack(self._rows_best), elite_mean=torch.stack(self._rows_elite))
