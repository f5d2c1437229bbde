"""iCEM: CEM with coloured noise, elite reuse and a shrinking population (Pinneri et al., 2020)."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

from planners.bounds import ActionBounds, coerce_bounds, resolve_bounds
from planners.early_stopping import EarlyStopping
from planners.elites import EliteRefit
from planners.population_search import (
    MeanCandidate,
    SearchSettings,
    decaying_population_sizes,
    run_population_search,
)
from planners.problem import prepare_problem
from planners.protocol import CostFn, Plan, ProblemIds
from planners.random_streams import SeededPlanner
from planners.sampling import gaussian_draws
from planners.settings_checks import check_float, check_int


@dataclass(frozen=True, kw_only=True, eq=False)
class ICEM(SeededPlanner):
    """Improved CEM.

    noise_beta:       exponent of the 1/f**beta noise along the horizon (0 = white;
                      larger = smoother sequences). The noise is circular over the
                      horizon, as in the FFT construction of the paper.
    keep_fraction:    fraction of each iteration's elites re-scored in the next
                      population (``round(keep_fraction * num_elites)`` sequences).
    population_decay: iteration t draws ``max(num_samples * decay**-t, min(2 * num_elites,
                      num_samples))`` fresh samples; 1.0 keeps the population constant.
    include_mean:     "last" (paper): the mean joins the final population only.
    return_best:      True (paper): return the cheapest sequence seen.
    Other settings as in :class:`planners.CEM`; ``momentum`` defaults to the paper's 0.1.
    """

    num_samples: int = 300
    num_elites: int = 30
    iterations: int = 10
    init_std: float = 1.0
    min_std: float = 0.0
    noise_beta: float = 2.0
    keep_fraction: float = 0.3
    population_decay: float = 1.25
    bounds: ActionBounds | tuple[float | Tensor, float | Tensor] | None = None
    momentum: float = 0.1
    include_mean: MeanCandidate = "last"
    return_best: bool = True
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
        check_float("noise_beta", self.noise_beta, at_least=0.0)
        check_float("keep_fraction", self.keep_fraction, at_least=0.0)
        if self.keep_fraction > 1.0:
            raise ValueError(f"keep_fraction must be <= 1, got {self.keep_fraction}")
        check_float("population_decay", self.population_decay, at_least=1.0)
        object.__setattr__(self, "bounds", coerce_bounds(self.bounds))
        search = SearchSettings(
            population_sizes=decaying_population_sizes(
                self.num_samples, self.iterations, self.population_decay, 2 * self.num_elites
            ),
            momentum=self.momentum,
            min_std=self.min_std,
            include_mean=self.include_mean,
            return_best=self.return_best,
            early_stopping=self.early_stopping,
        )
        object.__setattr__(self, "_search", search)

    @property
    def population_sizes(self) -> tuple[int, ...]:
        """Fresh samples drawn in each iteration (kept elites and proposals come on top)."""
        return self._search.population_sizes

    @property
    def num_kept(self) -> int:
        return int(round(self.keep_fraction * self.num_elites))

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

        ``proposals (P, M, H, A)`` join the first population; pass the previous
        step's shifted ``plan.elites`` here to get the paper's elite shifting.
        """
        problem = prepare_problem(
            init_mean, init_std=init_std, default_std=self.init_std, proposals=proposals, problem_ids=problem_ids
        )
        bounds = resolve_bounds(self.bounds, problem.init_mean)
        streams = self._randomness.streams(problem.problem_ids, problem.init_mean.device)
        refit = EliteRefit(self.num_elites, num_kept=self.num_kept)
        draws = gaussian_draws(streams, bounds, beta=self.noise_beta)
        return run_population_search(self._search, draws, refit, bounds, cost_fn, problem)
