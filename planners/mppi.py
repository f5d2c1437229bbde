"""Model-predictive path integral (MPPI) optimisation of action sequences."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from planners.bounds import ActionBounds, coerce_bounds, resolve_bounds
from planners.early_stopping import EarlyStopping
from planners.population_search import (
    MeanCandidate,
    RefitResult,
    SearchSettings,
    run_population_search,
)
from planners.problem import prepare_problem
from planners.protocol import CostFn, Plan, ProblemIds
from planners.random_streams import SeededPlanner
from planners.sampling import gaussian_draws
from planners.settings_checks import check_bool, check_float, check_int


@dataclass(frozen=True)
class SoftminRefit:
    """New mean = softmin(cost / temperature)-weighted average of the candidates.

    Non-finite costs get weight exactly 0. ``adapt_std`` also refits the std
    to the weighted spread; otherwise the std is left unchanged.
    """

    temperature: float
    adapt_std: bool = False

    def __call__(self, population: Tensor, costs: Tensor, mean: Tensor, std: Tensor) -> RefitResult:
        # Subtracting the minimum keeps exp() from underflowing for every sample.
        shifted = costs - costs.min(dim=1, keepdim=True).values
        weights = torch.softmax(-shifted / self.temperature, dim=1).to(population.dtype)
        weights4 = weights[:, :, None, None]
        new_mean = (weights4 * population).sum(dim=1)
        new_std = std
        if self.adapt_std:
            new_std = (weights4 * (population - new_mean.unsqueeze(1)) ** 2).sum(dim=1).sqrt()
        weighted_cost = torch.where(weights > 0, costs * weights.to(costs.dtype), 0.0).sum(dim=1)
        return RefitResult(new_mean, new_std, weighted_cost)


@dataclass(frozen=True, kw_only=True, eq=False)
class MPPI(SeededPlanner):
    """MPPI: Gaussian perturbations of the mean, exponentially weighted by cost.

    temperature: in cost units; smaller = greedier (approaches "take the best").
    adapt_std:   refit the std to the weighted samples each iteration
                 (off = classic MPPI with fixed noise ``init_std``).
    return_best: return the cheapest candidate seen instead of the final mean.
    Other settings as in :class:`planners.CEM`.
    """

    num_samples: int = 300
    iterations: int = 30
    temperature: float = 1.0
    init_std: float = 1.0
    min_std: float = 0.0
    adapt_std: bool = False
    bounds: ActionBounds | tuple[float | Tensor, float | Tensor] | None = None
    momentum: float = 0.0
    include_mean: MeanCandidate = "never"
    return_best: bool = False
    early_stopping: EarlyStopping | None = None
    _search: SearchSettings = field(init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int("num_samples", self.num_samples, minimum=1)
        check_int("iterations", self.iterations, minimum=1)
        check_float("temperature", self.temperature, above=0.0)
        check_float("init_std", self.init_std, above=0.0)
        check_bool("adapt_std", self.adapt_std)
        object.__setattr__(self, "bounds", coerce_bounds(self.bounds))
        search = SearchSettings(
            population_sizes=(self.num_samples,) * self.iterations,
            momentum=self.momentum,
            min_std=self.min_std,
            include_mean=self.include_mean,
            return_best=self.return_best,
            early_stopping=self.early_stopping,
        )
        object.__setattr__(self, "_search", search)

    def optimize(
        self,
        cost_fn: CostFn,
        init_mean: Tensor,
        *,
        init_std: Tensor | float | None = None,
        proposals: Tensor | None = None,
        problem_ids: ProblemIds | None = None,
    ) -> Plan:
        """Minimise ``cost_fn`` from ``init_mean (P, H, A)``; see :class:`planners.Planner`.

        ``proposals (P, M, H, A)`` join (and are weighted with) the first population.
        """
        problem = prepare_problem(
            init_mean, init_std=init_std, default_std=self.init_std, proposals=proposals, problem_ids=problem_ids
        )
        bounds = resolve_bounds(self.bounds, problem.init_mean)
        streams = self._randomness.streams(problem.problem_ids, problem.init_mean.device)
        refit = SoftminRefit(self.temperature, adapt_std=self.adapt_std)
        return run_population_search(self._search, gaussian_draws(streams, bounds), refit, bounds, cost_fn, problem)
