"""Gradient refinement: a sampling planner's result polished by gradient descent on the cost.

Sampling planners find the right basin but resolve its bottom only as finely as
their samples fall; a narrow valley needs many consistent small moves of every
action at once, which a differentiable cost's gradient gives directly. So the
refinement runs the base planner (CEM by default), then Adam on its returned
sequence and its best elites through ``cost_fn``, and returns the cheapest
sequence seen, never one costlier than the base planner's own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from planners.bounds import resolve_bounds
from planners.cem import CEM
from planners.cost_evaluation import evaluate_costs
from planners.protocol import CostFn, CostHistory, Plan, Planner, ProblemIds
from planners.settings_checks import check_float, check_int


@dataclass(frozen=True, kw_only=True, eq=False)
class GradientRefinement:
    """Run ``base``, then ``steps`` Adam steps (learning rate ``lr``) on its plan and its
    ``num_refined - 1`` best elites, all problems in one batch.

    ``cost_fn`` must be differentiable with respect to its ``actions (P, N, H, A)``
    (a world model's rollout is); the base planner still calls it under
    ``torch.no_grad()``. Bounds are the base planner's: refined actions are clamped
    into them after every step. ``Plan.history`` gains one last row: the best cost
    after refinement and the mean cost of the refined set.
    """

    base: Planner = field(default_factory=CEM)
    steps: int = 20
    lr: float = 0.05
    num_refined: int = 4

    def __post_init__(self) -> None:
        check_int("steps", self.steps, minimum=1)
        check_float("lr", self.lr, above=0.0)
        check_int("num_refined", self.num_refined, minimum=1)
        if not callable(getattr(self.base, "optimize", None)):
            raise ValueError(f"base must be a planner with optimize(...), got {self.base!r}")

    def manual_seed(self, seed: int) -> None:
        self.base.manual_seed(seed)

    def optimize(
        self,
        cost_fn: CostFn,
        init_mean: Tensor,
        *,
        init_std: Tensor | float | None = None,
        proposals: Tensor | None = None,
        problem_ids: ProblemIds | None = None,
    ) -> Plan:
        """Minimise ``cost_fn`` from ``init_mean (P, H, A)``; see :class:`planners.Planner`."""
        plan = self.base.optimize(cost_fn, init_mean, init_std=init_std, proposals=proposals,
                                  problem_ids=problem_ids)
        start = plan.actions.unsqueeze(1)  # (P, 1, H, A)
        if plan.elites is not None and self.num_refined > 1:
            start = torch.cat([start, plan.elites[:, : self.num_refined - 1]], dim=1)
        bounds = resolve_bounds(getattr(self.base, "bounds", None), init_mean)
        with torch.inference_mode(False):  # ordinary tensors: they are updated under autograd below
            best_actions, best_costs = plan.actions.clone(), plan.costs.clone()
            rows = torch.arange(len(best_costs), device=best_costs.device)

        def keep_cheapest(candidates: Tensor, costs: Tensor) -> None:
            """Replace a problem's best where one of its candidates (P, R, H, A) costs less."""
            costs = costs.detach().where(torch.isfinite(costs), torch.full_like(costs, float("inf")))
            cheapest = costs.argmin(dim=1)
            better = costs[rows, cheapest].to(best_costs.dtype) < best_costs
            best_actions[better] = candidates.detach()[rows, cheapest][better].to(best_actions.dtype)
            best_costs[better] = costs[rows, cheapest][better].to(best_costs.dtype)

        # inference_mode(False): callers often plan inside inference mode, which forbids autograd.
        with torch.inference_mode(False), torch.enable_grad():
            x = start.detach().clone().requires_grad_(True)
            optimiser = torch.optim.Adam([x], lr=self.lr)
            for _ in range(self.steps):
                costs = cost_fn(x)
                if not isinstance(costs, Tensor) or tuple(costs.shape) != tuple(x.shape[:2]):
                    shape = tuple(costs.shape) if isinstance(costs, Tensor) else type(costs).__name__
                    raise ValueError(f"cost_fn returned {shape} for actions of shape {tuple(x.shape)}; "
                                     f"expected a tensor of shape {tuple(x.shape[:2])}")
                if not costs.requires_grad:
                    raise ValueError("cost_fn is not differentiable with respect to the actions (its costs carry "
                                     "no gradient); GradientRefinement needs a differentiable cost: use the base "
                                     "planner alone for a black-box one")
                keep_cheapest(x, costs)  # the costs of x before this step
                finite = torch.isfinite(costs)
                optimiser.zero_grad()
                costs.where(finite, torch.zeros_like(costs)).sum().backward()
                optimiser.step()
                with torch.no_grad():
                    x.copy_(bounds.clamp_samples(x))
            refined = x.detach()
        final = evaluate_costs(cost_fn, refined)  # (P, R), +inf where non-finite
        keep_cheapest(refined, final)
        refined_mean = final.where(torch.isfinite(final), best_costs[:, None]).mean(dim=1)
        history = CostHistory(best=torch.cat([plan.history.best, best_costs[None].to(plan.history.best.dtype)]),
                              elite_mean=torch.cat([plan.history.elite_mean,
                                                    refined_mean[None].to(plan.history.elite_mean.dtype)]))
        return Plan(actions=best_actions, costs=best_costs, history=history, iterations=plan.iterations,
                    elites=plan.elites)
