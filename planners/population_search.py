"""The iteration loop shared by every sampling planner.

Each iteration: draw candidates around the current (mean, std), optionally put
the mean itself in the population, append carried-over candidates (iCEM's
kept elites) and, in the first iteration only, the caller's proposals; score
them; let a planner-specific *refit* propose a new (mean, std); blend with the
previous one (momentum); record the best sample. Everything is batched over
problems; only the iterations are a Python loop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

import torch
from torch import Tensor

from planners.bounds import ResolvedBounds
from planners.cost_evaluation import evaluate_costs
from planners.early_stopping import EarlyStopping
from planners.problem import PlanningProblem
from planners.protocol import CostFn, Plan
from planners.search_record import SearchRecord
from planners.settings_checks import check_bool, check_choice, check_float, check_int

MeanCandidate = Literal["every", "last", "never"]
"""When the current mean replaces the first fresh sample: every iteration (the
reference CEM), only in the last one (iCEM), or never."""

MEAN_CANDIDATES: tuple[str, ...] = ("every", "last", "never")

DrawSamples = Callable[[Tensor, Tensor, int], Tensor]
"""``(mean (P, H, A), std (P, H, A), n) -> samples (P, n, H, A)``, already inside the bounds."""


@dataclass(frozen=True)
class RefitResult:
    """What a refit proposes after one iteration.

    mean, std:  (P, H, A) the new sampling distribution (before momentum).
    elite_cost: (P,) cost summary recorded as ``history.elite_mean``.
    carry:      (P, K, H, A) candidates to re-score next iteration, or None.
    elites:     (P, E, H, A) elite set to report in ``Plan.elites``, or None.
    """

    mean: Tensor
    std: Tensor
    elite_cost: Tensor
    carry: Tensor | None = None
    elites: Tensor | None = None


class Refit(Protocol):
    def __call__(self, population: Tensor, costs: Tensor, mean: Tensor, std: Tensor) -> RefitResult:
        """population (P, N, H, A), costs (P, N) (+inf = infeasible), mean/std (P, H, A)."""
        ...


@dataclass(frozen=True)
class SearchSettings:
    """Loop settings; ``population_sizes[t]`` fresh samples are drawn in iteration t."""

    population_sizes: tuple[int, ...]
    momentum: float = 0.0
    min_std: float = 0.0
    include_mean: MeanCandidate = "never"
    return_best: bool = False
    early_stopping: EarlyStopping | None = None

    def __post_init__(self) -> None:
        if not self.population_sizes:
            raise ValueError("iterations must be >= 1")
        for size in self.population_sizes:
            check_int("population size", size, minimum=1)
        check_float("momentum", self.momentum, at_least=0.0, below=1.0)
        check_float("min_std", self.min_std, at_least=0.0)
        check_choice("include_mean", self.include_mean, MEAN_CANDIDATES)
        check_bool("return_best", self.return_best)
        if self.early_stopping is not None and not isinstance(self.early_stopping, EarlyStopping):
            raise ValueError(f"early_stopping must be EarlyStopping or None, got {self.early_stopping!r}")

    @property
    def iterations(self) -> int:
        return len(self.population_sizes)


def decaying_population_sizes(num_samples: int, iterations: int, decay: float, floor: int) -> tuple[int, ...]:
    """iCEM's schedule ``max(num_samples * decay**-t, floor)``; constant when decay == 1."""
    floor = min(floor, num_samples)
    return tuple(max(int(round(num_samples * decay ** (-t))), floor) for t in range(iterations))


def _includes_mean(policy: MeanCandidate, iteration: int, last_iteration: int) -> bool:
    return policy == "every" or (policy == "last" and iteration == last_iteration)


def _frozen_where(active: Tensor, new: Tensor, old: Tensor) -> Tensor:
    # Inactive (early-stopped) problems keep their old value.
    return torch.where(active.view(-1, *([1] * (new.dim() - 1))), new, old)


def run_population_search(
    settings: SearchSettings,
    draw: DrawSamples,
    refit: Refit,
    bounds: ResolvedBounds,
    cost_fn: CostFn,
    problem: PlanningProblem,
) -> Plan:
    """Run the loop and return the :class:`Plan` (see :mod:`planners.protocol`)."""
    # With clipping the search starts inside the box: from a mean outside it every clipped sample
    # would land on the same face and the elites' std collapse to zero. A truncated normal is
    # defined for a mean outside the box (its mass gathers at the nearest face), so it keeps it.
    mean, std = problem.init_mean, problem.init_std
    if bounds.mode == "clip":
        mean = bounds.clamp(mean)
    record = SearchRecord(bounds.clamp(mean), settings.early_stopping)
    proposals = None if problem.proposals is None else bounds.clamp_samples(problem.proposals)
    carry: Tensor | None = None
    elites: Tensor | None = None
    last_iteration = settings.iterations - 1
    for iteration, n_fresh in enumerate(settings.population_sizes):
        if settings.early_stopping is not None and not record.any_active:
            break
        active = record.active
        samples = draw(mean, std, n_fresh)
        if _includes_mean(settings.include_mean, iteration, last_iteration):
            samples[:, 0] = bounds.clamp(mean)
        extra = [t for t in (carry, proposals if iteration == 0 else None) if t is not None]
        population = torch.cat([samples, *extra], dim=1) if extra else samples
        costs = evaluate_costs(cost_fn, population, must_have_finite=active, iteration=iteration)

        result = refit(population, costs, mean, std)
        new_mean, new_std = result.mean, result.std
        if settings.momentum > 0:
            new_mean = settings.momentum * mean + (1.0 - settings.momentum) * new_mean
            new_std = settings.momentum * std + (1.0 - settings.momentum) * new_std
        if settings.min_std > 0:
            new_std = new_std.clamp_min(settings.min_std)
        mean = _frozen_where(active, new_mean, mean)
        std = _frozen_where(active, new_std, std)
        if result.elites is not None:
            elites = result.elites if elites is None else _frozen_where(active, result.elites, elites)
        carry = result.carry
        record.update(population, costs, result.elite_cost)

    if settings.return_best:
        actions, final_costs = record.best_actions, record.best_costs
    else:
        actions = bounds.clamp(mean)
        # The refitted mean was never scored; score it so Plan.costs is the truth.
        final_costs = evaluate_costs(cost_fn, actions.unsqueeze(1))[:, 0]
    return Plan(
        actions=actions,
        costs=final_costs,
        history=record.history(),
        iterations=record.iterations,
        elites=elites,
    )
