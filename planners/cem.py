"""Cross-entropy method over action sequences, following the DINO-WM planning protocol."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

from planners.bounds import ActionBounds, coerce_bounds, resolve_bounds
from planners.early_stopping import EarlyStopping
from planners.elites import EliteRefit
from planners.population_search import MeanCandidate, SearchSettings, run_population_search
from planners.problem import prepare_problem
from planners.protocol import CostFn, Plan, ProblemIds
from planners.random_streams import SeededPlanner
from planners.sampling import gaussian_draws
from planners.settings_checks import check_float, check_int


@dataclass(frozen=True, kw_only=True, eq=False)
class CEM(SeededPlanner):
    """CEM with a diagonal Gaussian over (horizon, action_dim).

    Each iteration draws ``num_samples`` sequences from N(mean, std) (the first
    replaced by the mean itself when ``include_mean="every"``), keeps the
    ``num_elites`` cheapest, and refits mean and unbiased std to them. The
    defaults (300 / 30 / 30, std 1 around ``init_mean``, no momentum, return the
    final elite mean, mean kept as a candidate) follow the reference (DINO-WM)
    protocol step for step.

    bounds:         ``ActionBounds`` or ``(low, high)``; every candidate and the
                    result respect them (``mode`` "clip" or "truncate").
    momentum:       weight of the previous mean/std in each refit, in [0, 1).
    min_std:        floor on the refitted std (0 = none, as in the reference).
    return_best:    return the cheapest candidate seen instead of the final mean.
    early_stopping: per-problem stop when the elite cost stalls; None = off.
    """

    num_samples: int = 300
    num_elites: int = 30
    iterations: int = 30
    init_std: float = 1.0
    min_std: float = 0.0
    bounds: ActionBounds | tuple[float | Tensor, float | Tensor] | None = None
    momentum: float = 0.0
    include_mean: MeanCandidate = "every"
    return_best: bool = False
    early_stopping: EarlyStopping | None = None
    _search: SearchSettings = field(init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int("num_samples", self.num_samples, minimum=1)
        check_int("num_elites", self.num_elites, minimum=1)
        if self.num_elites > self.num_samples:
            raise ValueError(f"num_elites ({self.num_elites}) must be <= num_samples ({self.num_samples})")
        check_int("iterations", self.iterations, minimum=1)
        check_float("init_std", self.init_std, above=0.0)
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

        ``proposals (P, M, H, A)`` join the first population (clipped into the
        bounds), in addition to the ``num_samples`` random candidates.
        """
        problem = prepare_problem(
            init_mean, init_std=init_std, default_std=self.init_std, proposals=proposals, problem_ids=problem_ids
        )
        bounds = resolve_bounds(self.bounds, problem.init_mean)
        streams = self._randomness.streams(problem.problem_ids, problem.init_mean.device)
        refit = EliteRefit(self.num_elites)
        return run_population_search(self._search, gaussian_draws(streams, bounds), refit, bounds, cost_fn, problem)
