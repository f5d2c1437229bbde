"""Sampling-based planners over action sequences, for any batched cost function.

``planners`` knows nothing about world models: it needs only torch. A cost
function maps ``actions (n_problems, n_samples, horizon, action_dim)`` to
``costs (n_problems, n_samples)``; a planner returns a :class:`Plan`::

    cem = planners.CEM(num_samples=300, num_elites=30, iterations=30, seed=0)
    plan = cem.optimize(cost_fn, init_mean)        # init_mean: (P, H, A)
    plan.actions, plan.costs, plan.history.best    # (P, H, A), (P,), (T, P)

``GradientRefinement(base=CEM(...))`` polishes a sampling planner's result by
gradient descent when the cost function is differentiable.
"""

from planners.bounds import ActionBounds
from planners.cem import CEM
from planners.cost_evaluation import NonFiniteCostError
from planners.early_stopping import EarlyStopping
from planners.gradient_refinement import GradientRefinement
from planners.icem import ICEM
from planners.mppi import MPPI
from planners.protocol import CostFn, CostHistory, Plan, Planner
from planners.random_shooting import RandomShooting
from planners.receding_horizon import RecedingHorizon, shift_plan

__all__ = [
    "ActionBounds",
    "CEM",
    "CostFn",
    "CostHistory",
    "EarlyStopping",
    "GradientRefinement",
    "ICEM",
    "MPPI",
    "NonFiniteCostError",
    "Plan",
    "Planner",
    "RandomShooting",
    "RecedingHorizon",
    "shift_plan",
]
