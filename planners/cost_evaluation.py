"""Calling a user cost function safely: shape check, no autograd, non-finite handling."""

from __future__ import annotations

import torch
from torch import Tensor

from planners.protocol import CostFn


class NonFiniteCostError(ValueError):
    """Every candidate of some problem got a non-finite cost, so nothing can be selected."""


def evaluate_costs(
    cost_fn: CostFn,
    population: Tensor,
    *,
    must_have_finite: Tensor | None = None,
    iteration: int | None = None,
) -> Tensor:
    """Score ``population (P, N, H, A)``; returns costs (P, N) with non-finite -> +inf.

    Non-finite costs (nan, +inf, -inf) all become +inf, so they sort after every
    finite cost and can be masked out of refits. ``must_have_finite`` (P,) bool
    marks the problems that need at least one finite cost; if any of them has
    none, :class:`NonFiniteCostError` names them. Raises ``ValueError`` when
    ``cost_fn`` returns anything but a real tensor of shape (P, N).
    """
    with torch.no_grad():
        costs = cost_fn(population)
    expected = tuple(population.shape[:2])
    if not isinstance(costs, Tensor):
        raise ValueError(
            f"cost_fn must return a tensor of shape (n_problems, n_samples) = {expected}, "
            f"got {type(costs).__name__}"
        )
    if tuple(costs.shape) != expected:
        raise ValueError(
            f"cost_fn returned shape {tuple(costs.shape)} for actions of shape "
            f"{tuple(population.shape)}; expected (n_problems, n_samples) = {expected}"
        )
    if costs.is_complex():
        raise ValueError(f"cost_fn must return real costs, got dtype {costs.dtype}")
    if not costs.is_floating_point():
        costs = costs.to(population.dtype)
    costs = costs.to(population.device)
    finite = torch.isfinite(costs)
    costs = torch.where(finite, costs, torch.full_like(costs, float("inf")))
    if must_have_finite is not None:
        hopeless = must_have_finite & ~finite.any(dim=1)
        if bool(hopeless.any()):
            where = f" at iteration {iteration}" if iteration is not None else ""
            raise NonFiniteCostError(
                f"all {expected[1]} candidate costs are non-finite{where} for problem index(es) "
                f"{hopeless.nonzero().flatten().tolist()}; check the cost function or the action bounds"
            )
    return costs
