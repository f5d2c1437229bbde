"""Receding-horizon (MPC) use of a planner: execute a prefix, shift, warm-start."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from torch import Tensor

from planners.problem import resolve_problem_ids
from planners.protocol import CostFn, Plan, Planner, ProblemIds

FillMode = Literal["zeros", "last"]


def shift_plan(actions: Tensor, steps: int, fill: FillMode = "zeros") -> Tensor:
    """Drop the first ``steps`` actions of each sequence and pad at the end.

    actions: (..., H, A), e.g. (P, H, A) plans or (P, E, H, A) elites.
    Returns a new tensor of the same shape: ``out[..., :H-steps, :] =
    actions[..., steps:, :]`` and the last ``steps`` rows are zeros (the prior
    mean in normalised action space) or copies of the input's last action.
    """
    if not isinstance(actions, Tensor) or actions.dim() < 2:
        raise ValueError("actions must be a tensor of shape (..., horizon, action_dim)")
    horizon = actions.shape[-2]
    if isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= horizon:
        raise ValueError(f"steps must be an int in [0, horizon={horizon}], got {steps!r}")
    if fill not in ("zeros", "last"):
        raise ValueError(f'fill must be "zeros" or "last", got {fill!r}')
    if steps == 0:
        return actions.clone()
    tail_shape = (*actions.shape[:-2], steps, actions.shape[-1])
    if fill == "zeros":
        tail = actions.new_zeros(tail_shape)
    else:
        tail = actions[..., -1:, :].expand(tail_shape)
    return torch.cat([actions[..., steps:, :], tail], dim=-2)


class RecedingHorizon:
    """Plan, return the first ``execute_steps`` actions, keep the shifted plan as warm start.

    reuse_elites: number of the previous plan's best elites (shifted the same
    way) passed as ``proposals`` to the next call (iCEM's elite shifting);
    needs a planner that fills ``Plan.elites`` (CEM, iCEM).

    Example::

        mpc = RecedingHorizon(planners.CEM(), execute_steps=1)
        mpc.reset(torch.zeros(n_envs, horizon, action_dim))
        while running:
            actions = mpc.act(cost_fn)          # (n_envs, 1, action_dim)
            ...                                  # step the environments
            mpc.keep(still_running_indices)      # optional: drop finished envs
    """

    def __init__(
        self, planner: Planner, *, execute_steps: int = 1, fill: FillMode = "zeros", reuse_elites: int = 0
    ) -> None:
        if isinstance(execute_steps, bool) or not isinstance(execute_steps, int) or execute_steps < 1:
            raise ValueError(f"execute_steps must be an int >= 1, got {execute_steps!r}")
        if fill not in ("zeros", "last"):
            raise ValueError(f'fill must be "zeros" or "last", got {fill!r}')
        if isinstance(reuse_elites, bool) or not isinstance(reuse_elites, int) or reuse_elites < 0:
            raise ValueError(f"reuse_elites must be an int >= 0, got {reuse_elites!r}")
        self.planner = planner
        self.execute_steps = execute_steps
        self.fill: FillMode = fill
        self.reuse_elites = reuse_elites
        self._mean: Tensor | None = None
        self._ids: tuple[int, ...] = ()
        self._carried_elites: Tensor | None = None
        self.last_plan: Plan | None = None

    def reset(self, init_mean: Tensor, problem_ids: ProblemIds | None = None) -> None:
        """Start a new episode from ``init_mean (P, H, A)``; ids default to 0..P-1."""
        if not isinstance(init_mean, Tensor) or init_mean.dim() != 3:
            raise ValueError("init_mean must be a tensor of shape (n_problems, horizon, action_dim)")
        if self.execute_steps > init_mean.shape[1]:
            raise ValueError(f"execute_steps ({self.execute_steps}) exceeds the horizon ({init_mean.shape[1]})")
        # Checked as the planner checks them: a float id would silently round onto another's stream.
        self._ids = resolve_problem_ids(problem_ids, init_mean.shape[0])
        self._mean = init_mean.detach().clone()
        self._carried_elites = None
        self.last_plan = None

    @property
    def warm_start(self) -> Tensor:
        """(P, H, A) mean the next :meth:`act` starts from."""
        if self._mean is None:
            raise RuntimeError("call reset(init_mean) first")
        return self._mean

    @property
    def problem_ids(self) -> tuple[int, ...]:
        return self._ids

    def act(self, cost_fn: CostFn, *, init_std: Tensor | float | None = None) -> Tensor:
        """Optimise from the warm start; return the actions to execute, (P, execute_steps, A)."""
        plan = self.planner.optimize(
            cost_fn,
            self.warm_start,
            init_std=init_std,
            proposals=self._carried_elites,
            problem_ids=list(self._ids),
        )
        self.last_plan = plan
        self._mean = shift_plan(plan.actions, self.execute_steps, self.fill)
        self._carried_elites = None
        if self.reuse_elites > 0 and plan.elites is not None:
            self._carried_elites = shift_plan(plan.elites[:, : self.reuse_elites], self.execute_steps, self.fill)
        return plan.actions[:, : self.execute_steps]

    def keep(self, index: Tensor | Sequence[int] | Sequence[bool]) -> None:
        """Keep only the problems at ``index``: positions (e.g. of the unfinished envs) or a boolean
        mask over the current problems; their ids, and so their random streams, are unchanged."""
        chosen = torch.as_tensor(index)
        n_problems = len(self._ids)
        if chosen.dtype == torch.bool:
            if tuple(chosen.shape) != (n_problems,):
                raise ValueError(f"a boolean keep mask needs one entry per problem ({n_problems}), "
                                 f"got shape {tuple(chosen.shape)}")
            chosen = chosen.nonzero().flatten()
        elif chosen.is_floating_point() or chosen.is_complex():
            raise ValueError(f"keep takes integer positions or a boolean mask, got dtype {chosen.dtype}")
        positions = chosen.flatten().tolist()
        if any(not 0 <= i < n_problems for i in positions) or len(set(positions)) != len(positions):
            raise ValueError(f"keep positions must be distinct and in 0..{n_problems - 1}, got {positions}")
        mean = self.warm_start
        self._mean = mean[positions]
        self._ids = tuple(self._ids[i] for i in positions)
        if self._carried_elites is not None:
            self._carried_elites = self._carried_elites[positions]
