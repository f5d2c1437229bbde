"""Random shooting: score one batch of random sequences, keep the cheapest."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

from planners.bounds import ActionBounds, coerce_bounds, resolve_bounds
from planners.population_search import MeanCandidate, RefitResult, SearchSettings, run_population_search
from planners.problem import prepare_problem
from planners.protocol import CostFn, Plan, ProblemIds
from planners.random_streams import SeededPlanner
from planners.sampling import gaussian_draws, uniform_draws
from planners.settings_checks import check_choice, check_float, check_int

Distribution = Literal["gaussian", "uniform"]


def _keep_best(population: Tensor, costs: Tensor, mean: Tensor, std: Tensor) -> RefitResult:
    # Random shooting never refits; the best cost is its only "elite" summary.
    return RefitResult(mean, std, costs.min(dim=1).values)


@dataclass(frozen=True, kw_only=True, eq=False)
class RandomShooting(SeededPlanner):
    """One round of ``num_samples`` candidates; returns the cheapest.

    distribution: "gaussian" = N(init_mean, init_std) (clipped/truncated to
                  ``bounds``); "uniform" = uniform over ``bounds`` (must be finite).
    include_mean: "every"/"last" (same thing here, one round) put ``init_mean``
                  among the candidates, so a warm start is never made worse.
    """

    num_samples: int = 1000
    init_std: float = 1.0
    distribution: Distribution = "gaussian"
    bounds: ActionBounds | tuple[float | Tensor, float | Tensor] | None = None
    include_mean: MeanCandidate = "every"
    _search: SearchSettings = field(init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int("num_samples", self.num_samples, minimum=1)
        check_float("init_std", self.init_std, above=0.0)
        check_choice("distribution", self.distribution, ("gaussian", "uniform"))
        object.__setattr__(self, "bounds", coerce_bounds(self.bounds))
        search = SearchSettings(population_sizes=(self.num_samples,), include_mean=self.include_mean, return_best=True)
        object.__setattr__(self, "_search", search)
        if self.distribution == "uniform":
            finite = self.bounds is not None and all(
                bool(torch.isfinite(torch.as_tensor(v, dtype=torch.float64)).all())
                for v in (self.bounds.low, self.bounds.high)
            )
            if not finite:
                raise ValueError('distribution="uniform" needs finite bounds')

    @property
    def iterations(self) -> int:
        return 1

    def optimize(
        self,
        cost_fn: CostFn,
        init_mean: Tensor,
        *,
        init_std: Tensor | float | None = None,
        proposals: Tensor | None = None,
        problem_ids: ProblemIds | None = None,
    ) -> Plan:
        """Best of ``num_samples`` (+ proposals, + init_mean) candidates; see :class:`planners.Planner`."""
        problem = prepare_problem(
            init_mean, init_std=init_std, default_std=self.init_std, proposals=proposals, problem_ids=problem_ids
        )
        bounds = resolve_bounds(self.bounds, problem.init_mean)
        streams = self._randomness.streams(problem.problem_ids, problem.init_mean.device)
        draws = uniform_draws(streams, bounds) if self.distribution == "uniform" else gaussian_draws(streams, bounds)
        return run_population_search(self._search, draws, _keep_best, bounds, cost_fn, problem)
