"""Elite selection and the Gaussian refit of CEM and iCEM."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from planners.population_search import RefitResult


def select_elites(population: Tensor, costs: Tensor, num_elites: int) -> tuple[Tensor, Tensor]:
    """The ``num_elites`` cheapest candidates per problem, cheapest first.

    population: (P, N, H, A); costs: (P, N) with +inf for infeasible candidates.
    Returns elites (P, E, H, A) and their costs (P, E). Selection is computed
    row by row (deterministic for a given row), so it does not depend on the
    other problems in the batch. topk and plain indexing are used because they
    are several times faster than a stable sort and ``take_along_dim`` here.
    """
    elite_costs, order = torch.topk(costs, num_elites, dim=1, largest=False, sorted=True)
    rows = torch.arange(population.shape[0], device=population.device).unsqueeze(1)
    return population[rows, order], elite_costs


def fit_diagonal_gaussian(elites: Tensor, feasible: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Mean and (Bessel-corrected) std of the feasible elites.

    elites: (P, E, H, A); feasible: (P, E) bool, at least one True per problem.
    Returns mean (P, H, A), std (P, H, A) and feasible count (P,). With a
    single feasible elite the std is 0 (``min_std`` then sets the floor).
    """
    count = feasible.sum(dim=1)
    if bool(feasible.all()):
        # Common case: the reference refit (mean, unbiased std), written out
        # because Tensor.std over a middle dimension is ~15x slower on CPU.
        n_elites = elites.shape[1]
        mean = elites.sum(dim=1) / n_elites
        deviation = elites - mean.unsqueeze(1)
        variance = (deviation * deviation).sum(dim=1) / max(n_elites - 1, 1)
        return mean, variance.sqrt(), count
    weights = feasible.to(elites.dtype)[:, :, None, None]
    denominator = count.to(elites.dtype)[:, None, None]
    mean = (elites * weights).sum(dim=1) / denominator
    deviation = (elites - mean.unsqueeze(1)) * weights
    variance = (deviation * deviation).sum(dim=1) / (denominator - 1).clamp_min(1)
    return mean, variance.sqrt(), count


@dataclass(frozen=True)
class EliteRefit:
    """Refit to the ``num_elites`` best candidates; carry the best ``num_kept`` over.

    Candidates with non-finite cost are never used: if fewer than
    ``num_elites`` are finite, the refit uses only the finite ones.
    """

    num_elites: int
    num_kept: int = 0

    def __call__(self, population: Tensor, costs: Tensor, mean: Tensor, std: Tensor) -> RefitResult:
        elites, elite_costs = select_elites(population, costs, self.num_elites)
        feasible = torch.isfinite(elite_costs)
        new_mean, new_std, count = fit_diagonal_gaussian(elites, feasible)
        elite_cost = torch.where(feasible, elite_costs, 0.0).sum(dim=1) / count.clamp_min(1)
        carry = elites[:, : self.num_kept] if self.num_kept > 0 else None
        return RefitResult(new_mean, new_std, elite_cost, carry=carry, elites=elites)
