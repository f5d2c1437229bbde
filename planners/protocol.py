"""What every planner promises: the cost-function contract, the result type, the call.

Shape conventions used throughout the package:

* ``P`` = n_problems  (independent problems solved in one call, e.g. one per environment)
* ``N`` = n_samples   (candidate action sequences per problem and iteration)
* ``H`` = horizon, ``A`` = action_dim
* ``T`` = number of iterations the planner actually ran
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from torch import Tensor

CostFn = Callable[[Tensor], Tensor]
"""Batched cost: ``actions (P, N, H, A) -> costs (P, N)``; lower is better.

``N`` may differ between calls (populations can shrink, proposals are appended,
the returned mean is scored with ``N == 1``), so a cost function must accept any
``N``. Sampling planners call it under ``torch.no_grad()``. Non-finite costs
(nan, +inf, -inf) mean "infeasible": they rank after every finite cost and are
never used to refit a sampling distribution.
"""

ProblemIds = Tensor | Sequence[int]


@dataclass(frozen=True)
class CostHistory:
    """Per-iteration diagnostics; row ``t`` describes iteration ``t``.

    best:       (T, P) lowest cost in iteration ``t``'s population.
    elite_mean: (T, P) mean cost of what the planner refits to (CEM/iCEM: the
                finite elites; MPPI: the weight-averaged cost; random shooting:
                the single best sample).

    A problem that stopped early keeps repeating its last values in later rows.
    """

    best: Tensor
    elite_mean: Tensor


@dataclass(frozen=True)
class Plan:
    """The result of one ``optimize`` call.

    actions:    (P, H, A) optimised sequence per problem (same device/dtype as init_mean).
    costs:      (P,) cost of ``actions`` as returned by the cost function
                (+inf where that cost was non-finite).
    history:    per-iteration costs, see :class:`CostHistory`.
    iterations: (P,) int64, iterations each problem ran (< configured when it stopped early).
    elites:     (P, E, H, A) final elite set for planners that keep one (CEM, iCEM),
                best first; ``None`` otherwise. Feed it back (shifted) as ``proposals``.
    """

    actions: Tensor
    costs: Tensor
    history: CostHistory
    iterations: Tensor
    elites: Tensor | None = None


@runtime_checkable
class Planner(Protocol):
    """Anything that optimises action sequences against a batched cost.

    All arguments after ``init_mean`` are keyword-only so that planners can grow
    new optional inputs (e.g. a differentiable cost for gradient refinement)
    without breaking callers.
    """

    def optimize(
        self,
        cost_fn: CostFn,
        init_mean: Tensor,
        *,
        init_std: Tensor | float | None = None,
        proposals: Tensor | None = None,
        problem_ids: ProblemIds | None = None,
    ) -> Plan:
        """Optimise ``init_mean (P, H, A)`` against ``cost_fn``.

        init_std:    overrides the planner's initial std; scalar or broadcastable to (P, H, A).
        proposals:   (P, M, H, A) extra candidates scored in the first iteration.
        problem_ids: (P,) distinct ints naming each problem's random stream
                     (default ``0..P-1``); the same id gives the same noise wherever
                     the problem sits in the batch.
        """
        ...

    def manual_seed(self, seed: int) -> None:
        """Reset the planner's random state as if it had been built with ``seed``."""
        ...
